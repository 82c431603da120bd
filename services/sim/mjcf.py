"""Small helpers for writing MJCF with xml.etree: numbers and vectors become attribute strings."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable

import numpy as np


def fmt(value) -> str:
    """An MJCF attribute string: numbers with enough digits to round-trip, vectors space-separated."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (Iterable, np.ndarray)):
        items = list(np.asarray(value).ravel())
        if all(isinstance(v, (int, np.integer)) for v in items):
            return " ".join(str(int(v)) for v in items)
        return " ".join(repr(float(v)) for v in items)
    raise TypeError(f"cannot write {value!r} as an MJCF attribute")


def sub(parent: ET.Element, tag: str, **attrs) -> ET.Element:
    """A child element; attribute values go through fmt, None values are left out."""
    return ET.SubElement(parent, tag, {k: fmt(v) for k, v in attrs.items() if v is not None})


def quat_x(angle_rad: float) -> tuple[float, float, float, float]:
    """MuJoCo quaternion (w, x, y, z) of a rotation about x."""
    return (math.cos(angle_rad / 2), math.sin(angle_rad / 2), 0.0, 0.0)


def quat_z(angle_rad: float) -> tuple[float, float, float, float]:
    """MuJoCo quaternion (w, x, y, z) of a rotation about z."""
    return (math.cos(angle_rad / 2), 0.0, 0.0, math.sin(angle_rad / 2))


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a 3x3 rotation matrix (Shepperd's method, w ≥ 0)."""
    r = np.asarray(rot, dtype=float)
    trace = np.trace(r)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def to_string(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode")
