"""`m2r robot` as a process: episodes on the twin from the registry, bad configuration, clean stops."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from services.common.config import ConfigError, load_service_config
from services.robot.settings import RobotSettings
from tests.conftest import REPO, m2r_command
from tests.robot.conftest import smoke_version

FAST = """
[robot]
pace = 0.0
episode_pause_s = 0.0
[robot.transitions]
grasp_bottle_budget_s = 0.3
grasp_cap_budget_s = 0.3
rotate_budget_s = 0.3
"""


def robot_process(home: Path, *args: str, config: str = FAST) -> subprocess.Popen:
    path = home / "robot.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(config)
    return subprocess.Popen(
        m2r_command("robot", "--config", str(path), "--fleet", "test", *args),
        cwd=REPO,
        env={**os.environ, "M2R_HOME": str(home)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_m2r_robot_runs_episodes_of_the_registrys_latest_version(router, home: Path) -> None:
    smoke_version(home)
    proc = robot_process(
        home, "--backend", "twin", "--policy", "latest", "--episodes", "2", "--connect", router.endpoint
    )
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "episode 1 (seed 0) with bottle-cap/v0001" in out and "episode 2 (seed 1)" in out
    assert out.count(": timeout after 3 steps") == 2


def test_sigterm_stops_an_agent_waiting_for_its_first_version(router, home: Path) -> None:
    proc = robot_process(home, "--policy", "promoted", "--connect", router.endpoint)
    try:
        deadline = time.monotonic() + 60
        seen = ""
        while "waiting" not in seen and time.monotonic() < deadline:
            seen += proc.stdout.readline()
        assert "no version of bottle-cap to run yet (promoted): waiting" in seen
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[robot]\nbackend = 'sim'\n", "robot.backend"),
        ("[robot.safety]\nmax_step_m = 1.0\n", "robot.safety.max_step_m"),
        ("[robot.safety.workspace.left]\nmin_m = [0, 0, 0]\nmax_m = [0, 1, 1]\n", "robot.safety"),
        ("[robot.ur5]\nservo_hz = 5000\n", "robot.ur5.servo_hz"),
        ("[robot.ur5.devices.camera]\nwidth_px = 2561\n", "even width"),
    ],
)
def test_bad_robot_settings_are_named(tmp_path: Path, text: str, named: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named):
        load_service_config(path, "robot", RobotSettings).service.safety.limits()


def test_the_subtasks_that_hold_still_while_gripping_come_from_the_config(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text("[robot.transitions]\ngrip_hold = ['GraspCap']\n")
    rule = load_service_config(path, "robot", RobotSettings).service.transitions.rule()
    assert rule.grip_hold == ("GraspCap",)
    path.write_text("[robot.transitions]\ngrip_hold = ['Rotate']\n")  # turning the cap moves as it grips
    with pytest.raises(ConfigError, match=r"robot\.transitions: grip_hold"):
        load_service_config(path, "robot", RobotSettings).service.transitions.rule()


def test_the_close_dead_band_comes_from_the_config(tmp_path: Path) -> None:
    path = tmp_path / "robot.toml"
    path.write_text("[robot.transitions]\nclose_deadband_m = 0.002\nclose_deadband = []\n")
    rule = load_service_config(path, "robot", RobotSettings).service.transitions.rule()
    assert rule.close_deadband_m == 0.002 and rule.close_deadband == ()
    path.write_text("[robot.transitions]\nclose_deadband = ['Rotate']\n")
    with pytest.raises(ConfigError, match=r"robot\.transitions: close_deadband"):
        load_service_config(path, "robot", RobotSettings).service.transitions.rule()


def test_a_bad_config_exits_2(home: Path) -> None:
    proc = robot_process(home, config="[robot]\ncontrol_hz = 0\n")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "robot.control_hz" in out


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["eval", "--policy", "1", "--json", "e.json", "--threads", "-1"], "--threads"),
        (["eval", "--policy", "1", "--json", "e.json", "--max-seconds", "0"], "--max-seconds"),
        (["eval", "--policy", "1", "--json", "e.json", "--max-seconds", "-2.5"], "--max-seconds"),
        (["gap", "--policy", "1", "--threads", "-1"], "--threads"),
        (["train", "--threads", "-1"], "--threads"),  # the same --threads type (services.common.cli_args)
    ],
)
def test_bad_eval_and_gap_flags_are_usage_errors_that_name_the_flag(argv, flag, capsys) -> None:
    from services.cli.main import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and f"argument {flag}:" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["eval", "gap"])
def test_threads_0_means_one_per_core_as_for_m2r_train(command, home: Path, tmp_path: Path, capsys) -> None:
    import torch

    from services.cli.main import main
    from services.common.cli_args import torch_threads

    smoke_version(home)
    extra = ["--json", str(tmp_path / "e.json")] if command == "eval" else []
    try:
        # gets as far as the version (none such): the threads were set, not a torch traceback
        assert main([command, "--home", str(home), "--policy", "v0009", "--threads", "0", *extra]) == 2
        assert torch.get_num_threads() == torch_threads(0)
    finally:
        torch.set_num_threads(1)
    assert "has no version v0009" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "named"),
    [(["--seed", "-1"], "--seed: robot.seed = -1"), (["--pace", "-1"], "--pace: robot.pace = -1.0")],
)
def test_robot_flags_meet_the_settings_limits(flags, named, capsys) -> None:
    from services.cli.main import main

    assert main(["robot", *flags]) == 2
    assert named in capsys.readouterr().err
