"""The model server's queryables without a network: a fake session hands queries to the adapter's callbacks.

Scenario: the adapter declares its queryables on a recording session; latent-search queries (good, with an
unreachable target, undecodable, for an unknown model) are answered with a reply or a reply_err, counted
by endpoint and outcome, and unreachable targets are counted and reported as an event. Trajectory
queries are answered with the service's reply, counted, flagged latents reported; bad ones get an error
naming the problem.
"""

from __future__ import annotations


import pytest
from prometheus_client import CollectorRegistry

from curvvae_proto.keys import Keys
from curvvae_proto.messages import ErrorReply, LatentSearchReply, LatentSearchRequest, TrajectoryReply, TrajectoryRequest
from services.model_server.adapter import ModelServerAdapter
from services.model_server.metrics import ModelServerMetrics

from tests.services.model_server import service_over
KEYS = Keys(prefix="test")


class FakeQuery:
    """A zenoh Query as the adapter sees it: a dropped (finalized) query refuses replies, as zenoh's does."""

    def __init__(self, key: str, payload: bytes | None, events: "Events | None" = None):
        self.key_expr = key
        self.payload = None if payload is None else type("Payload", (), {"to_bytes": lambda _s: payload})()
        self.ok: bytes | None = None
        self.err: bytes | None = None
        self.events = events
        self.dropped = False
        self.events_when_dropped: int | None = None  # how many events had been sent when it was finalized

    def reply(self, key, data: bytes) -> None:
        if self.dropped:
            raise RuntimeError("Dropped query")
        self.ok = data

    def reply_err(self, data: bytes) -> None:
        if self.dropped:
            raise RuntimeError("Dropped query")
        self.err = data

    def drop(self) -> None:
        if not self.dropped and self.events is not None:
            self.events_when_dropped = len(self.events.seen)
        self.dropped = True


class FakeSession:
    def __init__(self):
        self.queryables: dict[str, object] = {}

    def declare_queryable(self, key: str, callback):
        self.queryables[key] = callback
        return type("Queryable", (), {"undeclare": lambda _s: None})()


class Events:
    def __init__(self):
        self.seen: list[tuple[str, str, str]] = []
        self.details: list[dict] = []

    def accept(self, code, message, **details):
        self.seen.append(("accept", code, message))
        self.details.append(details)

    def reject(self, code, message, **details):
        self.seen.append(("reject", code, message))

    def fault(self, code, message, **details):
        self.seen.append(("fault", code, message))


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    return service_over(tmp_path_factory.mktemp("models"), ("curvvae", "pca"))


@pytest.fixture
def wired(served):
    session, events = FakeSession(), Events()
    metrics = ModelServerMetrics(CollectorRegistry())
    adapter = ModelServerAdapter(session, served, events, metrics, KEYS)
    yield session, events, metrics
    adapter.close()


def _ask(session, model: str, payload: bytes | None) -> FakeQuery:
    query = FakeQuery(KEYS.model_latent_search(model), payload)
    session.queryables[KEYS.model_latent_search_all](query)
    assert query.dropped
    return query


def _count(metrics, name, **labels) -> float:
    return metrics.registry.get_sample_value(name, labels) or 0.0


def test_the_latent_search_queryable_is_declared_on_its_key(wired):
    session, _, _ = wired
    assert KEYS.model_latent_search_all == "test/model/*/latent_search" and KEYS.model_latent_search_all in session.queryables


def test_a_search_is_answered_and_its_targets_counted(wired):
    session, events, metrics = wired
    q = _ask(session, "pca", LatentSearchRequest(tilt_deg=[30.0, 45.0], request_id="a").encode())
    reply = LatentSearchReply.decode(q.ok)
    assert q.err is None and reply.reached == [True, True] and reply.model == "pca" and reply.request_id == "a"
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="latent_search", outcome="ok") == 1
    assert _count(metrics, "curvvae_model_server_latent_search_targets_total", outcome="reached") == 2
    assert events.seen == []


def test_an_unreachable_target_is_counted_and_reported_as_an_event(wired):
    session, events, metrics = wired
    q = _ask(session, "curvvae", LatentSearchRequest(tilt_deg=[45.0, 170.0]).encode())
    assert LatentSearchReply.decode(q.ok).reached == [True, False]
    assert _count(metrics, "curvvae_model_server_latent_search_targets_total", outcome="unreachable") == 1
    (kind, code, message), = events.seen
    assert (kind, code) == ("accept", "tilt_unreachable") and "no latent for tilt(s) 170 deg" in message


@pytest.mark.parametrize("model, payload, code, words", [
    ("curvvae", b"\x93garbage", "bad_request", "LatentSearchRequest"),
    ("curvvae", None, "bad_request", "LatentSearchRequest"),
    ("curvvae", LatentSearchRequest(tilt_deg=[30.0], reference_latent=[0.0]).encode(), "bad_request",
     "reference_latent must be empty"),
    ("nope", LatentSearchRequest(tilt_deg=[30.0]).encode(), "unknown_model", "unknown model 'nope'"),
])
def test_bad_searches_get_reply_err_with_a_clear_message_and_are_counted(wired, model, payload, code, words):
    session, events, metrics = wired
    q = _ask(session, model, payload)
    err = ErrorReply.decode(q.err)
    assert q.ok is None and err.code == code and words in err.message
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="latent_search", outcome=code) == 1
    assert events.seen[-1][:2] == ("reject", code)


