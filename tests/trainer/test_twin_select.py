"""Candidates chosen in the twin (trainer.twin_select): per subtask the set with the most successes is
kept, named as a single set's; `m2r train --candidates` runs them in the twin from training episodes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from services.cli.main import main as m2r_main
from services.common.errors import ConfigError
from tests.trainer.conftest import POLICY, copy_home, normalization
from tests.trainer.test_pipeline import SMOKE, data
from trainer.jobs import TrainRequest, run_training
from trainer.pipeline import publish_policy, train_policy
from trainer.policy import Policy
from trainer.profiles import get_profile
from trainer.registry import signing, store
from trainer.twin_select import (
    GRASP_AXIS_LIMIT_M,
    REGION_SEED_BASE,
    candidate_profile,
    counts_for_choice,
    select_candidates,
)


@pytest.fixture(scope="module")
def two_subtasks():
    subtasks = {s: d for s, d in data(0).items() if s in ("GraspBottle", "GraspCap")}
    return train_policy(subtasks, candidate_profile(SMOKE, subtasks, 3), epochs=1, progress=False)


def _single(trained, subtask: str) -> set[str]:
    return {n for n in trained.networks if n.startswith(subtask) and n.count(".") == 1}


def test_each_subtask_keeps_its_best_candidate_the_lowest_on_a_tie(two_subtasks) -> None:
    trained = two_subtasks
    scores = {"GraspBottle": [2, 5, 5], "GraspCap": [4, 1, 3]}
    calls: list[tuple[str, str]] = []

    def score(one, subtask: str) -> int:
        # the candidate arrives as a single set: member 0's names, that member's weights
        member = len([c for c in calls if c[0] == subtask])
        calls.append((subtask, member))
        local = "global" if subtask == "GraspBottle" else "local"
        name = f"{subtask}.{local}" + ("" if member == 0 else f".{member}")
        source = trained.networks[name].state_dict()
        assert all(
            torch.equal(v, source[k]) for k, v in one.networks[f"{subtask}.{local}"].state_dict().items()
        )
        if subtask == "GraspBottle":
            assert set(one.networks) == _single(trained, "GraspBottle")
            assert [s.subtask for s in one.specs] == ["GraspBottle"]
        else:  # behind the GraspBottle set kept (member 1), so it starts where the robot's own leaves it
            assert set(one.networks) == _single(trained, "GraspBottle") | _single(trained, "GraspCap")
            assert one.networks["GraspBottle.global"] is trained.networks["GraspBottle.global.1"]
            assert [s.subtask for s in one.specs] == ["GraspBottle", "GraspCap"]
        return scores[subtask][member]

    chosen = select_candidates(trained, SMOKE, 3, score)
    assert len(calls) == 6
    assert set(chosen.networks) == {n for n in trained.networks if n.count(".") == 1}  # no members left
    for subtask, kept in (("GraspBottle", 1), ("GraspCap", 0)):
        assert chosen.metrics[f"{subtask}.select/kept"] == kept
        assert [chosen.metrics[f"{subtask}.select/successes_{m}"] for m in range(3)] == scores[subtask]
        role = "global" if subtask == "GraspBottle" else "local"
        source = trained.networks[f"{subtask}.{role}" + ("" if kept == 0 else f".{kept}")]
        assert chosen.networks[f"{subtask}.{role}"] is source
        assert (
            chosen.metrics[f"{subtask}.{role}/best_epoch"]
            == trained.metrics[f"{subtask}.{role}" + ("" if kept == 0 else f".{kept}") + "/best_epoch"]
        )
    assert chosen.profile is SMOKE


def test_without_the_chain_or_behind_a_subtask_not_trained_a_candidate_runs_alone(two_subtasks) -> None:
    held: list[list[str]] = []

    def score(one, subtask: str) -> int:
        held.append([s.subtask for s in one.specs])
        return 1

    select_candidates(two_subtasks, SMOKE, 3, score, chain=False)
    assert held == [["GraspBottle"]] * 3 + [["GraspCap"]] * 3
    held.clear()  # GraspCap chosen alone still runs behind GraspBottle's one set, which the run trained
    select_candidates(two_subtasks, SMOKE, 3, score, ("GraspCap",))
    assert held == [["GraspBottle", "GraspCap"]] * 3
    rotate = {s: d for s, d in data(1).items() if s in ("GraspBottle", "Rotate")}
    trained = train_policy(rotate, candidate_profile(SMOKE, ("Rotate",), 2), epochs=1, progress=False)
    held.clear()  # GraspCap between them is not trained here: Rotate runs from the hand-over
    select_candidates(trained, SMOKE, 2, score, ("Rotate",))
    assert held == [["Rotate"]] * 2


def test_only_the_named_subtasks_are_chosen_the_others_keep_their_one_set() -> None:
    subtasks = {s: d for s, d in data(1).items() if s in ("GraspBottle", "Rotate")}
    trained = train_policy(subtasks, candidate_profile(SMOKE, ("Rotate",), 2), epochs=1, progress=False)
    assert "Rotate.force.1" in trained.networks and "GraspBottle.global.1" not in trained.networks
    scored: list[str] = []

    def score(one, subtask: str) -> int:
        scored.append(subtask)
        return len(scored)  # the second candidate does better

    chosen = select_candidates(trained, SMOKE, 2, score, ("Rotate",))
    assert scored == ["Rotate", "Rotate"]
    assert chosen.networks["Rotate.force"] is trained.networks["Rotate.force.1"]
    assert chosen.networks["GraspBottle.global"] is trained.networks["GraspBottle.global"]
    assert "GraspBottle.select/kept" not in chosen.metrics and chosen.metrics["Rotate.select/kept"] == 1


def test_the_best_together_are_kept_as_an_ensemble_only_when_they_beat_the_best_alone(tmp_path: Path) -> None:
    subtasks = {s: d for s, d in data(2).items() if s == "GraspCap"}
    trained = train_policy(subtasks, candidate_profile(SMOKE, subtasks, 4), epochs=1, progress=False)
    singles = [3, 7, 1, 7]

    calls: list[int] = []  # the members of each set scored

    def scorer(together: int):
        def score(one, subtask: str) -> int:
            k = one.profile.members(subtask)
            calls.append(k)
            if k == 1:  # a candidate alone: which one, from its local net's weights
                local = one.networks["GraspCap.local"]
                return singles[next(m for m in range(4) if trained.networks[_member("local", m)] is local)]
            # the ensemble: the two best, the lower member first on their tie
            assert k == 2 and one.networks["GraspCap.local"] is trained.networks[_member("local", 1)]
            assert one.networks["GraspCap.local.1"] is trained.networks[_member("local", 3)]
            return together

        return score

    better = select_candidates(trained, SMOKE, 4, scorer(9), keep_best=2)
    assert calls == [1, 1, 1, 1, 2]  # each candidate once, then the best two together once
    assert better.profile.members("GraspCap") == 2 and SMOKE.members("GraspCap") == 1
    assert better.networks["GraspCap.gaze.1"] is trained.networks[_member("gaze", 3)]
    m = better.metrics
    assert (m["GraspCap.select/ensemble_successes"], m["GraspCap.select/members"]) == (9, 2)
    assert (m["GraspCap.select/member_0"], m["GraspCap.select/member_1"]) == (1, 3)
    assert m["GraspCap.select/kept"] == 1  # the best alone, whatever was kept
    assert m["GraspCap.local.1/best_epoch"] == trained.metrics[_member("local", 3) + "/best_epoch"]
    for together in (7, 2):  # a tie keeps the one set: it costs one chain a step, not two
        alone = select_candidates(trained, SMOKE, 4, scorer(together), keep_best=2)
        assert alone.profile is SMOKE and alone.metrics["GraspCap.select/members"] == 1
        assert alone.networks["GraspCap.local"] is trained.networks[_member("local", 1)]
        assert not any(n.count(".") > 1 for n in alone.networks)
    with pytest.raises(ConfigError, match="--keep-best must be between 1 and --candidates"):
        select_candidates(trained, SMOKE, 4, scorer(9), keep_best=5)

    # published, the version lists the members in that order and the robot's policy runs both chains
    prov = store.Provenance(profile="smoke", calibration_version="calib-1")
    path = publish_policy(better, tmp_path, POLICY, normalization=normalization().to_dict(), provenance=prov)
    loaded = store.load_version(path, signing.trusted_keys(tmp_path / "keys"))
    members = loaded.config["subtasks"]["GraspCap"]["members"]
    assert [mm["local"] for mm in members] == ["GraspCap.local", "GraspCap.local.1"]
    source = trained.networks[_member("local", 3)].state_dict()
    assert all(torch.equal(loaded.weights["GraspCap.local.1"][k], v) for k, v in source.items())
    assert Policy(loaded).members("GraspCap") == members


def _member(role: str, m: int) -> str:
    return f"GraspCap.{role}" + ("" if m == 0 else f".{m}")


def test_candidates_are_refused_where_they_cannot_be_chosen() -> None:
    with pytest.raises(ConfigError, match="at least 1"):
        candidate_profile(SMOKE, ("GraspCap",), 0)
    ensemble = candidate_profile(SMOKE, ("GraspCap",), 2)
    with pytest.raises(ConfigError, match="ensemble"):
        candidate_profile(ensemble, ("GraspCap",), 2)
    assert candidate_profile(SMOKE, ("GraspCap",), 1) is SMOKE


def test_m2r_train_candidates_runs_them_in_the_twin_and_publishes_the_kept_set(
    recorded_home: Path, tmp_path: Path, capsys
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    args = ["train", "--data", str(home), "--profile", "smoke", "--subtask", "GraspBottle", "--epochs", "1"]
    args += [
        "--threads",
        "1",
        "--no-progress",
        "--candidates",
        "2",
        "--select-trials",
        "2",
        "--keep-best",
        "2",
    ]
    assert m2r_main(args) == 0
    out = capsys.readouterr().out
    assert "GraspBottle: candidates' successes in the twin [" in out and "of 2, the best 2 together" in out, (
        out
    )
    loaded = store.load_version(home / "models" / POLICY / "v0001", signing.trusted_keys(home / "keys"))
    m = loaded.metrics
    counts = [m[f"GraspBottle.select/successes_{i}"] for i in range(2)]
    together = m["GraspBottle.select/ensemble_successes"]
    assert all(0 <= c <= 2 for c in [*counts, together])
    best = 1 if counts[1] > counts[0] else 0
    assert m["GraspBottle.select/kept"] == best
    if together > max(counts):  # the two together, the better first
        assert m["GraspBottle.select/members"] == 2 and m["GraspBottle.select/member_1"] == 1 - best
        assert len(loaded.config["subtasks"]["GraspBottle"]["members"]) == 2
        assert "GraspBottle.global.1" in loaded.network_names
    else:
        assert m["GraspBottle.select/members"] == 1
        assert loaded.network_names == ["GraspBottle.gaze", "GraspBottle.global"]
        assert "members" not in loaded.config["subtasks"]["GraspBottle"]
    # the candidates' scratch versions went with the run's checkpoints
    assert not (home / "runs").exists() or not any((home / "runs").iterdir())
    assert store.list_versions(store.models_root(home), POLICY) == ["v0001"]


def test_m2r_train_refuses_bad_candidate_counts(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_:
        m2r_main(["train", "--data", str(tmp_path), "--candidates", "0"])
    assert exit_.value.code == 2 and "--candidates" in capsys.readouterr().err
    for bad, why in (("1", "1: must be in [0, 1)"), ("half", "'half' is not a number")):
        with pytest.raises(SystemExit) as exit_:
            m2r_main(["train", "--data", str(tmp_path), "--select-split", bad])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and "--select-split" in err and why in err, err


def test_m2r_train_refuses_candidates_it_cannot_train_or_choose(tmp_path: Path, capsys) -> None:
    base = ["train", "--data", str(tmp_path), "--profile", "smoke", "--no-progress", "--candidates", "2"]
    assert m2r_main([*base, "--subtask", "GraspBottle", "--candidates-for", "Rotate"]) == 1
    assert "none of Rotate is trained here" in capsys.readouterr().err
    assert m2r_main([*base, "--init-from", "latest"]) == 1
    assert "fine-tuning" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--keep-best must be between 1 and --candidates \\(2\\), got 3"):
        run_training(TrainRequest(home=tmp_path, policy=POLICY, profile="smoke", candidates=2, keep_best=3))
    assert m2r_main([*base, "--keep-best", "3"]) == 2  # bad usage, as --epochs 0
    assert "--keep-best (3) exceeds --candidates (2)" in capsys.readouterr().err


def test_a_run_is_chosen_from_again_without_training_when_only_the_choice_changes(
    recorded_home: Path, tmp_path: Path
) -> None:
    """run_key names the run's checkpoints: the choice's settings leave it, what trains does not."""
    from trainer.dataset.build import build_corpus
    from trainer.jobs import run_key

    home = copy_home(recorded_home, tmp_path / "home")
    corpus = build_corpus(home, get_profile("smoke"), ("GraspBottle",))
    base = dict(home=home, profile="smoke", subtasks=("GraspBottle",), candidates=3)
    key = run_key(TrainRequest(**base, select_trials=2, keep_best=1), corpus, None)
    assert (
        run_key(TrainRequest(**base, select_trials=40, keep_best=3, select_starts="region"), corpus, None)
        == key
    )
    assert run_key(TrainRequest(**{**base, "candidates": 4}), corpus, None) != key
    assert run_key(TrainRequest(**base, seed=1), corpus, None) != key
    held_out = build_corpus(home, get_profile("smoke"), ("GraspBottle",), select_split=0.1)
    assert run_key(TrainRequest(**base), held_out, None) != key  # another training split


def test_a_chained_candidate_runs_in_the_twin_from_the_start_behind_the_kept_set(
    recorded_home: Path, tmp_path: Path, monkeypatch
) -> None:
    """GraspCap's candidates run from each training episode's start with GraspBottle's networks in
    front, and count only where both subtasks succeeded; GraspBottle's from the start alone."""
    from services.robot import evaluate as E

    runs: list[tuple[tuple[str, ...], str, str]] = []
    counted: list[tuple[int, int]] = []  # per run: trials, and those whose last subtask counts
    started: set[tuple[str, str]] = set()  # (source, episode) of every start
    seeds: set[int] = set()
    real = E.evaluate

    def watched(loaded, config, starts, **kw):
        runs.append((tuple(loaded.policy.subtasks), config.handoff, config.until))
        started.update((s.source, s.episode_uid) for s in starts)
        seeds.update(s.seed for s in starts)
        ev = real(loaded, config, starts, **kw)
        counted.append((len(ev.trials), sum(t.cumulative[config.until] for t in ev.trials)))
        assert all(t.cumulative[config.until] <= t.success["GraspBottle"] for t in ev.trials)
        return ev

    monkeypatch.setattr(E, "evaluate", watched)
    home = copy_home(recorded_home, tmp_path / "home")
    request = TrainRequest(
        home=home,
        policy=POLICY,
        profile="smoke",
        subtasks=("GraspBottle", "GraspCap"),
        epochs=1,
        progress=False,
        candidates=2,
        select_trials=2,
        select_split=0.25,
    )
    outcome = run_training(request)
    chained = ("GraspBottle", "GraspCap")
    assert (
        runs
        == [(("GraspBottle",), "GraspBottle", "GraspBottle")] * 2 + [(chained, "GraspBottle", "GraspCap")] * 2
    )
    m = outcome.metrics
    assert [m[f"GraspCap.select/successes_{i}"] for i in range(2)] == [c for _, c in counted[2:]]
    assert all(n == 2 for n, _ in counted)
    # the choice ran from the held-out episode (one of the 4: the rest train or validate)
    (held,) = outcome.corpus.select_uids
    assert (
        started == {("selection", held)} and held not in outcome.corpus.train_uids + outcome.corpus.val_uids
    )
    runs.clear()
    run_training(replace(request, select_from="handover"))  # the same run's checkpoints, chosen again
    assert (
        runs
        == [(("GraspBottle",), "GraspBottle", "GraspBottle")] * 2
        + [(("GraspCap",), "GraspCap", "GraspCap")] * 2
    )
    # on region draws: nothing held out, the same chain, every trial from a fresh seeded draw
    runs.clear(), started.clear(), seeds.clear()
    region = run_training(replace(request, select_starts="region"))
    assert region.corpus.select_uids == [] and set(region.corpus.train_uids) == {
        *outcome.corpus.train_uids,
        held,
    }
    assert (
        runs
        == [(("GraspBottle",), "GraspBottle", "GraspBottle")] * 2 + [(chained, "GraspBottle", "GraspCap")] * 2
    )
    assert started == {("region", "")} and seeds == {REGION_SEED_BASE, REGION_SEED_BASE + 1}


