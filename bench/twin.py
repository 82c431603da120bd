"""6. Twin: physics steps/s of the project's stepping vs bare mujoco.mj_step, and the twin's real-time factor.

Physics (no rendering), the robot variant's model at 500 Hz, on the same model and data, alternating with
its baseline in slices of 500 steps, in steps per CPU-second of the measuring thread (each ratio the
median of the runs' ratios):
    baseline   mujoco.mj_step(model, data, nstep=n): the steps in C, no Python per step
    SimWorld   services.sim.world.SimWorld.step() per physics step
    TwinRobot  services.robot.twin.TwinRobot's physics path (TwinRobot._advance: both arms' servo
               references, the steps, the F/T row with sensor noise after each step into the wrench
               window) with the servos holding their targets
Control periods, both sides from the same episode start and bit-identical physics (the arms moving):
    TwinRobot  each 0.1 s period both arms' servos take a new joint target (CartesianServo.command_joints,
               what TwinRobot._send does after the safety layer's IK), then TwinRobot._advance(period): the
               servoL segment's references at every step, the steps, the F/T rows
    baseline   mujoco.rollout stepping the same per-step controls (recorded from the twin) in C, on its
               own copy of the episode's start, alternating with the twin in slices of 10 periods: the
               least any loop that writes a control per step can cost
    and the same with a 100 Hz on_tick callback (the evaluation's detectors' rate; context, no target)
Real-time factor = simulated time / wall time of the twin at the 10 Hz control rate:
    physics + stereo 256² rendering (TwinRobot observe + hold each period)
    + policy: services.robot.runtime.PolicyRuntime (JPEG round trip of the views, Policy.act at the `cpu`
      profile with fresh weights, safety layer, servoL), torch at the robot's 1 thread
and bench/sim_render.py (one core, 256² stereo frames/s, its own target ≥ 20).
"""

from __future__ import annotations

import re
import statistics
import subprocess
import time

from bench.common import PY, REPO, Report, Row, Table, bench_args, finish, paired_row, short_func


