"""The planner's out-of-distribution refusal, worded for the distribution the model server measured to; what
the planner's processes import."""

import subprocess
import sys

import numpy as np

from curvvae_proto.messages import (FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_PRIOR, FLAG_OUTSIDE_RANGE,
                                    LatentCommand, TrajectoryReply)
from services.planner.adapter import out_of_distribution


def _reply(model: str, flags: list[str], distance: float) -> TrajectoryReply:
    return TrajectoryReply(model=model, t_s=[0.0, 1.0], poses=np.tile([0, 0, 0, 1.0, 0, 0, 0], (1, 2, 1)),
                           pose_names=("x_m", "y_m", "z_m", "qw", "qx", "qy", "qz"), flags=[flags],
                           latent_mahalanobis=[distance])


def test_a_latent_far_from_the_training_latents_is_refused_naming_them_and_the_limit():
    r = out_of_distribution(LatentCommand(latent=[40.0, -40.0, 40.0]),
                            _reply("curvvae", [FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_RANGE], 61.3))
    assert r.code == "latent_out_of_distribution" and r.details["limit"] == "ood_mahalanobis"
    assert "61.3 Mahalanobis units from model 'curvvae''s training latents" in r.message
    assert "limit ood_mahalanobis" in r.message and "allow_out_of_distribution" in r.message


def test_a_latent_far_from_the_prior_is_refused_naming_the_prior():
    r = out_of_distribution(LatentCommand(latent=[0.0, 0.0, 6.0]), _reply("banana-authors", [FLAG_OUTSIDE_PRIOR], 6.0))
    assert r.code == "latent_out_of_distribution" and r.details == {
        "mahalanobis": 6.0, "flags": [FLAG_OUTSIDE_PRIOR], "limit": "ood_prior_mahalanobis"}
    assert "6.0 Mahalanobis units from the prior N(0, I) of model 'banana-authors'" in r.message
    assert "training latents are not published" in r.message and "limit ood_prior_mahalanobis" in r.message


def test_unflagged_and_range_only_latents_are_not_refused_here():
    assert out_of_distribution(LatentCommand(latent=[0.0, -3.4, -3.1]), _reply("banana-authors", [], 4.6)) is None
    assert out_of_distribution(LatentCommand(latent=[1.0, 2.0, 3.0]), _reply("curvvae", [FLAG_OUTSIDE_RANGE], 2.0)) is None


def test_the_planner_process_does_not_import_torch():
    # it plans decoded poses: the model server is the only service that needs torch (seconds of start and
    # hundreds of MB per process, the feasibility map's worker processes included)
    code = "import sys, services.planner.main, services.planner.feasibility; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr
