"""deploy/systemd/ read as data: each unit's sections and keys, and its ExecStart as an `m2r` command."""

from __future__ import annotations

import shlex
from pathlib import Path

from tests.conftest import REPO

UNIT_DIR = REPO / "deploy" / "systemd"
M2R = "/opt/m2r/venv/bin/m2r"  # the installed console script (docs/deploy.md § 1)
INSTANCE = "station-1"  # what %i stands for when a template's command is compared or run


def unit_files() -> list[Path]:
    return sorted(p for p in UNIT_DIR.iterdir() if p.suffix in (".service", ".timer"))


def parse(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections of a unit file, each a list of (key, value) in order (systemd keys may repeat)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = line[1:-1]
            assert current not in sections, f"{path.name}:{n}: section [{current}] twice"
            sections[current] = []
            continue
        assert current is not None, f"{path.name}:{n}: a key before any section"
        assert "=" in line and not line.endswith("\\"), f"{path.name}:{n}: not a KEY=VALUE line: {raw!r}"
        key, value = line.split("=", 1)
        sections[current].append((key.strip(), value.strip()))
    return sections


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def exec_start(path: Path) -> list[str]:
    """The `m2r` arguments of a service's ExecStart, %i replaced by INSTANCE."""
    (line,) = values(parse(path), "Service", "ExecStart")
    argv = shlex.split(line.replace("%i", INSTANCE))
    assert argv[0] == M2R, f"{path.name}: ExecStart runs {argv[0]}, not {M2R}"
    return argv[1:]


def service_files() -> list[Path]:
    return [p for p in unit_files() if p.suffix == ".service"]
