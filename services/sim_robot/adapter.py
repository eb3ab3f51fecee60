"""The sim robot's Zenoh side: efforts in, states out, snapshots and the banana slice on request.

  <prefix>/robot/effort      subscriber   RobotEffort -> inbox.EffortInbox (validated here, in Zenoh's thread)
  <prefix>/robot/state       publisher    RobotState from the physics loop (express, real-time priority)
  <prefix>/robot/snapshot    queryable    SnapshotRequest or no payload -> Snapshot / ErrorReply
                                          (the arm as in the last published state, rendered in a child process)
  <prefix>/robot/food/place  queryable    FoodPlaceRequest or no payload (its defaults) -> FoodState / ErrorReply:
                                          a fresh slice on the plate (event food_placed)
  <prefix>/robot/food/state  queryable    no payload -> FoodState / ErrorReply: the slice now

The slice's own events (food_punctured, food_released, food_pushed) come from the
physics loop (loops.py), on the same event key.

A refused effort (garbage bytes, wrong schema, NaN, wrong length) changes
nothing: it never reaches the inbox, so the previous effort stays in force (free
mode) or no step is taken (lockstep). It is counted by reason, and reported as a
reject event at most once per second per reason with the count so far, so a
500 Hz stream of garbage cannot flood the event stream. Callbacks never raise.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import zenoh

from curvvae_proto.codec import ProtoError
from curvvae_proto.keys import KEYS, Keys
from curvvae_proto.messages import FoodPlaceRequest, RobotEffort, RobotState, Snapshot, SnapshotRequest
from services.runtime.events import RejectLimiter
from services.runtime.session import query_payload, reply_error, undeclare_all

from .arm import SimArm
from .config import FoodSettings
from .food import FoodError
from .inbox import EffortInbox
from .metrics import SimRobotMetrics
from .snapshot import SnapshotRenderer

log = logging.getLogger(__name__)


class SimRobotAdapter:
    """`clock`: the sim's state clock (that of its RobotState.stamp_s), for the food state's stamp."""

    def __init__(self, session: Any, inbox: EffortInbox, renderer: SnapshotRenderer, events: Any,
                 metrics: SimRobotMetrics, arm: SimArm, food: FoodSettings, keys: Keys = KEYS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.inbox, self.renderer, self.events, self.metrics, self.keys = inbox, renderer, events, metrics, keys
        self.arm, self.food, self.clock = arm, food, clock
        self._limiter = RejectLimiter(1.0)
        self._bad = {}  # (key, reason) -> labelled counter child, looked up once
        self._last_state: RobotState | None = None
        self._declared: list[Any] = []
        self._state_pub = self._declare(session.declare_publisher(
            keys.robot_state, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME,
            express=True))
        self._declare(session.declare_subscriber(keys.robot_effort, self._on_effort))
        self._declare(session.declare_queryable(keys.robot_snapshot, self._on_snapshot))
        self._declare(session.declare_queryable(keys.robot_food_place, self._on_food_place))
        self._declare(session.declare_queryable(keys.robot_food_state, self._on_food_state))

    def _declare(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def close(self) -> None:
        undeclare_all(self._declared)
        self._declared = []

    # -- out

    def publish_state(self, msg: RobotState) -> None:
        """The physics loop's publish callable."""
        self._state_pub.put(msg.encode())
        self._last_state = msg

    # -- in

    def _on_effort(self, sample: Any) -> None:
        try:
            effort = RobotEffort.decode(sample.payload.to_bytes())
        except ProtoError as e:
            self._refused(self.keys.robot_effort, e, "RobotEffort refused, nothing applied")
            return
        except Exception as e:  # a bug must not kill Zenoh's thread; still nothing applied
            log.exception("effort handling failed")
            self.events.fault("internal_error", f"effort on {self.keys.robot_effort} not handled: "
                              f"{type(e).__name__}: {e}")
            return
        self.inbox.put(effort.tau_nm, effort.seq)
        self.metrics.efforts.inc()

    def _refused(self, key: str, error: ProtoError, what: str) -> None:
        reason = error.reason
        counter = self._bad.get((key, reason))
        if counter is None:
            counter = self._bad[key, reason] = self.metrics.bad_messages.labels(key, reason)
        counter.inc()
        n = self._limiter.offer(f"{key} {reason}")
        if n is not None:  # at most one event per second per (key, reason), with the count it stands for
            self.events.reject("bad_message", f"{what} ({n} on {key} for {reason!r} since the last report): "
                               f"{error}", key=key, reason=reason, count=n)

    def _internal(self, query: Any, key: str, what: str, e: Exception) -> str:
        """A queryable's unexpected error: answer it, log and report it, keep serving; its outcome label."""
        log.exception("%s failed", what)
        reply_error(query, "internal", f"{what} failed: {type(e).__name__}: {e}")
        self.events.fault("internal_error", f"{what} on {key} failed: {type(e).__name__}: {e}")
        return "internal"

    def _on_snapshot(self, query: Any) -> None:
        key = self.keys.robot_snapshot
        t0 = time.perf_counter()
        outcome = "ok"
        try:
            payload = query_payload(query)
            if payload:
                request = SnapshotRequest.decode(payload)
                width, height = request.width_px, request.height_px
            else:
                width, height = self.renderer.camera.width_px, self.renderer.camera.height_px
            last = self._last_state
            if last is None:
                raise RuntimeError("no state published yet")
            food = self.arm.food_status()  # now, at most a state period after that state
            # exactly the arm's pose of that state
            png = self.renderer.render(last.q_rad, width, height, (food.position_m, food.quat_wxyz))
            reply = Snapshot(png=png, width_px=width, height_px=height, stamp_s=last.stamp_s, state_seq=last.seq)
            query.reply(key, reply.encode())
        except ProtoError as e:
            outcome = "bad_request"
            reply_error(query, "bad_request", f"snapshot query refused: {e}")
            self._refused(key, e, "SnapshotRequest refused")
        except Exception as e:
            outcome = self._internal(query, key, "snapshot", e)
        finally:
            self.metrics.snapshots.labels(outcome).inc()
            if outcome == "ok":
                self.metrics.snapshot_time.observe(time.perf_counter() - t0)

    def _on_food_place(self, query: Any) -> None:
        key = self.keys.robot_food_place
        outcome = "ok"
        try:
            payload = query_payload(query)
            request = FoodPlaceRequest.decode(payload) if payload else FoodPlaceRequest()
            jitter = self.food.jitter_m if request.jitter_m is None else request.jitter_m
            status = self.arm.place_food(request.plate, request.friction, jitter, request.seed, request.request_id)
            query.reply(key, status.to_message(self.clock()).encode())
            self.events.accept("food_placed", f"a banana slice on the {status.plate} plate (friction "
                               f"{status.friction:g}), {_mm(status.placed_m - status.marked_m)} from the mark",
                               plate=status.plate, friction=status.friction, jitter_m=jitter, seed=request.seed,
                               position_m=[round(v, 6) for v in status.position_m.tolist()],
                               placement=status.placement, request_id=request.request_id)
        except ProtoError as e:
            outcome = "bad_request"
            reply_error(query, "bad_request", f"food placement refused: {e}")
            self._refused(key, e, "FoodPlaceRequest refused")
        except FoodError as e:
            outcome = "refused"
            reply_error(query, "bad_request", f"food placement refused, the slice is where it was: {e}")
            self.events.reject("food_place_refused", f"food placement refused: {e}")
        except Exception as e:
            outcome = self._internal(query, key, "food placement", e)
        finally:
            self.metrics.food_queries.labels("place", outcome).inc()

    def _on_food_state(self, query: Any) -> None:
        key = self.keys.robot_food_state
        outcome = "ok"
        try:
            payload = query_payload(query)
            if payload:
                outcome = "bad_request"
                reply_error(query, "bad_request", f"{key} takes no payload, got {len(payload)} bytes")
                return
            query.reply(key, self.arm.food_status().to_message(self.clock()).encode())
        except Exception as e:
            outcome = self._internal(query, key, "food state", e)
        finally:
            self.metrics.food_queries.labels("state", outcome).inc()


def _mm(offset) -> str:
    return f"{float((offset[0] ** 2 + offset[1] ** 2) ** 0.5) * 1e3:.1f} mm"
