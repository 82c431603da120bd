"""`m2r gap`: a policy on the master's recorded views and on the twin's views of the same demonstrated
states, per subtask (services/robot/gap.py), on demonstrations recorded through the real ingest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from services.cli.main import main as m2r_main
from services.ingest.catalog import Catalog
from services.robot.runtime import LoadedPolicy
from tests.trainer.conftest import POLICY, copy_home, recorded_home  # noqa: F401 - the fixture
from trainer.dataset.episode import load_episode
from trainer.dataset.steps import episode_steps
from trainer.registry import signing, store


def test_gap_drives_the_twin_along_a_validation_demonstration_and_scores_both_views(
    recorded_home: Path,  # noqa: F811
    tmp_path: Path,
    capsys,
) -> None:
    home = copy_home(recorded_home, tmp_path / "home")
    train = ["train", "--data", str(home), "--profile", "smoke", "--threads", "1", "--no-progress"]
    assert m2r_main(train) == 0
    capsys.readouterr()
    out = tmp_path / "gap.json"
    code = m2r_main(["gap", "--policy", "latest", "--home", str(home), "--episodes", "3", "--json", str(out)])
    assert code == 0
    table = capsys.readouterr().out
    assert "| GraspCap |" in table and "gaze px, twin views" in table and "px fovea shift" in table
    report = json.loads(out.read_text())
    mv = store.load_version(home / "models" / POLICY / "v0001", signing.trusted_keys(home / "keys"))
    assert sorted(report["episodes"]) == sorted(mv.config["dataset"]["val_episodes"])  # its own split

    # every step of every subtask of those episodes was scored, the twin on the demonstrated states
    loaded = LoadedPolicy.from_model_version(mv)
    with Catalog.open_readonly(home) as catalog:
        records = [catalog.get(uid) for uid in report["episodes"]]
    window = dict(window=loaded.wrench_window, history=loaded.wrench_history)
    for subtask in ("GraspBottle", "GraspCap", "Rotate"):
        eps = [load_episode(home, r, loaded.view_size_for(subtask)) for r in records]
        n = sum(len(episode_steps(ep, subtask, rate_hz=10.0, **window)) for ep in eps)
        steps = report["steps"][subtask]
        assert report["subtasks"][subtask]["steps"] == n == len(steps["action_sq_master"]) > 0
        assert np.median(steps["state_error_mm"]) < 2.0
        assert len(steps["gaze_px_master"]) == n  # every subtask's policy has a gaze MDN
        assert steps["gaze_px_twin"] != steps["gaze_px_master"]  # the twin's views are its own renders
        # only a subtask with a local net, on the steps its classifier gives that net
        assert (len(steps["fovea_pull_mm"]) <= n) if subtask == "GraspCap" else not steps["fovea_pull_mm"]

    # the master-view figures are the policy's own outputs on the recorded steps
    table_ = episode_steps(eps[0], "GraspCap", rate_hz=10.0, **window)
    std = np.asarray(loaded.policy.norm.stats[loaded.policy._stat("GraspCap", "action")].std).reshape(-1)
    for k in (0, len(table_) - 1):
        view = torch.from_numpy(table_.frames[table_.frame_index[k]]).float() / 255
        act = loaded.policy.act("GraspCap", view, table_.state7[k], table_.wrench[k])
        expected = float(np.mean(((act.action7 - table_.action7[k]) / std) ** 2))
        assert np.isclose(report["steps"]["GraspCap"]["action_sq_master"][k], expected, rtol=1e-5)
        gaze_px = np.linalg.norm((act.gaze - table_.gaze[k]) * 128, axis=-1).mean()
        assert np.isclose(report["steps"]["GraspCap"]["gaze_px_master"][k], gaze_px, rtol=1e-5)
        # the signed errors: position action (mm) and gaze (px, x_l y_l x_r y_r), and the action again
        # with the foveae cut at the recorded gaze
        steps = report["steps"]["GraspCap"]
        bias = 1000 * (act.action7[:3] - table_.action7[k][:3])
        assert np.allclose(steps["action_bias_mm_master"][k], bias, rtol=1e-5, atol=1e-6)
        assert np.allclose(steps["gaze_bias_px_master"][k], ((act.gaze - table_.gaze[k]) * 128).reshape(-1))
        seen = loaded.policy.act("GraspCap", view, table_.state7[k], table_.wrench[k], gaze=table_.gaze[k])
        bias = 1000 * (seen.action7[:3] - table_.action7[k][:3])
        assert np.allclose(steps["action_bias_mm_recorded_gaze"][k], bias, rtol=1e-5, atol=1e-6)
    steps = report["steps"]["GraspCap"]
    n = len(steps["action_sq_master"])
    assert len(steps["action_bias_mm_recorded_gaze"]) == len(steps["gaze_bias_px_twin"]) == n
    # cut at the recorded gaze, not where the MDN looks: the actions differ on some step
    assert steps["action_bias_mm_recorded_gaze"] != steps["action_bias_mm_master"]
    summary = report["subtasks"]["GraspCap"]
    for key in ("action_bias_mm_master", "action_bias_mm_twin", "action_bias_mm_recorded_gaze"):
        assert np.allclose(summary[key], np.mean(report["steps"]["GraspCap"][key], axis=0), atol=1e-4)
    assert len(summary["gaze_bias_px_twin"]) == 4 and "gaze bias, twin" in table


def test_gap_refuses_bad_usage(tmp_path: Path, capsys) -> None:
    assert m2r_main(["gap", "--policy", "latest", "--home", str(tmp_path), "--episodes", "0"]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err
    assert m2r_main(["gap", "--policy", "latest", "--home", str(tmp_path)]) == 2
    assert "no policies" in capsys.readouterr().err


def test_the_fovea_pull_is_zero_for_a_local_net_blind_to_its_fovea_and_not_for_a_seeing_one(
    loaded_smoke,
) -> None:
    import pytest

    from services.robot.gap import fovea_pull_mm

    policy = loaded_smoke.policy
    view, state7 = torch.rand(2, 3, 32, 32), np.array([0.4, 0.2, 0.2, 3.1, 0.0, 0.0, 0.05])
    gaze = np.array([[0.1, -0.1], [0.05, -0.1]])
    classifier = policy._net("GraspCap", "classifier")
    last = [m for m in classifier.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias.fill_(-50.0)  # the classifier picks the global net: nothing to measure
        assert fovea_pull_mm(policy, "GraspCap", view, state7, gaze, 32) is None
        last.bias.fill_(50.0)  # now the local net
        seeing = fovea_pull_mm(policy, "GraspCap", view, state7, gaze, 32)
        assert seeing is not None and seeing > 0
        # the overrides: the foveae cut at the given gaze, the route forced
        at = policy.act("GraspCap", view, state7, gaze=gaze)
        assert at.route == "local" and np.allclose(at.gaze, gaze, atol=1e-6)
        assert policy.act("GraspCap", view, state7, gaze=gaze, route="global").route == "global"
        with pytest.raises(ValueError, match="cannot be chosen"):
            policy.act("GraspBottle", view, state7, route="local")
        local = policy._net("GraspCap", "local")
        for p in local.parameters():  # blind: a constant action whatever the fovea
            p.zero_()
        assert fovea_pull_mm(policy, "GraspCap", view, state7, gaze, 32) == 0.0
