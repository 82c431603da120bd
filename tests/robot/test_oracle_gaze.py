"""`m2r eval --gaze oracle`: the foveae at the demonstrator's fixation target in the twin's views."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from services.common.errors import ConfigError
from services.robot import evaluate as E
from services.robot.oracle_gaze import OracleGaze
from services.robot.starts import trial_starts
from services.robot.twin import TwinRobot
from services.sim.camera import EYES
from services.sim.render import StereoRenderer


class Recording:
    """A policy that records the gaze it was given."""

    def __init__(self) -> None:
        self.gazes: list[np.ndarray] = []

    def act(self, subtask, view, state7, wrench=None, *, gaze=None):
        self.gazes.append(gaze)
        return subtask


@pytest.mark.parametrize(
    ("subtask", "geom"), [("GraspBottle", "bottle"), ("GraspCap", "cap"), ("Rotate", "cap")]
)
def test_the_oracle_gaze_lands_on_the_subtasks_target_in_the_twins_views(subtask: str, geom: str) -> None:
    with TwinRobot("A", render=False) as robot:
        inner = Recording()
        assert OracleGaze(inner, robot).act(subtask, None, np.zeros(7)) == subtask
        (gaze,) = inner.gazes
        assert gaze.shape == (len(EYES), 2) and np.all(np.abs(gaze) < 1)
        world = robot.world
        renderer = StereoRenderer(world.model)
        for e, eye in enumerate(EYES):
            seg = renderer.segmentation(world.data, eye)
            h, w = seg.shape
            u, v = (gaze[e, 0] + 1) / 2 * w, (gaze[e, 1] + 1) / 2 * h  # back from trainer.batch's convention
            assert world.model.geom(int(seg[int(v), int(u)])).name.startswith(geom), (eye, u, v)


def test_an_evaluation_with_the_oracle_gaze_says_so(loaded_smoke, monkeypatch: pytest.MonkeyPatch) -> None:
    given = []
    act = OracleGaze.act

    def spy(self, subtask, *args):
        given.append(self.gaze(subtask))
        return act(self, subtask, *args)

    monkeypatch.setattr(OracleGaze, "act", spy)
    rule = E.TransitionRule()
    rule = dataclasses.replace(rule, budget_s={**rule.budget_s, "GraspBottle": 1.0})
    config = E.EvalConfig(bottle="A", rule=rule, until="GraspBottle", gaze="oracle")
    ev = E.evaluate(loaded_smoke, config, trial_starts(None, Path("/nonexistent"), "A", 1, 0))
    assert given and ev.trials[0].steps >= len(given)  # every learned step had its foveae cut at the oracle
    assert ev.to_dict()["gaze"] == "oracle" and "Oracle gaze:" in ev.to_markdown()
    with pytest.raises(ConfigError, match="gaze 'perfect'"):
        E.EvalConfig(gaze="perfect")
