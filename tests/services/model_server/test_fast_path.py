"""The one-latent C fast path against the Python path it replaces.

Two promises, checked on seeded random requests: it answers only requests that the Python fast
decoder (`_fast_trajectory_request`, itself held to the generic decoder in tests/proto/test_fuzz.py)
accepts, and where it answers, its reply bytes are exactly the Python path's
(`ModelService.trajectory(...).encode()`). Anything else it declines, so the Python path answers,
and bad requests keep their error messages.
"""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae_proto.messages import TrajectoryRequest
from services.model_server.core import (FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_PRIOR, FLAG_OUTSIDE_RANGE,
                                        ModelService, ServiceConfig)
from services.model_server.fast_path import FastTrajectory
from tests.proto.msgpack_forms import pack_any

from tests.services.model_server import service_over
SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    # banana-authors: prior latent statistics
    service = service_over(tmp_path_factory.mktemp("models"), ("curvvae", "betavae", "pca", "banana-authors"))
    if service.store.models["curvvae"].fast is None:
        pytest.skip("the C fast path cannot be built here (no C compiler?)")
    return service


def check_agrees(service: ModelService, data: bytes, model: str = "curvvae") -> bool:
    """The fast path's answer, if any, is the Python path's to the byte; True where it answered."""
    fast = service.trajectory_bytes(data, model)
    if fast is None:
        return False
    request = TrajectoryRequest.decode(data)  # never more lenient than the decoder
    reply = service.trajectory(request, model)
    assert bytes(fast[0]) == reply.encode(), data
    assert [list(fast[1])] == reply.flags
    return True


def test_the_common_request_takes_the_fast_path_with_the_python_bytes(service):
    mean = service.store.models["curvvae"].latent_mean
    for model in ("curvvae", "betavae", "banana-authors"):
        for req in (TrajectoryRequest(latents=np.array([[0.0, -1.2, 0.1]])),  # the bench's query
                    TrajectoryRequest(latents=mean[None], model="curvvae", n_waypoints=4096, duration_s=1e-3,
                                      request_id="r" * 128),
                    TrajectoryRequest(latents=mean[None] + 1e3, n_waypoints=2, request_id="far")):
            assert check_agrees(service, req.encode(), model)


def test_flags_come_back_with_the_reply(service):
    s = service.store.models["curvvae"]
    data = TrajectoryRequest(latents=(s.latent_max + 10.0)[None]).encode()
    _, flags = service.trajectory_bytes(data, "curvvae")
    assert flags == (FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_RANGE)
    assert check_agrees(service, data)


def test_a_prior_statistics_model_gets_its_own_limit_and_flag_on_both_paths(service):
    """banana-authors: distance to N(0, I), limit ood_prior_mahalanobis (5), no range flag; same bytes."""
    assert service.store.models["banana-authors"].fast is not None
    rng = np.random.default_rng(7)
    limit = service.config.ood_prior_mahalanobis
    seen = set()
    for r in (0.0, 1.2, 3.5, 4.6, limit - 1e-9, limit + 1e-9, 6.0, 10.0):
        for u in rng.normal(size=(4, 3)):
            z = r * u / np.linalg.norm(u)
            data = TrajectoryRequest(latents=z[None], request_id=f"r{r}").encode()
            assert check_agrees(service, data, "banana-authors")
            flags = service.trajectory_bytes(data, "banana-authors")[1]
            assert flags == ((FLAG_OUTSIDE_PRIOR,) if np.linalg.norm(z) > limit else ()), (z, flags)
            seen.add(flags)
    assert seen == {(), (FLAG_OUTSIDE_PRIOR,)}
    # a different limit reaches the C path too
    strict = ModelService(service.store, ServiceConfig(ood_prior_mahalanobis=1.0))
    data = TrajectoryRequest(latents=np.array([[0.0, -1.2, 0.1]])).encode()
    assert strict.trajectory_bytes(data, "banana-authors")[1] == (FLAG_OUTSIDE_PRIOR,)
    assert bytes(strict.trajectory_bytes(data, "banana-authors")[0]) == strict.trajectory(
        TrajectoryRequest.decode(data), "banana-authors").encode()


@pytest.mark.parametrize("fields", [
    {"latents": np.zeros((2, 3))},  # a batch: numpy's distance, not the one-latent loop
    {"latents": np.zeros((1, 2))},  # the wrong size: the Python path names it
    {"latents": np.zeros((1, 3)), "request_id": "é"},  # non-ASCII strings
    {"latents": np.full((1, 3), 1e301)},  # huge: the Python path decides
])
def test_it_declines_what_the_python_path_must_answer_or_refuse(service, fields):
    assert service.trajectory_bytes(TrajectoryRequest(**fields).encode(), "curvvae") is None


