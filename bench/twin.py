"""6. Twin: physics steps/s of the project's stepping vs bare mujoco.mj_step, and the twin's real-time factor.

Physics (no rendering), the robot variant's model at 500 Hz, alternated on the same model and data, in
steps per CPU-second of the measuring thread:
    baseline   for _ in range(n): mujoco.mj_step(model, data)
    SimWorld   services.sim.world.SimWorld.step() per physics step
    TwinRobot  services.robot.twin.TwinRobot's physics path per step (both arms' CartesianServo.apply,
               SimWorld.step, the F/T read with sensor noise into the wrench window) — what the robot twin
               runs 50 times per control period
Real-time factor = simulated time / wall time of the twin at the 10 Hz control rate:
    physics + stereo 256² rendering (TwinRobot observe + hold each period)
    + policy: services.robot.runtime.PolicyRuntime (JPEG round trip of the views, Policy.act at the `cpu`
      profile with fresh weights, safety layer, servoL), torch at the robot's 1 thread
and bench/sim_render.py (one core, 256² stereo frames/s, its own target ≥ 20).
"""

from __future__ import annotations

import re
import subprocess
import time

from bench.common import PY, REPO, Report, Row, Table, bench_args, finish, ratio_row, short_func


def _rate(fn, seconds: float) -> float:
    """Calls fn(k) with growing k for `seconds` of this thread's CPU time (time.thread_time: physics is
    single-threaded, so the neighbours' load does not count); returns steps per CPU-second."""
    k, total, t0 = 200, 0, time.thread_time()
    while (elapsed := time.thread_time() - t0) < seconds:
        fn(k)
        total += k
        k = min(k * 2, 20000)
    return total / elapsed


def main() -> None:
    args = bench_args(__doc__.splitlines()[0])
    report = Report("twin", "Twin: physics and real-time factor")
    report.how = (
        "Physics steps/s of SimWorld.step and of the robot twin's per-step path against a bare "
        "mujoco.mj_step loop on the same model, alternated; then the twin's real-time factor at 10 Hz "
        "with stereo rendering, and with the policy runtime in the loop."
    )
    import mujoco
    import numpy as np
    import torch

    import services.sim  # noqa: F401  (GL backend before mujoco renders)
    from services.sim.demonstrator import home_tip_poses
    from services.sim.rig import home_joint_angles
    from services.sim.scene import SceneConfig
    from services.sim.world import EpisodeSetup, SimWorld

    torch.set_num_threads(1)
    secs = 0.5 if args.quick else 2.0
    reps = 4 if args.quick else 6
    world = SimWorld(SceneConfig(variant="robot"))
    world.reset(EpisodeSetup((0.47, -0.01), 0.2, 0.2), home_joint_angles(world, home_tip_poses()), 0.085)
    m, d = world.model, world.data
    step = mujoco.mj_step

    def bare(k: int) -> None:
        for _ in range(k):
            step(m, d)

    def project(k: int) -> None:
        for _ in range(k):
            world.step()

    twin, twin_err = None, ""
    try:
        from services.robot.twin import TwinRobot

        twin = TwinRobot(render=False)
        twin.connect()
    except Exception as e:  # the robot agent is being written: measure what exists
        twin_err = f"{type(e).__name__}: {e}"
        twin = None
    dt = m.opt.timestep

    def twin_physics(k: int) -> None:
        twin._advance(k * dt)

    bare_r, proj_r, twin_r, twin_bare_r = [], [], [], []
    for _ in range(reps):
        bare_r.append(_rate(bare, secs))
        proj_r.append(_rate(project, secs))
        if twin is not None:
            tm, td = twin.world.model, twin.world.data
            twin_bare_r.append(_rate(lambda k, tm=tm, td=td: [step(tm, td) for _ in range(k)], secs))
            twin_r.append(_rate(twin_physics, secs))
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    report.add(
        ratio_row("SimWorld.step physics", med(proj_r), med(bare_r), "steps/CPU-s", "bare mj_step", 0.90)
    )
    if twin is not None:
        report.add(
            ratio_row(
                "TwinRobot physics path (servo + step + F/T)",
                med(twin_r),
                med(twin_bare_r),
                "steps/CPU-s",
                "bare mj_step",
                0.90,
            )
        )
        twin.disconnect()
    else:
        report.add(Row("TwinRobot physics path", None, f"not measurable yet: {twin_err}"))
    report.tables.append(
        Table(
            "Physics runs (steps/s)",
            ["run", "bare mj_step", "SimWorld.step", "bare (twin model)", "TwinRobot path"],
            [
                [
                    i + 1,
                    bare_r[i],
                    proj_r[i],
                    twin_bare_r[i] if twin_r else None,
                    twin_r[i] if twin_r else None,
                ]
                for i in range(reps)
            ],
        )
    )
    if twin_r and med(twin_r) / med(twin_bare_r) < 0.90:
        _profile_twin(report, dt)

    # Real-time factor
    steps = 30 if args.quick else 100
    rtf_rows = []
    try:
        from services.robot.robot import Command
        from services.robot.twin import TwinRobot

        with TwinRobot(render=True) as robot:
            robot.observe()
            robot.act(Command({}))  # warm-up: GL context, first frame
            t0 = time.perf_counter()
            for _ in range(steps):
                robot.observe()
                robot.act(Command({}))
            wall = time.perf_counter() - t0
        rtf = steps * robot.period_s / wall
        report.add(
            Row(
                "twin RTF: physics + stereo rendering at 10 Hz",
                rtf,
                "× real time",
                target="≥ 1",
                met=rtf >= 1.0,
            )
        )
        rtf_rows.append(["physics + render (TwinRobot)", steps, wall, rtf])
        rtf_p, wall_p, infer = _rtf_with_policy(steps)
        report.add(
            Row(
                "twin RTF: physics + rendering + policy (cpu profile)",
                rtf_p,
                "× real time",
                target="≥ 1",
                met=rtf_p >= 1.0,
            )
        )
        rtf_rows.append(["+ policy runtime (PolicyRuntime, cpu profile)", steps, wall_p, rtf_p])
        report.note(
            f"With the policy, one 0.1 s control period costs {1e3 * wall_p / steps:.0f} ms of wall time: "
            f"physics + rendering {1e3 * wall / steps:.0f} ms, Policy.act p50 {np.median(infer):.1f} ms, the "
            "rest the views' JPEG round trip, safety/IK and the servo."
        )
    except Exception as e:
        report.add(Row("twin RTF", None, f"not measurable yet: {type(e).__name__}: {e}"))
    report.tables.append(
        Table("Real-time factor (10 Hz control)", ["loop", "control steps", "wall s", "RTF"], rtf_rows)
    )
    fps = _sim_render(40 if args.quick else 200)
    if fps is not None:
        report.add(
            Row(
                "stereo 256² frames/s on one core (bench/sim_render.py)",
                fps,
                "frames/s",
                target="≥ 20",
                met=fps >= 20,
            )
        )
    finish(report, args)


