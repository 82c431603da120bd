"""Config files: every bad key, type or value is an error that names it, through the real command."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from services.common.config import CommonConfig, ZenohSettings, from_mapping, load_service_config
from services.common.errors import ConfigError
from services.master.settings import MasterSettings
from services.router.settings import RouterSettings
from tests.conftest import REPO, m2r_command


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m2r.toml"
    path.write_text(text)
    return path


def test_a_valid_file_fills_typed_dataclasses(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        'fleet = "lab"\n[zenoh]\nconnect = ["tcp/10.0.0.5:7447"]\nshared_memory = true\n'
        '[master]\nstation = "station-7"\n[master.rates_hz]\nwrench = 1000\n'
        '[router]\nlisten = ["tcp/127.0.0.1:7450"]\n',
    )
    cfg = load_service_config(path, "master", MasterSettings)
    assert cfg.common == CommonConfig(
        fleet="lab", zenoh=ZenohSettings(connect=["tcp/10.0.0.5:7447"], shared_memory=True)
    )
    assert cfg.service.station == "station-7"
    assert cfg.service.rates_hz.wrench == 1000.0 and isinstance(cfg.service.rates_hz.wrench, float)
    assert cfg.service.rates_hz.joints == 100.0


def test_no_file_means_defaults() -> None:
    cfg = load_service_config(None, "router", RouterSettings)
    assert cfg.service.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.common.zenoh.mode == "client" and cfg.common.zenoh.multicast_scouting is False


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[master]\nstaton = 'x'\n", "master.staton"),
        ("[zenoh]\nshared_memory = 'yes'\n", "zenoh.shared_memory"),
        ("[master.rates_hz]\njoints = -5\n", "master.rates_hz.joints"),
        ("[master.rates_hz]\nstereo = true\n", "master.rates_hz.stereo"),
        ("[master]\nrig = 'robot'\n", "master.rig"),
        ("[zenoh]\nconnect = 'tcp/127.0.0.1:7447'\n", "zenoh.connect"),
        ("[zenoh]\nmax_message_bytes = 10\n", "zenoh.max_message_bytes"),
        ("colour = 'red'\n", "colour"),
        ("[ingest]\nworkers = 2\n", "ingest.workers"),
        ("[calibrate]\nwaypoints = 5\n", "[calibrate]"),
    ],
)
def test_bad_values_are_rejected_with_the_key_named(tmp_path: Path, text: str, named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace("[", r"\[").replace("]", r"\]")):
        load_service_config(write(tmp_path, text), "router", RouterSettings)


def test_nested_tables_must_be_tables() -> None:
    with pytest.raises(ConfigError, match="rates_hz"):
        from_mapping(MasterSettings, {"rates_hz": 5})


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[router]\nlisen = ['tcp/127.0.0.1:7447']\n", "router.lisen"),
        ("[master.rates_hz]\ngaze = 0\n", "master.rates_hz.gaze"),
        ("[zenoh]\nmulticast_scouting = 1\n", "zenoh.multicast_scouting"),
    ],
)
def test_the_command_exits_non_zero_naming_the_key(tmp_path: Path, text: str, named: str) -> None:
    result = subprocess.run(
        m2r_command("router", "--config", str(write(tmp_path, text))),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert result.returncode == 2
    assert named in result.stderr
    assert "listening" not in result.stdout


def test_a_missing_or_broken_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_service_config(tmp_path / "nope.toml", "router", RouterSettings)
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_service_config(write(tmp_path, "fleet = \n"), "router", RouterSettings)


def test_a_directory_or_a_file_that_is_not_utf8_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=f"cannot read config file {tmp_path}: Is a directory"):
        load_service_config(tmp_path, "router", RouterSettings)
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('fleet = "café"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=f"config file {latin1} is not UTF-8 text"):
        load_service_config(latin1, "router", RouterSettings)


@pytest.mark.parametrize("kind", ["directory", "latin-1"])
def test_the_command_says_bad_configuration_not_a_traceback(tmp_path: Path, kind: str) -> None:
    path = tmp_path
    if kind == "latin-1":
        path = tmp_path / "m2r.toml"
        path.write_bytes('fleet = "café"\n'.encode("latin-1"))
    result = subprocess.run(
        m2r_command("ingest", "--config", str(path)), capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert result.returncode == 2, result.stderr
    assert "m2r ingest: bad configuration: " in result.stderr and str(path) in result.stderr
    assert "Traceback" not in result.stderr


def test_the_shipped_station_example_is_valid() -> None:
    cfg = load_service_config(REPO / "deploy" / "stations" / "station-1.toml", "master", MasterSettings)
    assert cfg.common.fleet == "lab" and cfg.service.station == "station-1"
