"""The UR5 backend on the fake ur_rtde cell: watchdog, limits, stops, stalls, what a killed agent leaves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.robot.robot import ARMS, Command
from services.robot.runtime import PolicyRuntime
from services.robot.ur5 import UR5Robot
from tests.conftest import REPO, wait_until
from tests.robot.conftest import smoke_version, ur5_settings
from tests.robot.fake_rtde import HOSTS, FakePeripherals
from tests.robot.fakes import scripted_policy

UR5_MAX_JOINT_SPEED_RAD_S = 3.14


def test_connect_arms_the_watchdogs_and_the_limits_are_far_below_the_hardware(make_robot, fake_cell) -> None:
    with make_robot("ur5") as robot:
        config = robot.servo_config()
        for host in HOSTS.values():
            arm = fake_cell.arm(host)
            assert arm.watchdog_hz == config.watchdog_min_hz > 0
            assert arm.connected_control == 1 and arm.connected_receive == 1
        assert config.max_joint_speed_rad_s <= 0.5 * UR5_MAX_JOINT_SPEED_RAD_S
        defaults = UR5Robot().servo_config()  # what a real cell gets unless configured otherwise
        assert defaults.max_joint_speed_rad_s <= 0.5 * UR5_MAX_JOINT_SPEED_RAD_S
        assert defaults.home_speed_rad_s <= 0.1 * UR5_MAX_JOINT_SPEED_RAD_S
        assert defaults.stop_decel < 10.0  # gentler than ur_rtde's default servoStop deceleration
        assert wait_until(lambda: fake_cell.arm(HOSTS["left"]).calls["kickWatchdog"] > 10, 5.0)


def test_disconnect_stops_servoing_and_the_script_on_both_arms(make_robot, fake_cell) -> None:
    robot = make_robot("ur5")
    with robot:
        robot.begin_episode()
        obs = robot.observe()
        robot.act(Command({arm: obs.state7[arm] for arm in ARMS}))
        assert wait_until(lambda: fake_cell.arm(HOSTS["right"]).servo_active, 2.0)
    for host in HOSTS.values():
        arm = fake_cell.arm(host)
        assert arm.calls["servoStop"] == 1 and arm.calls["stopScript"] == 1
        assert arm.stop_cause == "servoStop" and arm.stopped()
        assert arm.connected_control == 0
    assert robot.peripherals is None


def test_begin_episode_moves_both_arms_home_slowly(make_robot, fake_cell) -> None:
    with make_robot("ur5") as robot:
        t0 = time.monotonic()
        robot.begin_episode()
        took = time.monotonic() - t0
        obs = robot.observe()
        for arm in ARMS:
            assert np.allclose(
                obs.q_rad[arm], robot.settings.home_q_rad[arm], atol=robot.settings.home_tolerance_rad
            )
        assert took >= 0.05 / robot.settings.home_speed_rad_s * 0.8  # the fake starts 0.05 rad away


def test_a_protective_stop_is_surfaced_and_ends_the_episode(make_robot, fake_cell) -> None:
    with make_robot("ur5") as robot:
        robot.begin_episode()
        fake_cell.trigger_protective_stop(HOSTS["left"])
        assert wait_until(lambda: robot.observe().protective_stop, 2.0)
        obs = robot.observe()
        assert "left arm protective stop" in obs.fault
        runtime = PolicyRuntime(robot, scripted_policy(lambda *_: np.zeros(7)), wall_period_s=0.1)
        result = runtime.run_episode()
        assert result.outcome == "protective_stop"
        assert robot.interventions["protective_stop"] == 1
        before = fake_cell.arm(HOSTS["left"]).calls["servoJ"]
        time.sleep(0.1)
        assert fake_cell.arm(HOSTS["left"]).calls["servoJ"] == before  # nothing is commanded meanwhile


def test_no_command_for_two_periods_holds_position(make_robot, fake_cell) -> None:
    with make_robot("ur5") as robot:
        robot.begin_episode()
        obs = robot.observe()
        target = obs.state7["right"].copy()
        target[2] += 0.02
        robot.act(Command({"right": target}))
        time.sleep(0.6)  # the policy "stalls": no command for six periods
        counters = robot.servo_counters()
        assert counters["servo_stalls"] == 1
        robot.observe()
        assert robot.interventions["stalled_policy"] == 1
        q1 = fake_cell.arm(HOSTS["right"]).target.copy()
        time.sleep(0.2)
        assert np.allclose(fake_cell.arm(HOSTS["right"]).target, q1)  # holding, not drifting
        assert fake_cell.arm(HOSTS["right"]).servo_active  # still servoing (holding), watchdog kicked


def test_an_unreachable_controller_fails_connect_clearly(fake_cell) -> None:
    settings = ur5_settings()
    settings.hosts = {"left": "ur-left", "right": "ur-nowhere"}
    settings.connect_timeout_s = 5.0
    robot = UR5Robot(settings, rtde_factory=fake_cell.factory(), peripherals=FakePeripherals())
    with pytest.raises(Exception, match="ur-nowhere"):
        robot.connect()
    assert not robot.is_connected
    left = fake_cell.arm("ur-left")
    assert left.connected_control == 0  # what was opened was closed again


def start_agent(fake_cell, router, home: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.robot.agent_on_fake_ur5",
            *("--cell", fake_cell.address, "--connect", router.endpoint, "--home", str(home)),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group: the servo child is in it
    )


@pytest.mark.parametrize("what", ["agent", "agent-and-servo-process"])
def test_killing_the_agent_leaves_the_arms_stopped(fake_cell, router, home: Path, what: str) -> None:
    smoke_version(home)
    proc = start_agent(fake_cell, router, home)
    try:
        running = wait_until(lambda: fake_cell.arm(HOSTS["right"]).calls["servoJ"] > 50, 60.0)
        assert running, proc.stdout.read() if proc.poll() is not None else "the agent never servoed"
        assert not fake_cell.arm(HOSTS["right"]).stopped()
        if what == "agent":
            os.kill(proc.pid, signal.SIGKILL)  # the servo process notices and leaves through `finally`
        else:
            os.killpg(proc.pid, signal.SIGKILL)  # nobody left to say stop: the controllers' watchdogs
        proc.wait(10)
        for host in HOSTS.values():
            assert wait_until(lambda h=host: fake_cell.arm(h).stopped(), 3.0), fake_cell.arm(host)
        causes = {fake_cell.arm(h).stop_cause for h in HOSTS.values()}
        assert causes == ({"servoStop"} if what == "agent" else {"watchdog"})
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        proc.stdout.close()


def test_the_observation_spec_follows_the_f_t_rate_and_keeps_a_control_period_of_samples() -> None:
    """A version's F/T history averages each control period's samples (runtime.WrenchInput): at 1 kHz
    and 10 Hz that is 100 rows, more than the 64 kept by default."""
    import dataclasses

    from services.robot.runtime import WrenchInput
    from services.robot.ur5 import UR5Settings

    settings = UR5Settings()
    fast = dataclasses.replace(settings, devices=dataclasses.replace(settings.devices, wrench_hz=1000.0))
    spec = UR5Robot(fast, control_hz=10.0).observation_spec
    assert (spec.wrench_rate_hz, spec.wrench_window, spec.control_hz) == (1000.0, 100, 10.0)
    assert UR5Robot(settings, control_hz=10.0).observation_spec.wrench_window == 64
    policy = dataclasses.replace(scripted_policy(lambda *a: np.zeros(7)), wrench_history=16)
    assert WrenchInput.for_policy(policy, spec, 0.1).period_rows == 100