def test_it_declines_models_it_was_not_built_for(service):
    data = TrajectoryRequest(latents=np.zeros((1, 3))).encode()
    assert service.store.models["pca"].fast is None and service.trajectory_bytes(data, "pca") is None
    assert service.trajectory_bytes(data, "") is None and service.trajectory_bytes(data, "nope") is None
    few = ModelService(service.store, ServiceConfig(max_latents=0))
    assert few.trajectory_bytes(data, "curvvae") is None


def test_it_runs_unchanged_on_many_threads(service):
    from concurrent.futures import ThreadPoolExecutor
    rng = np.random.default_rng(3)
    requests = [TrajectoryRequest(latents=rng.normal(size=(1, 3)), n_waypoints=int(n)).encode()
                for n in rng.integers(2, 400, 64)]
    expected = [service.trajectory(TrajectoryRequest.decode(r), "curvvae").encode() for r in requests]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda r: bytes(service.trajectory_bytes(r, "curvvae")[0]), requests * 4))
    assert got == expected * 4


# --- random requests: canonical ones, near misses, and other encodings of the same values

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
request_fields = st.fixed_dictionaries({
    "schema_version": st.sampled_from([1, 1, 1, 2, True, 1.0]),
    "latents": st.fixed_dictionaries({
        "dtype": st.sampled_from(["<f8", "<f8", "<f8", "<f4", ">f8"]),
        "shape": st.sampled_from([[1, 3], [1, 3], [1, 3], [1, 2], [2, 3], [3], [1, 3, 1], [True, 3]]),
        "data": st.lists(finite | st.floats(), min_size=3, max_size=3).map(lambda v: struct.pack("<3d", *v))
        | st.binary(max_size=32)}),
}, optional={
    "model": st.sampled_from(["", "curvvae", "a/b", "x" * 128, "x" * 129, "é"]) | st.text(max_size=6),
    "n_waypoints": st.integers(0, 5000) | st.sampled_from([True, 64.0, -1, 2**40]),
    "duration_s": st.floats() | st.sampled_from([5e-324, 3600.0, 3600.0000000000005, 6]) | st.integers(-2, 5),
    "request_id": st.text(max_size=140) | st.text(st.characters(max_codepoint=127), min_size=30, max_size=140),
    "extra": st.integers(-(2**63), 2**63 - 1),
})


@SETTINGS
@given(request_fields, st.randoms(use_true_random=False))
def test_random_requests_are_answered_as_by_the_python_path_or_declined(service, fields, rnd):
    items = list(fields.items())
    rnd.shuffle(items)  # any key order is canonical: a dict keeps the order it was given
    check_agrees(service, msgpack.packb(dict(items), use_bin_type=True))


def _valid(draw_z) -> dict:
    return {"schema_version": 1, "latents": {"dtype": "<f8", "shape": [1, 3], "data": struct.pack("<3d", *draw_z)},
            "model": "curvvae", "n_waypoints": 300, "duration_s": 2.5, "request_id": "q" * 40}


@SETTINGS
@given(st.lists(finite, min_size=3, max_size=3), st.randoms(use_true_random=False), st.sampled_from([1.0, 0.9, 0.5]))
def test_only_the_shortest_encoding_is_answered(service, z, rnd, p_shortest):
    data, shortest = pack_any(_valid(z), rnd, p_shortest)
    assert check_agrees(service, data) == shortest


@SETTINGS
@given(st.lists(finite, min_size=3, max_size=3), st.integers(0, 10**6), st.integers(0, 255),
       st.sampled_from(["flip", "cut", "append"]))
def test_damaged_requests_are_answered_as_by_the_python_path_or_declined(service, z, where, byte, how):
    data = bytearray(msgpack.packb(_valid(z), use_bin_type=True))
    i = where % len(data)
    if how == "flip":
        data[i] = byte
    elif how == "cut":
        del data[i:]
    else:
        data.append(byte)
    check_agrees(service, bytes(data))


def test_duplicate_keys_are_declined(service):
    valid = msgpack.packb(_valid([0.0, -1.2, 0.1]), use_bin_type=True)
    assert check_agrees(service, valid)
    for extra in (b"\xabrequest_id\xa1x", b"\xa5model\xa0", b"\xaen_waypoints\x05"):
        dup = bytes([valid[0] + 1]) + valid[1:] + extra  # one more map entry, a key seen before
        assert service.trajectory_bytes(dup, "curvvae") is None


def test_build_declines_without_a_fused_decoder(service):
    s = service.store.models["pca"]
    assert FastTrajectory.build("pca", s.model, s.latent_mean, s.latent_prec, s.latent_min, s.latent_max,
                                flags=(FLAG_OUTSIDE_DISTRIBUTION, FLAG_OUTSIDE_RANGE)) is None
