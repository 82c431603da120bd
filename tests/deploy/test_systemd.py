"""The systemd units of deploy/systemd: `systemd-analyze verify`, a parser check, and their commands."""

from __future__ import annotations

import os
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from services.cli.main import COMMANDS, build_parser
from tests.conftest import REPO, m2r_command
from tests.deploy.units import INSTANCE, M2R, exec_start, parse, service_files, unit_files, values

SYSTEM_UNITS = next(
    (p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")) if p.is_dir()), None
)


def names(text: str) -> set[str]:
    return set(text.split())


KNOWN_KEYS = {
    "Unit": names("Description Documentation Wants After Requires Before PartOf"),
    "Service": names(
        """Type User Group Environment StateDirectory StateDirectoryMode WorkingDirectory ExecStart Restart
        RestartSec TimeoutStopSec TimeoutStartSec LimitNOFILE LimitNICE NoNewPrivileges ProtectSystem
        ProtectHome
        PrivateTmp PrivateDevices ProtectKernelTunables ProtectKernelModules ProtectKernelLogs
        ProtectControlGroups ProtectClock ProtectHostname RestrictNamespaces RestrictSUIDSGID
        RestrictRealtime LockPersonality CapabilityBoundingSet SystemCallArchitectures SystemCallFilter
        RestrictAddressFamilies UMask SupplementaryGroups DevicePolicy DeviceAllow Nice
        IOSchedulingClass"""
    ),
    "Timer": names("OnCalendar Persistent RandomizedDelaySec AccuracySec Unit"),
    "Install": {"WantedBy"},
}
BOOLEAN_KEYS = names(
    """NoNewPrivileges ProtectHome PrivateTmp PrivateDevices ProtectKernelTunables ProtectKernelModules
    ProtectKernelLogs ProtectControlGroups ProtectClock ProtectHostname RestrictNamespaces RestrictSUIDSGID
    RestrictRealtime LockPersonality Persistent"""
)
EXPECTED = {
    "m2r-router.service",
    "m2r-master@.service",
    "m2r-ingest.service",
    "m2r-dashboard.service",
    "m2r-robot.service",
    "m2r-trainer.service",
    "m2r-trainer.timer",
    "m2r-trainer-serve.service",
}


def unit_name(path: Path) -> str:
    """The name to verify: a template as its INSTANCE."""
    return path.name.replace("@.", f"@{INSTANCE}.")


def test_the_units_are_all_there() -> None:
    assert {p.name for p in unit_files()} == EXPECTED


def test_the_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    """Verified in a scratch root holding the system's own units (verify resolves every dependency) and
    an executable at ExecStart's path (verify checks it exists), so no real m2r install is needed."""
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip(
            "systemd-analyze is not installed (Debian: apt-get install -y systemd); see the parser check"
        )
    if SYSTEM_UNITS is None:
        pytest.skip("no system unit directory for systemd-analyze verify --root; see the parser check")
    root = tmp_path / "root"
    shutil.copytree(SYSTEM_UNITS, root / "usr" / "lib" / "systemd" / "system", symlinks=True)
    etc = root / "etc" / "systemd" / "system"
    etc.mkdir(parents=True)
    for path in unit_files():
        shutil.copy(path, etc / path.name)
    fake = root / M2R.lstrip("/")
    fake.parent.mkdir(parents=True)
    fake.write_text("#!/bin/sh\n")
    fake.chmod(0o755)
    names = [f"/etc/systemd/system/{unit_name(p)}" for p in unit_files()]
    result = subprocess.run(
        [analyze, f"--root={root}", "verify", *names],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "SYSTEMD_LOG_COLOR": "0"},
    )
    problems = [line for line in (result.stdout + result.stderr).splitlines() if "m2r" in line]
    assert result.returncode == 0 and not problems, result.stdout + result.stderr
    # The check is real: an unknown key is reported.
    (etc / "m2r-router.service").write_text((etc / "m2r-router.service").read_text() + "Bogus=1\n")
    broken = subprocess.run(
        [analyze, f"--root={root}", "verify", "/etc/systemd/system/m2r-router.service"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "Bogus" in broken.stderr


@pytest.mark.parametrize("path", unit_files(), ids=lambda p: p.name)
def test_every_unit_has_known_sections_and_keys(path: Path) -> None:
    """The parser check, for machines without systemd-analyze: sections, keys, the values m2r relies on."""
    unit = parse(path)
    kind = "Timer" if path.suffix == ".timer" else "Service"
    assert set(unit) <= {"Unit", kind, "Install"} and {"Unit", kind} <= set(unit)
    for section, pairs in unit.items():
        for key, value in pairs:
            assert key in KNOWN_KEYS[section], f"{path.name}: unknown key {key} in [{section}]"
            if key in BOOLEAN_KEYS:
                assert value in ("yes", "no", "true", "false"), f"{path.name}: {key}={value}"
    assert values(unit, "Unit", "Description")


@pytest.mark.parametrize("path", service_files(), ids=lambda p: p.name)
def test_every_service_runs_as_m2r_with_its_data_home_hardened(path: Path) -> None:
    unit = parse(path)

    def one(key: str) -> str:
        (value,) = values(unit, "Service", key)
        return value

    assert one("User") == "m2r" and one("Group") == "m2r"
    assert "M2R_HOME=/var/lib/m2r" in values(unit, "Service", "Environment")
    assert one("StateDirectory") == "m2r" and one("WorkingDirectory") == "/var/lib/m2r"
    for key, value in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes"}.items():
        assert one(key) == value, f"{path.name}: {key}"
    assert one("CapabilityBoundingSet") == ""
    if path.name == "m2r-trainer.service":
        # A oneshot pass started by the timer: no restart loop, no [Install] (the timer is enabled).
        assert one("Type") == "oneshot" and not values(unit, "Service", "Restart") and "Install" not in unit
    else:
        assert one("Type") == "simple" and one("Restart") == "on-failure"
        assert values(unit, "Install", "WantedBy") == ["multi-user.target"]


def test_the_timer_runs_one_training_pass_hourly_and_catches_up() -> None:
    timer = parse(REPO / "deploy" / "systemd" / "m2r-trainer.timer")
    assert values(timer, "Timer", "OnCalendar") == ["hourly"]
    assert values(timer, "Timer", "Persistent") == ["true"]
    assert values(timer, "Timer", "Unit") == ["m2r-trainer.service"]
    assert values(timer, "Install", "WantedBy") == ["timers.target"]
    assert exec_start(REPO / "deploy" / "systemd" / "m2r-trainer.service")[-1] == "--once"


def test_beside_the_timer_a_unit_serves_the_registry_with_the_same_config() -> None:
    """Robots fetch files and ask for aliases between passes: `m2r trainer --serve-only`, always up."""
    units = REPO / "deploy" / "systemd"
    serve, once = exec_start(units / "m2r-trainer-serve.service"), exec_start(units / "m2r-trainer.service")
    assert serve[-1] == "--serve-only" and serve[:-1] == once[:-1]  # the same command, config, certificate
    unit = parse(units / "m2r-trainer-serve.service")
    assert values(unit, "Service", "Restart") == ["on-failure"]
    assert values(unit, "Install", "WantedBy") == ["multi-user.target"]


@pytest.mark.parametrize("name", ["m2r-master@.service", "m2r-robot.service"])
def test_units_driving_hardware_may_open_its_serial_ports_and_camera(name: str) -> None:
    """A station's encoders and F/T sensors, the UR5 cell's gripper board and F/T sensors are serial
    ports, both stereo cameras UVC devices (the same drivers): DevicePolicy=closed must allow them."""
    unit = parse(REPO / "deploy" / "systemd" / name)
    assert values(unit, "Service", "DevicePolicy") == ["closed"]
    allowed = {v.split()[0] for v in values(unit, "Service", "DeviceAllow")}
    assert {"char-ttyUSB", "char-ttyACM", "char-video4linux"} <= allowed, name
    groups = {g for v in values(unit, "Service", "SupplementaryGroups") for g in v.split()}
    assert {"dialout", "video"} <= groups, name


def test_the_robot_unit_runs_the_ur5_backend() -> None:
    """What the device check above is for: the deployed robot config drives the real cell."""
    config = tomllib.loads((REPO / "deploy" / "config" / "robot.toml").read_text())
    assert config["robot"]["backend"] == "ur5"


def parses(args: list[str]) -> bool:
    """Whether the real `m2r` parser accepts `args` (argparse exits on an unknown flag or a bad value)."""
    try:
        build_parser(args[0]).parse_args(args)
    except SystemExit:
        return False
    return True


def built(command: str) -> bool:
    return next(c for c in COMMANDS if c.name == command).module is not None


@pytest.mark.parametrize("path", service_files(), ids=lambda p: p.name)
def test_exec_start_is_an_m2r_command_its_help_accepts(path: Path) -> None:
    args = exec_start(path)
    command, flags = args[0], [a for a in args[1:] if a.startswith("--")]
    assert "--config" in flags and args[args.index("--config") + 1].startswith("/etc/m2r/")
    assert command in {c.name for c in COMMANDS}, f"{path.name}: m2r has no subcommand {command!r}"
    assert built(command), f"{path.name}: m2r {command} is not built"
    assert parses(args), f"{path.name}: `m2r {' '.join(args)}` does not parse"
    shown = subprocess.run(
        m2r_command(command, "--help"), capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert shown.returncode == 0
    for flag in flags:
        assert flag in shown.stdout, f"`m2r {command} --help` does not list {flag}"
