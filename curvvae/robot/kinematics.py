"""Pinocchio kinematics and gravity of the Gen3 description, in the project's 7-angle convention.

Pinocchio models a URDF `continuous` joint with two configuration entries
(cos θ, sin θ); the rest of the system speaks seven angles. `Kinematics` hides
that: every method takes q_rad of shape (7,). The Pinocchio model is immutable
and one `data` workspace is reused, so a `Kinematics` must not be shared
between threads (make one per thread; they are cheap).

Frames follow Pinocchio's naming: `oMtip` is the pose of the fork tip in the
base (world) frame. Jacobians are always LOCAL_WORLD_ALIGNED: linear velocity of
the tip origin and angular velocity, both in base axes.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .gen3 import GEN3_LIMITS, JOINT_NAMES, N_JOINTS, TIP_FRAME, ForkMount, JointLimits, urdf


class Kinematics:
    def __init__(self, mount: ForkMount = ForkMount(), limits: JointLimits = GEN3_LIMITS):
        self.mount, self.limits = mount, limits
        self.model = pin.buildModelFromXML(urdf(mount, limits))
        self.data = self.model.createData()
        self.tip_id = self.model.getFrameId(TIP_FRAME)
        if self.tip_id >= self.model.nframes:
            raise ValueError(f"the URDF has no frame {TIP_FRAME!r}")
        # where each of the 7 angles lives in Pinocchio's configuration vector, and whether it is (cos, sin)
        self._idx_q, self._cont = [], []
        for name in JOINT_NAMES:
            jid = self.model.getJointId(name)
            if jid >= self.model.njoints:
                raise ValueError(f"the URDF has no joint {name!r}")
            self._idx_q.append(self.model.joints[jid].idx_q)
            self._cont.append(self.model.joints[jid].nq == 2)
        if self.model.nv != N_JOINTS:
            raise ValueError(f"expected {N_JOINTS} degrees of freedom, the URDF has {self.model.nv}")
        self._q_pin = pin.neutral(self.model)
        cont = np.array(self._cont)
        idx = np.array(self._idx_q)
        self._rev_j, self._rev_k = np.flatnonzero(~cont), idx[~cont]
        self._cont_j, self._cos_k = np.flatnonzero(cont), idx[cont]
        self._sin_k = self._cos_k + 1

    def configuration_layout(self) -> dict[str, np.ndarray]:
        """Where `configuration` puts the angles, for code that writes its buffer itself (the controller's
        C tick): revolute angles `rev_j` at entries `rev_k`; continuous angles `cont_j` as cos at `cos_k`
        and sin at `sin_k`."""
        return {"rev_j": self._rev_j, "rev_k": self._rev_k, "cont_j": self._cont_j, "cos_k": self._cos_k,
                "sin_k": self._sin_k}

    def configuration(self, q_rad: np.ndarray) -> np.ndarray:
        """Pinocchio's configuration vector for seven joint angles (a reused buffer: copy to keep it)."""
        qp = self._q_pin
        q = np.asarray(q_rad, dtype=np.float64)
        qc = q[self._cont_j]
        qp[self._cos_k], qp[self._sin_k] = np.cos(qc), np.sin(qc)
        qp[self._rev_k] = q[self._rev_j]
        return qp

    def tip_pose(self, q_rad: np.ndarray) -> pin.SE3:
        """oMtip: the fork tip's pose in the base frame."""
        pin.framesForwardKinematics(self.model, self.data, self.configuration(q_rad))
        return self.data.oMf[self.tip_id].copy()

    def tip_jacobian(self, q_rad: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """(oMtip, J) with J of shape (6, 7): [v; ω] of the tip in base axes (LOCAL_WORLD_ALIGNED)."""
        qp = self.configuration(q_rad)
        J = pin.computeFrameJacobian(self.model, self.data, qp, self.tip_id, pin.LOCAL_WORLD_ALIGNED)
        pin.updateFramePlacement(self.model, self.data, self.tip_id)
        return self.data.oMf[self.tip_id].copy(), J

    def gravity(self, q_rad: np.ndarray) -> np.ndarray:
        """Joint torques (N·m) that hold the arm still against gravity at q (shape (7,))."""
        return pin.computeGeneralizedGravity(self.model, self.data, self.configuration(q_rad))


def quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    x, y, z, w = pin.Quaternion(rotation).coeffs()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q
