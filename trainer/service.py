"""The retraining service (`m2r trainer`): new episodes in the catalog → a retrained, evaluated, gated,
signed, announced and served policy version.

One pass (`TrainerService.run_pass`, the whole of `m2r trainer --once`):

    1. count committed episodes that are new since the last version's provenance and the last attempt
       (a rejected or failed candidate is not retrained on the same data); fewer than
       `min_new_episodes`: nothing to do;
    2. train on every committed episode, fine-tuned from the last version (`init = "finetune"`: its
       weights and normalisation) or from scratch, checkpointed under M2R_HOME/runs/;
    3. score the candidate and the last version on the same validation split (trainer.evaluate); refuse
       to publish when any network regressed past `max_regression`;
    4. publish the version, then announce it on m2r/<fleet>/models/<policy>/announce and serve its files.

While running (`--watch`, `--serve-only`), every version of the policy in the registry is served
(trainer.registry.publish), also those published by hand with `m2r train`, and the latest is announced
at start so robots that join later hear of it. The policy's aliases are answered too
(m2r/<fleet>/models/<policy>/alias/<alias>, trainer.registry.alias_wire, read from the registry at each
query), so a robot following `promoted` that starts after `m2r models promote` can ask for it.
`--once` announces what it publishes but serves nothing (it exits): with the timer, keep a
`m2r trainer --serve-only` running (m2r-trainer-serve.service) for robots to fetch from. What each
attempt ended in is kept in M2R_HOME/trainer/<policy>.json.
"""

from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import zenoh

from services.common.config import ServiceConfig
from services.common.errors import M2RError
from services.common.keys import FleetKeys
from services.common.paths import m2r_home
from services.common.session import open_session
from trainer.dataset.build import catalog_episodes
from trainer.evaluate import evaluate_networks, evaluate_version, regression_gate
from trainer.fsutil import atomic_write_bytes
from trainer.jobs import TrainRequest, publish_outcome, run_training
from trainer.registry import aliases, signing, store
from trainer.registry.alias_wire import AliasServer
from trainer.registry.errors import RegistryError
from trainer.registry.publish import VersionServer, publish_announcement, serve_version
from trainer.settings import TrainerSettings

log = logging.getLogger("m2r.trainer.service")

STATE_FORMAT = "m2r.trainer-state/1"
Outcome = Literal["nothing", "published", "rejected", "failed"]


@dataclass
class PassResult:
    outcome: Outcome
    reason: str
    new_episodes: int = 0
    version: str = ""
    metrics: dict[str, float] = field(default_factory=dict)
    elapsed_s: float = 0.0


