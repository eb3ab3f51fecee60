"""EventLog: events reach Zenoh subscribers and the log, and never raise into the caller."""

from __future__ import annotations

import logging

import pytest

from curvvae_proto.keys import KEYS
from curvvae_proto.messages import Event

from services.runtime.events import EventLog, RejectLimiter
from services.runtime.session import open_session

from .helpers import free_port, isolated_zenoh, wait_until


class BrokenSession:
    class Publisher:
        def put(self, payload):
            raise RuntimeError("link down")

        def undeclare(self):
            raise RuntimeError("already closed")

    def declare_publisher(self, key):
        return self.Publisher()


def test_levels_codes_seq_and_log_without_a_session(caplog):
    clock = iter([1.0, 2.0, 3.0])
    events = EventLog(None, "planner", clock=lambda: next(clock))
    with caplog.at_level(logging.INFO):
        a = events.accept("plan_sent", "plan sent", waypoints=64)
        r = events.reject("bad_latent", "latent has 2 values, expected 3", got=2)
        f = events.fault("model_timeout", "model server did not answer")
    assert [(e.level, e.code, e.seq, e.stamp_s) for e in (a, r, f)] == [
        ("info", "plan_sent", 0, 1.0), ("warning", "bad_latent", 1, 2.0), ("error", "model_timeout", 2, 3.0)]
    assert r.details == {"got": 2} and a.service == "planner"
    assert [rec.levelno for rec in caplog.records] == [logging.INFO, logging.WARNING, logging.ERROR]
    assert "bad_latent: latent has 2 values, expected 3" in caplog.records[1].getMessage()


def test_publish_and_encode_failures_are_logged_not_raised(caplog):
    events = EventLog(BrokenSession(), "planner")
    with caplog.at_level(logging.ERROR):
        assert events.fault("link_lost", "router gone") is not None  # publish failed, event built
        assert events.reject("Not A Code", "bad code") is None  # contract refuses the code
        assert events.accept("ok", "x", blob=object()) is None  # details not encodable
        events.close()
    messages = [rec.getMessage() for rec in caplog.records]
    assert any("not published on curvvae/events/planner: link down" in m for m in messages)
    assert sum("cannot encode" in m for m in messages) == 2


def test_events_reach_a_subscriber_on_another_session():
    """Scenario: two loopback sessions; one publishes an event, the other decodes it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(isolated_zenoh(listen=[endpoint]), "listener") as sub_session, \
            open_session(isolated_zenoh(connect=[endpoint]), "planner") as pub_session:
        received: list[Event] = []
        sub = sub_session.declare_subscriber(KEYS.events_all, lambda s: received.append(Event.decode(s.payload.to_bytes())))
        events = EventLog(pub_session, "planner")
        wait_until(lambda: events.accept("plan_sent", "plan sent", n=len(received)) and received, 5.0, 0.05)
        e = received[0]
        assert (e.service, e.code, e.level) == ("planner", "plan_sent", "info")
        events.close()
        sub.undeclare()


def test_reject_events_are_at_most_one_per_interval_per_code_and_carry_the_count():
    now = [0.0]
    limiter = RejectLimiter(1.0, clock=lambda: now[0])
    assert limiter.offer("bad_robot_state") == 1  # the first is reported at once
    for _ in range(499):
        now[0] += 0.001
        assert limiter.offer("bad_robot_state") is None
    assert limiter.offer("bad_trajectory") == 1  # another code has its own budget
    assert limiter.due() == {}
    now[0] = 1.2
    assert limiter.due() == {"bad_robot_state": 499}  # the rest, summarised once the interval is over
    assert limiter.due() == {}
    now[0] = 2.5
    assert limiter.offer("bad_robot_state", 3) == 3
