"""4×4 rigid transforms ⇄ m2r.v1.Pose (position + unit quaternion, w last)."""

from __future__ import annotations

import numpy as np

from m2r.v1 import geometry_pb2


def quat_xyzw_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w ≥ 0, of a rotation matrix (Shepperd's method: stable everywhere)."""
    m = np.asarray(rot, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def matrix_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_msg(transform: np.ndarray, out: geometry_pb2.Pose | None = None) -> geometry_pb2.Pose:
    """Fill (or make) a Pose from a 4×4 parent_from_child transform."""
    out = geometry_pb2.Pose() if out is None else out
    t = np.asarray(transform, dtype=float)
    out.position_m.x, out.position_m.y, out.position_m.z = (float(v) for v in t[:3, 3])
    out.qx, out.qy, out.qz, out.qw = (float(v) for v in quat_xyzw_from_matrix(t[:3, :3]))
    return out


def matrix_from_pose_msg(pose: geometry_pb2.Pose) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = matrix_from_quat_xyzw([pose.qx, pose.qy, pose.qz, pose.qw])
    t[:3, 3] = [pose.position_m.x, pose.position_m.y, pose.position_m.z]
    return t
