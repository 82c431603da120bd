"""The task's one table agrees with the wire's enum, and every part reads it."""

from __future__ import annotations

from m2r.v1 import events_pb2
from services.common import task
from services.dashboard import log as dashboard_log
from services.robot import transitions
from trainer import policy_spec
from trainer.dataset import episode


def test_the_wire_names_are_the_enum_s_values_in_the_task_s_order() -> None:
    values = [events_pb2.Subtask.Value(task.WIRE_NAMES[s]) for s in task.SUBTASKS]
    assert values == sorted(values)
    assert set(events_pb2.Subtask.values()) - set(values) == {events_pb2.Subtask.SUBTASK_UNSPECIFIED}


def test_every_part_maps_the_subtasks_alike() -> None:
    assert set(task.ACTING_ARM) == set(task.SUBTASKS) and set(task.GRASP_SUBTASKS) < set(task.SUBTASKS)
    for name in task.SUBTASKS:
        value = transitions.SUBTASK_ENUM[name]
        assert episode.SUBTASK_NAMES[value] == dashboard_log.SUBTASK_NAMES[value] == name
        assert policy_spec.subtask_spec(name, "none").arm == task.ACTING_ARM[name]
