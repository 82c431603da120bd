"""The robot agent process on the UR5 backend, its ur_rtde interfaces those of a fake cell (a test helper).

    python -m tests.robot.agent_on_fake_ur5 --cell ADDRESS --connect ENDPOINT --home DIR

It is `m2r robot --backend ur5` with the fake's factory and peripherals injected, so a test can kill it.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path


def main() -> int:
    import torch

    from services.common.config import CommonConfig, ServiceConfig, ZenohSettings
    from services.robot.agent import RobotAgent
    from services.robot.settings import RobotSettings
    from services.robot.ur5 import UR5Robot
    from tests.robot.conftest import ur5_settings
    from tests.robot.fake_rtde import FakePeripherals, FakeRTDEFactory

    parser = argparse.ArgumentParser()
    parser.add_argument("--cell", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--home", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = RobotSettings(robot_id="ur5-test", backend="ur5", policy="latest", episode_pause_s=0.0)
    settings.transitions.grasp_bottle_budget_s = 30.0
    zenoh = ZenohSettings(connect=[args.connect], connect_timeout_s=10.0)
    cfg = ServiceConfig(CommonConfig(fleet="test", zenoh=zenoh), settings)
    robot = UR5Robot(ur5_settings(), rtde_factory=FakeRTDEFactory(args.cell), peripherals=FakePeripherals())
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print("agent starting", flush=True)
    return RobotAgent(cfg, robot, args.home).run(stop)


if __name__ == "__main__":
    sys.exit(main())
