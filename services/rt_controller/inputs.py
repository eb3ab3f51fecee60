"""What comes in, checked before the loop sees it: trajectories, the single-slot mailbox, reject labels.

- `Mailbox`: a single slot, latest wins (`collections.deque(maxlen=1)`: append
  and popleft are atomic in CPython, so the loop's `take()` never blocks and
  never sees half a value).
- `TrajectoryIntake.receive(payload)`: decodes a `JointTrajectory`, checks
  positions and waypoint-to-waypoint speeds (safety.check_trajectory), and
  posts an accepted one to the mailbox; everything else is a `Refusal` that
  names what was wrong. Runs on a non-realtime thread: it is O(N).
- `bad_reason(error)`: a short, bounded label for a message the codec refused
  (metric label and event code suffix).
- `RejectLimiter`: at most one reject event per code per interval, carrying
  how many happened since the last one.

Never imports zenoh. Nothing here moves the robot: a refusal only produces a
`Refusal` for the caller to report.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

from curvvae.robot.gen3 import JointLimits
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import JointTrajectory

from .interpolation import PreparedTrajectory
from .safety import check_trajectory

__all__ = ["Mailbox", "Refusal", "TrajectoryIntake", "RejectLimiter", "bad_reason"]


class Mailbox:
    """Single-slot, latest-wins hand-over from one thread to the loop."""

    def __init__(self) -> None:
        self._slot: collections.deque = collections.deque(maxlen=1)

    def put(self, item: Any) -> None:
        self._slot.append(item)  # replaces an item not yet taken

    def take(self) -> Any:
        """The newest item, or None; never blocks."""
        try:
            return self._slot.popleft()
        except IndexError:
            return None


def bad_reason(error: ProtoError) -> str:
    """'not_msgpack', 'schema_version', 'fields', 'non_finite', 'shape' or 'invalid', from the codec's message."""
    text = str(error)
    if "not a valid msgpack payload" in text or "expected a msgpack map" in text or "expected bytes" in text:
        return "not_msgpack"
    if ".schema_version:" in text:
        return "schema_version"
    if "unknown field" in text or "missing field" in text:
        return "fields"
    if "finite" in text:
        return "non_finite"
    if "shape" in text or "length" in text or "dimension" in text or "bytes for shape" in text:
        return "shape"
    return "invalid"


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
            reason = bad_reason(e)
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


class RejectLimiter:
    """At most one event per `interval_s` per code; `offer` says whether to emit now and how many it covers."""

    def __init__(self, interval_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._pending: dict[str, int] = {}  # occurrences not yet reported, per code

    def offer(self, code: str, count: int = 1) -> int | None:
        """Count `count` occurrences of `code`; return the number to report if an event is due now, else None."""
        now = self._clock()
        with self._lock:
            pending = self._pending.get(code, 0) + count
            last = self._last.get(code)
            if last is not None and now - last < self.interval_s:
                self._pending[code] = pending
                return None
            self._last[code] = now
            self._pending[code] = 0
            return pending

    def due(self) -> dict[str, int]:
        """Codes with unreported occurrences whose interval has passed (marked reported)."""
        now = self._clock()
        out = {}
        with self._lock:
            for code, pending in self._pending.items():
                if pending and now - self._last.get(code, -1e18) >= self.interval_s:
                    out[code] = pending
                    self._pending[code] = 0
                    self._last[code] = now
        return out
