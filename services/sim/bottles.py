"""The three bottles of the paper's experiments and their MJCF: a free body with a cap on a hinge.

A (reference), B (A's shape and size, another colour and texture), C (another size, cross-section, cap
and texture). The cap turns about the bottle's axis; its required torque is the hinge's dry friction
(frictionloss), set per episode and invisible. "Opened" means the cap turned ≥ 90° (the paper starts from a
cap already loosened by about 90°, so one turn of that size opens it).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace

from services.sim.mjcf import sub

BOTTLE_NAMES = ("A", "B", "C")
# Objects collide with the grippers (contype 2) and, through their feet only, with the table (bit 1).
CONAFFINITY_OBJECT = 2


# How far short of a bottle's axis the demonstrator's right tip may stop (DemoConfig.bottle_grasp_short_m):
# the narrowest bottle is 29 mm from its axis to its side, and further short the fingers would miss it.
MAX_GRASP_SHORT_M = 0.025


def grasp_short_problem(short_m) -> str | None:
    """What is wrong with a [low, high] range for DemoConfig.bottle_grasp_short_m, or None."""
    values = list(short_m)
    if len(values) != 2 or not 0.0 <= values[0] <= values[1] <= MAX_GRASP_SHORT_M:
        return (
            f"bottle_grasp_short_m = {values}: expected [low, high] with 0 <= low <= high <= "
            f"{MAX_GRASP_SHORT_M} m"
        )
    return None


@dataclass(frozen=True)
class BottleSpec:
    name: str
    body_shape: str  # "cylinder" or "box" (square cross-section)
    body_half_width_m: float  # radius, or half the side of the square
    body_height_m: float
    shoulder_half_width_m: float
    shoulder_height_m: float
    neck_radius_m: float
    neck_height_m: float
    cap_radius_m: float
    cap_height_m: float
    mass_kg: float
    body_rgba: tuple[float, float, float, float]
    label_rgb: tuple[tuple[float, float, float], tuple[float, float, float]]
    label_builtin: str  # MuJoCo builtin texture of the label: "checker" or "gradient"
    cap_rgba: tuple[float, float, float, float]
    cap_torque_nm: tuple[float, float] = (0.08, 0.45)  # per-episode required torque, uniform

    @property
    def grasp_height_m(self) -> float:
        """Height above the table where the right hand grasps the body (its middle)."""
        return 0.5 * self.body_height_m

    @property
    def cap_centre_height_m(self) -> float:
        return self.body_height_m + self.shoulder_height_m + self.neck_height_m + self.cap_height_m / 2

    @property
    def total_height_m(self) -> float:
        return self.cap_centre_height_m + self.cap_height_m / 2


_A = BottleSpec(
    name="A",
    body_shape="cylinder",
    body_half_width_m=0.034,
    body_height_m=0.13,
    shoulder_half_width_m=0.024,
    shoulder_height_m=0.03,
    neck_radius_m=0.012,
    neck_height_m=0.016,
    cap_radius_m=0.015,
    cap_height_m=0.02,
    mass_kg=0.35,
    body_rgba=(0.55, 0.75, 0.92, 1),
    label_rgb=((0.95, 0.95, 0.95), (0.15, 0.35, 0.75)),
    label_builtin="gradient",
    cap_rgba=(0.96, 0.96, 0.94, 1),
)
BOTTLES: dict[str, BottleSpec] = {
    "A": _A,
    # A's shape and size; another colour and label texture
    "B": replace(
        _A,
        name="B",
        body_rgba=(0.55, 0.85, 0.55, 1),
        label_rgb=((0.95, 0.85, 0.20), (0.85, 0.20, 0.15)),
        label_builtin="checker",
        cap_rgba=(0.85, 0.15, 0.12, 1),
    ),
    # another size, cross-section, cap and texture
    "C": BottleSpec(
        name="C",
        body_shape="box",
        body_half_width_m=0.029,
        body_height_m=0.12,
        shoulder_half_width_m=0.021,
        shoulder_height_m=0.025,
        neck_radius_m=0.014,
        neck_height_m=0.014,
        cap_radius_m=0.0175,
        cap_height_m=0.018,
        mass_kg=0.30,
        body_rgba=(0.95, 0.62, 0.25, 1),
        label_rgb=((0.25, 0.25, 0.30), (0.95, 0.95, 0.90)),
        label_builtin="checker",
        cap_rgba=(0.15, 0.30, 0.80, 1),
    ),
}


def bottle_spec(name: str) -> BottleSpec:
    try:
        return BOTTLES[name.upper()]
    except KeyError:
        raise ValueError(f"unknown bottle {name!r}: expected one of {BOTTLE_NAMES}") from None


def add_bottle_assets(asset: ET.Element, spec: BottleSpec) -> None:
    sub(
        asset,
        "texture",
        name="label_tex",
        type="2d",
        builtin=spec.label_builtin,
        rgb1=spec.label_rgb[0],
        rgb2=spec.label_rgb[1],
        width=64,
        height=64,
    )
    sub(asset, "material", name="label", texture="label_tex", texrepeat=(3, 2), texuniform="false")
    sub(asset, "material", name="bottle", rgba=spec.body_rgba, specular=0.6, shininess=0.6)


def add_bottle(worldbody: ET.Element, spec: BottleSpec) -> None:
    """The bottle body (free joint) standing on its feet at the origin; the episode sets its pose."""
    bottle = sub(worldbody, "body", name="bottle")
    sub(bottle, "freejoint", name="bottle")
    w, h = spec.body_half_width_m, spec.body_height_m
    sub(
        bottle,
        "inertial",
        pos=(0, 0, 0.4 * h),
        mass=spec.mass_kg,
        diaginertia=(spec.mass_kg * (3 * w * w + h * h) / 12,) * 2 + (spec.mass_kg * w * w / 2,),
    )
    touch = {"contype": 0, "conaffinity": CONAFFINITY_OBJECT, "friction": (0.8, 0.01, 0.0001)}
    if spec.body_shape == "cylinder":
        sub(
            bottle,
            "geom",
            name="bottle_body",
            type="cylinder",
            size=(w, h / 2),
            pos=(0, 0, h / 2),
            material="bottle",
            **touch,
        )
        sub(
            bottle,
            "geom",
            name="bottle_label",
            type="cylinder",
            size=(w + 0.0005, h * 0.22),
            pos=(0, 0, h * 0.5),
            material="label",
            contype=0,
            conaffinity=0,
        )
        feet = [(0.8 * w * c, 0.8 * w * s) for c, s in ((1, 0), (-0.5, 0.866), (-0.5, -0.866))]
    else:
        sub(
            bottle,
            "geom",
            name="bottle_body",
            type="box",
            size=(w, w, h / 2),
            pos=(0, 0, h / 2),
            material="bottle",
            **touch,
        )
        sub(
            bottle,
            "geom",
            name="bottle_label",
            type="box",
            size=(w + 0.0005, w + 0.0005, h * 0.22),
            pos=(0, 0, h * 0.5),
            material="label",
            contype=0,
            conaffinity=0,
        )
        feet = [(0.8 * w * x, 0.8 * w * y) for x, y in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    # Feet: small spheres that alone touch the table, so the bottle stands on several contact points.
    for i, (x, y) in enumerate(feet):
        sub(
            bottle,
            "geom",
            name=f"bottle_foot{i}",
            type="sphere",
            size=(0.003,),
            pos=(x, y, 0.003),
            contype=0,
            conaffinity=1,
            friction=(0.8, 0.01, 0.0001),
            rgba=(0, 0, 0, 0),
            group=3,
        )
    z = h + spec.shoulder_height_m / 2
    sub(
        bottle,
        "geom",
        name="bottle_shoulder",
        type="cylinder" if spec.body_shape == "cylinder" else "box",
        size=(spec.shoulder_half_width_m, spec.shoulder_height_m / 2)
        if spec.body_shape == "cylinder"
        else (spec.shoulder_half_width_m,) * 2 + (spec.shoulder_height_m / 2,),
        pos=(0, 0, z),
        material="bottle",
        **touch,
    )
    z = h + spec.shoulder_height_m + spec.neck_height_m / 2
    sub(
        bottle,
        "geom",
        name="bottle_neck",
        type="cylinder",
        size=(spec.neck_radius_m, spec.neck_height_m / 2),
        pos=(0, 0, z),
        material="bottle",
        **touch,
    )
    sub(
        bottle,
        "site",
        name="bottle_grasp",
        pos=(0, 0, spec.grasp_height_m),
        size=(0.004,),
        rgba=(0, 0, 1, 0),
        group=4,
    )
    cap = sub(bottle, "body", name="cap", pos=(0, 0, spec.cap_centre_height_m))
    # Dry friction is a soft constraint in MuJoCo: on a light cap it would creep at torques well below
    # frictionloss. A stiff friction constraint and a rotor-like armature kept the creep at 0.2°/s under
    # 90 % of it; the scene's noslip pass (scene.py) now removes it (0.00°/s). The armature stays: with
    # the pass, a lighter cap did no better in the twin (docs/evaluation.md).
    sub(
        cap,
        "joint",
        name="cap",
        type="hinge",
        axis=(0, 0, 1),
        damping=0.002,
        armature=2e-3,
        frictionloss=0.1,
        solreffriction=(0.004, 1),
        solimpfriction=(0.99, 0.999, 0.001),
    )
    r, ch = spec.cap_radius_m, spec.cap_height_m
    sub(cap, "inertial", pos=(0, 0, 0), mass=0.008, diaginertia=(0.008 * r * r / 2,) * 3)
    sub(
        cap,
        "geom",
        name="cap",
        type="cylinder",
        size=(r, ch / 2),
        rgba=spec.cap_rgba,
        contype=0,
        conaffinity=CONAFFINITY_OBJECT,
        friction=(1.0, 0.01, 0.0001),
        solref=(0.004, 1),
        solimp=(0.95, 0.99, 0.001),
    )
    # Visible ridge marks so the cap's rotation shows in the images.
    for k in range(4):
        sub(
            cap,
            "geom",
            type="box",
            size=(0.0015, r * 0.45, 0.001),
            pos=(0, 0, ch / 2 + 0.0005),
            euler=(0, 0, k * math.pi / 4),
            rgba=(0.2, 0.2, 0.2, 1),
            contype=0,
            conaffinity=0,
        )
    sub(cap, "site", name="cap", size=(0.004,), rgba=(1, 0, 1, 0), group=4)
