"""What comes in, checked before the loop sees it: trajectories, the single-slot mailbox, reject labels.

- `Mailbox`: a single slot, latest wins (`collections.deque(maxlen=1)`: append
  and popleft are atomic in CPython, so the loop's `take()` never blocks and
  never sees half a value).
- `TrajectoryIntake.receive(payload)`: decodes a `JointTrajectory`, checks
  positions and waypoint-to-waypoint speeds (safety.check_trajectory), and
  posts an accepted one to the mailbox; everything else is a `Refusal` that
  names what was wrong. Runs on a non-realtime thread: it is O(N).

Never imports zenoh. Nothing here moves the robot: a refusal only produces a
`Refusal` for the caller to report.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

from curvvae.robot.gen3 import JointLimits
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import JointTrajectory

from .interpolation import PreparedTrajectory
from .safety import check_trajectory

__all__ = ["Mailbox", "Refusal", "TrajectoryIntake"]


class Mailbox:
    """Single-slot, latest-wins hand-over from one thread to the loop."""

    def __init__(self) -> None:
        self._slot: collections.deque = collections.deque(maxlen=1)

    def put(self, item: Any) -> None:
        self._slot.append(item)  # replaces an item not yet taken

    def take(self) -> Any:
        """The newest item, or None; never blocks."""
        slot = self._slot
        if not slot:  # the usual case, without raising and catching (a few µs on every tick)
            return None
        try:
            return slot.popleft()
        except IndexError:
            return None


@dataclasses.dataclass(frozen=True)
class Refusal:
    """A trajectory message that was not accepted; `code` is the event code, `reason` the metric label."""

    code: str
    reason: str
    message: str
    details: dict


class TrajectoryIntake:
    """Decode + static checks of `controller/trajectory` payloads; accepted ones go to `mailbox`."""

    def __init__(self, limits: JointLimits, mailbox: Mailbox) -> None:
        self.limits = limits
        self.mailbox = mailbox

    def receive(self, payload: bytes) -> PreparedTrajectory | Refusal:
        try:
            msg = JointTrajectory.decode(payload)
        except ProtoError as e:
            reason = e.reason
            return Refusal("bad_trajectory", reason, f"undecodable trajectory ({len(payload)} bytes) ignored: {e}",
                           {"reason": reason, "bytes": len(payload)})
        traj = PreparedTrajectory(msg.trajectory_id, msg.q_rad, msg.time_to_goal_s)
        violation = check_trajectory(traj, self.limits)
        if violation is not None:
            return Refusal(f"refused_{violation.code}", violation.code,
                           f"trajectory {traj.trajectory_id!r} refused: {violation.message()}; current motion "
                           "or hold unchanged", {"trajectory_id": traj.trajectory_id, **violation.details()})
        self.mailbox.put(traj)
        return traj


