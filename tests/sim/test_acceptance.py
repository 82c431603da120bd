"""The issue's acceptance numbers (50 episodes each): slow, run with `pytest -m slow tests/sim`."""

from __future__ import annotations

import pytest

from services.sim.democheck import DemoCheckConfig, run

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(
    ("bottle", "variant", "floor"),
    [
        ("A", "master", 0.95),
        ("A", "robot", 0.90),
        ("B", "master", 0.90),
        ("B", "robot", 0.90),
        ("C", "master", 0.90),
        ("C", "robot", 0.90),
    ],
)
def test_demo_check_cumulative_success(bottle: str, variant: str, floor: float) -> None:
    report = run(DemoCheckConfig(bottle=bottle, episodes=50, seed=0, variant=variant)).to_dict()
    assert report["cumulative"]["Rotate"] >= floor, report["failures"]


def test_turning_ft_adaptation_off_costs_rotate_success() -> None:
    on = run(DemoCheckConfig(episodes=50, seed=0)).to_dict()["cumulative"]["Rotate"]
    off = run(DemoCheckConfig(episodes=50, seed=0, ft_adaptation=False)).to_dict()["cumulative"]["Rotate"]
    assert off <= on - 0.15