def _paired_rates(fn, baseline, seconds: float, slice_steps: int = 500) -> tuple[float, float]:
    """Steps per CPU-second of fn(k) and baseline(k), the two alternating in slices of `slice_steps` steps
    until each had `seconds` of this thread's CPU time (time.thread_time: physics is single-threaded, so
    the neighbours' load does not count). Slices of a few ms put both sides on the same state of a shared
    machine, whose speed can change by half from one second to the next."""
    fn_s = base_s = 0.0
    steps = 0
    while fn_s < seconds or base_s < seconds:
        t0 = time.thread_time()
        fn(slice_steps)
        t1 = time.thread_time()
        baseline(slice_steps)
        t2 = time.thread_time()
        fn_s, base_s, steps = fn_s + t1 - t0, base_s + t2 - t1, steps + slice_steps
    return steps / fn_s, steps / base_s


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
        step(m, d, nstep=k)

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
        proj, base = _paired_rates(project, bare, secs)
        proj_r.append(proj)
        bare_r.append(base)
        if twin is not None:
            tm, td = twin.world.model, twin.world.data
            tw, base = _paired_rates(twin_physics, lambda k, tm=tm, td=td: step(tm, td, nstep=k), secs)
            twin_r.append(tw)
            twin_bare_r.append(base)
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    periods_r, periods_bare_r, ticks_r, ticks_bare_r = [], [], [], []
    if twin is not None:
        periods = 150 if args.quick else 600
        for _ in range(reps):
            t, b = _control_periods(twin, periods, ticks=False)
            periods_r.append(t)
            periods_bare_r.append(b)
            t, b = _control_periods(twin, periods // 3, ticks=True)
            ticks_r.append(t)
            ticks_bare_r.append(b)
    report.add(paired_row("SimWorld.step physics", proj_r, bare_r, "steps/CPU-s", "bare mj_step", 0.90))
    if twin is not None:
        physics_row = paired_row(
            "TwinRobot physics path (servo + step + F/T)",
            twin_r,
            twin_bare_r,
            "steps/CPU-s",
            "bare mj_step",
            0.90,
        )
        periods_row = paired_row(
            "TwinRobot control periods (servoL segment + step + F/T)",
            periods_r,
            periods_bare_r,
            "steps/CPU-s",
            "bare rollout of the same controls",
            0.90,
        )
        report.add(physics_row)
        report.add(periods_row)
        if not periods_row.met:
            report.note(_periods_bound(periods_r, periods_bare_r, round(twin.period_s / dt)))
        report.add(
            Row(
                "TwinRobot control periods with a 100 Hz on_tick (evaluation)",
                med(ticks_r),
                "steps/CPU-s",
                med(ticks_bare_r),
                "bare rollout of the same controls",
                statistics.median(t / b for t, b in zip(ticks_r, ticks_bare_r, strict=True)),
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
    if twin_r:
        report.tables.append(
            Table(
                "Control periods (steps/s; the baseline replays the twin's controls on the same episode)",
                ["run", "bare rollout", "TwinRobot periods", "bare rollout", "TwinRobot periods + on_tick"],
                [[i + 1, periods_bare_r[i], periods_r[i], ticks_bare_r[i], ticks_r[i]] for i in range(reps)],
            )
        )
        if not (physics_row.met and periods_row.met):  # the rows' own verdicts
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


def _control_periods(twin, periods: int, *, ticks: bool, slice_periods: int = 10) -> tuple[float, float]:
    """(TwinRobot, bare rollout) steps per CPU-second over `periods` control periods from episode 0's
    start, each period both servos retargeted by ±0.02 rad. The bare side replays the twin's controls
    through mujoco.rollout (the steps in C) on its own copy of the episode's start (the same physics, bit
    for bit), the two alternating in slices of `slice_periods` periods."""
    import mujoco
    import numpy as np
    from mujoco import rollout

    w = twin.world
    m, d = w.model, w.data
    per = max(1, round(twin.period_s / m.opt.timestep))
    acts = twin._servo_actuators

    def start() -> dict:
        twin.on_tick = [lambda: None] if ticks else []
        twin.begin_episode(0)
        return {arm: w.joint_angles_rad(arm) for arm in twin._servos}

    def retarget(q0: dict, i: int) -> None:
        for arm, servo in twin._servos.items():
            servo.command_joints(q0[arm] + (0.02 if i % 2 else -0.02))

    q0 = start()  # the controls the twin applies, period by period, as user-input vectors (ctrl leads)
    user = int(mujoco.mjtState.mjSTATE_USER)
    inputs = np.empty(mujoco.mj_stateSize(m, user))
    mujoco.mj_getState(m, d, inputs, user)
    rows = np.empty((periods * per, len(inputs)))
    rows[:] = inputs
    for i in range(periods):
        retarget(q0, i)
        block = rows[i * per : (i + 1) * per]
        block[:, : m.nu] = d.ctrl
        block[:, acts] = twin._servo_ctrl(per)
        twin._advance(twin.period_s)

    q0 = start()
    bare = mujoco.MjData(m)
    mujoco.mj_copyData(bare, m, d)
    runner, full = rollout.Rollout(nthread=0), int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0, warm = np.empty((1, mujoco.mj_stateSize(m, full))), np.empty((1, m.nv))
    twin_s = bare_s = 0.0
    for first in range(0, periods, slice_periods):
        last = min(periods, first + slice_periods)
        t0 = time.thread_time()
        for i in range(first, last):
            retarget(q0, i)
            twin._advance(twin.period_s)
        t1 = time.thread_time()
        mujoco.mj_getState(m, bare, state0[0], full)
        warm[0] = bare.qacc_warmstart
        runner.rollout(
            [m], [bare], state0, rows[first * per : last * per], control_spec=user, skip_checks=True,
            nstep=(last - first) * per, initial_warmstart=warm,
        )  # fmt: skip
        t2 = time.thread_time()
        twin_s, bare_s = twin_s + t1 - t0, bare_s + t2 - t1
    twin.on_tick = []
    if not np.array_equal(d.qpos, bare.qpos):
        raise RuntimeError("the bare replay did not follow the twin's physics")
    return periods * per / twin_s, periods * per / bare_s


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


def _periods_bound(twin_r: list[float], bare_r: list[float], per: int) -> str:
    """What the twin spends per control period beyond the bare rollout, run by run, and how the ratio
    follows the machine's speed (the bare rate)."""
    runs = sorted(zip(bare_r, twin_r, strict=True))  # slowest machine state first
    extra = [per * (1 / t - 1 / b) * 1e6 for b, t in runs]  # µs per period
    half = len(runs) // 2
    slow, fast = runs[:half], runs[-half:]
    ratio = lambda rs: statistics.median(t / b for b, t in rs)  # noqa: E731
    return (
        f"TwinRobot control periods: beyond the bare rollout of a period's {per} steps, the twin took "
        f"{min(extra):.0f}-{max(extra):.0f} µs more a period (its Python: the servos' new segments, their "
        "controls for the period, the F/T noise and ring, the rollout's setup), against "
        f"{per / max(bare_r) * 1e6:.0f}-{per / min(bare_r) * 1e6:.0f} µs of stepping. The ratio was "
        f"{ratio(slow):.1%} in the {half} runs with the slowest bare rollout "
        f"({slow[0][0]:,.0f}-{slow[-1][0]:,.0f} steps/s), {ratio(fast):.1%} in the {half} fastest "
        f"({fast[0][0]:,.0f}-{fast[-1][0]:,.0f})"
        + (
            ": in the machine's slow state the Python slows down more than MuJoCo's C does."
            if ratio(fast) - ratio(slow) > 0.02
            else ": here it does not follow the machine's state."
        )
    )


def _profile_twin(report: Report, dt: float) -> None:
    import cProfile
    import pstats

    from services.robot.twin import TwinRobot

    twin = TwinRobot(render=False)
    twin.connect()
    q0 = {arm: twin.world.joint_angles_rad(arm) for arm in twin._servos}
    periods = max(1, round(2000 * dt / twin.period_s))
    prof = cProfile.Profile()
    prof.enable()
    for i in range(periods):  # control periods, as in _control_periods
        for arm, servo in twin._servos.items():
            servo.command_joints(q0[arm] + (0.02 if i % 2 else -0.02))
        twin._advance(twin.period_s)
    prof.disable()
    twin.disconnect()
    st = pstats.Stats(prof)
    rows = sorted(((tt, f) for f, (_cc, _nc, tt, _ct, _c) in st.stats.items()), reverse=True)[:6]
    total = st.total_tt
    parts = ", ".join(f"{short_func(f[0], f[2])} {100 * tt / total:.0f} %" for tt, f in rows)
    report.note(f"TwinRobot control periods, cProfile own time ({periods} periods, 2000 steps): {parts}.")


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
