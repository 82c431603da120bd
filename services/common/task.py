"""The bottle-cap task's subtasks as every part names them: their order, the arm that acts in each, the
ones that end with a grasp, their names on the wire (m2r.v1.Subtask) and the paper's ablations. One
table, so that the master, the trainer, the robot and the dashboard cannot disagree; plain Python, cheap
to import from a CLI."""

from __future__ import annotations

SUBTASKS: tuple[str, ...] = ("GraspBottle", "GraspCap", "Rotate")
ACTING_ARM: dict[str, str] = {"GraspBottle": "right", "GraspCap": "left", "Rotate": "left"}
GRASP_SUBTASKS: tuple[str, ...] = ("GraspBottle", "GraspCap")  # the subtasks that end with a grasp
# the paper's ablations (trainer.policy_spec: which networks each leaves out)
ABLATIONS: tuple[str, ...] = ("none", "no-force", "no-da", "no-gaze")
# the m2r.v1.Subtask value of each (events_pb2.Subtask.Value(WIRE_NAMES[s]))
WIRE_NAMES: dict[str, str] = {
    "GraspBottle": "SUBTASK_GRASP_BOTTLE",
    "GraspCap": "SUBTASK_GRASP_CAP",
    "Rotate": "SUBTASK_ROTATE",
}