def test_region_draws_are_refused_where_a_candidate_would_start_from_a_hand_over(tmp_path: Path) -> None:
    base = TrainRequest(home=tmp_path, policy=POLICY, profile="smoke", candidates=2, select_starts="region")
    for request in (replace(base, select_from="handover"), replace(base, subtasks=("GraspCap",))):
        with pytest.raises(ConfigError, match="a draw has no demonstration to hand over"):
            run_training(request)
    with pytest.raises(ConfigError, match="select_starts 'fresh': one of episodes, region"):
        run_training(replace(base, select_starts="fresh"))


def test_a_graspbottle_success_counts_for_the_choice_only_with_the_hand_on_the_bottle_s_axis() -> None:
    from services.robot.evaluate import SUBTASKS, TrialResult

    def trial(off_mm, ok=True, handed_over=True) -> TrialResult:
        return TrialResult(
            0, 1, "training", "", dict.fromkeys(SUBTASKS, ok), dict.fromkeys(SUBTASKS, ok),
            dict.fromkeys(SUBTASKS, "ok"), "", "done", 10, [], 0.0, 0.0, {},
            handed_over=handed_over, grasp_off_axis_mm=off_mm,
        )  # fmt: skip

    limit_mm = 1e3 * GRASP_AXIS_LIMIT_M
    assert counts_for_choice(trial(1.0), "GraspBottle")
    assert counts_for_choice(trial(limit_mm), "GraspBottle")
    assert not counts_for_choice(trial(limit_mm + 0.1), "GraspBottle")  # held, but beside the axis
    assert not counts_for_choice(trial(None), "GraspBottle")  # never judged
    assert not counts_for_choice(trial(1.0, ok=False), "GraspBottle")
    assert not counts_for_choice(trial(1.0, handed_over=False), "GraspCap")
    assert counts_for_choice(trial(limit_mm + 10), "GraspCap")  # judged by its own success
