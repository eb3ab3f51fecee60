"""The de-normalisation (fused.to_metric, C): against its numpy statement, on every build this CPU runs."""

from __future__ import annotations

import numpy as np
import pytest

from curvvae.models import fused
from curvvae.models.fused import GridDecoder


def numpy_to_metric(x_norm: np.ndarray, scale, mean, quat: slice | None, ref) -> np.ndarray:
    """The oracle: x / scale + mean; the quaternion renormalised (a zero one left) and put in ref's hemisphere."""
    x = np.asarray(x_norm, dtype=np.float64) / scale + mean
    if quat is not None:
        q = x[..., quat]
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
        q = q / np.where(norm > 0, norm, 1.0)
        sign = np.where((q * ref).sum(axis=-1, keepdims=True) < 0, -1.0, 1.0)
        x[..., quat] = q * sign
    return x


def _levels() -> list[str]:
    base = fused.kernels("baseline")
    return ["baseline"] + [level for _, level in fused.VARIANTS if base.cpu_runs(level)]


@pytest.mark.parametrize("level", _levels())
@pytest.mark.parametrize("quat", [slice(3, 7), None])
def test_to_metric_is_the_numpy_statement_to_rounding(level, quat):
    rng = np.random.default_rng(3)
    scale, mean = rng.uniform(0.5, 50.0, 7), rng.normal(size=7)
    ref = None if quat is None else mean[quat]
    x = rng.normal(size=(5, 64, 7))
    x[0, 0, 3:7] = -mean[3:7] * scale[3:7]  # a zero quaternion once de-normalised: left as it is
    metric = GridDecoder.metric_params(scale, mean, quat, ref)
    got = np.array(x)
    fused.kernels(level).to_metric(x=got, metric=metric)
    want = numpy_to_metric(x, scale, mean, quat, ref)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    if quat is not None:  # every quaternion in ref's hemisphere, and the flip happened somewhere
        dots = (got[..., quat] * ref).sum(axis=-1)
        assert (dots >= 0).all() and (((x / scale + mean)[..., quat] * ref).sum(axis=-1) < 0).any()


def test_to_metric_returns_a_new_array_and_leaves_its_argument():
    scale, mean = np.full(7, 2.0), np.arange(7.0)
    x = np.ones((3, 7))
    out = fused.to_metric(x, GridDecoder.metric_params(scale, mean, None, None))
    assert out is not x and (x == 1.0).all()
    np.testing.assert_array_equal(out, np.broadcast_to(0.5 + mean, (3, 7)))


def test_to_metric_refuses_what_it_cannot_read():
    lib = fused.kernels()
    metric = GridDecoder.metric_params(np.ones(7), np.zeros(7), slice(3, 7), np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="not whole poses of 7"):
        lib.to_metric(x=np.zeros(10), metric=metric)
    with pytest.raises(ValueError, match="2 D \\+ 5"):
        lib.to_metric(x=np.zeros(7), metric=np.zeros(6))
    with pytest.raises(ValueError, match="quaternion index"):
        lib.to_metric(x=np.zeros(7), metric=GridDecoder.metric_params(np.ones(7), np.zeros(7), slice(5, 9), np.ones(4)))
    with pytest.raises(TypeError, match="float64"):
        lib.to_metric(x=np.zeros(7, np.float32), metric=metric)
    with pytest.raises(TypeError, match="writable"):
        ro = np.zeros(7)
        ro.flags.writeable = False
        lib.to_metric(x=ro, metric=metric)
