"""The robot: the Gen3 description (limits, URDF) and its Pinocchio kinematics.

`gen3` has no heavy imports; `kinematics` needs Pinocchio.
"""

from .gen3 import (BASE_FRAME, GEN3_LIMITS, HOME_Q_RAD, JOINT_NAMES, N_JOINTS, TIP_FRAME, ForkMount, JointLimits, LimitError,
                   urdf, write_urdf)

__all__ = ["BASE_FRAME", "GEN3_LIMITS", "HOME_Q_RAD", "JOINT_NAMES", "N_JOINTS", "TIP_FRAME", "ForkMount", "JointLimits",
           "LimitError", "urdf", "write_urdf"]
