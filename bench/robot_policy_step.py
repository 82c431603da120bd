"""Benchmark: one full control step of the robot's policy, p50/p99, at the `cpu` and `paper` profiles.

    python bench/robot_policy_step.py [--profiles cpu paper] [--steps 200] [--threads 1] [--device cpu]

Per profile it builds a version of untrained networks for all three subtasks (timing does not depend on
the weights), signs and loads it like the robot does, and runs steps on the MuJoCo twin with each
subtask's route forced: GraspBottle (gaze MDN → fovea → global net), GraspCap with the classifier picking
the global and then the local net (both timed: every network of the dual action), Rotate (gaze MDN →
fovea → force net on the F/T window). Columns, in ms:

    inference   trainer.policy.Policy.act alone: every network of the route
    step        what the control loop spends between an observation and the command it sends: the views'
                JPEG encode/decode to the profile's size, inference, Δ → target, the safety clamps and IK
    render      the twin's stereo rendering of the observation (the real camera needs none)

A benchmark, not a test: it prints a table and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def build_version(home: Path, profile_name: str):
    import torch

    from trainer.normalization import Normalization
    from trainer.policy import policy_config
    from trainer.policy_spec import fresh_networks, policy_specs
    from trainer.profiles import get_profile
    from trainer.registry import signing, store

    torch.manual_seed(0)
    profile = get_profile(profile_name)
    specs = policy_specs("none")
    nets = fresh_networks(specs, profile)
    norm = Normalization.fit(
        {"state": torch.randn(64, 10), "action": torch.randn(64, 7) * 0.01, "wrench": torch.randn(64, 12)}
    )
    path = store.write_version(
        store.models_root(home),
        f"bench-{profile_name}",
        nets,
        signer=signing.load_or_create_signer(home / "keys"),
        normalization=norm.to_dict(),
        metrics={},
        provenance=store.Provenance(profile=profile_name),
        extra_config=policy_config(specs, profile),
    )
    return store.load_version(path, signing.trusted_keys(home / "keys"))


def bench_route(robot, loaded, subtask: str, steps: int, warmup: int, threshold: float | None):
    import numpy as np

    import trainer.policy as tp
    from services.kinematics.state import apply_action7
    from services.robot.robot import Command
    from services.robot.runtime import WrenchInput, view_tensor

    saved = tp.LOCAL_THRESHOLD
    if threshold is not None:
        tp.LOCAL_THRESHOLD = threshold
    arm = loaded.arms[subtask]
    infer, step, render, routes = [], [], [], set()
    try:
        robot.begin_episode(0)
        wrench_input = WrenchInput.for_policy(loaded, robot.observation_spec, robot.period_s)
        for i in range(warmup + steps):
            t_r = time.perf_counter_ns()
            obs = robot.observe()
            t0 = time.perf_counter_ns()
            views = view_tensor(obs, loaded.view_size_for(subtask), arm_mask=loaded.mask_for(subtask))
            wrench = wrench_input(obs.wrench)
            t1 = time.perf_counter_ns()
            action = loaded.policy.act(subtask, views, obs.state7[arm], wrench)
            t2 = time.perf_counter_ns()
            target = apply_action7(obs.state7[arm], np.clip(action.action7, -0.01, 0.01))
            t3 = time.perf_counter_ns()
            robot.act(Command({arm: target}))  # safety + IK, then the twin's physics for one period
            safety_ns = robot.last_safety_ns
            if i >= warmup:
                render.append((t0 - t_r) / 1e6)
                infer.append((t2 - t1) / 1e6)
                step.append((t3 - t0 + safety_ns) / 1e6)
                routes.add(action.route)
    finally:
        tp.LOCAL_THRESHOLD = saved
    return infer, step, render, routes


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profiles", nargs="+", default=["cpu", "paper"])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (the agent's default: 1)"
    )
    parser.add_argument("--device", default="cpu", help="torch device of the networks (cpu, cuda)")
    args = parser.parse_args()

    import numpy as np
    import torch

    from services.robot.runtime import LoadedPolicy

    torch.set_num_threads(args.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, TimedTwin("A") as robot:
        for name in args.profiles:
            loaded = LoadedPolicy.from_model_version(build_version(Path(tmp), name), device=args.device)
            cases = [
                ("GraspBottle", None),
                ("GraspCap", 2.0),  # the classifier runs, then the global net (threshold never reached)
                ("GraspCap", -1.0),  # the classifier runs, then the local net
                ("Rotate", None),
            ]
            for subtask, threshold in cases:
                infer, step, render, routes = bench_route(
                    robot, loaded, subtask, args.steps, args.warmup, threshold
                )
                route = "/".join(sorted(routes))
                p = lambda v: np.percentile(v, [50, 99])  # noqa: E731
                rows.append((name, f"{subtask} ({route})", *p(infer), *p(step), float(np.median(render))))
    print(
        f"\nrobot policy step, {args.steps} steps each, torch threads {args.threads}, device {args.device}, "
        f"{os.cpu_count()} CPU cores\n"
    )
    print("| profile | subtask (net) | inference p50 | inference p99 | step p50 | step p99 | render p50 |")
    print("|---|---|---|---|---|---|---|")
    for name, what, i50, i99, s50, s99, r50 in rows:
        print(
            f"| {name} | {what} | {i50:.2f} ms | {i99:.2f} ms | {s50:.2f} ms | {s99:.2f} ms | {r50:.2f} ms |"
        )
    return 0


class TimedTwin:
    """A TwinRobot that also measures the time its safety clamps and IK take in each act."""

    def __init__(self, bottle: str) -> None:
        from services.robot.twin import TwinRobot

        class _Twin(TwinRobot):
            last_safety_ns = 0

            def _dispatch(self, sent):
                self.last_safety_ns = time.perf_counter_ns() - self._act_t0
                return super()._dispatch(sent)

            def act(self, command):
                self._act_t0 = time.perf_counter_ns()
                return super().act(command)

        self.robot = _Twin(bottle)

    def __enter__(self):
        self.robot.connect()
        return self.robot

    def __exit__(self, *exc) -> None:
        self.robot.disconnect()


if __name__ == "__main__":
    sys.exit(main())
