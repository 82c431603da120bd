"""Benchmark: stereo 256×256 global views rendered per second on one core (target ≥ 20 frames/s).

A stereo frame is both eyes. Run: .venv/bin/python bench/sim_render.py [--frames 200] [--full]
Uses MuJoCo's offscreen renderer with the headless backend chosen in services/sim (EGL by default).
"""

from __future__ import annotations

import argparse
import os
import time

import services.sim  # noqa: F401  (selects the GL backend before mujoco is imported)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--full", action="store_true", help="full 1280×720 frames instead of the crops")
    parser.add_argument("--variant", choices=("master", "robot"), default="master")
    args = parser.parse_args()
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core

    from services.sim.demonstrator import home_tip_poses
    from services.sim.render import StereoRenderer
    from services.sim.rig import home_joint_angles
    from services.sim.scene import SceneConfig
    from services.sim.world import EpisodeSetup, SimWorld

    world = SimWorld(SceneConfig(variant=args.variant))
    world.reset(EpisodeSetup((0.47, -0.01), 0.2, 0.2), home_joint_angles(world, home_tip_poses()), 0.085)
    renderer = StereoRenderer(world.model, full=args.full)
    renderer.render(world.data)  # warm-up: context and texture upload
    start = time.perf_counter()
    for _ in range(args.frames):
        world.step()
        renderer.render(world.data)
    elapsed = time.perf_counter() - start
    renderer.close()
    size = "1280x720" if args.full else "256x256"
    print(
        f"{args.variant} stereo {size}: {args.frames / elapsed:.1f} stereo frames/s "
        f"({2 * args.frames / elapsed:.1f} images/s) on one core, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )


if __name__ == "__main__":
    main()
