"""Which networks each subtask trains and runs, per ablation (paper, Table I and Sec. "Test setup").

    ablation   GraspBottle           GraspCap                              Rotate
    none       gaze → global         gaze → classifier → global | local   gaze → force (F/T Transformer)
    no-force   gaze → global         gaze → classifier → global | local   gaze → global (no F/T)
    no-da      gaze → global         gaze → global                         gaze → force
    no-gaze    no_gaze               no_gaze                               no_gaze + F/T Transformer

Roles name a network inside a subtask; a policy version stores each as "<subtask>.<role>", and the further
members of an ensemble (Profile.ensemble) as "<subtask>.<role>.<member>" (member 1, 2, ...). The acting arm
is the right one for GraspBottle and the left one after (paper). No-DA follows the paper's wording "global
and local actions are not distinguished": only GraspCap, the one dual-action subtask, changes.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Literal

from torch import nn

from services.common.errors import ConfigError
from services.common.task import ABLATIONS, ACTING_ARM, SUBTASKS
from trainer.networks import build_network
from trainer.profiles import Profile

ROLE_KINDS: dict[str, str] = {
    "gaze": "gaze_mdn",
    "global": "global_action",
    "local": "local_action",
    "classifier": "classifier",
    "force": "force_net",
    "no_gaze": "no_gaze",
}
# The roles whose networks take the robot's whole state as input, and so train on the state-noise steps
# (trainer.dataset.augment.StateNoise). The force net reads only the state's gripper slot (with
# Profile.force_gripper) and trains on the recorded steps only.
STATE_READERS = frozenset({"global", "no_gaze"})
Route = Literal["global", "dual", "force", "no_gaze"]
StepSubset = Literal["all", "global", "local"]
ARMS = ACTING_ARM  # the arm each subtask's networks act with


@dataclass(frozen=True)
class SubtaskSpec:
    subtask: str
    ablation: str
    route: Route
    roles: tuple[str, ...]  # networks trained for this subtask and run at test time
    uses_wrench: bool

    @property
    def arm(self) -> str:
        return ARMS[self.subtask]

    def network_name(self, role: str, member: int = 0) -> str:
        """ "<subtask>.<role>"; the further members of an ensemble (Profile.ensemble) add ".<member>"."""
        return f"{self.subtask}.{role}" if member == 0 else f"{self.subtask}.{role}.{member}"

    def member_names(self, role: str, present: Collection[str]) -> list[str]:
        """`role`'s networks among `present`, member 0 first, as many members as are there in a row."""
        names = []
        while (name := self.network_name(role, len(names))) in present:
            names.append(name)
        return names

    def kind(self, role: str) -> str:
        return ROLE_KINDS[role]

    def training_steps(self, role: str) -> StepSubset:
        """Which of the subtask's steps train `role`: in dual action the global net learns from the
        global-labelled steps and the local net from the local-labelled ones; everything else from all."""
        if self.route == "dual" and role in ("global", "local"):
            return role  # type: ignore[return-value]
        return "all"

    def build(self, profile: Profile) -> dict[str, nn.Module]:
        """Freshly initialised networks for every role, at the profile's sizes."""
        return {
            role: build_network(
                self.kind(role),
                profile.network_config(
                    self.kind(role),
                    with_wrench=self.uses_wrench and role == "no_gaze",
                    subtask=self.subtask,
                ),
            )
            for role in self.roles
        }


def subtask_spec(subtask: str, ablation: str = "none") -> SubtaskSpec:
    if subtask not in SUBTASKS:
        raise ConfigError(f"unknown subtask {subtask!r}; known: {', '.join(SUBTASKS)}")
    if ablation not in ABLATIONS:
        raise ConfigError(f"unknown ablation {ablation!r}; known: {', '.join(ABLATIONS)}")
    if ablation == "no-gaze":
        return SubtaskSpec(subtask, ablation, "no_gaze", ("no_gaze",), uses_wrench=subtask == "Rotate")
    if subtask == "GraspCap" and ablation != "no-da":
        return SubtaskSpec(subtask, ablation, "dual", ("gaze", "classifier", "global", "local"), False)
    if subtask == "Rotate" and ablation != "no-force":
        return SubtaskSpec(subtask, ablation, "force", ("gaze", "force"), True)
    return SubtaskSpec(subtask, ablation, "global", ("gaze", "global"), False)


def fresh_networks(specs: list[SubtaskSpec], profile: Profile) -> dict[str, nn.Module]:
    """Freshly initialised networks of every subtask, every ensemble member's too, by network name."""
    return {
        spec.network_name(role, member): net
        for spec in specs
        for member in range(profile.members(spec.subtask))
        for role, net in spec.build(profile).items()
    }


def policy_specs(ablation: str = "none", subtasks: tuple[str, ...] = SUBTASKS) -> list[SubtaskSpec]:
    return [subtask_spec(s, ablation) for s in subtasks]
