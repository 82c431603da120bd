"""The master-to-robot gap of a trained policy, measured open loop (`m2r gap`).

Closed-loop success mixes everything: a network's error on the master's own data, the visual gap
between the master's views and the robot's, and how errors compound once the robot leaves the
demonstrated states. This module takes the second apart. For each of a version's validation episodes
the twin is driven along the demonstration (every subtask's acting arm to its calibrated recorded state,
one control period at a time, in order, so the right hand holds the bottle when the left reaches for
the cap), and at every step the policy runs twice from the same state: on the view the master recorded
and on the view the twin renders. What differs between the two is what the eyes see: the human's hands
and the master's thin links against the robot's arms. Both get the recorded F/T window (the twin's
would differ through contact, not through vision).

Per subtask it reports the gaze MDN's distance to the recorded gaze (px of a 256² view) and the action
error against the demonstration's next step (mean squared, in units of the version's action std), on
each view, and how often the two runs took the same route (global or local). The networks learn from
the master alone; the twin's views are only looked at, never trained on.

Errors that average out and errors that add up look alike in an MSE; a closed loop only cares about the
second kind, so it also reports the signed means: the position action minus the demonstration's, per axis
of the arm's base frame (mm a step: a bias that the closed loop adds up step after step), and the gaze
minus the recorded one, per image coordinate of each eye (px at 256²; the two eyes' x together are the
disparity, that is the depth the foveae are cut at).

For a subtask with a local net it also reports how much that net steers to the fovea's centre rather than
to what the fovea shows: on the master's view, its fovea cut FOVEA_SHIFT_PX pixels (of the subtask's view:
at 128² half the distance on the table of a 64² view's) beside the recorded gaze, in each of ±x and ±y,
against cut at the gaze; the mean change of its position action, mm. A net that steered only by the scene
would not move (the scene did not), one that steered only to the centre would move by the shift's size on
the table.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from services.robot.transitions import ACTING_ARM, SUBTASKS

GAZE_PX = 256  # gaze errors in px of a 256² view, as everywhere in m2r
FOVEA_SHIFT_PX = 2


@dataclass
class SubtaskGap:
    """One subtask's steps over the measured episodes: per-step errors on each view."""

    gaze_px_master: list[float] = field(default_factory=list)
    gaze_px_twin: list[float] = field(default_factory=list)
    action_sq_master: list[float] = field(default_factory=list)  # mean over the 7 dims, in action stds²
    action_sq_twin: list[float] = field(default_factory=list)
    same_route: list[bool] = field(default_factory=list)
    state_error_mm: list[float] = field(default_factory=list)  # twin vs demonstration, acting arm
    fovea_pull_mm: list[float] = field(default_factory=list)  # the local net's steps on the master's view
    # signed, per step: position action − demonstration (mm, base frame xyz), gaze − recorded (px at 256²,
    # x_l, y_l, x_r, y_r)
    action_bias_mm_master: list[list[float]] = field(default_factory=list)
    action_bias_mm_twin: list[list[float]] = field(default_factory=list)
    action_bias_mm_recorded_gaze: list[list[float]] = field(default_factory=list)  # master's view and gaze
    gaze_bias_px_master: list[list[float]] = field(default_factory=list)
    gaze_bias_px_twin: list[list[float]] = field(default_factory=list)

    def summary(self) -> dict[str, float | None]:
        def med(xs):
            return float(np.median(xs)) if xs else None

        def p90(xs):
            return float(np.percentile(xs, 90)) if xs else None

        def mean(xs):
            return float(np.mean(xs)) if xs else None

        def means(rows):
            return np.mean(rows, axis=0).round(4).tolist() if rows else None

        return {
            "steps": len(self.action_sq_master),
            "gaze_px_master_median": med(self.gaze_px_master),
            "gaze_px_twin_median": med(self.gaze_px_twin),
            "gaze_px_master_p90": p90(self.gaze_px_master),
            "gaze_px_twin_p90": p90(self.gaze_px_twin),
            "action_mse_master": mean(self.action_sq_master),
            "action_mse_twin": mean(self.action_sq_twin),
            "same_route": mean(self.same_route),
            "state_error_mm_max": max(self.state_error_mm, default=0.0),
            "fovea_pull_mm_mean": mean(self.fovea_pull_mm),
            "action_bias_mm_master": means(self.action_bias_mm_master),
            "action_bias_mm_twin": means(self.action_bias_mm_twin),
            "action_bias_mm_recorded_gaze": means(self.action_bias_mm_recorded_gaze),
            "gaze_bias_px_master": means(self.gaze_bias_px_master),
            "gaze_bias_px_twin": means(self.gaze_bias_px_twin),
        }


