"""`m2r eval` on the twin with an untrained smoke policy: valid JSON and Markdown, initial poses from the
policy's validation episodes, rollouts recorded in the demonstrations' schemas."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import json_format

from m2r.v1 import robot_pb2
from services.ingest.catalog import Catalog, EpisodeRecord
from services.robot import ceiling as C
from services.robot import evaluate as E
from services.robot.starts import TrialStart, trial_starts
from tests.conftest import REPO, m2r_command
from tests.robot.conftest import smoke_version
from trainer.registry import signing, store


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [(0, 2, 0.0, 0.6576), (15, 18, 0.6078, 0.9416), (40, 50, 0.6696, 0.8875), (50, 50, 0.9287, 1.0)],
)
def test_wilson_interval(k: int, n: int, low: float, high: float) -> None:
    lo, hi = E.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-3) and hi == pytest.approx(high, abs=1e-3)


def test_failure_reasons_count_together_without_their_numbers() -> None:
    assert E.reason_category("Rotate: cap turned only 45°") == E.reason_category("Rotate: cap turned only 7°")


def run_eval(home: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "M2R_HOME": str(home)}
    args = ["--policy", "latest", "--trials", "2", "--seed", "3", "--max-seconds", "1"]
    args += ["--json", str(out / "eval.json"), "--markdown", str(out / "eval.md"), *extra]
    return subprocess.run(
        m2r_command("eval", *args),
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_m2r_eval_writes_the_result_as_json_and_a_paper_style_table(home: Path, tmp_path: Path) -> None:
    smoke_version(home)
    out = tmp_path / "out"
    done = run_eval(home, out, "--record", str(out / "rollouts"), "--ablation", "none")
    assert done.returncode == 0, done.stderr
    data = json.loads((out / "eval.json").read_text())
    result = json_format.ParseDict(data, robot_pb2.EvaluationResult(), ignore_unknown_fields=True)
    assert (result.policy_version, result.bottle, result.trials, result.seed) == ("v0001", "A", 2, 3)
    assert [s.trials for s in result.subtasks] == [2, 2, 2]
    successes = [s.successes for s in result.subtasks]
    assert successes == sorted(successes, reverse=True)  # cumulative: never more later than earlier
    assert result.cumulative_success == successes[-1] / 2
    assert 0.0 <= result.ci95_low <= result.cumulative_success <= result.ci95_high <= 1.0
    assert sum(result.failure_reasons.values()) == 2 - successes[-1]
    assert 0 < result.inference_p50_ms <= result.inference_p99_ms
    assert len(data["trial_results"]) == 2 and data["initial_poses"].startswith("seeded draws")
    table = (out / "eval.md").read_text()
    assert "| Bottle index | GraspBottle | GraspCap | Rotate |" in table
    assert "paper, DA-force, 18 trials | 100.0 % | 94.4 % | 83.3 %" in table
    assert "Wilson interval" in table and table.strip() in done.stdout

    # the rollouts: shards in the demos' layout that the trainer's reader decodes, and a rerun recording
    from services.ingest.shard_reader import read_shard
    from trainer.dataset.episode import read_episode

    shards = sorted((out / "rollouts" / "shards").glob("*/*.mcap"))
    assert len(shards) == 2 and (out / "rollouts" / "rollouts.rrd").stat().st_size > 0
    contents = read_shard(shards[0])
    assert {s for s, msgs in contents.messages.items() if msgs} == {
        "joints",
        "wrench",
        "gaze",
        "stereo",
        "events",
    }
    ep = read_episode(shards[0], shards[0].stem, "0" * 64, 32)
    assert ep.frames.shape[1:] == (2, 3, 32, 32) and len(ep.joints_t_ns) == len(ep.frames_t_ns) == 10
    assert len(ep.wrench_t_ns) >= 500 and ep.boundaries[0][0] == "GraspBottle"


def test_an_ablation_other_than_the_versions_is_refused(home: Path, tmp_path: Path, capsys) -> None:
    from services.cli.main import main

    smoke_version(home)
    argv = [
        "eval",
        "--home",
        str(home),
        "--policy",
        "1",
        "--ablation",
        "no-force",
        "--json",
        str(tmp_path / "e.json"),
    ]
    assert main(argv) == 2
    assert "trained with ablation 'none', not 'no-force'" in capsys.readouterr().err
    assert main([*argv[:4], "v0009", *argv[5:]]) == 2  # no such version
    assert "has no version v0009" in capsys.readouterr().err


def test_trials_start_from_the_policys_validation_episodes(home: Path) -> None:
    from trainer.dataset.build import split_episodes

    uids = [f"ep{i:04d}" for i in range(40)]
    with Catalog.open(home) as catalog:
        for i, uid in enumerate(uids):
            record = EpisodeRecord(uid, "station-a", "committed", 10, 100, "ab" * 32, f"shards/{uid}.mcap", 1)
            record.bottle, record.seed = "A", 1000 + i
            catalog.insert(record)
    path = smoke_version(home)
    mv = store.load_version(path, signing.trusted_keys(home / "keys"))
    mv.provenance.shards = [store.ShardRef(uid, "station-a", "ab" * 32) for uid in uids]
    _, val = split_episodes(uids, 0.1, 0)
    starts = trial_starts(mv, home, "A", 6, seed=0)
    assert {s.source for s in starts} == {"validation"}
    assert {s.episode_uid for s in starts} <= set(val)
    assert all(s.seed == 1000 + uids.index(s.episode_uid) for s in starts)
    assert len({s.episode_uid for s in starts}) == min(6, len(val))  # without replacement while they last
    assert trial_starts(mv, home, "A", 6, seed=0) == starts  # seeded
    twice = trial_starts(mv, home, "A", 2 * len(val), seed=0)
    for k, start in enumerate(twice):  # a start used again is that start's next repeat (another trial)
        assert start.repeat == [s.episode_uid for s in twice[:k]].count(start.episode_uid)
    assert sorted(s.repeat for s in twice) == [0] * len(val) + [1] * len(val)
    assert trial_starts(mv, home, "B", 2, seed=0)[0].source == "region"  # no validation episode of B
    # --starts region: the same draws whatever the version, to compare versions of different splits
    region = trial_starts(mv, home, "A", 6, seed=0, source="region")
    assert {s.source for s in region} == {"region"}
    assert region == trial_starts(None, home, "A", 6, seed=0) != trial_starts(None, home, "A", 6, seed=1)
    with pytest.raises(ValueError, match=r"validation.*region"):
        trial_starts(mv, home, "A", 6, seed=0, source="train")
    # a version trained with another --seed lists its own validation episodes: those, not seed 0's
    own = split_episodes(uids, 0.1, 7)[1]
    assert set(own) != set(val)
    mv.config["dataset"] = {"split_seed": 7, "val_episodes": own}
    assert {s.episode_uid for s in trial_starts(mv, home, "A", 20, seed=0)} == set(own)


def test_the_oracle_repeats_the_last_regrasp_and_stroke_past_the_demonstrated_rotate() -> None:
    # a wrist turn in yaw, the gripper: closed 0.02 (steps 0-3), open 0.04 (4-5), closed again (6-8)
    grip = [0.02, 0.02, 0.02, 0.02, 0.03, 0.04, 0.03, 0.02, 0.02]
    seq = [np.array([0.4, 0.1, 0.2, 0.0, 0.0, 0.1 * i, g]) for i, g in enumerate(grip)]
    assert C.DemonstrationOracle.last_cycle_start(seq) == 3  # the period in which the fingers start opening
    oracle = C.DemonstrationOracle({"Rotate": seq})
    targets = []
    state = seq[0]
    for _ in range(14):
        state = state + oracle.act("Rotate", None, state).action7
        targets.append(round(float(state[5]) * 10))
    assert targets == [1, 2, 3, 4, 5, 6, 7, 8, 3, 4, 5, 6, 7, 8]  # never back to Rotate's first step
    assert C.DemonstrationOracle.last_cycle_start(seq[:4]) == 0  # no regrasp: the whole sequence


def test_the_table_shows_the_ceiling_rows_next_to_the_papers() -> None:
    trial = E.TrialResult(
        0, 1, "region", "", dict.fromkeys(E.SUBTASKS, True), dict.fromkeys(E.SUBTASKS, True),
        dict.fromkeys(E.SUBTASKS, "ok"), "", "done", 100, [], 95.0, 1.0, {},
    )  # fmt: skip
    ev = E.Evaluation(
        E.summarize("v0007", "B", "no-force", 0, [trial], [2.0, 3.0]), [trial], [4.0], "cpu", "x"
    )
    ev.ceiling = {
        "trials": 1,
        **{k: dict.fromkeys(E.SUBTASKS, 1.0) for k in ("master", "twin_replay", "runtime")},
    }
    table = ev.to_markdown()
    assert "of v0007 on bottle B (no-force)" in table
    for label in (
        "demonstrations through this runtime",
        "calibrated replay on the twin",
        "scripted demonstrator",
    ):
        assert f"B — ceiling: {label}, 1 trials | 100.0 % | 100.0 % | 100.0 % |" in table
    assert "B — paper, DA-force, 18 trials | 100.0 % | 94.4 % | 77.8 % |" in table


@pytest.mark.slow
def test_the_demonstrations_through_this_runtime_grasp_bottle_and_cap() -> None:
    """The subtask rule, the clamps and the twin executing the scripted demonstrator's own trajectories."""
    starts = trial_starts(None, Path("/nonexistent"), "A", 4, 0)
    done = []
    ceiling = C.demonstrator_ceiling("A", starts, progress=lambda: done.append(1))
    assert len(done) == 4  # one tick a start
    assert ceiling["master"]["Rotate"] == 1.0 and ceiling["twin_replay"]["Rotate"] == 1.0
    assert ceiling["runtime"]["GraspBottle"] == 1.0 and ceiling["runtime"]["GraspCap"] >= 0.75


