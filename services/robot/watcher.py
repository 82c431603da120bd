"""Following the fleet: which policy version the next episode runs, fetched, verified and loaded.

    watcher = ModelWatcher(session, keys, "bottle-cap", "latest", trusted, registry_root, cache_root)
    watcher.start()                        # subscribes to m2r/<fleet>/models/bottle-cap/announce
    ...
    loaded, swapped = watcher.select()     # at each episode start, never during one

Selectors:
    latest     the newest version known: announced over Zenoh (and verified), or the registry's `latest`
    promoted   the registry's `promoted` alias, re-read at every episode start, so `m2r models promote`
               and `m2r models rollback` take effect at the next episode
    v0003      exactly that version

Where a version's files come from, in order: the registry directory (`registry_root`, e.g. M2R_HOME/models
on a one-box fleet), the robot's cache (`cache_root`), else fetched over Zenoh into the cache
(trainer.registry.publish.fetch_version: manifest signature checked before any weight is asked for, every
file's sha256, safetensors only). A fetched manifest must also be the announced one (sha256 and signature
of the announcement, trainer.registry.announce.check_announcement). Loading is trainer.registry.store.
load_version (verified again) and building every network (services.robot.runtime.LoadedPolicy).

A version that fails any of this is refused: counted (`refused_versions`), logged with the reason, never
tried again by this process, and the current version keeps running. A fetch that got nothing (the trainer
is not serving it, a timeout) is not a verdict on the version: counted (`fetch_failures`), tried again at
the next episode start. Announced versions are prefetched by a
worker thread (never in Zenoh's callback thread), so an episode start rarely waits for the network.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path

from services.common.errors import M2RError
from services.common.keys import FleetKeys
from services.robot.runtime import LoadedPolicy

log = logging.getLogger("m2r.robot.watcher")

SELECTORS = ("latest", "promoted")


@dataclass
class WatcherCounters:
    announcements: int = 0
    bad_announcements: int = 0
    fetched: int = 0
    fetch_failures: int = 0  # nothing came (trainer not serving, timeout): tried again next episode
    swaps: int = 0
    refused_versions: int = 0
    refused: dict[str, str] = field(default_factory=dict)  # version → why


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
    ) -> None:
        from trainer.registry import store

        if selector not in SELECTORS:
            store.version_number(selector)  # RegistryError for a malformed name
        self.session = session
        self.keys = keys
        self.policy_name = policy
        self.selector = selector
        self.trusted = trusted
        self.registry_root = Path(registry_root) if registry_root else None
        self.cache_root = Path(cache_root)
        self.fetch_timeout_s = fetch_timeout_s
        self.device = device
        self.counters = WatcherCounters()
        self.current: LoadedPolicy | None = None
        self._lock = threading.Lock()  # the dictionaries below and the counters
        self._load_lock = threading.Lock()  # one fetch/load at a time
        self._announced: dict[str, object] = {}  # version → ModelAnnouncement (verified or not yet)
        self._ready: dict[str, LoadedPolicy] = {}
        self._queue: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._subscriber = None

    # -- the network side ---------------------------------------------------------------------------
    def start(self) -> None:
        if self.session is not None:
            # Announcements are rare and small: the default FIFO callback channel, no drop concerns.
            self._subscriber = self.session.declare_subscriber(
                self.keys.model_announce(self.policy_name), self._on_announcement
            )
        self._worker = threading.Thread(target=self._prefetch, name="m2r-robot-models", daemon=True)
        self._worker.start()

    def close(self) -> None:
        self._stop.set()
        self._queue.put(None)
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
        if self._worker is not None:
            self._worker.join(self.fetch_timeout_s + 5.0)

    def _on_announcement(self, sample) -> None:
        from trainer.registry.announce import decode_announcement

        try:
            ann = decode_announcement(sample.payload.to_bytes())
        except M2RError as e:
            self.counters.bad_announcements += 1
            log.warning("ignoring an undecodable model announcement: %s", e)
            return
        if ann.policy != self.policy_name:
            return
        self.counters.announcements += 1
        log.info("announced: %s/%s", ann.policy, ann.version)
        with self._lock:
            self._announced[ann.version] = ann
        if self.selector == "latest" or self.selector == ann.version:
            self._queue.put(ann.version)

    def _prefetch(self) -> None:
        while not self._stop.is_set():
            version = self._queue.get()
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
        from_registry = None
        if self.registry_root is not None:
            try:
                from_registry = aliases.resolve(self.registry_root, self.policy_name, self.selector)
            except RegistryError:
                from_registry = None
        if self.selector == "promoted":
            return from_registry
        with self._lock:
            candidates = [v for v in self._announced if v not in self.counters.refused]
        if from_registry is not None:
            candidates.append(from_registry)
        return max(candidates, key=store.version_number) if candidates else None

    def select(self) -> tuple[LoadedPolicy | None, bool]:
        """The policy for the next episode and whether it changed: the desired version if it loads, else
        the current one (a refused version is not retried)."""
        version = self.desired()
        current = self.current
        if version is None or (current is not None and version == current.version):
            return current, False
        loaded = self._obtain(version)
        if loaded is None:
            return current, False
        with self._lock:
            self._ready.clear()  # taken now; older prefetched versions are not wanted any more
        self.current = loaded
        self.counters.swaps += 0 if current is None else 1
        log.info(
            "policy %s/%s for the next episode%s",
            self.policy_name,
            version,
            f" (was {current.version})" if current else "",
        )
        return loaded, True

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
        from trainer.registry.errors import FetchError

        try:
            loaded = self._load_or_raise(version)
        except FetchError as e:
            self.counters.fetch_failures += 1
            log.warning("cannot fetch %s/%s yet: %s; will try again", self.policy_name, version, e)
            return None
        except (M2RError, OSError, ValueError, TypeError, KeyError, RuntimeError) as e:
            with self._lock:
                self.counters.refused_versions += 1
                self.counters.refused[version] = str(e)
            log.error("REFUSED policy %s/%s: %s; keeping the current version", self.policy_name, version, e)
            return None
        with self._lock:
            if self.selector == "latest" or version == self.selector:
                self._ready[version] = loaded
        return loaded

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
                    self.trusted,
                    timeout_s=self.fetch_timeout_s,
                )
                self.counters.fetched += 1
        with self._lock:
            ann = self._announced.get(version)
        if ann is not None:
            check_announcement(ann, (path / store.MANIFEST).read_bytes(), self.trusted)
        mv = store.load_version(path, self.trusted, expect=expect)
        return LoadedPolicy.from_model_version(mv, device=self.device)