def _rtf_with_policy(steps: int):
    from bench.policies import fresh_version
    from services.robot.runtime import LoadedPolicy, PolicyRuntime
    from services.robot.twin import TwinRobot

    loaded = LoadedPolicy.from_model_version(fresh_version("cpu"))
    with TwinRobot(render=True, wrench_window=max(64, loaded.wrench_window)) as robot:
        PolicyRuntime(robot, loaded, max_steps=2).run_episode()  # warm-up
        robot.begin_episode(0)
        runtime = PolicyRuntime(robot, loaded, max_steps=steps)
        t0 = time.perf_counter()
        result = runtime.run_episode()
        wall = time.perf_counter() - t0
    return result.steps * robot.period_s / wall, wall, result.inference_ms


def _profile_twin(report: Report, dt: float) -> None:
    import cProfile
    import pstats

    from services.robot.twin import TwinRobot

    twin = TwinRobot(render=False)
    twin.connect()
    prof = cProfile.Profile()
    prof.enable()
    twin._advance(2000 * dt)
    prof.disable()
    twin.disconnect()
    st = pstats.Stats(prof)
    rows = sorted(((tt, f) for f, (_cc, _nc, tt, _ct, _c) in st.stats.items()), reverse=True)[:6]
    total = st.total_tt
    parts = ", ".join(f"{short_func(f[0], f[2])} {100 * tt / total:.0f} %" for tt, f in rows)
    report.note(f"TwinRobot per-step path, cProfile own time (2000 steps): {parts}.")


def _sim_render(frames: int) -> float | None:
    try:
        out = subprocess.run(
            [PY, str(REPO / "bench" / "sim_render.py"), "--frames", str(frames)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=REPO,
        )
        m = re.search(r"([\d.]+) stereo frames/s", out.stdout)
        return float(m.group(1)) if m else None
    except (subprocess.TimeoutExpired, OSError):
        return None


if __name__ == "__main__":
    main()