class TrainerService:
    """The service in this process. `session` None: no Zenoh (a pass still trains and publishes)."""

    def __init__(
        self,
        cfg: ServiceConfig[TrainerSettings],
        *,
        home: Path | None = None,
        session: zenoh.Session | None = None,
    ) -> None:
        self.settings = cfg.service
        self.home = (home or m2r_home()).resolve()
        self.keys = FleetKeys(cfg.common.fleet)
        self.session = session
        self.root = store.models_root(self.home)
        self.servers: dict[str, VersionServer] = {}
        self.alias_server: AliasServer | None = None
        self.passes = 0
        self.long_running = True
        self._token = None

    # -- Zenoh side -------------------------------------------------------------------------------------
    def start(self, *, long_running: bool = True) -> None:
        """Declare the liveliness token; long-running: serve every version and announce the latest
        (a one-pass run does neither: it exits before anyone could fetch). No-op without a session."""
        if self.session is None:
            return
        self._token = self.session.liveliness().declare_token(
            self.keys.alive("trainer", str(self.session.zid()))
        )
        self.long_running = long_running
        if long_running:
            if self.settings.serve:
                self.alias_server = AliasServer(self.session, self.keys, self.root, self.settings.policy)
            self.serve_all()
            latest = self._latest()
            if latest:
                self.announce(latest)

    def serve_all(self) -> None:
        """Serve the versions of the policy not served yet."""
        if self.session is None or not self.settings.serve or not self.long_running:
            return
        for version in store.list_versions(self.root, self.settings.policy):
            if version not in self.servers:
                path = store.policy_dir(self.root, self.settings.policy) / version
                try:
                    self.servers[version] = serve_version(self.session, self.keys, path)
                except (OSError, ValueError, KeyError) as e:
                    log.error("cannot serve %s: %s", path, e)

    def announce(self, version: str) -> bool:
        if self.session is None:
            return False
        path = store.policy_dir(self.root, self.settings.policy) / version
        try:
            publish_announcement(self.session, self.keys, path, signing.trusted_keys(self.home / "keys"))
        except (RegistryError, zenoh.ZError) as e:
            log.error("cannot announce %s: %s", path, e)
            return False
        log.info("announced %s/%s", self.settings.policy, version)
        return True

    def close(self) -> None:
        for server in self.servers.values():
            server.close()
        self.servers.clear()
        if self.alias_server is not None:
            self.alias_server.close()
            self.alias_server = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    # -- one pass ---------------------------------------------------------------------------------------
    def _latest(self) -> str:
        if not store.list_versions(self.root, self.settings.policy):
            return ""
        try:
            return aliases.resolve(self.root, self.settings.policy, "latest")
        except RegistryError:
            return store.list_versions(self.root, self.settings.policy)[-1]

    def _state_path(self) -> Path:
        return self.home / "trainer" / f"{self.settings.policy}.json"

    def _read_state(self) -> dict:
        try:
            data = json.loads(self._state_path().read_bytes())
        except FileNotFoundError:
            return {}
        except ValueError as e:
            log.warning("%s: not JSON (%s); starting afresh", self._state_path(), e)
            return {}
        return data if data.get("format") == STATE_FORMAT else {}

    def _write_state(self, uids: list[str], result: PassResult) -> None:
        path = self._state_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        attempt = {**asdict(result), "uids": uids, "wall_ns": time.time_ns()}
        data = {"format": STATE_FORMAT, "policy": self.settings.policy, "last_attempt": attempt}
        atomic_write_bytes(path, (json.dumps(data, indent=1) + "\n").encode())

    def new_episodes(self) -> tuple[list[str], list[str], str]:
        """(every trainable uid, the new ones, the latest version or "")."""
        uids = [r.episode_uid for r in catalog_episodes(self.home)]
        latest = self._latest()
        seen: set[str] = set()
        if latest:
            summary = store.read_summary(store.policy_dir(self.root, self.settings.policy) / latest)
            seen |= {s["episode_uid"] for s in summary["provenance"].get("shards", [])}
        # The last attempt's episodes count as seen whatever it ended in: a rejected or failed candidate
        # is not retrained on the same data, and an episode no version could use does not count forever.
        attempt = self._read_state().get("last_attempt") or {}
        seen |= set(attempt.get("uids", []))
        return uids, [u for u in uids if u not in seen], latest

    def run_pass(self) -> PassResult:
        t0 = time.perf_counter()
        s = self.settings
        self.passes += 1
        try:
            uids, new, latest = self.new_episodes()
        except M2RError as e:  # no catalog yet: nothing to train on
            return PassResult("nothing", str(e))
        if len(new) < s.min_new_episodes:
            reason = f"{len(new)} new episode(s), retraining needs {s.min_new_episodes}"
            return PassResult("nothing", reason, len(new), latest)
        finetune = s.init == "finetune" and bool(latest)
        epochs = (s.finetune_epochs or s.epochs) if finetune else s.epochs
        request = TrainRequest(
            home=self.home,
            policy=s.policy,
            profile=s.profile,
            subtasks=tuple(s.subtasks),
            ablation=s.ablation,
            epochs=epochs or None,
            seed=s.seed,
            rate_hz=s.rate_hz,
            labels=s.labels,
            init_from=latest if finetune else "",
            episodes=uids,
            progress=False,
            # candidates train from scratch (trainer.jobs refuses them with init_from)
            candidates=1 if finetune else s.candidates,
            select_trials=s.select_trials,
            select_split=s.select_split,
            candidates_for=tuple(s.candidates_for),
            keep_best=1 if finetune else s.keep_best,
            select_from=s.select_from,
            select_starts=s.select_starts,
        )
        how = f"fine-tuning {latest}" if finetune else "from scratch"
        if request.candidates > 1:
            how += f", {request.candidates} candidates chosen in the twin"
        log.info("%d new episodes: training %s on %d (%s)", len(new), s.profile, len(uids), how)
        try:
            outcome = run_training(request)
            result = self._gate_and_publish(outcome, latest, len(new))
        except M2RError as e:
            log.error("retraining failed: %s", e)
            result = PassResult("failed", str(e), len(new))
        except (OSError, RuntimeError) as e:
            # not the trainer's own errors: a full disk under a checkpoint or a version, torch out of
            # memory. Recorded like them, with the traceback, so a long-running service outlives them.
            log.exception("retraining failed: %s: %s", type(e).__name__, e)
            result = PassResult("failed", f"{type(e).__name__}: {e}", len(new))
        result.elapsed_s = time.perf_counter() - t0
        self._write_state(uids, result)
        return result

    def _gate_and_publish(self, outcome, latest: str, n_new: int) -> PassResult:
        s = self.settings
        data = outcome.corpus.subtask_data()
        specs = outcome.trained.specs
        candidate = evaluate_networks(outcome.trained.networks, specs, data)
        if latest:
            trusted = signing.trusted_keys(self.home / "keys")
            previous = store.load_version(store.policy_dir(self.root, s.policy) / latest, trusted)
            prev_scores = evaluate_version(previous, specs, data)
            gate = regression_gate(candidate, prev_scores, s.max_regression)
            for name, value in prev_scores.items():
                outcome.metrics[f"{name}/parent_val_loss"] = value
            if not gate.publish:
                shutil.rmtree(outcome.run_dir, ignore_errors=True)
                log.warning("candidate not published: %s", gate.reason)
                return PassResult("rejected", gate.reason, n_new, latest, dict(outcome.metrics))
            reason = gate.reason
        else:
            reason = "the policy's first version"
        path = publish_outcome(outcome)
        version = path.name
        log.info("published %s/%s: %s", s.policy, version, reason)
        self.serve_all()
        self.announce(version)
        return PassResult("published", reason, n_new, version, dict(outcome.metrics))

    # -- the loop ---------------------------------------------------------------------------------------
    def watch(self, stop: threading.Event, *, train: bool = True) -> None:
        """Passes every poll_s until `stop` is set (train=False: serve and announce only)."""
        while not stop.is_set():
            if train:
                try:
                    result = self.run_pass()
                except (M2RError, OSError, RuntimeError) as e:  # e.g. the attempt cannot be recorded
                    log.exception("pass %d failed outside training: %s; watching on", self.passes, e)
                else:
                    level = logging.INFO if result.outcome in ("nothing", "published") else logging.WARNING
                    log.log(level, "pass %d: %s: %s", self.passes, result.outcome, result.reason)
            self.serve_all()
            stop.wait(self.settings.poll_s)


