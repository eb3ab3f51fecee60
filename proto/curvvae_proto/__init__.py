"""curvvae_proto: the wire contract every process speaks (see proto/README.md).

Key expressions (keys.py), typed and versioned msgpack messages with strict
decoding (codec/, messages.py), the fork/latent and fork/baseline text parsers (latent.py, baseline.py).
Pure: this package never imports zenoh or touches the network.
"""

from .baseline import parse_baseline_command, parse_fork_command
from .codec import Message, ProtoError
from .keys import KEYS, Keys, check_name
from .latent import parse_latent_command
from .messages import (
    CONTROLLER_MODES, ERROR_CODES, EVENT_LEVELS, MESSAGES, N_JOINTS, BaselineCommand, ControllerState, ErrorReply, Event,
    FeasibilityReply, FeasibilityRequest, HoldCommand, PLATE_PRESETS, FoodPlaceRequest, FoodState,
    JointTrajectory, LatentCommand, LatentSearchReply, LatentSearchRequest, ModelInfo, ModelList, PlanReply,
    RobotEffort, RobotState, Snapshot, SnapshotRequest, TrajectoryReply, TrajectoryRequest,
)

__all__ = [
    "ProtoError", "Message", "KEYS", "Keys", "check_name", "parse_latent_command",
    "N_JOINTS", "ERROR_CODES", "EVENT_LEVELS", "CONTROLLER_MODES", "MESSAGES",
    "TrajectoryRequest", "TrajectoryReply", "ModelInfo", "ModelList", "ErrorReply", "Event",
    "LatentCommand", "JointTrajectory", "ControllerState", "RobotEffort", "RobotState", "SnapshotRequest",
    "Snapshot", "PlanReply", "LatentSearchRequest", "LatentSearchReply", "FeasibilityRequest", "FeasibilityReply",
    "HoldCommand", "BaselineCommand", "parse_baseline_command", "parse_fork_command",
    "PLATE_PRESETS", "FoodPlaceRequest", "FoodState",
]
