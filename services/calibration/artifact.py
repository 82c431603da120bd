"""A calibration artifact: per arm, the 4×4 A_p for positions and the 3×3 A_o for orientations.

As in the paper: R_p = A_p · [M_p; 1] and R_o = A_o · M_o, where M is the master's pose from FK of its
encoders and R the calibrated robot pose. Stored as JSON (a data file, never code), with a version
string that every calibrated message records.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.common.errors import M2RError

ARMS = ("left", "right")


class CalibrationError(M2RError):
    """A calibration file is missing, malformed, or its matrices are not usable."""


@dataclass
class ArmCalibration:
    a_p: np.ndarray  # 4×4, homogeneous position map
    a_o: np.ndarray  # 3×3, orientation map (a rotation for a well-posed fit)

    def apply(self, base_from_tip: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, 3] = (self.a_p @ np.append(base_from_tip[:3, 3], 1.0))[:3]
        out[:3, :3] = self.a_o @ base_from_tip[:3, :3]
        return out


@dataclass
class Calibration:
    version: str
    arms: dict[str, ArmCalibration]
    residuals: dict = field(default_factory=dict)  # fit report: errors per axis before and after, m

    def apply(self, arm: str, base_from_tip: np.ndarray) -> np.ndarray:
        if arm not in self.arms:
            return np.array(base_from_tip, dtype=float)
        return self.arms[arm].apply(base_from_tip)

    def to_json(self) -> dict:
        return {
            "version": self.version,
            "arms": {n: {"a_p": a.a_p.tolist(), "a_o": a.a_o.tolist()} for n, a in self.arms.items()},
            "residuals": self.residuals,
        }

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=2))

    @classmethod
    def load(cls, path: Path) -> Calibration:
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist") from None
        except json.JSONDecodeError as e:
            raise CalibrationError(f"calibration file {path} is not JSON: {e}") from None
        try:
            arms = {}
            for name, arm in data["arms"].items():
                if name not in ARMS:
                    raise CalibrationError(f"{path}: unknown arm {name!r}, expected {ARMS}")
                a_p, a_o = np.array(arm["a_p"], dtype=float), np.array(arm["a_o"], dtype=float)
                if (
                    a_p.shape != (4, 4)
                    or a_o.shape != (3, 3)
                    or not (np.isfinite(a_p).all() and np.isfinite(a_o).all())
                ):
                    raise CalibrationError(f"{path}: arm {name}: a_p must be finite 4x4 and a_o finite 3x3")
                arms[name] = ArmCalibration(a_p, a_o)
            return cls(version=str(data["version"]), arms=arms, residuals=data.get("residuals", {}))
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{path}: malformed calibration ({e!r})") from None
