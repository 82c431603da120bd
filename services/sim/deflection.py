"""The master controller's encoder model: true joint angles plus a gravity-dependent deflection.

The master's thin links bend under their own weight (and the gripper's), so the tip sits lower than
FK(encoder angles) says. Modelled as torsional compliance at the shoulder-lift and elbow joints (the
upper arm and forearm, where the paper found the error): the structure sags by compliance × gravity
torque, which the joint encoders do not see, so

    encoder = q_true + compliance · tau_gravity(q_true),

where tau_gravity is the torque that holds the master against gravity (MuJoCo's gravity compensation
force). With the defaults FK(encoders) sits 1–2 cm above the true tip over the task workspace, mostly in
z (tests/sim/test_deflection.py measures it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DeflectionModel:
    # rad per N·m of gravity torque, joints 1..6; only the upper arm (2) and forearm (3) bend.
    compliance_rad_per_nm: tuple[float, ...] = (0.0, 2.1e-3, 1.4e-3, 0.0, 0.0, 0.0)

    def encoder_angles(self, q_true_rad: np.ndarray, gravity_torque_nm: np.ndarray) -> np.ndarray:
        """What the master's encoders read at true angles q_true_rad under gravity_torque_nm."""
        return np.asarray(q_true_rad) + np.asarray(self.compliance_rad_per_nm) * np.asarray(gravity_torque_nm)


NO_DEFLECTION = DeflectionModel(compliance_rad_per_nm=(0.0,) * 6)
