"""`m2r robot --backend twin|ur5 --policy latest|promoted|VERSION`: the robot agent.

    m2r robot --backend twin --policy latest --episodes 5     # the MuJoCo twin, 5 episodes, then exit
    m2r robot --backend ur5 --policy promoted --config robot.toml

`--policy promoted` follows the alias that `m2r models promote` and `rollback` announce over Zenoh
(services.robot.watcher), switching at the next episode. Trusted keys: M2R_HOME/keys (keys/trusted/*.pub),
read again when a version's signature does not verify.

Exit status: 0 stopped in order (SIGINT/SIGTERM, or --episodes done); 1 a robot or device error, or a
protective stop; 2 bad usage or configuration. Only the standard library is imported at top level.
"""

from __future__ import annotations

import argparse

from services.common.cli_args import add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--backend", choices=("twin", "ur5"), help="robot backend (default: [robot] backend)")
    parser.add_argument(
        "--policy",
        metavar="latest|promoted|VERSION",
        help="which version to follow (default: [robot] policy)",
    )
    parser.add_argument("--policy-name", help="the policy (default: [robot] policy_name, bottle-cap)")
    parser.add_argument("--id", dest="robot_id", help="robot id (default: [robot] robot_id)")
    parser.add_argument("--episodes", type=int, metavar="N", help="run N episodes, then exit")
    twin = parser.add_argument_group("twin backend")
    twin.add_argument("--bottle", choices=("A", "B", "C"), help="bottle of the simulated task")
    twin.add_argument("--seed", type=int, help="seed of the first episode (then +1 per episode)")
    twin.add_argument("--pace", type=float, help="simulated time × real time (0: flat out)")


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import sys
    import threading

    from services.common.cli_args import load_service_config
    from services.common.errors import M2RError
    from services.common.paths import m2r_home
    from services.robot.settings import RobotSettings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_service_config(args, "robot", RobotSettings)
    if cfg is None:
        return 2
    s = cfg.service
    from services.common.config import from_mapping

    flags = {"backend": "--backend", "policy": "--policy", "policy_name": "--policy-name"}
    flags |= {"robot_id": "--id", "bottle": "--bottle", "seed": "--seed", "pace": "--pace"}
    for name, flag in flags.items():
        value = getattr(args, name)
        if value is None:
            continue
        try:  # a flag meets the limits the same setting meets in the config file
            from_mapping(RobotSettings, {name: value}, "robot")
        except M2RError as e:
            print(f"m2r robot: {flag}: {e}", file=sys.stderr)
            return 2
        setattr(s, name, value)
    if args.episodes is not None and args.episodes < 1:
        print("m2r robot: --episodes must be at least 1", file=sys.stderr)
        return 2
    from services.common.keys import check_name

    try:
        check_name("robot", s.robot_id)
        check_name("policy", s.policy_name)
        if s.policy not in ("latest", "promoted"):
            check_name("version", s.policy)
    except M2RError as e:
        print(f"m2r robot: {e}", file=sys.stderr)
        return 2

    import torch

    torch.set_num_threads(s.torch_threads)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        from services.robot.agent import RobotAgent

        robot = make_robot(s)
        return RobotAgent(cfg, robot, m2r_home()).run(stop, episodes=args.episodes)
    except M2RError as e:
        print(f"m2r robot: {e}", file=sys.stderr)
        return 1


def make_robot(s):
    """The configured backend (services.robot.settings.RobotSettings)."""
    limits = s.safety.limits()
    if s.backend == "twin":
        from services.robot.twin import TwinRobot

        return TwinRobot(s.bottle, control_hz=s.control_hz, limits=limits)
    from services.robot.ur5 import UR5Robot

    return UR5Robot(s.ur5, control_hz=s.control_hz, limits=limits)
