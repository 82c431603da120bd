"""Success detectors per subtask, as in the paper's test, and the cumulative success it reports.

GraspBottle: both right finger pads touch the bottle and its axis is tilted less than the tilt limit.
GraspCap: both left pads touch the cap, which lies between them (the tip within a cap radius of its axis)
and along them (the tip within `grasp_height_m` of the cap's mid-height: a grasp on the cap's rim touches
it with both pads but cannot turn it; the demonstrator grasps within 2 mm).
Rotate: the cap turned ≥ 90°, the fingers did not slide on the cap by more than the slip limit while
gripping it, the bottle never tilted past the limit and the right hand still holds it.
Each subtask is judged at its end (the demonstrator's or the replayed foot-pedal "end" press, or the end
of the episode); cumulative success is GraspBottle ∧ ... ∧ that subtask, the paper's measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.task import SUBTASKS
from services.sim.world import SimWorld


@dataclass(frozen=True)
class DetectorLimits:
    tilt_limit_rad: float = math.radians(10.0)
    opened_rad: float = math.radians(90.0)
    slip_limit_rad: float = math.radians(10.0)
    min_grip_force_n: float = 2.0
    # the 22 mm pads then cover at least half of bottle A's 20 mm cap; policies that missed it grasped
    # 10-23 mm above the middle and then failed to turn the cap
    grasp_height_m: float = 0.01


@dataclass
class TaskOutcome:
    success: dict[str, bool] = field(default_factory=lambda: dict.fromkeys(SUBTASKS, False))
    reason: dict[str, str] = field(default_factory=lambda: dict.fromkeys(SUBTASKS, "not reached"))
    slip_rad: float = 0.0
    max_tilt_rad: float = 0.0
    cap_angle_rad: float = 0.0
    # the right tip's distance from the bottle's axis when GraspBottle was judged (None before): every
    # demonstration grasps on the axis, and a hand off it misleads GraspCap's gaze (docs/evaluation.md)
    grasp_off_axis_m: float | None = None

    def cumulative(self) -> dict[str, bool]:
        out, ok = {}, True
        for name in SUBTASKS:
            ok = ok and self.success[name]
            out[name] = ok
        return out


def _tip_yaw_rad(world_from_tip: np.ndarray, world_from_bottle: np.ndarray) -> float:
    """The tip's x axis angle about the bottle's axis (rad)."""
    x_in_bottle = world_from_bottle[:3, :3].T @ world_from_tip[:3, 0]
    return math.atan2(x_in_bottle[1], x_in_bottle[0])


class TaskMonitor:
    """Watches a world through an episode; call update() every control tick and end() at subtask ends."""

    def __init__(self, world: SimWorld, limits: DetectorLimits | None = None) -> None:
        self.world, self.limits = world, limits or DetectorLimits()
        self.outcome = TaskOutcome()
        self._rotating = False
        self._last: tuple[float, float] | None = None  # (tip yaw, cap angle) at the previous gripping tick

    def start_rotate(self) -> None:
        self._rotating = True

    def update(self) -> None:
        w, o = self.world, self.outcome
        o.cap_angle_rad = w.cap_angle_rad()
        if not self._rotating:
            return
        o.max_tilt_rad = max(o.max_tilt_rad, w.bottle_tilt_rad())
        gripping = all(w.pad_contacts("left", frozenset({w.cap_geom})))
        if not gripping:
            self._last = None
            return
        now = (_tip_yaw_rad(w.world_from_tip("left"), w.world_from_bottle()), w.cap_angle_rad())
        if self._last is not None:
            d_tip = math.remainder(now[0] - self._last[0], 2 * math.pi)
            o.slip_rad += abs(d_tip - (now[1] - self._last[1]))
        self._last = now

    def _off_axis_m(self, arm: str) -> float:
        """The arm's tip's distance from the bottle's axis, across it (m)."""
        tip = np.linalg.inv(self.world.world_from_bottle()) @ self.world.world_from_tip(arm)
        return float(math.hypot(tip[0, 3], tip[1, 3]))

    def _bottle_held(self) -> tuple[bool, str]:
        w = self.world
        if not all(w.pad_contacts("right", w.bottle_geoms)):
            return False, "right pads not both on the bottle"
        if w.grip_force_n("right") < self.limits.min_grip_force_n:
            return False, "right grip too weak"
        if w.bottle_tilt_rad() > self.limits.tilt_limit_rad:
            return False, f"bottle tilted {math.degrees(w.bottle_tilt_rad()):.1f}°"
        return True, "ok"

    def _cap_grasped(self) -> tuple[bool, str]:
        w = self.world
        if not all(w.pad_contacts("left", frozenset({w.cap_geom}))):
            return False, "left pads not both on the cap"
        bottle_from_world = np.linalg.inv(w.world_from_bottle())
        tip_in_bottle = bottle_from_world @ np.append(w.world_from_tip("left")[:3, 3], 1.0)
        cap_in_bottle = bottle_from_world @ np.append(w.world_cap_centre_m(), 1.0)
        if math.hypot(*(tip_in_bottle[:2] - cap_in_bottle[:2])) > w.spec.cap_radius_m:
            return False, "cap not between the fingers"
        height_m = tip_in_bottle[2] - cap_in_bottle[2]
        if abs(height_m) > self.limits.grasp_height_m:
            where = "above" if height_m > 0 else "below"
            return False, f"fingers {1000 * abs(height_m):.0f} mm {where} the cap's middle (on its rim)"
        return True, "ok"

    def end(self, subtask: str) -> bool:
        """Judge the subtask now; returns its verdict."""
        o, lim = self.outcome, self.limits
        if subtask == "GraspBottle":
            ok, why = self._bottle_held()
            o.grasp_off_axis_m = self._off_axis_m("right")
        elif subtask == "GraspCap":
            ok, why = self._cap_grasped()
        elif subtask == "Rotate":
            held, why_held = self._bottle_held()
            if o.cap_angle_rad < lim.opened_rad:
                ok, why = False, f"cap turned only {math.degrees(o.cap_angle_rad):.0f}°"
            elif o.slip_rad > lim.slip_limit_rad:
                ok, why = False, f"fingers slipped {math.degrees(o.slip_rad):.0f}° on the cap"
            elif o.max_tilt_rad > lim.tilt_limit_rad:
                ok, why = False, f"bottle tilted {math.degrees(o.max_tilt_rad):.1f}°"
            else:
                ok, why = held, why_held
        else:
            raise ValueError(f"unknown subtask {subtask!r}")
        o.success[subtask], o.reason[subtask] = ok, why
        if subtask == "GraspCap":
            self.start_rotate()
        return ok