@dataclass
class GapReport:
    version: str
    episodes: list[str]
    subtasks: dict[str, SubtaskGap]

    def to_json(self) -> str:
        return json.dumps(
            {
                "version": self.version,
                "episodes": self.episodes,
                "subtasks": {s: g.summary() for s, g in self.subtasks.items()},
                "steps": {s: asdict(g) for s, g in self.subtasks.items()},
            },
            indent=2,
        )

    def to_markdown(self) -> str:
        rows = [
            f"Master-to-robot gap of {self.version}, open loop along {len(self.episodes)} validation "
            "demonstrations (the twin driven to the recorded states; the same policy on each view):",
            "",
            "| subtask | steps | gaze px, master views | gaze px, twin views | action MSE, master | "
            f"action MSE, twin | same route | local net moved by a {FOVEA_SHIFT_PX} px fovea shift |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for s, g in self.subtasks.items():
            m = g.summary()
            if not m["steps"]:
                rows.append(f"| {s} | 0 | — | — | — | — | — | — |")
                continue
            pull = "—" if m["fovea_pull_mm_mean"] is None else f"{m['fovea_pull_mm_mean']:.2f} mm"
            gaze = {
                view: "—" if m[f"gaze_px_{view}_median"] is None else
                f"{m[f'gaze_px_{view}_median']:.1f} (p90 {m[f'gaze_px_{view}_p90']:.1f})"
                for view in ("master", "twin")
            }  # fmt: skip
            rows.append(
                f"| {s} | {m['steps']} | {gaze['master']} | {gaze['twin']} | {m['action_mse_master']:.3f} | "
                f"{m['action_mse_twin']:.3f} | {100 * m['same_route']:.0f} % | {pull} |"
            )
        rows += [
            "",
            "gaze: median distance to the recorded gaze (px at 256²); action MSE in action stds²;",
            "fovea shift: how far the local net's position action moved with its fovea cut beside the"
            " recorded gaze (mean, mm).",
            "",
            "Signed means over the same steps: position action − demonstration (mm a step, the arm's base"
            " frame x, y, z) and gaze − recorded gaze (px at 256², left x, y, right x, y):",
            "",
            "| subtask | action bias, master | action bias, twin | action bias, master view, recorded gaze "
            "| gaze bias, master | gaze bias, twin |",
            "|---|---|---|---|---|---|",
        ]
        for s, g in self.subtasks.items():
            m = g.summary()
            if not m["steps"]:
                continue
            cells = [
                "—" if m[k] is None else ", ".join(f"{v:+.2f}" for v in m[k])
                for k in (
                    "action_bias_mm_master",
                    "action_bias_mm_twin",
                    "action_bias_mm_recorded_gaze",
                    "gaze_bias_px_master",
                    "gaze_bias_px_twin",
                )
            ]
            rows.append(f"| {s} | " + " | ".join(cells) + " |")
        return "\n".join(rows)


def measure_gap(
    loaded,
    home: Path,
    *,
    episodes: int,
    subtasks: tuple[str, ...] = SUBTASKS,
    control_hz: float = 10.0,
    progress: Callable[[str], None] | None = None,
) -> GapReport:
    """`loaded`: a services.robot.runtime.LoadedPolicy holding `subtasks`. The twin steps one control
    period per recorded step, at the rate the version's steps were cut at (its config; else
    `control_hz`)."""
    from services.ingest.catalog import Catalog
    from services.robot.robot import Command
    from services.robot.starts import validation_starts
    from services.robot.twin import TwinRobot
    from trainer.dataset.episode import load_episode
    from trainer.dataset.steps import episode_steps

    mv, policy = loaded.model_version, loaded.policy
    rate_hz = float((mv.config.get("dataset") or {}).get("rate_hz", control_hz))
    uids = dict.fromkeys(s.episode_uid for b in ("A", "B", "C") for s in validation_starts(mv, home, b))
    starts = list(uids)[:episodes]
    if not starts:
        from services.common.errors import ConfigError

        raise ConfigError(
            f"version {loaded.version} has no validation episode with a simulator seed in {home}"
        )
    with Catalog.open_readonly(Path(home)) as catalog:
        records = [catalog.get(uid) for uid in starts]
    report = GapReport(loaded.version, [r.episode_uid for r in records], {s: SubtaskGap() for s in subtasks})
    std = {s: _action_std(policy, s) for s in subtasks}
    for record in records:
        eps = {v: load_episode(Path(home), record, v) for v in {loaded.view_size_for(s) for s in SUBTASKS}}
        with TwinRobot(record.bottle.upper(), control_hz=rate_hz) as robot:
            robot.begin_episode(int(record.seed))
            for subtask in SUBTASKS:  # every subtask is driven, so the scene is the demonstration's
                table = episode_steps(
                    eps[loaded.view_size_for(subtask)],
                    subtask,
                    rate_hz=rate_hz,
                    window=loaded.wrench_window,
                    history=loaded.wrench_history,
                    arm_mask=loaded.arm_mask,
                )
                if table is None:
                    continue
                arm = loaded.arms.get(subtask, ACTING_ARM[subtask])
                gap = report.subtasks.get(subtask)
                obs = robot.observe()
                for k in range(len(table)):
                    if gap is not None:
                        _one_step(policy, subtask, table, k, obs, arm, std[subtask], loaded, gap)
                    target = table.state7[min(k + 1, len(table) - 1)]
                    robot.act(Command({arm: target}))
                    obs = robot.observe()
        if progress is not None:
            progress(record.episode_uid)
    return report


def _action_std(policy, subtask: str) -> np.ndarray:
    return np.asarray(policy.norm.stats[policy._stat(subtask, "action")].std, dtype=np.float64).reshape(-1)


def _one_step(policy, subtask, table, k, obs, arm, std, loaded, gap: SubtaskGap) -> None:
    from services.robot.runtime import view_tensor

    master_view = torch.from_numpy(table.frames[table.frame_index[k]]).to(torch.float32) / 255.0
    wrench = table.wrench[k] if table.wrench.size else None
    on_master = policy.act(subtask, master_view, table.state7[k], wrench)
    twin_view = view_tensor(obs, loaded.view_size_for(subtask), arm_mask=loaded.mask_for(subtask))
    on_twin = policy.act(subtask, twin_view, table.state7[k], wrench)
    demo = table.action7[k]
    gap.action_sq_master.append(float(np.mean(((on_master.action7 - demo) / std) ** 2)))
    gap.action_sq_twin.append(float(np.mean(((on_twin.action7 - demo) / std) ** 2)))
    gap.action_bias_mm_master.append((1000.0 * (on_master.action7[:3] - demo[:3])).tolist())
    gap.action_bias_mm_twin.append((1000.0 * (on_twin.action7[:3] - demo[:3])).tolist())
    gap.same_route.append(on_master.route == on_twin.route)
    if policy.subtasks[subtask]["route"] == "dual":
        view_size = loaded.view_size_for(subtask)
        pull = fovea_pull_mm(policy, subtask, master_view, table.state7[k], table.gaze[k], view_size)
        if pull is not None:
            gap.fovea_pull_mm.append(pull)
    gap.state_error_mm.append(float(np.abs(obs.state7[arm][:3] - table.state7[k][:3]).max() * 1000))
    if on_master.gaze is not None:
        recorded = np.asarray(table.gaze[k], dtype=np.float64)
        half = GAZE_PX / 2
        gap.gaze_px_master.append(float(np.linalg.norm((on_master.gaze - recorded) * half, axis=-1).mean()))
        gap.gaze_px_twin.append(float(np.linalg.norm((on_twin.gaze - recorded) * half, axis=-1).mean()))
        gap.gaze_bias_px_master.append(((on_master.gaze - recorded) * half).reshape(-1).tolist())
        gap.gaze_bias_px_twin.append(((on_twin.gaze - recorded) * half).reshape(-1).tolist())
        seen = policy.act(subtask, master_view, table.state7[k], wrench, gaze=recorded)  # where they looked
        gap.action_bias_mm_recorded_gaze.append((1000.0 * (seen.action7[:3] - demo[:3])).tolist())


def fovea_pull_mm(policy, subtask: str, view: torch.Tensor, state7, gaze, view_size: int) -> float | None:
    """The local net's position action moved by cutting its fovea FOVEA_SHIFT_PX beside `gaze` (mean of
    ±x, ±y; mm), on a step where the classifier picks it at `gaze`; None on the global net's steps."""
    gaze = np.asarray(gaze, dtype=np.float64)
    at = policy.act(subtask, view, state7, gaze=gaze)
    if at.route != "local":
        return None
    step = 2.0 * FOVEA_SHIFT_PX / view_size  # normalised image coordinates span 2
    moved = [
        np.linalg.norm(
            policy.act(subtask, view, state7, gaze=gaze + step * np.array(d), route="local").action7[:3]
            - at.action7[:3]
        )
        for d in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    ]
    return 1000.0 * float(np.mean(moved))
