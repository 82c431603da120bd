"""The pairs file for real motion-capture data: one CSV row per paired reading of one arm.

Columns (a header row is required):

    arm, master_x_m, master_y_m, master_z_m, master_rx_rad, master_ry_rad, master_rz_rad,
         robot_x_m,  robot_y_m,  robot_z_m,  robot_rx_rad,  robot_ry_rad,  robot_rz_rad

`master_*` is the master's tip pose from FK of its encoders and `robot_*` the pose the robot must take to
reproduce it (the mocap pose, played back on the robot), both base_from_tip in that arm's base frame;
rotations as rotation vectors (UR's rx, ry, rz).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from services.calibration.artifact import ARMS, CalibrationError
from services.kinematics.rotations import matrix_from_pose, pose_from_matrix

POSE = ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")
COLUMNS = ("arm", *(f"master_{c}" for c in POSE), *(f"robot_{c}" for c in POSE))

Pairs = dict[str, tuple[np.ndarray, np.ndarray]]  # arm → (master poses (n,4,4), robot poses (n,4,4))


def write_pairs(path: Path, pairs: Pairs) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(COLUMNS)
        for arm, (master, robot) in pairs.items():
            for m, r in zip(master, robot, strict=True):
                out.writerow(
                    [
                        arm,
                        *(f"{v:.9g}" for v in pose_from_matrix(m)),
                        *(f"{v:.9g}" for v in pose_from_matrix(r)),
                    ]
                )


def read_pairs(path: Path) -> Pairs:
    """Read a pairs CSV; errors name the line and column that is wrong."""
    rows: dict[str, tuple[list, list]] = {}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise CalibrationError(f"{path}: missing column(s) {', '.join(missing)}; expected {COLUMNS}")
            for line, row in enumerate(reader, start=2):
                arm = row["arm"]
                if arm not in ARMS:
                    raise CalibrationError(f"{path}:{line}: arm {arm!r} is not one of {ARMS}")
                try:
                    master = [float(row[f"master_{c}"]) for c in POSE]
                    robot = [float(row[f"robot_{c}"]) for c in POSE]
                except ValueError as e:
                    raise CalibrationError(f"{path}:{line}: not a number ({e})") from None
                if not np.all(np.isfinite(master + robot)):
                    raise CalibrationError(f"{path}:{line}: NaN or inf")
                m_list, r_list = rows.setdefault(arm, ([], []))
                m_list.append(matrix_from_pose(master))
                r_list.append(matrix_from_pose(robot))
    except FileNotFoundError:
        raise CalibrationError(f"pairs file {path} does not exist") from None
    if not rows:
        raise CalibrationError(f"{path}: no pairs")
    return {arm: (np.array(m), np.array(r)) for arm, (m, r) in rows.items()}
