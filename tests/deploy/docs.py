"""docs/deploy.md read as data: its code blocks, the blocks the tests run, and the `m2r` commands in them."""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass

from tests.conftest import REPO

DOC = REPO / "docs" / "deploy.md"
# A block the tests run is preceded by this marker line: <!-- test: NAME -->
_BLOCK = re.compile(r"(?:<!-- test: (?P<name>[\w-]+) -->\n)?```(?P<lang>\w*)\n(?P<body>.*?)\n```", re.S)
# `m2r` as the doc runs it: the installed console script, or a line that starts with it.
_M2R = re.compile(r"(?:^|\s)(?:/opt/m2r/venv/bin/)m2r\s+(?P<args>\S.*)$|^m2r\s+(?P<args2>\S.*)$")


@dataclass(frozen=True)
class Block:
    name: str | None  # the test marker, None for blocks the tests only read
    lang: str
    body: str

    @property
    def lines(self) -> list[str]:
        return [line for line in self.body.splitlines() if line.strip() and not line.startswith("#")]


def blocks() -> list[Block]:
    return [Block(m["name"], m["lang"], m["body"]) for m in _BLOCK.finditer(DOC.read_text())]


def block(name: str) -> Block:
    found = [b for b in blocks() if b.name == name]
    assert len(found) == 1, f"docs/deploy.md has {len(found)} blocks marked <!-- test: {name} -->"
    return found[0]


def m2r_commands(text: str | None = None) -> list[list[str]]:
    """The argument lists of every `m2r` command in the doc's code blocks (or in `text`)."""
    bodies = [text] if text is not None else [b.body for b in blocks()]
    commands = []
    for body in bodies:
        for line in body.splitlines():
            m = _M2R.search(line.strip())
            if m:
                commands.append(shlex.split(m["args"] or m["args2"]))
    return commands


def inline_m2r_commands() -> list[list[str]]:
    """The argument lists of the `m2r ...` code spans in the doc's prose."""
    prose = _BLOCK.sub("", DOC.read_text())
    return [shlex.split(span[4:]) for span in re.findall(r"`([^`\n]+)`", prose) if span.startswith("m2r ")]