def serve(
    cfg: ServiceConfig[TrainerSettings],
    *,
    once: bool = False,
    train: bool = True,
    stop: threading.Event | None = None,
    home: Path | None = None,
) -> int:
    """`m2r trainer`: one pass (once) or passes until SIGINT/SIGTERM. Exit status 0, 1 when a pass failed
    (once) or the Zenoh session cannot be opened (watch)."""
    import signal
    import sys

    import torch

    from services.common.cli_args import torch_threads

    s = cfg.service
    torch.set_num_threads(torch_threads(s.threads))
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum, _frame) -> None:
            # The pass in progress finishes (its checkpoints make a second signal, the default action,
            # harmless: the next pass resumes the run).
            stop.set()
            signal.signal(signum, signal.SIG_DFL)

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    session = None
    try:
        try:
            session = open_session(cfg.common.zenoh)
        except M2RError as e:
            if not once:
                print(f"m2r trainer: {e}", file=sys.stderr)
                return 1
            log.warning("no Zenoh session (%s): the pass runs, nothing is announced", e)
        service = TrainerService(cfg, home=home, session=session)
        try:
            service.start(long_running=not once)
            where = f"fleet {cfg.common.fleet!r}, data under {service.home}"
            if once:
                result = service.run_pass()
                print(f"m2r trainer: {result.outcome}: {result.reason}", flush=True)
                return 1 if result.outcome == "failed" else 0
            print(f"m2r trainer: watching for new episodes, {where}", flush=True)
            service.watch(stop, train=train)
        finally:
            service.close()
    finally:
        if session is not None:
            session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("m2r trainer: stopped", flush=True)
    return 0
