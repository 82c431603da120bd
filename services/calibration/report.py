"""The calibration's error table, as the paper's Fig. 6: mean error per axis and overall, before and after."""

from __future__ import annotations

import numpy as np

from services.calibration.artifact import ArmCalibration


def error_table(
    master: np.ndarray,
    robot: np.ndarray,
    calibration: ArmCalibration,
    axes_from_base: np.ndarray | None = None,
) -> dict[str, dict[str, float]]:
    """Mean |error| per axis (x, y, z) and mean Euclidean error, m, of the raw and calibrated poses.

    `axes_from_base` (3×3) expresses the errors in another frame (the sim: the world, where gravity is −z);
    by default they are in the arm's base frame, the frame of the pairs.
    """
    rot = np.eye(3) if axes_from_base is None else np.asarray(axes_from_base)
    calibrated = np.array([calibration.apply(p) for p in master])
    table = {}
    for name, poses in (("before", master), ("after", calibrated)):
        err = (poses[:, :3, 3] - robot[:, :3, 3]) @ rot.T
        table[name] = {
            "x_m": float(np.mean(np.abs(err[:, 0]))),
            "y_m": float(np.mean(np.abs(err[:, 1]))),
            "z_m": float(np.mean(np.abs(err[:, 2]))),
            "overall_m": float(np.mean(np.linalg.norm(err, axis=1))),
            "mean_z_m": float(np.mean(err[:, 2])),
        }
    return table


def markdown(tables: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| arm | | x (mm) | y (mm) | z (mm) | overall (mm) |", "|---|---|---|---|---|---|"]
    for arm, table in tables.items():
        for when in ("before", "after"):
            t = table[when]
            cells = " | ".join(f"{t[k] * 1e3:.2f}" for k in ("x_m", "y_m", "z_m", "overall_m"))
            lines.append(f"| {arm} | {when} | {cells} |")
    return "\n".join(lines)
