"""The arm's model terms the effort law needs, from Pinocchio: gravity g(q) and joint-space inertia M(q).

One `ArmDynamics` per loop thread (Pinocchio's data workspace is reused, so it
must not be shared). `update(q)` computes g(q) and M(q) into Pinocchio's data
in about 10 µs; `gravity_nm` (7,) and `inertia` (7, 7) are views of them
(fixed addresses), handed to the C tick's effort (kernel.py); `compute(qp)`
does the same at a configuration vector the kernel wrote. Nothing else is
computed (no Coriolis: at the arm's speeds it is below the PID's reach).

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
        self.kinematics = kin = Kinematics(mount)
        n = kin.model.nv
        # views into Pinocchio's data: fixed addresses, filled by each computeGeneralizedGravity / crba
        self.gravity_nm = kin.data.g
        self.inertia = kin.data.M
        if self.gravity_nm.shape != (n,) or self.inertia.shape != (n, n):
            raise RuntimeError(f"unexpected Pinocchio data: g {self.gravity_nm.shape}, M {self.inertia.shape}")
        self.gravity_nm.fill(0.0)
        self.inertia.fill(0.0)

    def update(self, q_rad: np.ndarray) -> None:
        """g and M at seven joint angles."""
        self.compute(self.kinematics.configuration(q_rad))

    def compute(self, qp: np.ndarray) -> None:
        """g and M at Pinocchio's configuration vector `qp` (the controller's kernel writes its own)."""
        kin = self.kinematics
        pin.computeGeneralizedGravity(kin.model, kin.data, qp)
        pin.crba(kin.model, kin.data, qp)  # Pinocchio >= 3's binding fills both triangles (tested)
