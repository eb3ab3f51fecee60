"""Where latents lie (fused.latent_screen, C): against its numpy statement, on every build this CPU runs."""

from __future__ import annotations

import numpy as np
import pytest

from curvvae.models import fused


def numpy_screen(z, mean, prec, lo, hi, limit):
    """The oracle: Mahalanobis distance sqrt(max(d' P d, 0)) and the two flag bits, per latent."""
    d = z - mean
    dist = np.sqrt(np.maximum(((d @ prec) * d).sum(axis=1), 0.0))
    far = dist > limit
    outside = ((z < lo) | (z > hi)).any(axis=1)
    return dist, far * fused.SCREEN_FAR + outside * fused.SCREEN_OUTSIDE


def _levels() -> list[str]:
    base = fused.kernels("baseline")
    return ["baseline"] + [level for _, level in fused.VARIANTS if base.cpu_runs(level)]


@pytest.mark.parametrize("level", _levels())
@pytest.mark.parametrize("L", [1, 3, 8, 64])
def test_latent_screen_is_the_numpy_statement(level, L, monkeypatch):
    monkeypatch.setattr(fused, "kernels", lambda variant=None, _lib=fused.kernels(level): _lib)
    rng = np.random.default_rng(L)
    a = rng.normal(size=(L, L))
    prec = np.linalg.pinv(a @ a.T / L + 0.1 * np.eye(L))
    if L > 1:
        prec[0, :], prec[:, 0] = 0.0, 0.0  # a degenerate direction, as pinv gives for a latent that never varied
    mean, lo, hi = rng.normal(size=L), -np.abs(rng.normal(size=L)) - 1.5, np.abs(rng.normal(size=L)) + 1.5
    lo[-1] = -np.inf  # an unbounded side never flags
    z = rng.normal(scale=2.0, size=(500, L))
    stats = fused.latent_screen_stats(mean, prec, lo, hi)
    for limit in (0.5, 3.0, np.inf):
        dist, bits, flagged = fused.latent_screen(z, stats, limit)
        want_dist, want_bits = numpy_screen(z, mean, prec, lo, hi, limit)
        np.testing.assert_allclose(dist, want_dist, rtol=1e-12, atol=1e-12)
        near = np.abs(want_dist - limit) < 1e-9  # a distance on the limit may round either way
        np.testing.assert_array_equal(bits[~near], want_bits[~near])
        assert flagged == np.count_nonzero(bits)
    assert np.count_nonzero(want_bits & fused.SCREEN_OUTSIDE) > 0  # the range flag was exercised


def test_latent_screen_refuses_mismatched_arrays():
    stats = fused.latent_screen_stats(np.zeros(3), np.eye(3), np.full(3, -1.0), np.full(3, 1.0))
    with pytest.raises(ValueError, match="not whole latents of 3"):
        fused.latent_screen(np.zeros((2, 2)), stats, 5.0)
    with pytest.raises(ValueError, match=r"expected L \(L \+ 3\)"):
        fused.latent_screen(np.zeros((2, 3)), stats[:-1], 5.0)
    dist, bits, flagged = fused.latent_screen(np.zeros((0, 3)), stats, 5.0)
    assert dist.shape == (0,) and bits.shape == (0,) and flagged == 0
