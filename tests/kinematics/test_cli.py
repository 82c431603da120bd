"""`m2r kin fk|ik` through the real entry point: JSON output, text output, exit codes and messages."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli.main import main
from services.kinematics.fk import fk_flange, fk_tip
from services.kinematics.ik import ik_tip_all
from services.kinematics.rotations import matrix_from_pose, pose_from_matrix

Q = [0.4, -1.2, 1.3, -1.7, -1.4, 0.6]
Q_ARG = "--q=" + ",".join(map(str, Q))
WRIST_SINGULAR_POSE = pose_from_matrix(fk_flange(np.array([0.3, -1.2, 1.1, -1.5, 0.0, 0.4]))).tolist()


def run_json(capsys, argv: list[str]) -> dict:
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # one JSON object on one line
    return json.loads(out)


def test_fk_json_matches_fk_flange(capsys):
    result = run_json(capsys, ["kin", "fk", "--robot", "ur5", Q_ARG, "--json"])
    expected = fk_flange(np.array(Q))
    np.testing.assert_allclose(result["base_from_flange"], expected, atol=1e-15)
    np.testing.assert_allclose(result["xyz_m"], expected[:3, 3], atol=1e-15)
    np.testing.assert_allclose(matrix_from_pose(result["pose"]), expected, atol=1e-12)
    assert result["tool"] == "flange" and result["robot"] == "ur5"


def test_fk_tip_json_for_ur5e(capsys):
    result = run_json(capsys, ["kin", "fk", "--robot", "ur5e", Q_ARG, "--tip", "--json"])
    np.testing.assert_allclose(result["base_from_tip"], fk_tip(np.array(Q), "ur5e"), atol=1e-15)


def test_ik_json_lists_solutions_that_reach_the_pose(capsys):
    pose = run_json(capsys, ["kin", "fk", Q_ARG, "--tip", "--json"])["pose"]
    result = run_json(capsys, ["kin", "ik", "--pose=" + ",".join(map(repr, pose)), "--tip", "--json"])
    assert len(result["solutions_rad"]) == len(ik_tip_all(matrix_from_pose(pose))) >= 1
    for q in result["solutions_rad"]:
        np.testing.assert_allclose(fk_tip(np.array(q)), matrix_from_pose(pose), atol=1e-9)
    seeded = run_json(
        capsys,
        [
            "kin",
            "ik",
            "--pose=" + ",".join(map(repr, pose)),
            "--tip",
            "--seed=" + ",".join(map(str, Q)),
            "--json",
        ],
    )
    np.testing.assert_allclose(seeded["q_rad"], Q, atol=1e-8)


def test_text_output_shows_pose_and_matrix(capsys):
    assert main(["kin", "fk", Q_ARG]) == 0
    out = capsys.readouterr().out
    x = fk_flange(np.array(Q))[0, 3]
    assert "base_from_flange" in out and f"{x:+.6f}" in out


@pytest.mark.parametrize(
    ("argv", "status", "needle"),
    [
        (["kin", "ik", "--pose=0.4,-0.2,abc,3.1,0,0"], 2, "'abc'"),
        (["kin", "ik", "--pose=0.4,-0.2,0.3"], 2, "needs 6"),
        (["kin", "ik", "--pose=0.4,-0.2,nan,3.1,0,0"], 2, "not finite"),
        (["kin", "fk", "--q=0,0,0,0,0,0", "--robot", "ur10"], 2, "ur10"),
        (["kin", "ik", "--pose=0.4,0,0.3,0,0,0", "--seed=1,2"], 2, "--seed"),
        (["kin", "ik", "--pose=2,0,0.3,3.14,0,0", "--json"], 1, "unreachable"),
        # FK of q = (0.3, -1.2, 1.1, -1.5, 0, 0.4): q5 = 0, a wrist singularity.
        (["kin", "ik", f"--pose={','.join(map(repr, WRIST_SINGULAR_POSE))}"], 1, "wrist singularity"),
    ],
)
def test_bad_input_gives_one_line_and_a_status(capsys, argv, status, needle):
    assert main(argv) == status
    captured = capsys.readouterr()
    assert captured.out == ""
    assert needle in captured.err and captured.err.count("\n") == 1


def test_cli_module_imports_only_the_standard_library():
    code = "import sys, services.kinematics.cli; print('numpy' in sys.modules)"
    repo = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=repo)
    out = done.stdout
    assert out.strip() == "False"


def test_negative_first_value_with_equals_sign(capsys):
    result = run_json(capsys, ["kin", "fk", f"--q={-math.pi / 2},0,0,0,0,0", "--json"])
    np.testing.assert_allclose(result["q_rad"][0], -math.pi / 2)
