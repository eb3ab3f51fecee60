"""The console's Zenoh-free core: who may ask, what a body may say, the latent box, the previews shown."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.console.core import BOX_STDS, ModelView, PreviewBook, RequestError, check_request_origin, json_body

DEFAULTS = Path(__file__).resolve().parents[3] / "curvvae" / "default_models"


@pytest.mark.parametrize("host, origin", [
    ("127.0.0.1:8470", None), ("localhost:8470", "http://localhost:8470"), ("[::1]:8470", "http://[::1]:8470"),
    ("127.0.0.1:8470", "http://127.0.0.1:8470"), ("console.lab:8470", None),
])
def test_loopback_and_allowed_hosts_may_ask(host, origin):
    check_request_origin(host, origin, allowed_hosts=("console.lab",))


@pytest.mark.parametrize("host, origin, words", [
    (None, None, "no Host header"),
    ("attacker.example:8470", None, "neither a loopback address nor in the console's allowed_hosts"),
    ("127.0.0.1.attacker.example", None, "neither a loopback address"),
    ("127.0.0.1:8470", "http://attacker.example", "is not this console"),
    ("127.0.0.1:8470", "http://127.0.0.1:9999", "is not this console"),
    ("127.0.0.1:8470", "null", "Origin 'null'"),
])
def test_other_hosts_and_sites_are_refused(host, origin, words):
    with pytest.raises(RequestError) as e:
        check_request_origin(host, origin)
    assert e.value.status == 403 and words in e.value.message


def test_a_body_must_be_a_json_object_with_known_fields():
    fields = {"model": True, "latent": True, "fastest": False}
    assert json_body(b'{"model": "m", "latent": [1]}', "application/json; charset=utf-8", fields) == \
        {"model": "m", "latent": [1]}
    cases = [(b"{}", "text/plain", 415, "Content-Type application/json"),
             (b"{}", None, 415, "no Content-Type"),
             (b'{"model": "m"}', "application/json", 400, "missing field(s) 'latent'"),
             (b'{"model": "m", "latent": [], "x": 1}', "application/json", 400, "unknown field(s) 'x'"),
             (b'{"model": "m", "latent": [Infinity]}', "application/json", 400, "Infinity is not allowed"),
             (b"\xff", "application/json", 400, "not UTF-8"),
             (b"[]", "application/json", 400, "expected a JSON object"),
             (b" " * 70000, "application/json", 413, "exceeds")]
    for raw, kind, status, words in cases:
        with pytest.raises(RequestError) as e:
            json_body(raw, kind, fields)
        assert e.value.status == status and words in e.value.message, (raw[:20], e.value.message)


def _view(name: str) -> ModelView:
    meta = json.loads((DEFAULTS / name / "model.json").read_text())
    entry = {"name": name, "family": meta["family"], "latent_dim": 3, "default": False, "source": "x",
             "latent_stats": meta["latent_stats"].get("source", "training")}
    return ModelView.from_info(entry, {**meta, "out_of_distribution": {"mahalanobis_limit": 5.0}})


@pytest.mark.parametrize("name", ["curvvae", "betavae", "pca", "banana-authors"])
def test_the_latent_box_spans_three_sigma_and_every_stored_tilt_latent(name):
    view = _view(name)
    stats = json.loads((DEFAULTS / name / "model.json").read_text())["latent_stats"]
    mean, std = np.asarray(stats["mean"]), np.asarray(stats["std"])
    assert np.all(np.asarray(view.lo) <= mean - BOX_STDS * std + 1e-3)
    assert np.all(np.asarray(view.hi) >= mean + BOX_STDS * std - 1e-3)
    for z in view.tilt_latents.values():
        assert np.all(np.asarray(view.lo) <= np.asarray(z) + 1e-3) and np.all(np.asarray(z) <= np.asarray(view.hi) + 1e-3)


def test_execute_must_name_a_preview_of_exactly_its_latent_model_weights_and_timing():
    book = PreviewBook(size=2)
    z = np.array([0.1, -0.2, 0.3])
    pid = book.issue("curvvae", z, "w1", None, False)
    book.check(pid, "curvvae", z.copy(), "w1", None, False)  # the same: fine
    cases = [(pid, "curvvae", z + 1e-12, "w1", None, False, "a stale page?"),
             (pid, "betavae", z, "w1", None, False, "a stale page?"),
             (pid, "curvvae", z, "w1", 3.0, False, "duration_s"),
             (pid, "curvvae", z, "w2", None, False, "reloaded with other weights"),
             (pid, "curvvae", z, None, None, False, "no longer served"),
             ("p404", "curvvae", z, "w1", None, False, "not one this console showed")]
    for args in cases:
        with pytest.raises(RequestError) as e:
            book.check(*args[:6])
        assert e.value.status == 409 and args[6] in e.value.message and "nothing moved" in e.value.message
    book.issue("curvvae", z, "w1")
    book.issue("curvvae", z, "w1")  # the oldest is forgotten (size 2)
    with pytest.raises(RequestError, match="not one this console showed"):
        book.check(pid, "curvvae", z, "w1")
