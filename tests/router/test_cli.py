"""`m2r router --connect`: the routers this one meshes with ([router] connect), not a client's router."""

from __future__ import annotations

import subprocess

import pytest

from services.cli import main as cli
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import open_session
from tests.conftest import REPO, RouterProcess, free_port, m2r_command, wait_until


def test_help_says_connect_replaces_the_router_section(capsys) -> None:
    with pytest.raises(SystemExit):
        cli.main(["router", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "replaces [router] connect" in out and "[zenoh] connect" not in out


def test_connect_replaces_router_connect(tmp_path, monkeypatch) -> None:
    import services.router.service as service

    seen = []
    monkeypatch.setattr(service, "serve", lambda cfg: seen.append(cfg) or 0)
    config = tmp_path / "m2r.toml"
    config.write_text('[router]\nconnect = ["tcp/10.0.0.1:7447"]\n')
    argv = [
        "router",
        "--config",
        str(config),
        "--connect",
        "tcp/10.0.0.2:7447",
        "--connect",
        "tcp/10.0.0.3:7447",
    ]
    assert cli.main(argv) == 0
    assert seen[0].service.connect == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]


def test_a_router_started_with_connect_meshes_with_that_router(router: RouterProcess) -> None:
    fleet = FleetKeys("mesh")
    second = subprocess.Popen(
        m2r_command(
            *("router", "--fleet", "mesh", "--listen", f"tcp/127.0.0.1:{free_port()}"),
            *("--connect", router.endpoint),
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )
    try:
        line = second.stdout.readline()
        assert "listening" in line and f"meshing with {router.endpoint}" in line, line
        # A client of the first router sees the second one's liveliness token: they are meshed.
        with open_session(ZenohSettings(connect=[router.endpoint])) as session:

            def routers() -> list[str]:
                pattern = fleet.alive("router", "x")[: -len("x")] + "*"
                replies = session.liveliness().get(pattern, timeout=1.0)
                return [str(r.ok.key_expr) for r in replies if r.ok is not None]

            assert wait_until(lambda: bool(routers()), timeout_s=15, interval_s=0.2)
    finally:
        second.terminate()
        assert second.wait(timeout=20) == 0
        second.stdout.close()
