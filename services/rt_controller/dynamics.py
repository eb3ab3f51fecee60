"""The arm's model terms the effort law needs, from Pinocchio: gravity g(q) and joint-space inertia M(q).

One `ArmDynamics` per loop thread (Pinocchio's data workspace is reused, so it
must not be shared). `update(q)` fills the preallocated `gravity_nm` (7,) and
`inertia` (7, 7) in about 10 µs; nothing else is computed (no Coriolis: at the
arm's speeds it is below the PID's reach).

Never imports zenoh.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from curvvae.robot.gen3 import ForkMount
from curvvae.robot.kinematics import Kinematics

__all__ = ["ArmDynamics"]


class ArmDynamics:
    def __init__(self, mount: ForkMount = ForkMount()) -> None:
        self.kinematics = Kinematics(mount)
        n = self.kinematics.model.nv
        self.gravity_nm = np.zeros(n)
        self.inertia = np.zeros((n, n))

    def update(self, q_rad: np.ndarray) -> None:
        kin = self.kinematics
        qp = kin.configuration(q_rad)
        np.copyto(self.gravity_nm, pin.computeGeneralizedGravity(kin.model, kin.data, qp))
        np.copyto(self.inertia, pin.crba(kin.model, kin.data, qp))  # Pinocchio >= 3 fills both triangles
