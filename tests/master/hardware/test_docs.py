"""docs/hardware.md is the firmware's contract: its examples must be what the code reads."""

from __future__ import annotations

import re
import tomllib

from services.common.config import from_mapping
from services.master.rigs.hardware.encoders import parse_line
from services.master.settings import MasterSettings
from tests.conftest import REPO

DOC = (REPO / "docs" / "hardware.md").read_text()


def blocks(language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", DOC, re.S)


def test_the_documented_configuration_loads() -> None:
    (toml,) = blocks("toml")
    settings = from_mapping(MasterSettings, tomllib.loads(toml)["master"], "master")
    assert settings.rig == "hardware" and len(settings.hardware.force_torque.ports) == 2


def test_the_documented_encoder_lines_parse() -> None:
    lines = [line for line in DOC.splitlines() if line.startswith(("J L ", "J R "))]
    assert [parse_line(line.encode())[:2] for line in lines] == [("left", 7), ("right", 7)]
