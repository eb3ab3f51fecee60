"""The feasibility map without Zenoh: the slice's cells, their verdicts against Planner.plan, and the cache.

The model server's core (services.model_server.core.ModelService, the shipped models) decodes the
slice exactly as the model server process does; the map judges it with a real Planner, in its own
thread (workers=0) or in worker processes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import curvvae
from curvvae.robot import HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from curvvae_proto.messages import FeasibilityReply, FeasibilityRequest, LatentCommand, TrajectoryRequest
from curvvae.fork import start_tilt_deg
from services.model_server.core import ModelService, ModelStore
from services.planner.adapter import out_of_distribution
from services.planner.config import PlannerSettings
from services.planner.core import PlanError, Planner
from services.planner.feasibility import VERDICT_CODES, FeasibilityMap, slice_latents

DEFAULTS = Path(curvvae.__file__).parent / "default_models"
HOME = np.array(HOME_Q_RAD)


@pytest.fixture(scope="module")
def service():
    store = ModelStore(DEFAULTS)
    store.reload()
    return ModelService(store)


@pytest.fixture(scope="module")
def planner():
    s = PlannerSettings()
    return Planner(Kinematics(s.robot.mount()), s.planner_config())


def _decode(service, request: FeasibilityRequest):
    _, _, z = slice_latents(request)
    return service.trajectory(TrajectoryRequest(latents=z, model=request.model or "curvvae", n_waypoints=64,
                                                duration_s=request.duration_s or 6.4))


# a slice over latents 1 and 2 of the shipped CurvVAE wide enough to hold refused cells (out of distribution)
WIDE = FeasibilityRequest(latent=[0.1, 0.0, 0.0], axes=[1, 2], lo=[-4.0, -3.5], hi=[3.0, 2.5], n=6, model="curvvae")


def test_the_slice_is_row_major_with_y_outer():
    r = FeasibilityRequest(latent=[7.0, 8.0, 9.0], axes=[2, 0], lo=[-1.0, 10.0], hi=[1.0, 12.0], n=3)
    x, y, z = slice_latents(r)
    assert x.tolist() == [-1.0, 0.0, 1.0] and y.tolist() == [10.0, 11.0, 12.0]
    assert z.shape == (9, 3)
    assert z[1 * 3 + 2].tolist() == [11.0, 8.0, 1.0]  # [iy=1][ix=2]: latent[0] = y[1], latent[2] = x[2]
    assert (z[:, 1] == 8.0).all()


def test_every_cell_is_the_planners_verdict_for_its_latent(service, planner):
    reply = _decode(service, WIDE)
    m = FeasibilityMap(planner, workers=0)
    out = m.judge(WIDE, reply, HOME)
    assert isinstance(FeasibilityReply.decode(out.encode()), FeasibilityReply)
    assert out.verdict_codes[:len(VERDICT_CODES)] == list(VERDICT_CODES) and not out.cached
    _, _, z = slice_latents(WIDE)
    seen = set()
    for k in range(WIDE.n ** 2):
        iy, ix = divmod(k, WIDE.n)
        code = out.verdict_codes[out.verdict[iy][ix]]
        # what the dry run does for this one latent (adapter.PlannerAdapter._plan): the OOD refusal, then the plan
        one = service.trajectory(TrajectoryRequest(latents=z[k:k + 1], model="curvvae", n_waypoints=64,
                                                   duration_s=6.4))
        refused = out_of_distribution(LatentCommand(latent=z[k]), one)
        if refused is not None:
            want, duration = refused.code, 0.0
        else:
            try:
                plan = planner.plan(one.poses[0], one.t_s, HOME)
                want, duration = "planned", plan.report.duration_s
            except PlanError as e:
                want, duration = e.code, 0.0
        assert code == want, f"cell [{iy}][{ix}] latent {z[k].tolist()}"
        assert out.duration_s[iy, ix] == pytest.approx(duration, rel=1e-12)
        assert out.tilt_deg[iy, ix] == pytest.approx(start_tilt_deg(one.poses[0]), abs=1e-9)
        assert out.latent_mahalanobis[iy, ix] == pytest.approx(one.latent_mahalanobis[0])
        seen.add(code)
    assert {"planned", "latent_out_of_distribution"} <= seen


def test_worker_processes_give_the_same_map(service, planner):
    reply = _decode(service, WIDE)
    local = FeasibilityMap(planner, workers=0).judge(WIDE, reply, HOME)
    pool = FeasibilityMap(planner, workers=2, cells_per_task=5)
    try:
        remote = pool.judge(WIDE, reply, HOME)
    finally:
        pool.close()
    assert remote.verdict == local.verdict and remote.verdict_codes == local.verdict_codes
    assert np.array_equal(remote.duration_s, local.duration_s) and np.array_equal(remote.tilt_deg, local.tilt_deg)


def test_allow_out_of_distribution_plans_flagged_cells(service, planner):
    reply = _decode(service, WIDE)
    strict = FeasibilityMap(planner, workers=0).judge(WIDE, reply, HOME)
    lax = FeasibilityMap(planner, workers=0, allow_out_of_distribution=True).judge(WIDE, reply, HOME)
    ood = strict.verdict_codes.index("latent_out_of_distribution")
    flagged = np.asarray(strict.verdict) == ood
    assert flagged.any() and not (np.asarray(lax.verdict) == ood).any()
    assert (np.asarray(lax.verdict)[~flagged] == np.asarray(strict.verdict)[~flagged]).all()


SMALL = FeasibilityRequest(latent=[0.1, 0.0, -0.15], axes=[0, 2], lo=[-0.5, -0.8], hi=[0.6, 0.5], n=3)


def test_the_cache_returns_the_same_map_for_the_same_slice_pose_and_model(service, planner):
    reply = _decode(service, SMALL)
    m = FeasibilityMap(planner, workers=0, same_pose_rad=1e-4)
    first = m.judge(SMALL, reply, HOME)
    again = m.judge(dataclasses.replace(SMALL, request_id="again"), _decode(service, SMALL), HOME + 5e-5)
    assert again.cached and not first.cached and (m.hits, m.misses) == (1, 1)
    assert again.request_id == "again"
    for f in ("verdict", "verdict_codes", "x", "y", "model", "axes", "n"):
        assert np.array_equal(getattr(again, f), getattr(first, f)), f
    for f in ("tilt_deg", "duration_s", "latent_mahalanobis", "q_rad"):
        assert np.array_equal(getattr(again, f), getattr(first, f)), f
    # the current latent moved along the map's own axes: the same map, marking the new latent
    moved = dataclasses.replace(SMALL, latent=[0.3, 0.0, 0.2])
    hit = m.judge(moved, _decode(service, moved), HOME)
    assert hit.cached and hit.latent.tolist() == [0.3, 0.0, 0.2] and hit.verdict == first.verdict


@pytest.mark.parametrize("change", ["pose", "held", "timing", "model", "box"])
def test_the_cache_never_serves_a_map_for_anything_else(service, planner, change):
    m = FeasibilityMap(planner, workers=0, same_pose_rad=1e-4)
    m.judge(SMALL, _decode(service, SMALL), HOME)
    request, q = SMALL, HOME
    if change == "pose":
        q = HOME + np.r_[0.0, 2e-4, 0.0, 0.0, 0.0, 0.0, 0.0]
    elif change == "held":
        request = dataclasses.replace(SMALL, latent=[0.1, 0.25, -0.15])
    elif change == "timing":
        request = dataclasses.replace(SMALL, fastest=True)
    elif change == "model":
        request = dataclasses.replace(SMALL, model="betavae")
    else:
        request = dataclasses.replace(SMALL, hi=[0.6, 0.6])
    out = m.judge(request, _decode(service, request), q)
    assert not out.cached and m.misses == 2
    assert np.array_equal(out.q_rad, q)


def test_the_cache_holds_at_most_its_size(service, planner):
    m = FeasibilityMap(planner, workers=0, cache_size=2)
    reply = _decode(service, SMALL)
    for i in range(4):  # four poses of the same slice
        m.judge(SMALL, reply, HOME + i * 1e-3)
    assert sum(len(v) for v in m._cache.values()) == 2
    assert m.judge(SMALL, reply, HOME + 3e-3).cached  # the newest is kept ...
    assert not m.judge(SMALL, reply, HOME).cached  # ... the oldest went
    none = FeasibilityMap(planner, workers=0, cache_size=0)
    none.judge(SMALL, reply, HOME)
    assert not none.judge(SMALL, reply, HOME).cached
