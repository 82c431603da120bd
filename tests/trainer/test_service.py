"""The retraining service: retrain after K new episodes, gate on validation regressions, announce and
serve over Zenoh (a robot-side session fetches and verifies), `--once` for the timer."""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from services.common.config import CommonConfig, ServiceConfig, ZenohSettings, load_service_config
from services.common.errors import ConfigError
from services.common.keys import FleetKeys
from services.common.session import open_session
from tests.conftest import REPO, m2r_command
from tests.trainer.conftest import POLICY, add_episodes, copy_home, episodes_of, make_version
from trainer import service as service_mod
from trainer.evaluate import regression_gate
from trainer.registry import signing, store
from trainer.registry.announce import check_announcement, decode_announcement
from trainer.registry.publish import fetch_version
from trainer.service import TrainerService
from trainer.settings import TrainerSettings

FLEET = "trainer-test"


def test_the_gate_refuses_regressions_past_the_bound() -> None:
    prev = {"A.global": 0.50, "A.gaze": -2.0, "B.force": 0.30}
    assert regression_gate({"A.global": 0.52, "A.gaze": -1.95, "B.force": 0.2}, prev, 0.05).publish
    worse = regression_gate({"A.global": 0.60, "A.gaze": -2.1, "B.force": 0.2}, prev, 0.05)
    assert not worse.publish and "A.global 0.5 → 0.6 (+20.0%)" in worse.reason
    assert not regression_gate({"A.gaze": -1.5}, prev, 0.05).publish  # an NLL of -2 rising to -1.5 is worse
    assert regression_gate({"C.local": 9.0}, prev, 0.0).publish  # nothing to compare with
    assert regression_gate({"A.global": 0.5}, prev, 0.0).publish  # equal is not a regression


def test_settings_are_validated_from_the_config_file(tmp_path: Path) -> None:
    path = tmp_path / "m2r.toml"
    path.write_text('[trainer]\nprofile = "smoke"\nmin_new_episodes = 3\ninit = "scratch"\n')
    cfg = load_service_config(path, "trainer", TrainerSettings)
    assert (cfg.service.profile, cfg.service.min_new_episodes, cfg.service.init) == ("smoke", 3, "scratch")
    for bad, match in (
        ('init = "warm"', "trainer.init"),
        ("min_new_episodes = 0", "must be >= 1"),
        ('subtasks = ["Pour"]', "trainer.subtasks"),
        ("max_regression = -1.0", "must be >= 0"),
        ("retrain = true", "unknown key 'trainer.retrain'"),
        ("candidates = 0", "must be >= 1"),
        ("candidates = 2\nkeep_best = 3", r"trainer.keep_best = 3: at most trainer.candidates \(2\)"),
        (
            'candidates = 2\nselect_starts = "region"\nselect_from = "handover"',
            "no demonstration to hand over",
        ),
        ('candidates = 2\nselect_starts = "region"\nsubtasks = ["GraspCap"]', "GraspBottle first"),
        ("select_split = 1.0", "must be <= 0.99"),
        (
            'subtasks = ["GraspBottle"]\ncandidates_for = ["Rotate"]',
            r"trainer.candidates_for\[0\] = 'Rotate'",
        ),
    ):
        path.write_text(f"[trainer]\n{bad}\n")
        with pytest.raises(ConfigError, match=match):
            load_service_config(path, "trainer", TrainerSettings)


def config(**settings) -> ServiceConfig[TrainerSettings]:
    base = dict(profile="smoke", subtasks=["GraspBottle"], epochs=1, threads=1, min_new_episodes=2)
    return ServiceConfig(CommonConfig(fleet=FLEET), TrainerSettings(**{**base, **settings}))


def test_passes_retrain_after_k_new_episodes_and_fine_tune(recorded_home: Path, tmp_path: Path) -> None:
    uids = [r.episode_uid for r in episodes_of(recorded_home)]
    home = copy_home(recorded_home, tmp_path / "home", uids[:2])
    svc = TrainerService(config(max_regression=1e6), home=home)
    first = svc.run_pass()
    assert (first.outcome, first.version, first.new_episodes) == ("published", "v0001", 2)
    assert svc.run_pass().outcome == "nothing"  # no new episodes
    add_episodes(recorded_home, home, uids[2:3])
    assert svc.run_pass().reason == "1 new episode(s), retraining needs 2"
    add_episodes(recorded_home, home, uids[3:])
    second = svc.run_pass()
    assert (second.outcome, second.version) == ("published", "v0002")
    trusted = signing.trusted_keys(home / "keys")
    child = store.load_version(home / "models" / POLICY / "v0002", trusted)
    assert child.provenance.parent_version == "v0001" and len(child.provenance.shards) == 4
    assert "GraspBottle.global/parent_val_loss" in child.metrics