# --- trajectories


def _traj(session, model: str, payload: bytes | None, events: Events | None = None) -> FakeQuery:
    query = FakeQuery(KEYS.model_trajectory(model), payload, events)
    session.queryables[KEYS.model_trajectory_all](query)
    assert query.dropped  # every query is finalized, answered or refused
    return query


def test_one_latent_is_answered_with_the_services_reply_and_counted(wired, served):
    session, events, metrics = wired
    request = TrajectoryRequest(latents=[[0.0, -1.2, 0.1]], request_id="t1")
    for _ in range(2):  # the key parsed the first time, remembered the second
        q = _traj(session, "curvvae", request.encode())
        assert bytes(q.ok) == served.trajectory(request, "curvvae").encode()
    assert TrajectoryReply.decode(q.ok).request_id == "t1"
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="trajectory", outcome="ok") == 2
    assert _count(metrics, "curvvae_model_server_trajectories_total") == 2
    assert _count(metrics, "curvvae_model_server_request_seconds_count", endpoint="trajectory") == 2
    assert events.seen == []


def test_a_flagged_latent_is_counted_and_reported(wired, served):
    session, events, metrics = wired
    far = served.store.models["curvvae"].latent_max + 10.0
    for i in range(2):
        q = _traj(session, "curvvae", TrajectoryRequest(latents=far[None], request_id=f"far{i}").encode(), events)
        assert TrajectoryReply.decode(q.ok).flags == [["latent_outside_training_distribution",
                                                       "latent_outside_training_range"]]
        assert q.events_when_dropped == i  # the client had its answer before the event was sent
    assert [d["request_id"] for d in events.details] == ["far0", "far1"]
    assert events.seen[0][2] == events.seen[1][2] and "served 1 trajectories from curvvae" in events.seen[0][2]
    assert _count(metrics, "curvvae_model_server_flagged_latents_total",
                  flag="latent_outside_training_range") == 2


@pytest.mark.parametrize("payload, code, words", [
    (b"\x93garbage", "bad_request", "TrajectoryRequest"),
    (None, "bad_request", "TrajectoryRequest"),
    (TrajectoryRequest(latents=[[0.0, 1.0]]).encode(), "bad_request", "3 entries each"),
    (TrajectoryRequest(latents=[[0.0, 1.0, 2.0]], request_id="é").encode(), None, None),  # answered
])
def test_bad_requests_get_an_error_naming_the_problem_and_others_an_answer(wired, payload, code, words):
    session, events, metrics = wired
    _traj(session, "curvvae", TrajectoryRequest(latents=[[0.0, 0.0, 0.0]]).encode())  # the key is known now
    q = _traj(session, "curvvae", payload)
    if code is None:
        assert q.err is None and TrajectoryReply.decode(q.ok).request_id == "é"
        return
    err = ErrorReply.decode(q.err)
    assert q.ok is None and err.code == code and words in err.message
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="trajectory", outcome=code) == 1


def test_a_refusal_is_finalized_before_its_event_is_sent(wired):
    session, events, _ = wired
    q = _traj(session, "curvvae", b"\x93garbage", events)
    assert q.err is not None and q.events_when_dropped == 0 and events.seen[-1][:2] == ("reject", "bad_request")


def test_a_bug_in_answering_gets_an_internal_error_and_a_fault_event_and_the_server_keeps_serving(wired, served,
                                                                                                  monkeypatch):
    session, events, metrics = wired
    monkeypatch.setattr(served, "trajectory", lambda request, name: 1 / 0)
    q = _traj(session, "curvvae", TrajectoryRequest(latents=[[0.0, 0.0, 0.0]]).encode(), events)
    err = ErrorReply.decode(q.err)
    assert q.ok is None and err.code == "internal" and "ZeroDivisionError" in err.message
    assert q.events_when_dropped == 0 and events.seen[-1][:2] == ("fault", "internal_error")
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="trajectory", outcome="internal") == 1
    monkeypatch.undo()
    assert _traj(session, "curvvae", TrajectoryRequest(latents=[[0.0, 0.0, 0.0]]).encode()).ok is not None


def test_a_bug_in_the_accounting_after_an_answer_leaves_the_answer_alone(wired, monkeypatch, caplog):
    session, events, metrics = wired
    monkeypatch.setattr(ModelServerAdapter, "_count_served", lambda self, reply: 1 / 0)
    q = _traj(session, "curvvae", TrajectoryRequest(latents=[[0.0, 0.0, 0.0]]).encode(), events)
    assert q.err is None and TrajectoryReply.decode(q.ok).poses.shape == (1, 64, 7)
    assert "its accounting failed" in caplog.text and events.seen == []
    assert _count(metrics, "curvvae_model_server_requests_total", endpoint="trajectory", outcome="ok") == 1
