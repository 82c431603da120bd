"""Where m2r keeps its data: everything lives under M2R_HOME (default ./var)."""

from __future__ import annotations

import os
from pathlib import Path

HOME_ENV = "M2R_HOME"
DEFAULT_HOME = "var"


def m2r_home() -> Path:
    """The data root: $M2R_HOME if set, else ./var relative to the working directory."""
    return Path(os.environ.get(HOME_ENV) or DEFAULT_HOME)