def test_a_pass_from_scratch_chooses_candidates_in_the_twin_fine_tuning_trains_one_set(
    recorded_home: Path, tmp_path: Path
) -> None:
    uids = [r.episode_uid for r in episodes_of(recorded_home)]
    home = copy_home(recorded_home, tmp_path / "home", uids[:3])
    svc = TrainerService(
        config(max_regression=1e6, min_new_episodes=1, candidates=2, select_trials=1, keep_best=2), home=home
    )
    assert svc.run_pass().version == "v0001"
    trusted = signing.trusted_keys(home / "keys")
    first = store.load_version(home / "models" / POLICY / "v0001", trusted)
    members = int(first.metrics["GraspBottle.select/members"])  # 2 if the two together beat the best
    assert {"GraspBottle.gaze", "GraspBottle.global"} <= set(first.network_names)
    assert len(first.network_names) == 2 * members
    counts = [first.metrics[f"GraspBottle.select/successes_{m}"] for m in range(2)]
    assert all(c in (0, 1) for c in counts)
    assert first.metrics["GraspBottle.select/kept"] == (1 if counts[1] > counts[0] else 0)
    assert first.metrics["GraspBottle.select/ensemble_successes"] in (0, 1)
    add_episodes(recorded_home, home, uids[3:])
    assert svc.run_pass().version == "v0002"  # fine-tuning v0001: one set, nothing chosen (keep_best too)
    second = store.load_version(home / "models" / POLICY / "v0002", trusted)
    assert second.provenance.parent_version == "v0001"
    assert not any(".select/" in k for k in second.metrics)


