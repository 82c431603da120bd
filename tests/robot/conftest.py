"""Fixtures of the robot agent's tests: one torch thread, smoke-profile versions, the two backends."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from services.robot.transitions import SUBTASKS
from tests.robot.fake_rtde import HOSTS, FakePeripherals, FakeURCell
from tests.trainer.conftest import make_version

torch.set_num_threads(1)

POLICY = "bottle-cap"


def smoke_version(home: Path, **kwargs) -> Path:
    """A signed smoke-profile version of untrained networks for all three subtasks under home/models."""
    return make_version(home, subtasks=SUBTASKS, **kwargs)


@pytest.fixture
def home(tmp_path: Path) -> Path:
    return tmp_path / "home"


@pytest.fixture
def loaded_smoke(home: Path):
    from services.robot.runtime import LoadedPolicy
    from trainer.registry import signing, store

    path = smoke_version(home)
    return LoadedPolicy.from_model_version(store.load_version(path, signing.trusted_keys(home / "keys")))


@pytest.fixture
def fake_cell() -> Iterator[FakeURCell]:
    cell = FakeURCell()
    yield cell
    cell.close()


def ur5_settings(**kw):
    """Settings for the fake cell. The watchdog expects a kick every 0.5 s, not every 0.1 s: this machine is
    shared and its scheduler is no real-time kernel (a real cell runs the servo process with rt priority)."""
    from services.robot.ur5 import UR5Settings

    kw = {"hosts": dict(HOSTS), "servo_hz": 100.0, "home_speed_rad_s": 1.0, "watchdog_min_hz": 2.0, **kw}
    return UR5Settings(**kw)


@pytest.fixture
def make_robot(fake_cell) -> Callable:
    """make_robot("twin" | "ur5") → an unconnected robot of that backend (the UR5 on the fake cell)."""

    def make(kind: str, **kw):
        if kind == "twin":
            from services.robot.twin import TwinRobot

            return TwinRobot("A", **kw)
        from services.robot.ur5 import UR5Robot

        return UR5Robot(ur5_settings(), rtde_factory=fake_cell.factory(), peripherals=FakePeripherals(), **kw)

    return make
