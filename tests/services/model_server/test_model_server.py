"""The model server as its own process, queried the way an outside client would.

Scenario: copy the shipped default artifacts to a temp folder, start
`python -m services.model_server.main` on a free loopback port (mesh and
multicast off), and talk to it from a Zenoh session in this process: good and
bad requests, latent searches for a start tilt, info and list, hot reload of a
changed and of a broken artifact, SIGTERM shutdown, and the liveliness token
after a SIGKILL.
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

import curvvae
from curvvae.fork import start_tilt_deg
from curvvae_proto.keys import KEYS
from curvvae_proto.messages import (ErrorReply, LatentSearchReply, LatentSearchRequest, ModelInfo, ModelList,
                                    TrajectoryReply, TrajectoryRequest)
from services.runtime.session import open_session
from tests.services.runtime.helpers import free_port, isolated_flags, isolated_settings, spawn, wait_until

DEFAULTS = Path(curvvae.__file__).parent / "default_models"


class Server:
    def __init__(self, models: Path):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.proc = spawn("services.model_server.main", *isolated_flags(listen=[self.endpoint]),
                          "--models-dir", str(models), "--reload-interval-s", "0.1", "--log-level", "info")


def _copy_defaults(root: Path) -> Path:
    out = root / "models"
    for name in ("curvvae", "betavae", "pca", "banana-authors"):
        shutil.copytree(DEFAULTS / name, out / name)
    return out


@contextlib.contextmanager
def _running(models: Path):
    srv = Server(models)
    try:
        yield srv
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
        srv.proc.wait(timeout=10)


@contextlib.contextmanager
def _connected(srv: Server):
    with open_session(isolated_settings("test_client", connect=[srv.endpoint])) as session:
        wait_until(lambda: _alive(session), timeout_s=30)
        yield session


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """One server for the tests that only query it."""
    with _running(_copy_defaults(tmp_path_factory.mktemp("shared"))) as srv, _connected(srv) as session:
        yield session


@pytest.fixture
def models(tmp_path):
    return _copy_defaults(tmp_path)


@pytest.fixture
def server(models):
    """A server of its own, for tests that change its models or stop it."""
    with _running(models) as srv:
        yield srv


@pytest.fixture
def own_client(server):
    with _connected(server) as session:
        yield session


def _alive(session) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(KEYS.alive("model_server"), timeout=0.5))


def _get(session, key: str, payload: bytes = b""):
    replies = list(session.get(key, payload=payload, timeout=10))
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    return replies[0]


def _ok(session, key, payload=b"") -> bytes:
    r = _get(session, key, payload)
    assert r.ok is not None, ErrorReply.decode(r.err.payload.to_bytes())
    return r.ok.payload.to_bytes()


def _err(session, key, payload=b"") -> ErrorReply:
    r = _get(session, key, payload)
    assert r.err is not None, "expected an error reply"
    return ErrorReply.decode(r.err.payload.to_bytes())


def _raw_request(latents, n=64, duration=6.4) -> bytes:
    """A TrajectoryRequest on the wire, built by hand so it can carry what the codec refuses to build."""
    a = np.asarray(latents, dtype="<f8")
    return msgpack.packb({"schema_version": 1, "latents": {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()},
                          "model": "", "n_waypoints": n, "duration_s": duration, "request_id": "x"})


def test_serves_metric_trajectories_for_one_latent_and_for_a_batch(client):
    one = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("curvvae"),
                                     TrajectoryRequest(latents=np.array([[0.0, -1.2, 0.1]])).encode()))
    assert one.poses.shape == (1, 64, 7) and one.t_s[-1] == pytest.approx(6.4)
    assert np.allclose(np.linalg.norm(one.poses[..., 3:], axis=-1), 1.0)
    assert np.abs(one.poses[..., :3]).max() < 0.2  # metres, near the food: not normalised units
    batch = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("pca"), TrajectoryRequest(
        latents=np.zeros((5, 3)), n_waypoints=128, duration_s=3.0, request_id="b").encode()))
    assert batch.poses.shape == (5, 128, 7) and batch.request_id == "b" and batch.t_s[-1] == pytest.approx(3.0)
    far = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("curvvae"),
                                     TrajectoryRequest(latents=np.array([[40.0, 0.0, 0.0]])).encode()))
    assert "latent_outside_training_distribution" in far.flags[0]
    # the authors' model has prior latent statistics: the paper's farthest latent passes, |z| = 6 is flagged
    for z, flags in (((0.0, -3.4, -3.1), []), ((0.0, 0.0, 6.0), ["latent_outside_prior_distribution"])):
        reply = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("banana-authors"),
                                           TrajectoryRequest(latents=np.array([z])).encode()))
        assert reply.flags == [flags] and reply.latent_mahalanobis[0] == pytest.approx(np.linalg.norm(z))


@pytest.mark.parametrize("payload,code,words", [
    (_raw_request([[0.0, float("nan"), 0.0]]), "bad_request", "finite"),
    (_raw_request([[0.0, 1.0]]), "bad_request", "3 entries"),
    (_raw_request([[0.0, 1.0, 2.0]], n=1), "bad_request", "n_waypoints"),
    (_raw_request([[0.0, 1.0, 2.0]], n=5000), "bad_request", "n_waypoints"),
    (b"\x93garbage", "bad_request", "TrajectoryRequest"),
    (b"", "bad_request", "TrajectoryRequest"),
])
def test_bad_requests_get_a_clear_error_and_the_server_keeps_serving(client, payload, code, words):
    err = _err(client, KEYS.model_trajectory("curvvae"), payload)
    assert err.code == code and words in err.message
    assert TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("curvvae"),
                                      TrajectoryRequest(latents=np.zeros((1, 3))).encode())).poses.shape == (1, 64, 7)


def test_unknown_model_is_named_in_the_error(client):
    err = _err(client, KEYS.model_trajectory("nope"), TrajectoryRequest(latents=np.zeros((1, 3))).encode())
    assert err.code == "unknown_model" and "'nope'" in err.message and "curvvae" in err.message


def test_latent_search_finds_latents_for_target_tilts_and_says_which_it_cannot_reach(client):
    reply = LatentSearchReply.decode(_ok(client, KEYS.model_latent_search("curvvae"), LatentSearchRequest(
        tilt_deg=[30.0, 45.0, 60.0, 170.0], request_id="tilts").encode()))
    assert reply.model == "curvvae" and reply.request_id == "tilts" and reply.reached == [True, True, True, False]
    assert np.abs(reply.tilt_deg[:3] - [30.0, 45.0, 60.0]).max() <= 1.0 and reply.latents.shape == (4, 3)
    assert "tilt 170 deg is not reachable" in reply.notes[3]
    # what it found is what the trajectory endpoint then serves: the start tilts match
    traj = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("curvvae"),
                                      TrajectoryRequest(latents=reply.latents[:3]).encode()))
    assert [start_tilt_deg(p) for p in traj.poses] == pytest.approx([30.0, 45.0, 60.0], abs=1.0)


def test_a_bad_latent_search_gets_a_clear_error(client):
    err = _err(client, KEYS.model_latent_search("pca"), msgpack.packb({"schema_version": 1, "tilt_deg": [200.0]}))
    assert err.code == "bad_request" and "LatentSearchRequest.tilt_deg: expected values in [0, 180]" in err.message
    err = _err(client, KEYS.model_latent_search("nope"), LatentSearchRequest(tilt_deg=[30.0]).encode())
    assert err.code == "unknown_model" and "'nope'" in err.message


def test_info_and_list_describe_the_served_models(client):
    listed = ModelList.decode(_ok(client, KEYS.model_list)).models
    assert {m["name"] for m in listed} == {"curvvae", "betavae", "pca", "banana-authors"}
    assert [m["name"] for m in listed if m["default"]] == ["curvvae"]
    rows = {m["name"]: m for m in listed}
    assert rows["banana-authors"]["latent_stats"] == "prior" and "IROS2022CurvVAE" in rows["banana-authors"]["source"]
    assert rows["pca"]["latent_stats"] == "training" and rows["pca"]["source"].startswith("trained on")
    provenance = ModelInfo.decode(_ok(client, KEYS.model_info("banana-authors"))).info["provenance"]
    assert provenance["source"]["sha256"] == provenance["source"]["published_sha256"]
    info = ModelInfo.decode(_ok(client, KEYS.model_info("curvvae"))).info
    assert info["family"] == "curvvae" and info["architecture"]["hidden"] == [1000]
    assert len(info["normalisation"]["mean"]) == 7 and "test_rmse" in info["metrics"]
    assert len(info["latent_stats"]["mean"]) == 3


def test_hot_reload_swaps_a_changed_artifact_and_keeps_the_old_one_when_the_new_is_broken(own_client, models):
    client = own_client
    events = []
    sub = client.declare_subscriber(KEYS.events("model_server"), lambda s: events.append(s.payload.to_bytes()))
    try:
        # a changed artifact: "curvvae" now holds the beta-VAE, swapped in by rename as artifact.save does
        staged = models / ".staged"
        shutil.copytree(DEFAULTS / "betavae", staged)
        shutil.rmtree(models / "curvvae")
        staged.rename(models / "curvvae")
        wait_until(lambda: ModelInfo.decode(_ok(client, KEYS.model_info("curvvae"))).info["family"] == "betavae",
                   timeout_s=10)
        # a broken new file: pca's weights truncated; the old pca keeps serving, an error event says why
        weights = models / "pca" / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:100])
        from curvvae_proto.messages import Event
        wait_until(lambda: any(Event.decode(e).code == "model_load_failed" for e in events), timeout_s=10)
        reply = TrajectoryReply.decode(_ok(client, KEYS.model_trajectory("pca"),
                                           TrajectoryRequest(latents=np.zeros((1, 3))).encode()))
        assert reply.poses.shape == (1, 64, 7)
    finally:
        sub.undeclare()


def test_sigterm_stops_it_within_two_seconds(server, own_client):
    server.proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    assert server.proc.wait(timeout=5) == 0
    assert time.monotonic() - t0 < 2.0


def test_liveliness_token_disappears_after_sigkill(server, own_client):
    client = own_client
    assert _alive(client)
    server.proc.kill()
    server.proc.wait(timeout=5)
    wait_until(lambda: not _alive(client), timeout_s=15)


def test_start_up_fails_clearly_without_any_model(tmp_path):
    proc = spawn("services.model_server.main", *isolated_flags(listen=[f"tcp/127.0.0.1:{free_port()}"]),
                 "--models-dir", str(tmp_path))
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1 and "no model to serve" in err
