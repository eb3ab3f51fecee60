"""The console's JSON API against a running stack: bad input gets a 4xx naming what was wrong, nothing that
moves the arm answers a GET, a stale page's latent is refused, a read-only console refuses to move anything,
and requests naming another host (DNS rebinding) or another site are refused.

Scenario: the package's private stack (conftest.py): the four services, an operator console and an
observer console. The arm's joint angles are watched on robot/state; every refused request must leave
them where they were (within 1e-4 rad).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

CURVVAE = json.loads((__import__("pathlib").Path(__file__).resolve().parents[3] / "curvvae" / "default_models"
                      / "curvvae" / "model.json").read_text())
Z30 = CURVVAE["tilt_latents"]["30"]


def _still(cs, q_before: np.ndarray) -> None:
    time.sleep(0.5)  # anything that were to move would have started by now
    assert np.abs(cs.arm.q - q_before).max() <= 1e-4


def test_models_carry_their_latent_box_and_tilts(console_stack):
    status, body = console_stack.operator.get("/api/models")
    assert status == 200
    models = {m["name"]: m for m in body["models"]}
    m = models["curvvae"]
    stats = CURVVAE["latent_stats"]
    assert m["latent_dim"] == 3 and m["latent_stats"] == "training"
    for i in range(3):
        assert m["lo"][i] <= stats["mean"][i] - 3 * stats["std"][i] + 1e-3
        assert m["hi"][i] >= stats["mean"][i] + 3 * stats["std"][i] - 1e-3
        assert all(m["lo"][i] <= z[i] <= m["hi"][i] for z in m["tilt_latents"].values())
    assert models["banana-authors"]["lo"] == [-3.0, -3.0, -3.0]  # the prior N(0, I): latent_search's box


def test_preview_shows_path_fork_ood_and_the_dry_run_verdict(console_stack):
    status, p = console_stack.operator.post("/api/preview", {"model": "curvvae", "latent": Z30})
    assert status == 200, p
    assert p["verdict"]["planned"] and p["verdict"]["duration_s"] > 6.0 and p["verdict"]["peak_joint_speed_rad_s"] > 0
    assert abs(p["start"]["tilt_deg"] - 30.0) < 1.5  # the stored 30-degree latent
    assert len(p["tip_mm"]) == 3 and len(p["tip_mm"][0]) == len(p["t_s"]) == 64
    assert p["glyph_mm"] and not p["ood"]["outside"] and p["ood"]["limit"] == 5.0
    status, far = console_stack.operator.post("/api/preview", {"model": "curvvae", "latent": [40, -40, 40]})
    assert status == 200, far
    assert far["ood"]["outside"] and not far["verdict"]["planned"]
    assert far["verdict"]["code"] == "latent_out_of_distribution" and "Mahalanobis" in far["verdict"]["message"]


@pytest.mark.parametrize("body, status, words", [
    ({"model": "curvvae"}, 400, "missing field(s) 'latent'"),
    ({"model": "curvvae", "latent": [0, 1]}, 400, "latent: expected 3 numbers"),
    ({"model": "curvvae", "latent": [0, "x", 1]}, 400, "latent[1]: expected a finite number"),
    ({"model": "curvvae", "latent": [0, 0, 0], "speed": 2}, 400, "unknown field(s) 'speed'"),
    ({"model": "nosuch", "latent": [0, 0, 0]}, 404, "model 'nosuch' is not served"),
    ({"model": "a/b", "latent": [0, 0, 0]}, 400, "model: expected one key chunk"),
    ({"model": "curvvae", "latent": [0, 0, 0], "fastest": True, "duration_s": 3}, 400, "fastest and duration_s"),
    ({"model": "curvvae", "latent": [0, 0, 0], "duration_s": -1}, 400, "duration_s: expected a number in"),
])
def test_bad_preview_requests_name_what_was_wrong(console_stack, body, status, words):
    got, answer = console_stack.operator.post("/api/preview", body)
    assert got == status and words in answer["error"], answer


def test_bodies_must_be_json_objects(console_stack):
    http = console_stack.operator
    status, answer = http.post("/api/preview", raw=b"model=curvvae", content_type="application/x-www-form-urlencoded")
    assert status == 415 and "application/json" in answer["error"]
    status, answer = http.post("/api/preview", raw=b'{"model": "curvvae", "latent": [NaN, 0, 0]}')
    assert status == 400 and "NaN is not allowed" in answer["error"]
    status, answer = http.post("/api/preview", raw=b"[1, 2, 3]")
    assert status == 400 and "expected a JSON object" in answer["error"]
    status, answer = http.post("/api/hold", raw=b"{", content_type="application/json")
    assert status == 400 and "not JSON" in answer["error"]


def test_nothing_that_moves_the_arm_answers_a_get(console_stack):
    cs = console_stack
    q = cs.arm.q.copy()
    for path in ("/api/execute", "/api/hold", "/api/execute?model=curvvae&latent=" + ",".join(map(str, Z30))):
        status, answer = cs.operator.get(path)
        assert status == 405 and "nothing that moves the arm answers a GET" in answer["error"], (path, answer)
    _still(cs, q)


def test_execute_refuses_a_latent_the_page_does_not_show(console_stack):
    cs = console_stack
    _, p = cs.operator.post("/api/preview", {"model": "curvvae", "latent": Z30})
    q = cs.arm.q.copy()
    moved = [z + 0.05 for z in Z30]
    cases = [({"preview_id": p["id"], "model": "curvvae", "latent": moved}, "a stale page?"),
             ({"preview_id": "p999999", "model": "curvvae", "latent": Z30}, "not one this console showed"),
             ({"preview_id": p["id"], "model": "curvvae", "latent": Z30, "fastest": True}, "fastest"),
             ({"preview_id": p["id"], "model": "betavae", "latent": Z30}, "a stale page?")]
    for body, words in cases:
        status, answer = cs.operator.post("/api/execute", body)
        assert status == 409 and words in answer["error"] and "nothing moved" in answer["error"], answer
    status, answer = cs.operator.post("/api/execute", {"model": "curvvae", "latent": Z30})
    assert status == 400 and "preview_id" in answer["error"]
    _still(cs, q)


def test_an_observer_console_refuses_to_move_anything(console_stack):
    cs = console_stack
    status, config = cs.observer.get("/api/config")
    assert status == 200 and config["read_only"] and config["role"] == "observer"
    status, p = cs.observer.post("/api/preview", {"model": "curvvae", "latent": Z30})
    assert status == 200 and p["verdict"]["planned"]  # it may look
    q = cs.arm.q.copy()
    status, answer = cs.observer.post("/api/execute", {"preview_id": p["id"], "model": "curvvae", "latent": Z30})
    assert status == 403 and "read-only" in answer["error"] and "nothing moved" in answer["error"]
    status, answer = cs.observer.post("/api/hold", {})
    assert status == 403 and "read-only" in answer["error"]
    _still(cs, q)


@pytest.mark.parametrize("headers, words", [
    ({"Host": "attacker.example:8470"}, "neither a loopback address"),
    ({"Origin": "http://attacker.example"}, "is not this console"),
    ({"Origin": "null"}, "Origin 'null'"),
])
def test_requests_from_other_sites_are_refused(console_stack, headers, words):
    cs = console_stack
    _, p = cs.operator.post("/api/preview", {"model": "curvvae", "latent": Z30})
    q = cs.arm.q.copy()
    status, answer = cs.operator.post("/api/execute", {"preview_id": p["id"], "model": "curvvae", "latent": Z30},
                                      headers=headers)
    assert status == 403 and words in answer["error"], answer
    _still(cs, q)


def test_latent_search_finds_the_tilt_asked_for(console_stack):
    status, r = console_stack.operator.post("/api/latent_search", {"model": "curvvae", "tilt_deg": [45]})
    assert status == 200, r
    hit = r["results"][0]
    assert hit["reached"] and abs(hit["tilt_deg"] - 45) <= 1.0 and len(hit["latent"]) == 3
    status, r = console_stack.operator.post("/api/latent_search", {"model": "curvvae", "tilt_deg": [200]})
    assert status == 400 and "tilt_deg" in r["error"]


def test_bad_feasibility_requests_name_what_was_wrong(console_stack):
    http = console_stack.operator
    status, r = http.post("/api/feasibility", {"model": "curvvae", "latent": Z30, "axes": [1, 1]})
    assert status == 400 and "two different latents" in r["error"]
    status, r = http.post("/api/feasibility", {"model": "curvvae", "latent": Z30, "axes": [0, 3]})
    assert status == 400 and "axes: expected two latent indices from 0 to 2" in r["error"]
    status, r = http.post("/api/feasibility", {"model": "curvvae", "latent": Z30, "axes": [0, 1], "n": 500})
    assert status == 400 and "n: expected a whole number from 2 to 81" in r["error"]
