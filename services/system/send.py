"""`curvvae send 0 -1.2 0.1 [--wait]`: put a latent on fork/latent exactly as z_put would, and follow it.

The payload is UTF-8 text with encoding `zenoh/bytes` (z_put's): the bare
list `[0,-1.2,0.1]`, or the JSON object form when a model, duration or id is
given. `curvvae send --baseline baseline-75` puts a hard-coded baseline on
fork/baseline the same way (`baseline-75`, or its JSON object form). With
`wait`, `Execution` follows what happens to either: the planner's
event for this command id (sent, or refused and why), then the controller's
state for the trajectory it became, until it holds at the end (done) or
faults.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
import uuid
from collections.abc import Sequence

import zenoh

from curvvae_proto.codec import ProtoError
from curvvae_proto.keys import KEYS, Keys
from curvvae_proto.messages import ControllerState, Event
from services.runtime.session import undeclare_all


def latent_text(latent: Sequence[float], model: str = "", duration_s: float | None = None, command_id: str = "",
                fastest: bool = False) -> str:
    """What a person would type after `z_put -k fork/latent -p`."""
    values = [float(v) for v in latent]
    if not (model or duration_s or command_id or fastest):
        return "[" + ",".join(repr(v) for v in values) + "]"
    return _json_form({"latent": values, **({"model": model} if model else {})}, duration_s, command_id, fastest)


def baseline_text(name: str, duration_s: float | None = None, command_id: str = "", fastest: bool = False) -> str:
    """What a person would type after `z_put -k fork/baseline -p`."""
    if not (duration_s or command_id or fastest):
        return name
    return _json_form({"baseline": name}, duration_s, command_id, fastest)


def _json_form(obj: dict, duration_s: float | None, command_id: str, fastest: bool) -> str:
    """A command's JSON object form: what it is, then its timing and id where given."""
    if duration_s:
        obj["duration_s"] = float(duration_s)
    if fastest:
        obj["fastest"] = True
    if command_id:
        obj["id"] = command_id
    return json.dumps(obj)


def put_latent(session, text: str, keys: Keys = KEYS, key: str | None = None) -> None:
    """Put `text` as z_put does, on fork/latent or on `key` (fork/baseline for a baseline)."""
    session.put(key or keys.fork_latent, text.encode("utf-8"), encoding=zenoh.Encoding.ZENOH_BYTES)


def planner_subscribed(session, timeout_s: float, keys: Keys = KEYS, key: str | None = None) -> bool:
    """Whether a subscriber of fork/latent (or of `key`: the planner's) is known to this session within `timeout_s`.

    Peers and routers tell each other about subscribers in the background, so a put right after the
    session opens could go nowhere: this waits for the match (Zenoh's matching status) instead.
    """
    with session.declare_publisher(key or keys.fork_latent) as publisher:
        deadline = time.monotonic() + timeout_s
        while not publisher.matching_status.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
    return True


def controller_holds(session, timeout_s: float, keys: Keys = KEYS) -> bool:
    """Whether the controller's latest state is HOLD or IDLE within `timeout_s` (the planner refuses a command
    while the arm moves)."""
    got: list[bytes] = []
    sub = session.declare_subscriber(keys.controller_state, lambda s: got.append(s.payload.to_bytes()))
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if got and ControllerState.decode(got[-1]).mode in ("HOLD", "IDLE"):
                return True
            time.sleep(0.05)
        return False
    finally:
        sub.undeclare()


@dataclasses.dataclass
class Outcome:
    ok: bool
    stage: str  # "planner", "controller", "timeout", or the service whose event ended it
    message: str
    trajectory_id: str = ""
    planned_duration_s: float | None = None
    sent_at_s: float = 0.0  # monotonic: the put
    started_at_s: float | None = None  # first controller state TRACKING this trajectory
    finished_at_s: float | None = None
    plan: dict = dataclasses.field(default_factory=dict)  # the planner's accept-event details
    code: str = ""  # what ended it: the event's code (a refusal's, a fault's), "fault" for a controller in FAULT


