"""A deployment rehearsed on loopback: docs/deploy.md's commands run into a temporary root.

The doc's marked blocks run in bash in a scratch checkout (`deploy/` linked to the repository's, `pki/`
made there by the doc's own make-test-ca.sh command), with three stand-ins: `/etc/` becomes ROOT/etc/,
`sudo` runs its command, `install` drops its owner flags (-o/-g: no m2r user here) and `systemctl` only
records its arguments. The installed files' placeholders are then pointed at this machine: /etc/m2r at
ROOT/etc/m2r and the router's address (tls/0.0.0.0:7447, tls/router.lab.example:7447) at a free
loopback port. The router is the doc's own `m2r router --config` command.
"""

from __future__ import annotations

import dataclasses
import os
import re
import select
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.common.config import ZenohSettings, load_service_config
from services.common.session import open_session
from tests.conftest import REPO, RouterProcess, free_port, m2r_command
from tests.deploy import docs

# The blocks that set up each machine, all run into one root (the names do not collide).
MACHINES = ("router-box", "ingest-box", "station-box", "trainer-box", "robot-box")
ROUTER_LISTEN = "tls/0.0.0.0:7447"
ROUTER_CONNECT = "tls/router.lab.example:7447"

PRELUDE = r"""
set -euo pipefail
sudo() { "$@"; }
systemctl() { printf '%s\n' "$*" >> "$M2R_TEST_ROOT/systemctl.log"; }
install() {
    local args=()
    while (($#)); do case $1 in -o|-g) shift 2 ;; *) args+=("$1"); shift ;; esac; done
    command install "${args[@]}"
}
"""


def reroot(text: str, root: Path) -> str:
    """A doc command with its absolute /etc paths under `root`."""
    return re.sub(r"(?<![\w./-])/etc/", f"{root}/etc/", text)


def run_block(name: str, root: Path, workdir: Path) -> subprocess.CompletedProcess:
    body = reroot(docs.block(name).body, root)
    result = subprocess.run(
        ["bash", "-c", PRELUDE + body],
        cwd=workdir,
        env={**os.environ, "M2R_TEST_ROOT": str(root)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, f"docs block {name!r} failed:\n{result.stdout}\n{result.stderr}"
    return result


@dataclasses.dataclass
class Deployment:
    root: Path  # stands for / (ROOT/etc/m2r is /etc/m2r)
    workdir: Path  # the checkout the doc's commands ran in: deploy/ and pki/
    port: int  # the router's loopback TLS port

    @property
    def etc(self) -> Path:
        return self.root / "etc" / "m2r"

    @property
    def pki(self) -> Path:
        return self.workdir / "pki"

    def toml(self, name: str) -> Path:
        """The installed TOML of a certificate name: station-N, ingest, dashboard, trainer, robot-1."""
        if name.startswith("station-"):
            return self.etc / "stations" / f"{name}.toml"
        return self.etc / f"{name.removesuffix('-1')}.toml"

    def zenoh_settings(self, name: str, connect_timeout_s: float = 3.0) -> ZenohSettings:
        """[zenoh] of `name`'s installed TOML, as the service loads it (`--config`)."""
        section = "master" if name.startswith("station-") else name.removesuffix("-1")
        cfg = load_service_config(self.toml(name), section, _schema(section))
        return dataclasses.replace(cfg.common.zenoh, connect_timeout_s=connect_timeout_s)

    def session(self, name: str) -> zenoh.Session:
        return open_session(self.zenoh_settings(name))

    def add_client(self, name: str, like: str, json5_text: str | None = None) -> None:
        """A client `name` configured like `like` (its TOML and json5 copied with the name replaced)."""
        json5 = self.etc / "zenoh" / f"client-{name}.json5"
        text = json5_text if json5_text is not None else self.client_json5(like).replace(like, name)
        json5.write_text(text)
        toml = self.toml(like).read_text().replace(f"client-{like}.json5", json5.name)
        self.toml(name).write_text(toml.replace(f'"{like}"', f'"{name}"'))

    def client_json5(self, name: str) -> str:
        return (self.etc / "zenoh" / f"client-{name}.json5").read_text()


def _schema(section: str) -> type:
    from services.common.config import section_schema

    schema = section_schema(section)
    if schema is not None:
        return schema

    @dataclasses.dataclass
    class NoSettings:  # a section with no schema yet: its TOML holds only the common part
        pass

    return NoSettings


def deploy(root: Path) -> Deployment:
    """Run the doc's certificate and machine blocks into `root`, then point the files at loopback."""
    workdir = root / "checkout"
    workdir.mkdir(parents=True)
    (workdir / "deploy").symlink_to(REPO / "deploy")
    (root / "etc" / "systemd" / "system").mkdir(parents=True)  # there on every systemd machine
    run_block("certs", root, workdir)
    for name in MACHINES:
        run_block(name, root, workdir)
    d = Deployment(root, workdir, free_port())
    endpoint = f"tls/127.0.0.1:{d.port}"
    found = {ROUTER_LISTEN: 0, ROUTER_CONNECT: 0}
    for path in sorted(d.etc.rglob("*")):
        if path.suffix not in (".toml", ".json5"):
            continue
        text = path.read_text()
        for placeholder in found:
            found[placeholder] += text.count(f'"{placeholder}"')
            text = text.replace(f'"{placeholder}"', f'"{endpoint}"')
        path.write_text(reroot(text, d.root))
    # The router's TOML and json5 listen on the placeholder, every client TOML connects to it.
    assert found == {ROUTER_LISTEN: 2, ROUTER_CONNECT: 5}, found
    return d


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Deployment:
    return deploy(tmp_path_factory.mktemp("deploy"))


class ConfigRouter(RouterProcess):
    """`m2r router` started with the given arguments (the conftest fixture's variant for --config)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None, timeout_s: float = 30.0) -> None:
        self.endpoint = ""
        self.proc = subprocess.Popen(
            m2r_command(*args),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO,
            env={**os.environ, **(env or {})},
        )
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if "listening" not in line:
            self.proc.kill()
            rest = self.proc.stdout.read()
            self.proc.stdout.close()
            raise RuntimeError(f"router did not start: {line!r} {rest}")
        self.endpoint = line.rsplit("listening on ", 1)[1].strip()


def router_command(d: Deployment) -> list[str]:
    """The doc's foreground router command (what m2r-router.service runs), rerooted."""
    (command,) = docs.m2r_commands(docs.block("router-run").body)
    return [reroot(arg, d.root) for arg in command]


@pytest.fixture(scope="module")
def tls_router(deployment: Deployment) -> Iterator[ConfigRouter]:
    home = deployment.root / "var" / "lib" / "m2r"
    home.mkdir(parents=True, exist_ok=True)
    r = ConfigRouter(router_command(deployment), env={"M2R_HOME": str(home)})
    assert r.endpoint == f"tls/127.0.0.1:{deployment.port}"
    yield r
    assert r.stop() == 0