def test_a_one_subtask_version_is_scored_until_that_subtask_ends(home: Path, tmp_path: Path) -> None:
    """`m2r train --subtask GraspBottle` makes a version for GraspBottle only: the whole-task evaluation
    refuses it, `--until GraspBottle` runs it and scores GraspBottle alone."""
    from tests.trainer.conftest import make_version

    make_version(home, subtasks=("GraspBottle",))
    refused = run_eval(home, tmp_path / "whole")
    assert refused.returncode == 2 and "no policy for GraspCap, Rotate" in refused.stderr
    done = run_eval(home, tmp_path / "out", "--until", "GraspBottle")
    assert done.returncode == 0, done.stderr
    data = json.loads((tmp_path / "out" / "eval.json").read_text())
    result = json_format.ParseDict(data, robot_pb2.EvaluationResult(), ignore_unknown_fields=True)
    assert [s.trials for s in result.subtasks] == [2]
    assert result.cumulative_success == result.subtasks[0].successes / 2
    for trial in data["trial_results"]:
        assert [t["ended"] for t in trial["transitions"]] == ["GraspBottle"]  # never went on to GraspCap
        assert trial["failure"] == "" or trial["failure"].startswith("GraspBottle:")
    table = (tmp_path / "out" / "eval.md").read_text()
    assert (
        "| Bottle index | GraspBottle |\n|---|---|" in table
        and "paper, DA-force, 18 trials | 100.0 % |" in table
    )