class Execution:
    """Subscribes before the put, so no event about this command can be missed."""

    def __init__(self, session, command_id: str, keys: Keys = KEYS):
        self.session, self.command_id, self.keys = session, command_id, keys
        self._cv = threading.Condition()
        self._outcome: Outcome | None = None
        self._trajectory_id = ""
        self._sent_at = 0.0
        self._started_at: float | None = None
        self._plan: dict = {}
        self._subs = [session.declare_subscriber(keys.events_all, self._on_event),
                      session.declare_subscriber(keys.controller_state, self._on_state)]

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs = []

    def __enter__(self) -> Execution:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def mark_sent(self) -> None:
        self._sent_at = time.monotonic()

    @property
    def trajectory_id(self) -> str:
        """The controller trajectory this command became ('' until the planner says)."""
        return self._trajectory_id

    @property
    def plan(self) -> dict:
        """The planner's report for it (the accept event's details)."""
        return dict(self._plan)

    def wait_for_trajectory(self, timeout_s: float) -> str:
        """Block until the planner has sent the trajectory (its id) or refused / timed out ('')."""
        with self._cv:
            self._cv.wait_for(lambda: self._trajectory_id or self._outcome is not None, timeout=timeout_s)
            return self._trajectory_id

    def _finish(self, ok: bool, stage: str, message: str, code: str = "") -> None:
        with self._cv:
            if self._outcome is None:
                self._outcome = Outcome(ok, stage, message, self._trajectory_id, self._plan.get("duration_s"),
                                        self._sent_at, self._started_at,
                                        time.monotonic() if ok else None, dict(self._plan), code)
                self._cv.notify_all()

    def _on_event(self, sample) -> None:
        try:
            ev = Event.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        d = ev.details
        if ev.service == "planner" and d.get("command_id") == self.command_id:
            if ev.code == "trajectory_sent":
                with self._cv:
                    self._trajectory_id, self._plan = str(d.get("trajectory_id", "")), dict(d)
                    self._cv.notify_all()
            elif ev.level != "info":
                self._finish(False, "planner", f"{ev.code}: {ev.message}", ev.code)
        elif ev.service != "planner" and self._trajectory_id and ev.level != "info" and (
                d.get("trajectory_id") == self._trajectory_id
                or (ev.service == "rt_controller" and d.get("mode") == "FAULT" and self._started_at is not None)):
            # a refusal of our trajectory, or a fault while it executes (fault events name no trajectory)
            self._finish(False, ev.service, f"{ev.code}: {ev.message}", ev.code)

    def _on_state(self, sample) -> None:
        tid = self._trajectory_id
        if not tid:
            return
        try:
            st = ControllerState.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        if st.trajectory_id != tid:
            return
        if st.mode == "TRACKING" and self._started_at is None:
            self._started_at = time.monotonic()
        elif st.mode == "FAULT":
            self._finish(False, "controller", f"controller fault: {st.reason}", "fault")
        elif st.mode in ("HOLD", "IDLE") and st.progress >= 1.0:
            self._finish(True, "controller", f"trajectory {tid} done: {st.reason}", "done")
        elif st.mode in ("HOLD", "IDLE") and self._started_at is not None:
            self._finish(False, "controller", f"trajectory {tid} stopped at {st.progress:.0%}: {st.reason}", "stopped")

    def wait(self, timeout_s: float) -> Outcome:
        with self._cv:
            self._cv.wait_for(lambda: self._outcome is not None, timeout=timeout_s)
            if self._outcome is None:
                stage = "controller" if self._trajectory_id else "planner"
                self._outcome = Outcome(False, "timeout", f"no result within {timeout_s:g} s (waiting on the "
                                        f"{stage})", self._trajectory_id, self._plan.get("duration_s"), self._sent_at,
                                        self._started_at, None, dict(self._plan), "timeout")
            return self._outcome


def new_command_id() -> str:
    return f"send-{uuid.uuid4().hex[:12]}"
