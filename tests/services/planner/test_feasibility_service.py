"""The planner's feasibility queryable in a running stack: the map is the dry run's verdict, bad queries get
clear errors, a repeated query is cached, and a map being computed never delays a latent's execution.

A private stack (`services.system.stack.Stack`: model server, sim robot, rt controller, planner) is
started once for the module; this process queries `planner/feasibility` and `planner/plan` as a client.
"""

from __future__ import annotations

import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import ErrorReply, Event, FeasibilityReply, FeasibilityRequest, PlanReply, RobotState
from services.system.stack import Stack, free_offset


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    st = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=tmp_path_factory.mktemp("logs"))
    st.start()
    try:
        with st.session("test_feasibility") as session:
            st.wait_ready(session, 300)
            box = {}
            events: list[tuple[float, Event]] = []

            def on_state(sample):
                try:
                    box["q"] = RobotState.decode(sample.payload.to_bytes()).q_rad
                except ProtoError:
                    pass

            def on_event(sample):
                try:
                    events.append((time.monotonic(), Event.decode(sample.payload.to_bytes())))
                except ProtoError:
                    pass

            subs = [session.declare_subscriber(st.keys.robot_state, on_state),
                    session.declare_subscriber(st.keys.events_all, on_event)]
            deadline = time.monotonic() + 30
            while "q" not in box and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "q" in box, "no robot state"
            yield st, session, box, events
            for s in subs:
                s.undeclare()
    finally:
        codes = st.stop()
        assert all(c == 0 for c in codes.values()), codes


def _map(session, st, payload: bytes, timeout_s: float = 300.0):
    replies = list(session.get(st.keys.planner_feasibility, payload=payload, timeout=timeout_s))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return FeasibilityReply.decode(r.ok.payload.to_bytes())
    return ErrorReply.decode(r.err.payload.to_bytes())


@pytest.mark.parametrize("payload, code, words", [
    (b"not msgpack at all", "bad_request", "FeasibilityRequest"),
    (msgpack.packb({"schema_version": 1, "latent": [0.0, 0.0, 0.0], "axes": [1, 1], "lo": [-1.0, -1.0],
                    "hi": [1.0, 1.0]}), "bad_request", "FeasibilityRequest.axes: expected two different latent indices"),
    (msgpack.packb({"schema_version": 1, "latent": [0.0, 0.0, 0.0], "axes": [0, 1], "lo": [1.0, -1.0],
                    "hi": [1.0, 1.0]}), "bad_request", "expected hi > lo on the x axis"),
    (FeasibilityRequest(latent=[0.0, 0.0, 0.0], axes=[0, 1], lo=[-1.0, -1.0], hi=[1.0, 1.0], n=2,
                        model="nosuchmodel").encode(), "model_unknown_model", "nosuchmodel"),
    (FeasibilityRequest(latent=[0.0, 0.0], axes=[0, 1], lo=[-1.0, -1.0], hi=[1.0, 1.0], n=2).encode(),
     "model_bad_request", "3 entries"),
])
def test_a_bad_query_gets_an_error_naming_what_was_wrong(stack, payload, code, words):
    st, session, box, _ = stack
    q = box["q"].copy()
    err = _map(session, st, payload, 60)
    assert isinstance(err, ErrorReply) and err.code == code and words in err.message, err
    assert np.abs(box["q"] - q).max() <= 1e-4  # nothing moved


def _dry_run(session, st, latent) -> tuple[str, float]:
    payload = json.dumps({"latent": [float(v) for v in latent], "model": "curvvae"}).encode()
    r = list(session.get(st.keys.planner_plan, payload=payload, encoding=zenoh.Encoding.ZENOH_BYTES, timeout=30))[0]
    if r.ok is not None:
        return "planned", PlanReply.decode(r.ok.payload.to_bytes()).duration_s
    return ErrorReply.decode(r.err.payload.to_bytes()).code, 0.0


def test_each_cell_is_what_the_dry_run_answers_and_a_repeat_is_cached(stack):
    st, session, box, _ = stack
    q = box["q"].copy()
    request = FeasibilityRequest(latent=[0.1, 0.0, 0.0], axes=[1, 2], lo=[-4.0, -3.5], hi=[3.0, 2.5], n=4,
                                 model="curvvae", request_id="map-1")
    m = _map(session, st, request.encode())
    assert isinstance(m, FeasibilityReply), m
    assert m.model == "curvvae" and m.request_id == "map-1" and not m.cached and m.n == 4
    assert np.abs(m.q_rad - q).max() <= 1e-4  # planned from the arm's pose
    seen = set()
    for iy in range(4):
        for ix in range(4):
            z = np.array(m.latent)
            z[1], z[2] = m.x[ix], m.y[iy]
            code, duration = _dry_run(session, st, z)
            assert m.verdict_codes[m.verdict[iy][ix]] == code, f"cell [{iy}][{ix}] latent {z.tolist()}"
            # the held arm drifts up to ~1e-4 rad between the map and each dry run, which moves the
            # approach's duration by up to a few 1e-4 s
            assert m.duration_s[iy, ix] == pytest.approx(duration, rel=1e-3)
            seen.add(code)
    assert {"planned", "latent_out_of_distribution"} <= seen
    assert np.abs(box["q"] - q).max() <= 1e-4  # the arm stayed where it was: the comparison holds
    again = _map(session, st, FeasibilityRequest(**{**request.to_dict(), "request_id": "map-2"}).encode())
    assert again.cached and again.request_id == "map-2" and again.verdict == m.verdict
    assert np.array_equal(again.duration_s, m.duration_s) and np.array_equal(again.tilt_deg, m.tilt_deg)


def test_a_map_being_computed_does_not_delay_an_execution(stack):
    st, session, box, events = stack
    request = FeasibilityRequest(latent=[0.1, 0.0, -0.15], axes=[0, 1], lo=[-1.0, -2.4], hi=[1.2, 2.4], n=21,
                                 model="curvvae")
    done = {}

    def ask():
        done["reply"] = _map(session, st, request.encode(), 600)
        done["at"] = time.monotonic()

    t = threading.Thread(target=ask)
    t.start()
    time.sleep(1.0)  # the map is being judged now
    n = len(events)
    session.put("fork/latent", b"[0.315,-0.013,-0.442]", encoding=zenoh.Encoding.ZENOH_BYTES)
    deadline = time.monotonic() + 60
    got = None
    while got is None and time.monotonic() < deadline:
        got = next((at for at, e in events[n:] if e.service == "planner" and e.code == "trajectory_sent"), None)
        time.sleep(0.01)
    t.join(600)
    assert got is not None, [e for _, e in events[n:]]
    assert isinstance(done.get("reply"), FeasibilityReply), done
    assert got < done["at"], "the map was answered before the latent was planned: it did not overlap"
