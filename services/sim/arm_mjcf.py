"""MJCF of one UR-family arm built from its DH table, with the 1-DoF gripper and the wrist F/T sensor.

Body i (i = 1..6) sits at DH frame i−1 and turns about its own z axis (joint i); its child sits at
Tz(d_i)·Tx(a_i)·Rx(alpha_i), so MuJoCo's flange site is exactly fk_flange(q). The gripper hangs below the
flange: rod (the master's handle) → F/T sensor → palm → two fingers on slide joints driven as one DoF by a
tendon, so both fingers always push with the same force (self-centring, like a 2F-85). The tip site, the
point between the finger pads, is GRIPPER_TIP_FROM_FLANGE_M along the flange's z axis.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

from services.kinematics.dh import DHTable
from services.kinematics.tool import GRIPPER_OPEN_MAX_M, GRIPPER_TIP_FROM_FLANGE_M
from services.sim.mjcf import quat_x, sub

# Collision bits: the table collides with what has bit 1 in conaffinity; objects with bit 2 in contype.
CONTYPE_GRIPPER, CONAFFINITY_GRIPPER = 2, 1

# Gripper geometry along the tool axis (flange z), metres.
ROD_LENGTH_M = 0.035  # flange → F/T sensor: the master's handle
FT_THICKNESS_M = 0.012
PALM_LENGTH_M = 0.053
PAD_HALF_M = (0.011, 0.004, 0.011)  # x (width), y (thickness), z (length along the tool axis)
FINGER_TRAVEL_M = GRIPPER_OPEN_MAX_M / 2
TIP_IN_GRIPPER_M = GRIPPER_TIP_FROM_FLANGE_M - ROD_LENGTH_M

UR5_LINK_MASS_KG = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)  # Universal Robots' published values


@dataclass(frozen=True)
class ArmStyle:
    """What differs between the robot's arm and the master controller's arm (looks and mass)."""

    link_radius_m: float
    joint_radius_m: float
    link_rgba: tuple[float, float, float, float]
    joint_rgba: tuple[float, float, float, float]
    link_mass_kg: tuple[float, ...]


ROBOT_STYLE = ArmStyle(0.045, 0.058, (0.78, 0.79, 0.80, 1), (0.30, 0.55, 0.80, 1), UR5_LINK_MASS_KG)
# The master: thin aluminium tubes, dark joints, a fraction of the UR5's weight.
MASTER_STYLE = ArmStyle(
    0.014, 0.026, (0.20, 0.22, 0.26, 1), (0.85, 0.45, 0.10, 1), (1.2, 2.4, 1.0, 0.4, 0.4, 0.12)
)


@dataclass(frozen=True)
class ServoGains:
    """Joint position servos (a UR controller's inner loop) and the gripper's force-limited servo."""

    kp_nm_per_rad: tuple[float, ...] = (8000.0, 8000.0, 5000.0, 1000.0, 1000.0, 600.0)
    kd_nms_per_rad: tuple[float, ...] = (120.0, 120.0, 80.0, 15.0, 15.0, 8.0)
    armature_kgm2: tuple[float, ...] = (0.3, 0.3, 0.15, 0.04, 0.04, 0.03)
    # Peak rather than rated torques: the servo also feeds forward the damping of a moving reference.
    torque_limit_nm: tuple[float, ...] = (300.0, 300.0, 150.0, 56.0, 56.0, 56.0)
    grip_kp_n_per_m: float = 1000.0
    grip_force_limit_n: float = 40.0
    finger_damping_ns_per_m: float = 8.0


def _rod_inertia(parent: ET.Element, mass_kg: float, start, end, radius_m: float) -> None:
    """A uniform rod's inertial between two points on one body axis (x or z), diagonal in the body frame."""
    length = max(math.dist(start, end), 1e-3)
    mid = [(s + e) / 2 for s, e in zip(start, end, strict=True)]
    along = mass_kg * radius_m**2 / 2
    across = mass_kg * (length**2 / 12 + radius_m**2 / 4)
    axis_x = abs(end[0] - start[0]) > abs(end[2] - start[2])
    diag = (along, across, across) if axis_x else (across, across, along)
    sub(parent, "inertial", pos=mid, mass=mass_kg, diaginertia=diag)


def add_arm(
    worldbody: ET.Element,
    actuators: ET.Element,
    tendons: ET.Element,
    equalities: ET.Element,
    sensors: ET.Element,
    prefix: str,
    robot: DHTable,
    style: ArmStyle,
    gains: ServoGains,
    base_pos_m,
    base_quat,
) -> ET.Element:
    """Append one arm with its gripper; returns the flange body (the master's hand attaches there)."""
    base = sub(worldbody, "body", name=f"{prefix}base", pos=base_pos_m, quat=base_quat)
    sub(
        base,
        "geom",
        type="cylinder",
        size=(0.075, 0.03),
        pos=(0, 0, 0.01),
        rgba=style.joint_rgba,
        contype=0,
        conaffinity=0,
    )
    parent = base
    for i in range(6):
        d, a, alpha = robot.d_m[i], robot.a_m[i], robot.alpha_rad[i]
        link = sub(parent, "body", name=f"{prefix}link{i + 1}", gravcomp=1)
        sub(
            link,
            "joint",
            name=f"{prefix}j{i + 1}",
            axis=(0, 0, 1),
            limited="true",
            range=(robot.q_min_rad[i], robot.q_max_rad[i]),
            armature=gains.armature_kgm2[i],
            damping=gains.kd_nms_per_rad[i],
        )
        end = (a, 0.0, d)
        _rod_inertia(link, style.link_mass_kg[i], (0.0, 0.0, 0.0), end, style.link_radius_m)
        half = style.joint_radius_m * (1.1 if i < 3 else 0.9)
        sub(
            link,
            "geom",
            type="cylinder",
            size=(style.joint_radius_m, half),
            rgba=style.joint_rgba,
            contype=0,
            conaffinity=0,
            name=f"{prefix}housing{i + 1}",
        )
        if math.hypot(a, d) > 1e-6:
            sub(
                link,
                "geom",
                type="capsule",
                fromto=(0, 0, 0, *end),
                size=(style.link_radius_m,),
                rgba=style.link_rgba,
                contype=0,
                conaffinity=0,
                name=f"{prefix}tube{i + 1}",
            )
        sub(
            actuators,
            "position",
            name=f"{prefix}j{i + 1}",
            joint=f"{prefix}j{i + 1}",
            kp=gains.kp_nm_per_rad[i],
            forcelimited="true",
            forcerange=(-gains.torque_limit_nm[i], gains.torque_limit_nm[i]),
        )
        child = sub(link, "body", name=f"{prefix}frame{i + 1}", pos=end, quat=quat_x(alpha))
        parent = child
    flange = parent
    flange.set("name", f"{prefix}flange")
    sub(flange, "site", name=f"{prefix}flange", size=(0.005,), rgba=(1, 0, 0, 0), group=4)
    _add_gripper(flange, actuators, tendons, equalities, sensors, prefix, gains)
    return flange


def _add_gripper(flange, actuators, tendons, equalities, sensors, prefix: str, gains: ServoGains) -> None:
    metal, dark, pad_rgba = (0.55, 0.56, 0.58, 1), (0.12, 0.12, 0.13, 1), (0.10, 0.10, 0.10, 1)
    sub(flange, "inertial", pos=(0, 0, ROD_LENGTH_M / 2), mass=0.08, diaginertia=(2e-5, 2e-5, 1e-5))
    sub(
        flange,
        "geom",
        type="cylinder",
        size=(0.02, ROD_LENGTH_M / 2),
        pos=(0, 0, ROD_LENGTH_M / 2),
        rgba=metal,
        contype=0,
        conaffinity=0,
        name=f"{prefix}rod",
    )
    # The F/T sensor measures what the rod exerts on everything below it, in its own frame.
    grip = sub(flange, "body", name=f"{prefix}gripper", pos=(0, 0, ROD_LENGTH_M), gravcomp=1)
    sub(grip, "site", name=f"{prefix}ft", size=(0.004,), rgba=(0, 1, 0, 0), group=4)
    sub(grip, "inertial", pos=(0, 0, 0.035), mass=0.45, diaginertia=(6e-4, 5e-4, 3e-4))
    sub(
        grip,
        "geom",
        type="cylinder",
        size=(0.032, FT_THICKNESS_M / 2),
        pos=(0, 0, FT_THICKNESS_M / 2),
        rgba=(0.9, 0.9, 0.9, 1),
        contype=0,
        conaffinity=0,
        name=f"{prefix}ft_disk",
    )
    palm_z = FT_THICKNESS_M + PALM_LENGTH_M / 2
    sub(
        grip,
        "geom",
        type="box",
        size=(0.024, 0.052, PALM_LENGTH_M / 2),
        pos=(0, 0, palm_z),
        rgba=dark,
        contype=CONTYPE_GRIPPER,
        conaffinity=CONAFFINITY_GRIPPER,
        name=f"{prefix}palm",
    )
    sub(
        grip,
        "site",
        name=f"{prefix}tip",
        pos=(0, 0, TIP_IN_GRIPPER_M),
        size=(0.004,),
        rgba=(1, 1, 0, 0),
        group=4,
    )
    finger_top = FT_THICKNESS_M + PALM_LENGTH_M
    link_len = TIP_IN_GRIPPER_M - PAD_HALF_M[2] - finger_top
    for side, sign in (("a", 1.0), ("b", -1.0)):
        finger = sub(grip, "body", name=f"{prefix}finger_{side}", gravcomp=1)
        sub(
            finger,
            "joint",
            name=f"{prefix}finger_{side}",
            type="slide",
            axis=(0, sign, 0),
            limited="true",
            range=(0.0, FINGER_TRAVEL_M),
            damping=gains.finger_damping_ns_per_m,
            armature=0.02,
        )
        sub(
            finger,
            "inertial",
            pos=(0, sign * 0.01, TIP_IN_GRIPPER_M - 0.02),
            mass=0.04,
            diaginertia=(1e-5, 1e-5, 4e-6),
        )
        sub(
            finger,
            "geom",
            type="box",
            size=(0.011, 0.005, link_len / 2 + PAD_HALF_M[2]),
            pos=(0, sign * (2 * PAD_HALF_M[1] + 0.005), finger_top + link_len / 2 + PAD_HALF_M[2]),
            rgba=metal,
            contype=CONTYPE_GRIPPER,
            conaffinity=CONAFFINITY_GRIPPER,
            name=f"{prefix}finger_{side}",
        )
        # The rubber pad, its inner face at y = ±q: the finger gap is q_a + q_b.
        sub(
            finger,
            "geom",
            type="box",
            size=PAD_HALF_M,
            pos=(0, sign * PAD_HALF_M[1], TIP_IN_GRIPPER_M),
            rgba=pad_rgba,
            contype=CONTYPE_GRIPPER,
            conaffinity=CONAFFINITY_GRIPPER,
            condim=4,
            friction=(1.0, 0.01, 0.0001),
            solref=(0.004, 1),
            solimp=(0.95, 0.99, 0.001),
            name=f"{prefix}pad_{side}",
        )
    fixed = sub(tendons, "fixed", name=f"{prefix}gap")
    sub(fixed, "joint", joint=f"{prefix}finger_a", coef=1)
    sub(fixed, "joint", joint=f"{prefix}finger_b", coef=1)
    # Soft symmetry: keeps the fingers centred in free air, yields to contact (self-centring grasp).
    sub(equalities, "joint", joint1=f"{prefix}finger_a", joint2=f"{prefix}finger_b", solref=(0.05, 1))
    # Gap servo: the command is an opening (m); below the object's width the difference is squeeze.
    sub(
        actuators,
        "position",
        name=f"{prefix}grip",
        tendon=f"{prefix}gap",
        kp=gains.grip_kp_n_per_m,
        ctrllimited="true",
        ctrlrange=(-0.05, GRIPPER_OPEN_MAX_M),
        forcelimited="true",
        forcerange=(-gains.grip_force_limit_n, gains.grip_force_limit_n),
    )
    sub(sensors, "force", name=f"{prefix}ft_force", site=f"{prefix}ft")
    sub(sensors, "torque", name=f"{prefix}ft_torque", site=f"{prefix}ft")