def test_a_rejected_candidate_is_not_retrained_on_the_same_data(
    recorded_home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    uids = [r.episode_uid for r in episodes_of(recorded_home)]
    home = copy_home(recorded_home, tmp_path / "home", uids[:2])
    svc = TrainerService(config(max_regression=0.0, min_new_episodes=1), home=home)
    assert svc.run_pass().version == "v0001"
    monkeypatch.setattr(service_mod, "evaluate_version", lambda *_: {"GraspBottle.global": 1e-9})
    add_episodes(recorded_home, home, uids[2:3])
    rejected = svc.run_pass()
    assert rejected.outcome == "rejected" and "regressed past 0.0%" in rejected.reason
    assert store.list_versions(home / "models", POLICY) == ["v0001"]
    state = json.loads((home / "trainer" / f"{POLICY}.json").read_text())
    assert state["last_attempt"]["outcome"] == "rejected" and len(state["last_attempt"]["uids"]) == 3
    assert svc.run_pass().outcome == "nothing"  # the same data again: no retraining
    add_episodes(recorded_home, home, uids[3:])
    monkeypatch.setattr(service_mod, "evaluate_version", lambda *_: {"GraspBottle.global": 1e9})
    assert svc.run_pass().version == "v0002"
    assert not list((home / "runs").iterdir())


def run_once(home: Path, router, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        m2r_command("trainer", "--once", "--connect", router.endpoint, "--fleet", FLEET, *extra),
        capture_output=True,
        text=True,
        cwd=REPO,
        env={"M2R_HOME": str(home), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )


def test_once_exits_0_when_there_is_nothing_to_do(router, recorded_home: Path, tmp_path: Path) -> None:
    empty = run_once(tmp_path / "empty", router)
    assert empty.returncode == 0, empty.stderr[-2000:]
    assert "m2r trainer: nothing: no catalog" in empty.stdout
    home = copy_home(recorded_home, tmp_path / "home")
    (tmp_path / "k.toml").write_text("[trainer]\nmin_new_episodes = 50\n")
    few = run_once(home, router, "--config", str(tmp_path / "k.toml"))
    assert few.returncode == 0, few.stderr[-2000:]
    assert "nothing: 4 new episode(s), retraining needs 50" in few.stdout
    assert not (home / "models").exists()


def test_watch_publishes_announces_and_serves_each_new_version(
    router, recorded_home: Path, tmp_path: Path
) -> None:
    uids = [r.episode_uid for r in episodes_of(recorded_home)]
    home = copy_home(recorded_home, tmp_path / "trainer-home", uids[:2])
    cfg = tmp_path / "trainer.toml"
    cfg.write_text(
        f'fleet = "{FLEET}"\n[zenoh]\nconnect = ["{router.endpoint}"]\n'
        '[trainer]\nprofile = "smoke"\nepochs = 1\nthreads = 1\nmin_new_episodes = 2\npoll_s = 0.3\n'
        "max_regression = 1000.0\n"
    )
    keys = FleetKeys(FLEET)
    robot_keys = tmp_path / "robot" / "keys"
    announcements: queue.Queue[bytes] = queue.Queue()
    robot = open_session(ZenohSettings(connect=[router.endpoint]))
    sub = robot.declare_subscriber(
        keys.model_announce(POLICY), lambda s: announcements.put(s.payload.to_bytes())
    )
    log = open(tmp_path / "trainer.log", "w+b")  # noqa: SIM115
    proc = subprocess.Popen(
        m2r_command("trainer", "--config", str(cfg), "--watch"),
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env={"M2R_HOME": str(home), "PATH": "/usr/bin:/bin"},
    )
    try:

        def next_announcement(timeout_s: float = 180.0):
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    return decode_announcement(announcements.get(timeout=1.0))
                except queue.Empty:
                    assert proc.poll() is None, (tmp_path / "trainer.log").read_text()[-3000:]
            raise AssertionError(f"no announcement: {(tmp_path / 'trainer.log').read_text()[-3000:]}")

        def fetch_and_verify(ann) -> store.ModelVersion:
            (robot_keys / "trusted").mkdir(parents=True, exist_ok=True)
            shutil.copy(home / "keys" / "trainer-ed25519.pub", robot_keys / "trusted" / "trainer.pub")
            trusted = signing.trusted_keys(robot_keys)
            got = fetch_version(robot, keys, POLICY, ann.version, tmp_path / "robot" / "models", trusted)
            check_announcement(ann, (got / store.MANIFEST).read_bytes(), trusted)
            return store.load_version(got, trusted)

        first = next_announcement()
        assert (first.policy, first.version) == (POLICY, "v0001")
        v1 = fetch_and_verify(first)
        assert len(v1.provenance.shards) == 2 and set(v1.config["subtasks"]) == {
            "GraspBottle",
            "GraspCap",
            "Rotate",
        }

        add_episodes(recorded_home, home, uids[2:])  # new episodes arrive in the catalog
        second = next_announcement()
        assert second.version == "v0002" and second.provenance.parent_version == "v0001"
        v2 = fetch_and_verify(second)
        assert len(v2.provenance.shards) == 4 and v2.manifest_sha256 == second.manifest_sha256
        assert fetch_version(
            robot, keys, POLICY, "v0001", tmp_path / "again", signing.trusted_keys(robot_keys)
        )
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
            sub.undeclare()
            robot.close()
            log.close()
    assert code == 0, (tmp_path / "trainer.log").read_text()[-3000:]
    assert "m2r trainer: stopped" in (tmp_path / "trainer.log").read_text()


def test_serve_only_announces_the_latest_and_serves_every_version(router, tmp_path: Path) -> None:
    home = tmp_path / "home"
    make_version(home)
    make_version(home, parent="v0001")
    keys = FleetKeys(FLEET)
    got: queue.Queue[bytes] = queue.Queue()
    robot = open_session(ZenohSettings(connect=[router.endpoint]))
    sub = robot.declare_subscriber(keys.model_announce(POLICY), lambda s: got.put(s.payload.to_bytes()))
    proc = subprocess.Popen(
        m2r_command("trainer", "--serve-only", "--connect", router.endpoint, "--fleet", FLEET),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd=REPO,
        env={"M2R_HOME": str(home), "PATH": "/usr/bin:/bin"},
    )
    try:
        ann = decode_announcement(got.get(timeout=60))
        assert ann.version == "v0002"
        trusted = signing.trusted_keys(home / "keys")
        for version in ("v0001", "v0002"):
            path = fetch_version(robot, keys, POLICY, version, tmp_path / "robot", trusted, timeout_s=10.0)
            assert store.load_version(path, trusted).version == version
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=60)[0].decode()
        sub.undeclare()
        robot.close()
    assert proc.returncode == 0 and "m2r trainer: stopped" in out, out[-3000:]
    assert not (home / "runs").exists()  # it never trains
