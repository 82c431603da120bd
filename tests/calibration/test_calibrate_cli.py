"""`m2r calibrate`: recovers a known transform from noisy pairs, reads the documented CSV, and on the
simulated rig shows the paper's picture: z dominates the error before calibration and falls after."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.calibration.artifact import Calibration
from services.calibration.pairs import COLUMNS, read_pairs, write_pairs
from services.cli.main import main
from services.kinematics.rotations import matrix_from_rotvec


def noisy_pairs(rng: np.random.Generator, n: int = 200):
    """Master poses in a workspace, robot poses = a known A_p / A_o of them plus mocap noise."""
    a_p = np.eye(4)
    a_p[:3, :3] = matrix_from_rotvec([0.0, 0.01, 0.0]) * 1.002
    a_p[:3, 3] = [0.001, -0.002, -0.015]
    a_o = matrix_from_rotvec([0.0, 0.02, -0.01])
    master, robot = [], []
    for _ in range(n):
        m = np.eye(4)
        m[:3, :3] = matrix_from_rotvec(rng.normal(0, 0.4, 3))
        m[:3, 3] = rng.uniform([-0.6, -0.4, 0.0], [-0.2, 0.2, 0.4])
        r = np.eye(4)
        r[:3, 3] = (a_p @ np.append(m[:3, 3], 1))[:3] + rng.normal(0, 2e-4, 3)
        r[:3, :3] = matrix_from_rotvec(rng.normal(0, 1e-3, 3)) @ a_o @ m[:3, :3]
        master.append(m)
        robot.append(r)
    return np.array(master), np.array(robot), a_p, a_o


def test_a_known_transform_is_recovered_from_a_pairs_file(tmp_path: Path, capsys) -> None:
    master, robot, a_p, a_o = noisy_pairs(np.random.default_rng(0), n=1000)
    pairs_file = tmp_path / "pairs.csv"
    write_pairs(pairs_file, {"left": (master, robot)})
    assert pairs_file.read_text().splitlines()[0] == ",".join(COLUMNS)
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--pairs", str(pairs_file), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    cal = Calibration.load(out)
    assert cal.version == report["version"] and cal.version.startswith("cal-")
    np.testing.assert_allclose(cal.arms["left"].a_p, a_p, atol=2e-4)  # ~2 σ of a 1000-pair fit
    np.testing.assert_allclose(cal.arms["left"].a_o, a_o, atol=1e-3)
    # What matters: over the workspace the fitted map predicts the true one to well under the noise.
    fitted = np.array([cal.arms["left"].apply(m)[:3, 3] for m in master])
    true = (master[:, :3, 3] @ a_p[:3, :3].T) + a_p[:3, 3]
    assert np.max(np.linalg.norm(fitted - true, axis=1)) < 1e-4
    errors = report["errors"]["left"]
    assert errors["before"]["overall_m"] > 0.01 > 0.001 > errors["after"]["overall_m"]
    assert cal.residuals["left"]["after"]["overall_m"] == errors["after"]["overall_m"]


def test_bad_pairs_files_name_the_problem(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("arm,master_x_m\nleft,0.1\n")
    assert main(["calibrate", "--pairs", str(bad), "--out", str(tmp_path / "c.json")]) == 1
    assert "missing column" in capsys.readouterr().err
    master, robot, _, _ = noisy_pairs(np.random.default_rng(1), n=10)
    write_pairs(bad, {"right": (master, robot)})
    lines = bad.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "abc", 1)
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(Exception, match=r"bad.csv:4: not a number"):
        read_pairs(bad)
    assert main(["calibrate", "--pairs", str(tmp_path / "none.csv"), "--out", str(tmp_path / "c.json")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_simulated_calibration_shows_z_dominating_then_falling(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cal.json"
    assert main(["calibrate", "--sim", "--waypoints", "8", "--out", str(out), "--json"]) == 0
    errors = json.loads(capsys.readouterr().out)["errors"]
    for arm in ("left", "right"):
        before, after = errors[arm]["before"], errors[arm]["after"]
        assert 0.008 < before["overall_m"] < 0.025  # the documented 1-2 cm kinematic gap
        assert before["z_m"] > 3 * max(before["x_m"], before["y_m"])  # gravity: mostly z
        assert after["overall_m"] < 0.2 * before["overall_m"]
        assert after["z_m"] < 0.2 * before["z_m"]
    assert set(Calibration.load(out).arms) == {"left", "right"}
