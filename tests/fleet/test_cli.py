"""`m2r up --config/--connect`: the file is validated and given to every service; --connect meshes."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.cli import main as cli
from services.fleet import up


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> list[up.UpOptions]:
    """The options `m2r up` would run the fleet with (nothing is started)."""
    seen: list[up.UpOptions] = []
    monkeypatch.setattr(up, "run_up", lambda opts, _stop: seen.append(opts) or 0)
    monkeypatch.setattr("signal.signal", lambda *_: None)  # keep pytest's handlers
    return seen


def _args_of(opts: up.UpOptions) -> dict[str, list[str]]:
    router, backbone, masters = up._services(opts, f"tcp/127.0.0.1:{opts.port}")
    return {c.name: c.args for c in [router, *backbone, *masters]}


@pytest.mark.parametrize(
    ("text", "named"),
    [("[ingest]\nqueue_max_byts = 1\n", "ingest.queue_max_byts"), ("fleet = 'a/b'\n", "fleet 'a/b'")],
)
def test_a_bad_config_stops_up_naming_the_key(tmp_path: Path, started, capsys, text: str, named: str) -> None:
    config = tmp_path / "m2r.toml"
    config.write_text(text)
    assert cli.main(["up", "--config", str(config)]) == 2
    assert not started
    err = capsys.readouterr().err
    assert "m2r up: bad configuration" in err and named in err


def test_a_config_file_is_given_to_every_service(tmp_path: Path, started, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("m2r.toml").write_text('fleet = "lab"\n[zenoh]\nshared_memory = true\n')
    argv = [
        "up",
        "--config",
        "m2r.toml",
        "--connect",
        "tcp/10.0.0.2:7447",
        "--masters",
        "2",
        "--port",
        "7500",
    ]
    assert cli.main(argv) == 0
    (opts,) = started
    assert opts.fleet == "lab" and opts.zenoh.shared_memory
    args = _args_of(opts)
    assert set(args) == {"router", "ingest", "dashboard", "station-1", "station-2", "trainer", "robot"}
    for name, child in args.items():
        assert child[child.index("--config") + 1] == str(tmp_path / "m2r.toml"), name
        assert child[child.index("--fleet") + 1] == "lab", name
        if name != "router":  # every service is a client of the fleet's own router
            assert child[child.index("--connect") + 1] == "tcp/127.0.0.1:7500", name
    router = args["router"]
    assert router[router.index("--listen") + 1] == "tcp/127.0.0.1:7500"
    assert router[router.index("--connect") + 1] == "tcp/10.0.0.2:7447"


def test_without_a_config_the_fleet_is_local_and_no_file_is_passed(started) -> None:
    assert cli.main(["up", "--masters", "1"]) == 0
    (opts,) = started
    assert opts.fleet == "local" and opts.config == "" and opts.connect == []
    for child in _args_of(opts).values():
        assert "--config" not in child
    assert "--connect" not in _args_of(opts)["router"]


def test_help_says_what_config_and_connect_do(capsys) -> None:
    with pytest.raises(SystemExit):
        cli.main(["up", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "given to every service" in out and "mesh with" in out and "replaces [router] connect" in out
