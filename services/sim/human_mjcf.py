"""The demonstrator's hand and forearm holding the master's handle: the visual gap of the paper.

Visual only (no mass, no collisions): the human's hand closes around the rod between the flange and the
F/T sensor, the forearm runs back from the wrist. Built from capsules and boxes in skin colour; the
geoms are named "human_*" so renders can find them by segmentation.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from services.sim.arm_mjcf import ROD_LENGTH_M
from services.sim.mjcf import sub

SKIN_RGBA = (0.87, 0.66, 0.52, 1.0)
SLEEVE_RGBA = (0.25, 0.32, 0.45, 1.0)
HUMAN_PREFIX = "human_"


def add_hand(flange: ET.Element, prefix: str, side: float) -> None:
    """A hand gripping the rod (flange frame: z along the tool); side = +1 left hand, −1 right hand."""
    name = f"{HUMAN_PREFIX}{prefix}"
    visual = {"contype": 0, "conaffinity": 0, "group": 1}
    z_mid = ROD_LENGTH_M / 2
    sub(
        flange,
        "geom",
        name=f"{name}palm",
        type="box",
        size=(0.012, 0.042, 0.045),
        pos=(-0.032, 0.0, z_mid - 0.01),
        rgba=SKIN_RGBA,
        **visual,
    )
    # Four fingers wrapped over the rod's far side, one above the other along the rod.
    for k in range(4):
        z = -0.018 + 0.016 * k
        sub(
            flange,
            "geom",
            name=f"{name}finger{k}",
            type="capsule",
            fromto=(-0.026, -0.03, z, 0.028, 0.0, z),
            size=(0.0085,),
            rgba=SKIN_RGBA,
            **visual,
        )
        sub(
            flange,
            "geom",
            name=f"{name}fingertip{k}",
            type="capsule",
            fromto=(0.028, 0.0, z, -0.006, 0.03, z),
            size=(0.0080,),
            rgba=SKIN_RGBA,
            **visual,
        )
    sub(
        flange,
        "geom",
        name=f"{name}thumb",
        type="capsule",
        fromto=(-0.03, 0.035 * side, 0.03, 0.012, 0.028 * side, 0.055),
        size=(0.0095,),
        rgba=SKIN_RGBA,
        **visual,
    )
    # Forearm: from the wrist behind the palm, back and up the tool axis towards the operator.
    wrist = np.array([-0.04, 0.0, -0.03])
    elbow = wrist + 0.27 * np.array([-0.45, 0.0, -0.89])
    sub(
        flange,
        "geom",
        name=f"{name}wrist",
        type="capsule",
        fromto=(*wrist, *(wrist + 0.06 * (elbow - wrist))),
        size=(0.024,),
        rgba=SKIN_RGBA,
        **visual,
    )
    sub(
        flange,
        "geom",
        name=f"{name}forearm",
        type="capsule",
        fromto=(*(wrist + 0.06 * (elbow - wrist)), *elbow),
        size=(0.03,),
        rgba=SKIN_RGBA,
        **visual,
    )
    sub(
        flange,
        "geom",
        name=f"{name}sleeve",
        type="capsule",
        fromto=(*(wrist + 0.7 * (elbow - wrist)), *(elbow + 0.1 * (elbow - wrist))),
        size=(0.038,),
        rgba=SLEEVE_RGBA,
        **visual,
    )
