"""The scene generator: one procedural MJCF, two variants (the robot twin and the master rig).

Both variants share the table, the torso, the stereo head, the bottle and the grippers (the paper's
master and robot carry the same end effector). The robot variant has robot-coloured UR5 links; the
master variant has the master controller's thin links in other colours and the demonstrator's hands and
forearms on the handles. Kinematics differences (the master's deflection) live in the encoder model, not
in the geometry: the links themselves move rigidly.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import mujoco

from services.kinematics.dh import table
from services.sim import camera
from services.sim.arm_mjcf import MASTER_STYLE, ROBOT_STYLE, ServoGains, add_arm
from services.sim.bottles import add_bottle, add_bottle_assets, bottle_spec
from services.sim.human_mjcf import add_hand
from services.sim.layout import ARMS, Layout
from services.sim.mjcf import quat_from_matrix, quat_z, sub, to_string

VARIANTS = ("robot", "master")


@dataclass(frozen=True)
class SceneConfig:
    variant: str = "robot"
    bottle: str = "A"
    robot: str = "ur5"
    timestep_s: float = 0.002  # 500 Hz physics: the F/T stream's rate
    layout: Layout = field(default_factory=Layout)
    gains: ServoGains = field(default_factory=ServoGains)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}: expected one of {VARIANTS}")
        bottle_spec(self.bottle)  # raises for an unknown bottle
        table(self.robot)
        if not 0 < self.timestep_s <= 0.002:
            raise ValueError(f"timestep_s must be in (0, 0.002] (physics at ≥ 500 Hz), got {self.timestep_s}")


def _options(root: ET.Element, config: SceneConfig) -> None:
    sub(root, "compiler", angle="radian", autolimits="true", inertiafromgeom="false")
    # Elliptic cones and a high impedance ratio make dry friction hold: slip is then a matter of grip
    # force against torque, as on a real cap. The noslip pass removes what the soft contacts still let
    # drift inside the friction cone: without it a cap crept 0.2°/s under 90 % of its friction torque, and
    # the fingers crept round the cap while the 10 Hz robot turned it (one version, the same 50 trials:
    # the whole task 58 % without the pass, 84 % with it; docs/evaluation.md).
    sub(
        root,
        "option",
        timestep=config.timestep_s,
        integrator="implicitfast",
        cone="elliptic",
        impratio=50,
        iterations=60,
        ls_iterations=20,
        noslip_iterations=10,
    )
    visual = sub(root, "visual")
    # No shadows, no multisampling, coarse tessellation: CPU rendering at ≥ 20 stereo frames/s.
    sub(visual, "quality", shadowsize=0, offsamples=0, numslices=14, numstacks=6, numquads=1)
    sub(visual, "global", offwidth=camera.FULL_WIDTH_PX, offheight=camera.FULL_HEIGHT_PX)
    sub(visual, "headlight", ambient=(0.35, 0.35, 0.35), diffuse=(0.45, 0.45, 0.45), specular=(0.1, 0.1, 0.1))
    sub(visual, "map", znear=0.02, zfar=10.0)


def _room(asset: ET.Element, worldbody: ET.Element, layout: Layout) -> None:
    sub(
        asset,
        "texture",
        name="floor_tex",
        type="2d",
        builtin="checker",
        rgb1=(0.32, 0.33, 0.35),
        rgb2=(0.27, 0.28, 0.30),
        width=256,
        height=256,
    )
    sub(asset, "material", name="floor", texture="floor_tex", texrepeat=(8, 8))
    sub(
        asset,
        "texture",
        name="table_tex",
        type="2d",
        builtin="flat",
        rgb1=(0.66, 0.67, 0.66),
        rgb2=(0.60, 0.61, 0.60),
        width=128,
        height=128,
        mark="random",
        random=0.08,
        markrgb=(0.55, 0.56, 0.56),
    )
    sub(asset, "material", name="table", texture="table_tex", texrepeat=(4, 4), specular=0.2)
    sub(
        worldbody,
        "geom",
        name="floor",
        type="plane",
        size=(3, 3, 0.1),
        material="floor",
        contype=0,
        conaffinity=0,
    )
    sub(
        worldbody,
        "light",
        name="ceiling",
        pos=(0.5, 0.0, 2.6),
        dir=(0, 0, -1),
        directional="true",
        diffuse=(0.55, 0.55, 0.55),
        castshadow="false",
    )
    cx, cy = layout.table_centre_xy_m
    hx, hy = layout.table_half_xy_m
    top = layout.table_top_z_m
    # The table collides with grippers and bottle feet (contype 1).
    sub(
        worldbody,
        "geom",
        name="table",
        type="box",
        size=(hx, hy, 0.02),
        pos=(cx, cy, top - 0.02),
        material="table",
        contype=1,
        conaffinity=0,
        friction=(0.8, 0.01, 0.0001),
    )
    for sx in (-1, 1):
        for sy in (-1, 1):
            sub(
                worldbody,
                "geom",
                type="box",
                size=(0.025, 0.025, (top - 0.04) / 2),
                pos=(cx + sx * (hx - 0.05), cy + sy * (hy - 0.05), (top - 0.04) / 2),
                rgba=(0.3, 0.3, 0.3, 1),
                contype=0,
                conaffinity=0,
            )
    # Torso and the shelf the arms stand on.
    base_x = layout.base_xyz_m["left"][0]
    sub(
        worldbody,
        "geom",
        name="torso",
        type="box",
        size=(0.09, 0.2, 0.35),
        pos=(base_x - 0.16, 0, 1.0),
        rgba=(0.35, 0.36, 0.40, 1),
        contype=0,
        conaffinity=0,
    )
    sub(
        worldbody,
        "geom",
        name="shelf",
        type="box",
        size=(0.12, 0.45, 0.005),
        pos=(base_x - 0.04, 0, layout.base_xyz_m["left"][2] - 0.005),
        rgba=(0.3, 0.3, 0.33, 1),
        contype=0,
        conaffinity=0,
    )


def _head(worldbody: ET.Element, layout: Layout) -> None:
    head_pos = layout.head_xyz_m
    sub(
        worldbody,
        "geom",
        name="head_mount",
        type="box",
        size=(0.015, 0.09, 0.015),
        pos=head_pos,
        rgba=(0.1, 0.1, 0.1, 1),
        contype=0,
        conaffinity=0,
    )
    for eye in camera.EYES:
        world_from_cv = camera.world_from_eye(eye, layout)
        quat = quat_from_matrix(world_from_cv[:3, :3] @ camera.CV_FROM_GL)
        for full in (False, True):
            attrs = camera.intrinsics(eye, full).mjcf_attributes()
            sub(
                worldbody,
                "camera",
                name=eye + ("_full" if full else ""),
                pos=world_from_cv[:3, 3],
                quat=quat,
                **attrs,
            )


def build_mjcf(config: SceneConfig) -> str:
    """The scene's MJCF as a string (no files read or fetched)."""
    root = ET.Element("mujoco", model=f"m2r_{config.variant}_{config.bottle}")
    _options(root, config)
    asset = sub(root, "asset")
    worldbody = sub(root, "worldbody")
    actuators, tendons, equalities, sensors = (
        sub(root, t) for t in ("actuator", "tendon", "equality", "sensor")
    )
    layout = config.layout
    _room(asset, worldbody, layout)
    _head(worldbody, layout)
    style = MASTER_STYLE if config.variant == "master" else ROBOT_STYLE
    robot = table(config.robot)
    for arm in ARMS:
        flange = add_arm(
            worldbody,
            actuators,
            tendons,
            equalities,
            sensors,
            prefix=f"{arm}_",
            robot=robot,
            style=style,
            gains=config.gains,
            base_pos_m=layout.base_xyz_m[arm],
            base_quat=quat_z(layout.base_yaw_rad),
        )
        if config.variant == "master":
            add_hand(flange, f"{arm}_", side=1.0 if arm == "left" else -1.0)
    spec = bottle_spec(config.bottle)
    add_bottle_assets(asset, spec)
    add_bottle(worldbody, spec)
    return to_string(root)


def build_model(config: SceneConfig) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(config))
