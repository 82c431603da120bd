"""`m2r kin`: UR forward and inverse kinematics from the command line.

    m2r kin fk --robot ur5 --q=0,-1.5708,0,-1.5708,0,0 [--tip] [--json]
    m2r kin ik --robot ur5 --pose=0.4,-0.2,0.3,3.1416,0,0 [--tip] [--seed=q1,...,q6] [--json]

Values are comma-separated; write `--q=-1.57,...` (with `=`) when the first value is negative, or argparse
takes it for an option. Exit status: 0 ok, 2 bad input, 1 the pose is unreachable or singular.
Only the standard library is imported here; numpy and the solvers are imported inside run().
"""

from __future__ import annotations

import argparse
import json
import math
import sys

EXIT_OK = 0
EXIT_KINEMATICS = 1
EXIT_USAGE = 2


class _UsageError(Exception):
    """A flag's value is malformed; the message names the flag and the value."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kin_command", metavar="{fk,ik}", required=True)
    fk = sub.add_parser("fk", help="joint angles → tool pose", description="joint angles → tool pose")
    fk.add_argument("--q", required=True, help="six joint angles in rad, comma-separated: --q=q1,...,q6")
    ik = sub.add_parser("ik", help="tool pose → joint solutions", description="tool pose → joint solutions")
    ik.add_argument(
        "--pose", required=True, help="x,y,z (m),rx,ry,rz (rad, rotation vector), comma-separated"
    )
    ik.add_argument("--seed", help="six joint angles in rad: print only the solution nearest them")
    for p in (fk, ik):
        p.add_argument("--robot", default="ur5", help="DH table: ur5 (default) or ur5e")
        p.add_argument("--tip", action="store_true", help="the gripper tip instead of the flange")
        p.add_argument("--json", action="store_true", help="print one JSON object")


def _floats(flag: str, text: str, count: int) -> list[float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != count:
        raise _UsageError(f"--{flag} needs {count} comma-separated numbers, got {len(parts)}: {text!r}")
    values = []
    for i, part in enumerate(parts, start=1):
        try:
            value = float(part)
        except ValueError:
            raise _UsageError(f"--{flag} value {i} is not a number: {part!r}") from None
        if not math.isfinite(value):
            raise _UsageError(f"--{flag} value {i} is not finite: {part!r}")
        values.append(value)
    return values


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from services.kinematics import fk as fk_mod
    from services.kinematics import ik as ik_mod
    from services.kinematics.dh import table
    from services.kinematics.errors import KinematicsError
    from services.kinematics.rotations import matrix_from_pose, pose_from_matrix

    tool = "tip" if args.tip else "flange"
    try:
        try:
            robot = table(args.robot)
        except ValueError as err:
            raise _UsageError(f"--robot: {err}") from None
        if args.kin_command == "fk":
            q = np.array(_floats("q", args.q, 6))
            base_from_tool = fk_mod.fk_tip(q, robot) if args.tip else fk_mod.fk_flange(q, robot)
            pose = pose_from_matrix(base_from_tool)
            result = {"robot": robot.name, "tool": tool, "q_rad": q.tolist()}
            result |= {"xyz_m": pose[:3].tolist(), "rotvec_rad": pose[3:].tolist(), "pose": pose.tolist()}
            result[f"base_from_{tool}"] = base_from_tool.tolist()
        else:
            base_from_tool = matrix_from_pose(_floats("pose", args.pose, 6))
            result = {"robot": robot.name, "tool": tool, "pose": pose_from_matrix(base_from_tool).tolist()}
            if args.seed is not None:
                seed = _floats("seed", args.seed, 6)
                solve = ik_mod.ik_tip_nearest if args.tip else ik_mod.ik_nearest
                result |= {"seed_rad": seed, "q_rad": solve(base_from_tool, seed, robot).tolist()}
            else:
                solve = ik_mod.ik_tip_all if args.tip else ik_mod.ik_all
                result["solutions_rad"] = [q.tolist() for q in solve(base_from_tool, robot)]
    except _UsageError as err:
        print(f"m2r kin {args.kin_command}: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KinematicsError as err:
        print(f"m2r kin {args.kin_command}: {err}", file=sys.stderr)
        return EXIT_KINEMATICS

    if args.json:
        print(json.dumps(result))
    else:
        print(_text(result))
    return EXIT_OK


def _row(values) -> str:
    return "  ".join(f"{v:+.6f}" for v in values)


def _text(result: dict) -> str:
    lines = [f"{result['robot']} {result['tool']} in the base frame"]
    if "xyz_m" in result:
        lines.append(f"q_rad:       {_row(result['q_rad'])}")
        lines.append(f"xyz_m:       {_row(result['xyz_m'])}")
        lines.append(f"rotvec_rad:  {_row(result['rotvec_rad'])}")
        lines.append(f"base_from_{result['tool']}:")
        lines.extend(f"  {_row(r)}" for r in result[f"base_from_{result['tool']}"])
    elif "q_rad" in result:
        lines.append(f"pose:        {_row(result['pose'])}")
        lines.append(f"seed_rad:    {_row(result['seed_rad'])}")
        lines.append(f"q_rad:       {_row(result['q_rad'])}")
    else:
        lines.append(f"pose:        {_row(result['pose'])}")
        lines.append(f"{len(result['solutions_rad'])} solutions (q1..q6, rad):")
        lines.extend(f"  {_row(q)}" for q in result["solutions_rad"])
    return "\n".join(lines)