def test_from_rotate_the_demonstration_hands_over_to_the_policy_and_only_rotate_is_scored(
    loaded_smoke, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`m2r eval --from Rotate`: the trial's demonstration drives GraspBottle and GraspCap through the
    runtime (the oracle's route), the untrained Rotate policy acts from the hand-over, and the result
    scores Rotate alone, cumulatively from it."""
    import dataclasses

    from services.common.errors import ConfigError

    rule = E.TransitionRule()
    rule = dataclasses.replace(rule, budget_s={**rule.budget_s, "Rotate": 1.0})
    config = E.EvalConfig(bottle="A", rule=rule, handoff="Rotate")
    assert config.subtasks == ("Rotate",)
    routes: dict[str, set[str]] = {}
    acted: list[str] = []
    original = C.Handoff.act

    def act(self, subtask, *args):
        action = original(self, subtask, *args)
        routes.setdefault(subtask, set()).add(action.route)
        acted.append(subtask)
        return action

    monkeypatch.setattr(C.Handoff, "act", act)
    ev = E.evaluate(loaded_smoke, config, trial_starts(None, Path("/nonexistent"), "A", 1, 0))
    assert routes["GraspBottle"] == {C.ORACLE} and routes["GraspCap"] == {C.ORACLE}
    assert C.ORACLE not in routes["Rotate"]  # the learned policy's own routes from the hand-over
    trial = ev.trials[0]
    assert trial.handed_over and [t["ended"] for t in trial.transitions][:2] == ["GraspBottle", "GraspCap"]
    assert [s.subtask for s in ev.result.subtasks] == [E.SUBTASK_ENUM["Rotate"]]
    assert ev.result.trials == 1 and ev.not_handed_over == 0
    # step times like inference times: the policy's steps only (the twin never holds here)
    assert len(ev.step_ms) == acted.count("Rotate") < trial.steps
    assert trial.failure.startswith("Rotate:")  # an untrained net does not open the cap in 1 s
    table = ev.to_markdown()
    assert "From Rotate on" in table and "| Bottle index | Rotate |" in table
    assert "paper, DA-force, 18 trials | 83.3 % |" in table
    with pytest.raises(ConfigError, match="comes after"):
        E.EvalConfig(handoff="Rotate", until="GraspCap")


def test_m2r_eval_refuses_a_hand_over_after_the_last_scored_subtask(home: Path, tmp_path: Path) -> None:
    smoke_version(home)
    done = run_eval(home, tmp_path / "out", "--from", "Rotate", "--until", "GraspCap")
    assert done.returncode == 2 and "hand-over subtask Rotate comes after GraspCap" in done.stderr
    assert not (tmp_path / "out" / "eval.json").exists()


def test_a_trial_whose_physics_blew_up_says_so(loaded_smoke, monkeypatch, tmp_path: Path) -> None:
    """MuJoCo resets a simulation whose state went bad (mjWARN_BADQVEL/QACC); the detectors would then judge
    the reset scene. The twin reports it as a protective stop, which ends the episode; the trial names the
    instability as its failure and keeps MuJoCo's warning counts; the next episode starts clean."""
    from services.robot.twin import TwinRobot

    begin = TwinRobot._begin_episode

    def poisoned(self, seed):  # the bottle flung faster than MuJoCo accepts, as a diverging contact does
        begin(self, seed)
        self.world.data.qvel[self.world.model.jnt_dofadr[self.world.model.joint("bottle").id]] = 1e11

    starts = trial_starts(None, Path("/nonexistent"), "A", 2, 0)
    config = E.EvalConfig(until="GraspBottle")
    healthy = E.evaluate(loaded_smoke, config, starts[:1])
    assert healthy.trials[0].physics_warnings == {}
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the warning to MUJOCO_LOG.TXT in the working directory
    monkeypatch.setattr(TwinRobot, "_begin_episode", poisoned)
    ev = E.evaluate(loaded_smoke, config, starts[1:])
    trial = ev.trials[0]
    assert trial.physics_warnings.get("mjWARN_BADQVEL", 0) >= 1
    assert trial.failure == "GraspBottle: the physics went unstable (mjWARN_BADQVEL: MuJoCo reset the state)"
    assert trial.outcome == "protective_stop" and trial.steps <= 2
    assert "the physics went unstable" in ev.to_markdown()
    monkeypatch.undo()
    assert (tmp_path / "MUJOCO_LOG.TXT").exists() and not (REPO / "MUJOCO_LOG.TXT").exists()
    again = E.evaluate(loaded_smoke, config, starts[1:])
    assert again.trials[0].physics_warnings == {} and again.trials[0].outcome != "protective_stop"


class _FakeWorld:
    def warning_counts(self) -> dict:
        return {}

    def instability(self) -> str:
        return ""


class _FakeTwin:
    """What run_trial asks of a TwinRobot, without the physics."""

    def __init__(self) -> None:
        from services.robot.safety import InterventionCounter

        self.interventions, self.world, self.repeat, self.on_tick = InterventionCounter(), _FakeWorld(), 0, []

    def begin_episode(self, seed: int) -> None:
        pass


class _GraspBottleOnly:
    """A runtime whose episode ends when GraspBottle ends, grasped (`--until GraspBottle`)."""

    def run_episode(self, on_step=None, on_transition=None):
        from services.robot.runtime import EpisodeResult
        from services.robot.transitions import Transition

        t = Transition("GraspBottle", "GraspCap", "grasped", 1.0)
        on_transition(t)
        return EpisodeResult("done", 10, [t], "GraspCap", [], [], {}, 0)


def test_a_recorded_trial_succeeds_by_the_subtasks_it_scores(monkeypatch: pytest.MonkeyPatch) -> None:
    """`m2r eval --record --until GraspBottle`: a trial whose GraspBottle succeeded is a success in its
    shard's EpisodeEnd and metadata, though GraspCap and Rotate were never reached."""
    from services.sim import detectors

    class Monitor:
        def __init__(self, world) -> None:
            self.outcome = detectors.TaskOutcome()

        def update(self) -> None:
            pass

        def end(self, subtask: str) -> None:
            self.outcome.success[subtask], self.outcome.reason[subtask] = True, "ok"

    finished: list[bool] = []

    class Writer:
        def trial(self, *_):
            return self

        def step(self, _record) -> None:
            pass

        def transition(self, _t) -> None:
            pass

        def finish(self, success: bool) -> None:
            finished.append(success)

    monkeypatch.setattr(detectors, "TaskMonitor", Monitor)
    start = TrialStart(7, "region")
    trial, _ = E.run_trial(0, start, _FakeTwin(), _GraspBottleOnly(), Writer(), ("GraspBottle",))
    assert trial.cumulative["GraspBottle"] and not trial.cumulative["GraspCap"] and trial.failure == ""
    assert finished == [True]


def test_an_aborted_trial_closes_its_shard(tmp_path: Path) -> None:
    """A trial that raises leaves its shard writer open; closing the evaluation's writer closes it (a
    .partial file, no open file or pending chunk left behind)."""
    from types import SimpleNamespace

    from services.robot.record import RolloutWriter

    writer = RolloutWriter(tmp_path / "rollouts", policy_version="v0001", bottle="A")
    trial = writer.trial(0, 7, SimpleNamespace(now_ns=lambda: 0))
    assert not trial.writer._file.closed
    writer.close()
    assert trial.writer._file.closed and trial.writer.path.suffix == ".partial"
    assert writer.shards == []


def test_a_demonstration_source_whose_calibration_fails_lets_go_of_its_rig(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from services.sim import calibration_session

    class Rig:
        exited = None

        def __enter__(self):
            return self

        def __exit__(self, *exc) -> None:
            Rig.exited = exc

    def fail(*_a, **_k):
        raise RuntimeError("no calibration")

    monkeypatch.setattr(calibration_session, "calibrate", fail)
    source = C.DemonstrationSource.__new__(C.DemonstrationSource)
    source.rig, source.calibration_waypoints = Rig(), 4
    with pytest.raises(RuntimeError, match="no calibration"), source:
        pass
    assert Rig.exited is not None and Rig.exited[0] is RuntimeError
