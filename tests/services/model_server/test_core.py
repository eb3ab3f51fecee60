"""The model server's logic without Zenoh: store, trajectory answers, flags, refusals."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import curvvae
from curvvae_proto.messages import TrajectoryReply, TrajectoryRequest
from services.model_server.core import (FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_RANGE, ModelService, ModelStore,
                                        RequestError, ServiceConfig)

DEFAULTS = Path(curvvae.__file__).parent / "default_models"


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    for name in ("curvvae", "pca"):
        shutil.copytree(DEFAULTS / name, root / name)
    store = ModelStore(root)
    assert store.reload().loaded == ["curvvae", "pca"]
    return ModelService(store, ServiceConfig(default_model="curvvae"))


def test_replies_are_valid_messages_that_survive_the_strict_decoder(service):
    mean = service.store.models["curvvae"].latent_mean
    req = TrajectoryRequest(latents=np.stack([mean, mean + 0.1]), n_waypoints=17, duration_s=3.0, request_id="r1")
    reply = service.trajectory(req)
    back = TrajectoryReply.decode(reply.encode())  # the reply is built unchecked: the decoder is the judge
    assert back == reply and back.poses.shape == (2, 17, 7) and back.t_s[-1] == pytest.approx(3.0)
    assert back.request_id == "r1" and back.flags == [[], []]
    assert np.allclose(np.linalg.norm(back.poses[..., 3:7], axis=-1), 1.0)


def test_far_latents_are_flagged_and_near_ones_are_not(service):
    s = service.store.models["curvvae"]
    far = s.latent_max + 10.0
    reply = service.trajectory(TrajectoryRequest(latents=np.stack([s.latent_mean, far])))
    assert reply.flags[0] == []
    assert set(reply.flags[1]) == {FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_RANGE}
    assert reply.latent_mahalanobis[1] > service.config.ood_mahalanobis > reply.latent_mahalanobis[0]


@pytest.mark.parametrize("latents, model, code, words", [
    ([[0.0, 1.0]], "", "bad_request", "3 entries each"),
    ([[0.0, 1.0, 2.0]], "nope", "unknown_model", "unknown model 'nope'; served: curvvae, pca"),
])
def test_bad_requests_raise_request_errors_naming_the_problem(service, latents, model, code, words):
    with pytest.raises(RequestError, match=words) as e:
        service.trajectory(TrajectoryRequest(latents=np.array(latents)), model)
    assert e.value.code == code


def test_pca_and_vae_answer_through_the_same_path(service):
    reply = service.trajectory(TrajectoryRequest(latents=np.zeros((1, 3))), "pca")
    assert TrajectoryReply.decode(reply.encode()).poses.shape == (1, 64, 7)
