"""Running a policy version: raw observations in, a raw 7-D action (Δ state of the acting arm) out.

Per subtask the route recorded in the version's config.json (from trainer.policy_spec) decides the chain:

The view comes at the subtask's view_size (the version's, unless the profile gave the subtask its own:
Profile.subtask_views); the gaze MDN and the no-gaze net see it area-averaged to global_size, the foveae
(fovea_size, likewise per subtask) are cut from the view itself (trainer.profiles).

    global   gaze MDN → fovea → global-action net(fovea, state, gaze)
    dual     gaze MDN → fovea → classifier: local → local-action net(fovea), global → global-action net
    force    gaze MDN → fovea → force net(fovea, F/T window)
    no_gaze  no-gaze net(global view, state[, F/T window])

A subtask trained as an ensemble (Profile.ensemble) lists its members' networks in "members"; each
member runs the whole chain above on the same step and the robot gets the mean of their actions.

A subtask whose nets predict the gripper's opening to command ("gripper": "target") or the offset to the
subtask's last pose ("pose": "goal") has it turned back into a Δ (trainer.action_target), so every route
hands the robot a Δ.

    policy_config(specs, profile) → the "subtasks"/"image" part of config.json (trainer side)
    Policy(model_version).act(subtask, view, state7, wrench) → Action (robot side)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.common.errors import ConfigError
from services.kinematics.state import encode10
from trainer import batch as K
from trainer.action_target import ActionTarget
from trainer.networks.foveation import foveate, global_from_view
from trainer.normalization import Normalization
from trainer.policy_spec import SubtaskSpec
from trainer.profiles import Profile

LOCAL_THRESHOLD = 0.5  # classifier probability above which the local-action net acts


def policy_config(specs: list[SubtaskSpec], profile: Profile) -> dict[str, Any]:
    """What a Policy needs besides the networks: routing per subtask, image sizes, F/T window."""
    return {
        "subtasks": {
            s.subtask: {
                "route": s.route,
                "ablation": s.ablation,
                "arm": s.arm,
                "uses_wrench": s.uses_wrench,
                "networks": {role: s.network_name(role) for role in s.roles},
                **profile.action_target(s.subtask).config(),
                **_members(s, profile.members(s.subtask)),
                **_image(profile, s.subtask),
            }
            for s in specs
        },
        "image": {
            "global_size": profile.global_size,
            "fovea_size": profile.fovea_size,
            "view_size": profile.view_size,
        },
        "wrench_window": profile.wrench_window,
        "wrench_history": profile.wrench_history,
        "arm_mask": profile.arm_mask.to_config(),
        "profile": profile.name,
    }


def _image(profile: Profile, subtask: str) -> dict[str, int]:
    """The subtask's own view and fovea sizes where they are not the version's; nothing otherwise."""
    scoped = profile.for_subtask(subtask)
    if scoped is profile:
        return {}
    return {"view_size": scoped.view_size, "fovea_size": scoped.fovea_size}


def image_sizes(config: dict[str, Any], subtask: str) -> tuple[int, int]:
    """(view px, fovea px) a version's config gives `subtask` (its own, else the version's; versions from
    before view_size cut their foveae from the global view)."""
    image, spec = config["image"], config.get("subtasks", {}).get(subtask, {})
    view = spec.get("view_size", image.get("view_size", image["global_size"]))
    return int(view), int(spec.get("fovea_size", image["fovea_size"]))


def _members(spec: SubtaskSpec, k: int) -> dict[str, Any]:
    """An ensemble's networks, member by member (member 0's are "networks"); nothing for a single set."""
    if k == 1:
        return {}
    return {"members": [{role: spec.network_name(role, m) for role in spec.roles} for m in range(k)]}


@dataclass
class Action:
    action7: np.ndarray  # (7,) Δ of [x_m, y_m, z_m, roll_rad, pitch_rad, yaw_rad, gripper_m]
    route: str  # the net that acted: "global", "local", "force" or "no_gaze"
    gaze: np.ndarray | None  # (E, 2) predicted gaze, normalised image coordinates
    p_local: float | None  # the classifier's probability of "local" (dual route only)


class Policy:
    """A loaded version (trainer.registry.store.ModelVersion) ready to act; CPU by default."""

    def __init__(self, model_version, device: str | torch.device = "cpu") -> None:
        config = model_version.config
        if "subtasks" not in config:
            raise ConfigError(f"{model_version.path}: config.json has no subtask routing")
        self.version = model_version.version
        self.subtasks: dict[str, dict[str, Any]] = config["subtasks"]
        self.global_size = int(config["image"]["global_size"])
        self.fovea_size = int(config["image"]["fovea_size"])
        # versions from before view_size cut their foveae from the global view
        self.view_size = int(config["image"].get("view_size", self.global_size))
        self.sizes = {s: image_sizes(config, s) for s in self.subtasks}  # (view, fovea) px per subtask
        for subtask, (view, fovea) in self.sizes.items():
            if view % self.global_size or fovea > view:
                raise ConfigError(
                    f"{model_version.path}: {subtask}'s {view} px view cannot give the {self.global_size} px "
                    f"global view and a {fovea} px fovea"
                )
        self.device = torch.device(device)
        self.nets = {n: m.to(self.device) for n, m in model_version.build_all().items()}
        self.norm = Normalization.from_dict(model_version.normalization)

    def view_size_for(self, subtask: str) -> int:
        """px of the view `subtask` takes (its own where the version gives it one)."""
        return self.sizes[subtask][0]

    def fovea_size_for(self, subtask: str) -> int:
        return self.sizes[subtask][1]

    def _stat(self, subtask: str, key: str) -> str:
        """The normalisation stat for `key`: the subtask's own ("GraspCap/state", written by
        trainer.dataset) when the version has it, else the policy-wide one ("state")."""
        scoped = f"{subtask}/{key}"
        return scoped if scoped in self.norm.stats else key

    def members(self, subtask: str) -> list[dict[str, str]]:
        """role → network name, per member of `subtask`'s ensemble (one member without an ensemble)."""
        spec = self.subtasks[subtask]
        return spec.get("members") or [spec["networks"]]

    def _net(self, subtask: str, role: str) -> torch.nn.Module:
        """`subtask`'s network for `role` (member 0's in an ensemble)."""
        return self.nets[self.members(subtask)[0][role]]

    @torch.no_grad()
    def act(
        self,
        subtask: str,
        view: torch.Tensor,
        state7: np.ndarray,
        wrench: np.ndarray | None = None,
        *,
        gaze: np.ndarray | None = None,
        route: str | None = None,
    ) -> Action:
        """One step. view (E, 3, V, V) float in [0, 1] (V = view_size_for(subtask)); state7 (7,) raw; wrench
        (T, 12) raw. For diagnosis (services.robot.gap): `gaze` (E, 2), normalised, cuts the foveae there
        instead of where the gaze MDN looks; `route` "local" or "global" overrides a dual subtask's
        classifier."""
        if subtask not in self.subtasks:
            raise ConfigError(
                f"version {self.version} has no policy for {subtask!r}; has {', '.join(self.subtasks)}"
            )
        spec = self.subtasks[subtask]
        v = self.view_size_for(subtask)
        view = view.to(self.device, torch.float32)[None]  # (1, E, 3, V, V)
        if view.shape[-2:] != (v, v):
            raise ValueError(
                f"{subtask}'s view must be {v}×{v} px for this version, got {tuple(view.shape[-2:])}"
            )
        whole = global_from_view(view, self.global_size)  # (1, E, 3, G, G)
        state = self.norm.normalize(
            self._stat(subtask, K.STATE), torch.as_tensor(encode10(state7), dtype=torch.float32)[None]
        )
        state = state.to(self.device)
        ft = None
        if spec["uses_wrench"]:
            if wrench is None:
                raise ValueError(f"{subtask} needs the F/T window")
            ft = self.norm.normalize(
                self._stat(subtask, K.WRENCH), torch.as_tensor(wrench, dtype=torch.float32)[None]
            ).to(self.device)
        if route not in (None, "local", "global") or (route is not None and spec["route"] != "dual"):
            raise ValueError(f"{subtask}: route {route!r} cannot be chosen (its route is {spec['route']})")
        if gaze is not None:
            gaze = torch.as_tensor(np.asarray(gaze), dtype=torch.float32, device=self.device)[None]
        # An ensemble's members each run the whole chain; the robot acts on the mean of their outputs.
        members = self.members(subtask)
        fovea = self.fovea_size_for(subtask)
        steps = [self._chain(spec, nets, view, whole, state, ft, gaze, route, fovea) for nets in members]
        out = torch.stack([o for o, *_ in steps]).mean(dim=0)
        predicted = self.norm.denormalize(self._stat(subtask, K.ACTION), out.cpu())[0].numpy()
        action = ActionTarget.from_config(spec).step(state7, predicted)
        routes = [r for _, r, _, _ in steps]
        gazes = [g for _, _, g, _ in steps if g is not None]
        p_locals = [p for *_, p in steps if p is not None]
        return Action(
            action,
            max(routes, key=routes.count),  # the route most members took (member 0's on a tie)
            torch.stack(gazes).mean(dim=0)[0].cpu().numpy() if gazes else None,
            float(np.mean(p_locals)) if p_locals else None,
        )

    def _chain(self, spec, nets, view, whole, state, ft, gaze, chosen, fovea_size):
        """One member's networks (role → name in `nets`) on one step: (normalised action, route, gaze,
        the classifier's p(local) or None). `gaze` given: the foveae are cut there; `chosen`: the route."""
        net = {role: self.nets[name] for role, name in nets.items()}
        route, p_local = spec["route"], None
        if route == "no_gaze":
            return net["no_gaze"](whole, state, ft), route, None, None
        if gaze is None:
            gaze = net["gaze"].predict(whole)  # (1, E, 2)
        fovea = foveate(view, gaze, fovea_size)  # (1, E, 3, F, F)
        if route == "dual":
            p_local = torch.sigmoid(net["classifier"](fovea)).item()
            route = chosen or ("local" if p_local > LOCAL_THRESHOLD else "global")
        if route == "force":
            out = net["force"](fovea, ft, state)
        elif route == "local":
            out = net["local"](fovea)
        elif route == "global":
            out = net["global"](fovea, state, gaze)
        else:
            raise ConfigError(f"version {self.version}: unknown route {route!r}")
        return out, route, gaze, p_local
