"""The model server's queryables without a network: a fake session hands queries to the adapter's callbacks.

Scenario: the adapter declares its queryables on a recording session; latent-search queries (good, with an
unreachable target, undecodable, for an unknown model) are answered with a reply or a reply_err, counted
by endpoint and outcome, and unreachable targets are counted and reported as an event.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry

import curvvae
from curvvae_proto.keys import Keys
from curvvae_proto.messages import ErrorReply, LatentSearchReply, LatentSearchRequest
from services.model_server.adapter import ModelServerAdapter
from services.model_server.core import ModelService, ModelStore, ServiceConfig
from services.model_server.metrics import ModelServerMetrics

DEFAULTS = Path(curvvae.__file__).parent / "default_models"
KEYS = Keys(prefix="test")


class FakeQuery:
    def __init__(self, key: str, payload: bytes | None):
        self.key_expr = key
        self.payload = None if payload is None else type("Payload", (), {"to_bytes": lambda _s: payload})()
        self.ok: bytes | None = None
        self.err: bytes | None = None

    def reply(self, key, data: bytes) -> None:
        self.ok = data

    def reply_err(self, data: bytes) -> None:
        self.err = data


class FakeSession:
    def __init__(self):
        self.queryables: dict[str, object] = {}

    def declare_queryable(self, key: str, callback):
        self.queryables[key] = callback
        return type("Queryable", (), {"undeclare": lambda _s: None})()


class Events:
    def __init__(self):
        self.seen: list[tuple[str, str, str]] = []

    def accept(self, code, message, **details):
        self.seen.append(("accept", code, message))

    def reject(self, code, message, **details):
        self.seen.append(("reject", code, message))

    def fault(self, code, message, **details):
        self.seen.append(("fault", code, message))


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    for name in ("curvvae", "pca"):
        shutil.copytree(DEFAULTS / name, root / name)
    store = ModelStore(root)
    store.reload()
    return ModelService(store, ServiceConfig(default_model="curvvae"))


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
    return query


def _count(metrics, name, **labels) -> float:
    return metrics.registry.get_sample_value(name, labels) or 0.0


def test_the_latent_search_queryable_is_declared_on_its_key(wired):
    session, _, _ = wired
    assert KEYS.model_latent_search_all == "test/model/*/latent_search" and KEYS.model_latent_search_all in session.queryables


def test_a_search_is_answered_and_its_targets_counted(wired):
    session, events, metrics = wired
    q = _ask(session, "pca", LatentSearchRequest(tilt_deg=[30.0, 60.0], request_id="a").encode())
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
