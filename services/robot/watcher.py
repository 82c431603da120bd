"""Following the fleet: which policy version the next episode runs, fetched, verified and loaded.

    watcher = ModelWatcher(session, keys, "bottle-cap", "latest", trusted, registry_root, cache_root,
                           trusted_keys_dir=M2R_HOME / "keys")
    watcher.start()                        # subscribes to m2r/<fleet>/models/bottle-cap/announce
    ...
    loaded, swapped = watcher.select()     # at each episode start, never during one

Selectors:
    latest     the newest version known: announced over Zenoh (and verified), or the registry's `latest`
    promoted   the `promoted` alias: changes put on m2r/<fleet>/models/<policy>/alias/promoted by
               `m2r models promote` / `rollback` (subscribed; asked of the trainer service at start, and
               again every ALIAS_ASK_RETRY_S until one answers), or the registry's promoted.json when there
               is a registry directory, re-read at every episode start; the newer of the two (by the
               change's wall-clock time) wins. A change takes effect at the next episode, its version
               prefetched meanwhile.
    v0003      exactly that version

Where a version's files come from, in order: the registry directory (`registry_root`, e.g. M2R_HOME/models
on a one-box fleet), the robot's cache (`cache_root`), else fetched over Zenoh into the cache
(trainer.registry.publish.fetch_version: manifest signature checked before any weight is asked for, every
file's sha256, safetensors only). A fetched manifest must also be the announced one (sha256 and signature
of the announcement, trainer.registry.announce.check_announcement). Loading is trainer.registry.store.
load_version (verified again), building every network (services.robot.runtime.LoadedPolicy) and, given
the robot's `observation_spec`, checking that the robot keeps the F/T rows the version reads per step.

A version that fails any of this is refused: counted (`refused_versions`), logged with the reason, never
tried again by this process, and the current version keeps running. A fetch that got nothing (the trainer
is not serving it, a timeout) is not a verdict on the version: counted (`fetch_failures`), tried again at
the next episode start. Announced versions are prefetched by a
worker thread (never in Zenoh's callback thread), so an episode start rarely waits for the network.

Trusted keys rotate: when a signature does not verify, the trusted keys are read again from
`trusted_keys_dir` (trainer.registry.trust.Keyring, at most once per `key_reread_s`, counted in
`trusted_key_rereads`) and the version is verified again before it is refused. A version refused for its
signature gets another chance once the trusted keys have changed.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.common.errors import M2RError
from services.common.keys import FleetKeys
from services.robot.robot import ObservationSpec
from services.robot.runtime import LoadedPolicy
from trainer.registry.trust import Keyring

log = logging.getLogger("m2r.robot.watcher")

SELECTORS = ("latest", "promoted")
# However many versions fail their signature, the trusted keys are read from disk at most this often.
KEY_REREAD_S = 30.0
# A robot following `promoted` that got no answer for the alias (no trainer service yet) asks this often.
ALIAS_ASK_RETRY_S = 5.0


@dataclass
class WatcherCounters:
    announcements: int = 0
    bad_announcements: int = 0
    fetched: int = 0
    fetch_failures: int = 0  # nothing came (trainer not serving, timeout): tried again next episode
    swaps: int = 0
    refused_versions: int = 0
    refused: dict[str, str] = field(default_factory=dict)  # version → why
    alias_changes: int = 0  # `promoted` alias changes heard (announced, or the answer to asking)
    bad_alias_changes: int = 0
    trusted_key_rereads: int = 0  # re-reads of the trusted keys after a signature did not verify


class ModelWatcher:
    def __init__(
        self,
        session,
        keys: FleetKeys,
        policy: str,
        selector: str,
        trusted: list,
        registry_root: Path | None,
        cache_root: Path,
        *,
        fetch_timeout_s: float = 10.0,
        device: str = "cpu",
        trusted_keys_dir: Path | None = None,
        key_reread_s: float = KEY_REREAD_S,
        alias_ask_retry_s: float = ALIAS_ASK_RETRY_S,
        clock: Callable[[], float] = time.monotonic,
        observation_spec: ObservationSpec | None = None,
        control_hz: float = 10.0,
    ) -> None:
        """`trusted`: the keys trusted now; `trusted_keys_dir` (None: a fixed set) is where they are read
        again after a signature failure; `observation_spec` (None: not checked) and `control_hz`: the
        robot's, a version it cannot feed is refused."""
        from trainer.registry import store

        if selector not in SELECTORS:
            store.version_number(selector)  # RegistryError for a malformed name
        self.session = session
        self.keys = keys
        self.policy_name = policy
        self.selector = selector
        self.keyring = Keyring(trusted, trusted_keys_dir, min_reread_s=key_reread_s, clock=clock)
        self.alias_ask_retry_s = alias_ask_retry_s
        self.registry_root = Path(registry_root) if registry_root else None
        self.cache_root = Path(cache_root)
        self.fetch_timeout_s = fetch_timeout_s
        self.device = device
        self.observation_spec = observation_spec
        self.period_s = 1.0 / control_hz
        self.counters = WatcherCounters()
        self.current: LoadedPolicy | None = None
        self._previous: LoadedPolicy | None = None  # the current one before the last swap
        self._lock = threading.Lock()  # the dictionaries below and the counters
        self._load_lock = threading.Lock()  # one fetch/load at a time
        self._announced: dict[str, object] = {}  # version → ModelAnnouncement (verified or not yet)
        self._ready: dict[str, LoadedPolicy] = {}
        self._alias = None  # the newest m2r.v1.AliasChange of `promoted` heard over Zenoh
        self._alias_answered = threading.Event()  # asked and answered, or a change arrived: stop asking
        self._untrusted: dict[str, int] = {}  # version refused for its signature → keyring generation then
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._subscriber = None
        self._alias_subscriber = None

    @property
    def trusted(self) -> list:
        """The public keys trusted now."""
        return self.keyring.keys

    @property
    def follows_alias(self) -> bool:
        return self.selector == "promoted" and self.session is not None

    @property
    def alias_answered(self) -> bool:
        """Following the alias over Zenoh: whether the trainer service answered for it (set or not yet),
        or a change arrived; until then it is asked again every alias_ask_retry_s."""
        return self._alias_answered.is_set()

    # -- the network side ---------------------------------------------------------------------------
    def start(self) -> None:
        if self.session is not None:
            # Announcements are rare and small: the default FIFO callback channel, no drop concerns.
            self._subscriber = self.session.declare_subscriber(
                self.keys.model_announce(self.policy_name), self._on_announcement
            )
        if self.follows_alias:
            # Declared before the first query goes out, so no change falls between the answer and it.
            self._alias_subscriber = self.session.declare_subscriber(
                self.keys.model_alias(self.policy_name, "promoted"), self._on_alias_change
            )
        self._worker = threading.Thread(target=self._work, name="m2r-robot-models", daemon=True)
        self._worker.start()

    def close(self) -> None:
        self._stop.set()
        self._queue.put(None)
        for sub in (self._subscriber, self._alias_subscriber):
            if sub is not None:
                sub.undeclare()
        self._subscriber = self._alias_subscriber = None
        if self._worker is not None:
            self._worker.join(self.fetch_timeout_s + 5.0)

    def _on_announcement(self, sample) -> None:
        from trainer.registry.announce import decode_announcement

        try:
            ann = decode_announcement(sample.payload.to_bytes())
        except M2RError as e:
            self._count("bad_announcements")
            log.warning("ignoring an undecodable model announcement: %s", e)
            return
        if ann.policy != self.policy_name:
            return
        log.info("announced: %s/%s", ann.policy, ann.version)
        with self._lock:
            self.counters.announcements += 1
            self._announced[ann.version] = ann
        if self.selector == "latest" or self.selector == ann.version:
            self._queue.put(ann.version)

    def _on_alias_change(self, sample) -> None:
        from trainer.registry.alias_wire import decode_alias_change

        try:
            change = decode_alias_change(sample.payload.to_bytes())
        except M2RError as e:
            self._count("bad_alias_changes")
            log.warning("ignoring a bad alias change on %s: %s", sample.key_expr, e)
            return
        if (change.policy, change.alias) != (self.policy_name, "promoted"):
            return
        self._alias_answered.set()
        self._take_alias(change, "announced")

    def _take_alias(self, change, how: str) -> None:
        """Remember the alias change unless an already known one is newer; prefetch its version."""
        with self._lock:
            known = self._alias
            # older: e.g. the answer to asking, overtaken by a change announced meanwhile; equal: the
            # same change heard twice (announced and asked for), not another one
            if known is not None and change.changed_wall_ns <= known.changed_wall_ns:
                return
            self._alias = change
            self.counters.alias_changes += 1
        was = f", was {change.previous}" if change.previous else ""
        log.info(
            "%s/promoted is %s (%s: %s%s), from the next episode on",
            change.policy,
            change.version,
            how,
            change.action or "change",
            was,
        )
        self._queue.put(change.version)

    def _ask_alias(self) -> None:
        """Ask the registry's server (the trainer service) for the alias, once it answers."""
        from trainer.registry.alias_wire import query_alias
        from trainer.registry.errors import FetchError

        try:
            change = query_alias(
                self.session, self.keys, self.policy_name, "promoted", timeout_s=self.fetch_timeout_s
            )
        except FetchError as e:
            log.info("%s; asking again in %.0f s", e, self.alias_ask_retry_s)
            return
        self._alias_answered.set()
        if change is not None:
            self._take_alias(change, "asked for")

    def _work(self) -> None:
        """The worker thread: asks for the alias until answered, prefetches what is announced."""
        while not self._stop.is_set():
            asking = self.follows_alias and not self._alias_answered.is_set()
            if asking:
                self._ask_alias()
                asking = not self._alias_answered.is_set()
            try:
                version = self._queue.get(timeout=self.alias_ask_retry_s if asking else None)
            except queue.Empty:
                continue
            if version is None:
                return
            current = self.current
            if current is None or current.version != version:
                self._obtain(version)

    # -- choosing -----------------------------------------------------------------------------------
    def desired(self) -> str | None:
        """The version the selector names now (None: none known yet)."""
        from trainer.registry import aliases, store
        from trainer.registry.errors import RegistryError

        if self.selector not in SELECTORS:
            return self.selector
        if self.selector == "promoted":
            return self._promoted()
        from_registry = None
        if self.registry_root is not None:
            try:
                from_registry = aliases.resolve(self.registry_root, self.policy_name, self.selector)
            except RegistryError:
                from_registry = None
        with self._lock:
            candidates = [v for v in self._announced if v not in self.counters.refused]
        if from_registry is not None:
            candidates.append(from_registry)
        return max(candidates, key=store.version_number) if candidates else None

    def _promoted(self) -> str | None:
        """The newer of the registry's promoted.json (if any) and the last change heard over Zenoh."""
        from trainer.registry import aliases, store
        from trainer.registry.errors import RegistryError

        options: list[tuple[int, str]] = []
        if self.registry_root is not None:
            try:
                record = aliases.read_alias(
                    store.policy_dir(self.registry_root, self.policy_name), "promoted"
                )
            except RegistryError as e:
                log.warning("ignoring the registry's promoted alias: %s", e)
                record = None
            if record is not None:
                options.append((int(record.get("updated_wall_ns", 0)), record["version"]))
        with self._lock:
            heard = self._alias
        if heard is not None:
            options.append((heard.changed_wall_ns, heard.version))
        return max(options)[1] if options else None

    def _reconsider_untrusted(self) -> None:
        """Versions refused for their signature are tried again once the trusted keys changed (read
        again at most once per key_reread_s while any such version is waiting)."""
        with self._lock:
            if not self._untrusted:
                return
        self._reread_keys()
        with self._lock:
            for version, generation in list(self._untrusted.items()):
                if generation < self.keyring.generation:
                    del self._untrusted[version]
                    self.counters.refused.pop(version, None)
                    log.info("%s/%s: the trusted keys changed, trying it again", self.policy_name, version)

    def _reread_keys(self) -> bool:
        changed = self.keyring.reread()
        with self._lock:
            self.counters.trusted_key_rereads = self.keyring.rereads
        return changed

    def _count(self, counter: str) -> None:
        """One more of `counter`: the Zenoh callbacks, the worker and the episode loop all count."""
        with self._lock:
            setattr(self.counters, counter, getattr(self.counters, counter) + 1)

    def select(self) -> tuple[LoadedPolicy | None, bool]:
        """The policy for the next episode and whether it changed: the desired version if it loads, else
        the current one (a refused version is not retried, unless it was refused for a signature and the
        trusted keys changed since)."""
        self._reconsider_untrusted()
        version = self.desired()
        current = self.current
        if version is None or (current is not None and version == current.version):
            return current, False
        loaded = self._obtain(version)
        if loaded is None:
            return current, False
        with self._lock:
            self._ready.clear()  # taken now; older prefetched versions are not wanted any more
            self.counters.swaps += 0 if current is None else 1
        self._previous, self.current = current, loaded
        log.info(
            "policy %s/%s for the next episode%s",
            self.policy_name,
            version,
            f" (was {current.version})" if current else "",
        )
        return loaded, True

    def refuse_current(self, why: str) -> LoadedPolicy | None:
        """The version select() just took failed at its episode start: refuse it (counted, never tried
        again) and go back to the one before it (None: none), which is returned."""
        failed = self.current
        if failed is None:
            return None
        self._refuse(failed.version, why)
        with self._lock:
            if self._previous is not None:
                self.counters.swaps -= 1  # counted when it was taken; no swap happened
        self.current, self._previous = self._previous, None
        return self.current

    def _obtain(self, version: str) -> LoadedPolicy | None:
        """The loaded version (prefetched, or loaded now), or None when it is refused or cannot be had.
        One load at a time: an episode start that wants the version the worker is fetching waits for it."""
        with self._load_lock:
            with self._lock:
                if version in self.counters.refused:
                    return None
                if version in self._ready:
                    return self._ready[version]
            return self._load(version)

    def _load(self, version: str) -> LoadedPolicy | None:
        """Find, verify and build `version`; None (refused, counted) when anything is wrong with it."""
        from trainer.registry.errors import FetchError, SignatureError

        rereads = self.keyring.rereads
        try:
            loaded = self._load_trusting_rotated_keys(version)
        except FetchError as e:
            self._count("fetch_failures")
            log.warning("cannot fetch %s/%s yet: %s; will try again", self.policy_name, version, e)
            return None
        except SignatureError as e:
            reread = (
                f" (also after re-reading {self.keyring.describe()})"
                if self.keyring.rereads > rereads
                else ""
            )
            self._refuse(version, f"{e}{reread}", untrusted=True)
            return None
        except (M2RError, OSError, ValueError, TypeError, KeyError, RuntimeError) as e:
            self._refuse(version, str(e))
            return None
        with self._lock:
            if self.selector in SELECTORS or version == self.selector:
                self._ready[version] = loaded
        return loaded

    def _load_trusting_rotated_keys(self, version: str) -> LoadedPolicy:
        """A signature that does not verify may be by a key trusted since start: read the trusted keys
        again (rate-limited) and, if they changed, verify once more."""
        from trainer.registry.errors import SignatureError

        try:
            return self._load_or_raise(version)
        except SignatureError:
            if not self._reread_keys():
                raise
        log.info("%s/%s: verifying again with the re-read trusted keys", self.policy_name, version)
        return self._load_or_raise(version)

    def _refuse(self, version: str, why: str, *, untrusted: bool = False) -> None:
        with self._lock:
            self.counters.refused_versions += 1
            self.counters.refused[version] = why
            if untrusted:
                self._untrusted[version] = self.keyring.generation
        log.error("REFUSED policy %s/%s: %s; keeping the current version", self.policy_name, version, why)

    def _load_or_raise(self, version: str) -> LoadedPolicy:
        from trainer.registry import store
        from trainer.registry.announce import check_announcement
        from trainer.registry.errors import RegistryError
        from trainer.registry.publish import fetch_version

        expect = (self.policy_name, version)
        path = None
        if self.registry_root is not None:
            candidate = store.policy_dir(self.registry_root, self.policy_name) / version
            if candidate.is_dir():
                path = candidate
        if path is None:
            cached = store.policy_dir(self.cache_root, self.policy_name) / version
            if cached.is_dir():
                path = cached
            elif self.session is None:
                raise RegistryError(f"{self.policy_name}/{version}: not in the registry and no Zenoh session")
            else:
                path = fetch_version(
                    self.session,
                    self.keys,
                    self.policy_name,
                    version,
                    self.cache_root,
                    self.keyring.keys,
                    timeout_s=self.fetch_timeout_s,
                )
                self._count("fetched")
        with self._lock:
            ann = self._announced.get(version)
        if ann is not None:
            check_announcement(ann, (path / store.MANIFEST).read_bytes(), self.keyring.keys)
        mv = store.load_version(path, self.keyring.keys, expect=expect)
        loaded = LoadedPolicy.from_model_version(mv, device=self.device)
        if self.observation_spec is not None:  # else it would fail only once it is the current version
            loaded.check_robot(self.observation_spec, self.period_s)
        return loaded
