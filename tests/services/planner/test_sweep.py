"""The time law's sweeps in C (_native.c, `sweep`) against their Python statement, to the last bit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import curvvae
from curvvae import artifact
from curvvae.robot import GEN3_LIMITS, HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from services.planner import timing
from services.planner.core import Planner

MODEL = Path(curvvae.__file__).parent / "default_models" / "curvvae"


def sweep_oracle(st, x_max: np.ndarray) -> np.ndarray:
    """The Python statement of timing._sweep (what it was before it ran in C)."""
    back = [st.back.stage(k) for k in range(len(x_max) - 1)]
    forward = [st.forward.stage(k) for k in range(len(x_max) - 1)]
    xm = x_max.tolist()
    n = len(xm)
    K = [0.0] * n
    k_next = 0.0
    for k in range(n - 2, -1, -1):
        best = xm[k]
        for a, b in back[k]:
            v = k_next * a + b
            if v < best:
                best = v
        K[k] = k_next = best
    x = [0.0] * n
    xk = 0.0
    for k in range(n - 1):
        best = K[k + 1]
        for a, b in forward[k]:
            v = xk * a + b
            if v < best:
                best = v
        x[k + 1] = xk = best if best > 0.0 else 0.0
    x[-1] = 0.0
    return np.asarray(x)


def _stages_of_plans():
    """The stages time_path builds for the joint paths of three planned motions, with their speed limits."""
    m = artifact.load(MODEL)
    poses = m.decode(np.array([[0.1, -1.2, 0.1], [0.3, 1.5, -1.0], [0.0, -2.3, -1.5]]), 64)
    planner = Planner(Kinematics())
    got = []
    orig = timing._sweep

    def spy(st, x_max):
        got.append((st, np.array(x_max)))
        return orig(st, x_max)

    timing._sweep = spy
    try:
        for p in poses:
            planner.plan(p, np.linspace(0.0, 6.4, 64), np.array(HOME_Q_RAD))
            planner.plan(p, np.linspace(0.0, 6.4, 64), np.array(HOME_Q_RAD), fastest=True)
    finally:
        timing._sweep = orig
    return got


def test_the_c_sweeps_compute_what_the_python_statement_computes_bit_for_bit():
    cases = _stages_of_plans()
    assert len(cases) >= 6
    for st, x_max in cases:
        assert np.array_equal(timing._sweep(st, x_max), sweep_oracle(st, x_max))


def test_random_stages_too():
    rng = np.random.default_rng(3)
    for _ in range(50):
        g = int(rng.integers(2, 40))
        lines = int(rng.integers(1, 5))

        def stage_lines():
            a = rng.uniform(0.0, 2.0, (g - 1, lines))
            b = rng.uniform(-1.0, 5.0, (g - 1, lines))
            b[rng.random(b.shape) < 0.2] = np.inf  # a missing line
            return timing._envelopes(a, b)

        st = timing._Stages(np.linspace(0, 1, g), np.full(g, 4.0), stage_lines(), stage_lines())
        x_max = rng.uniform(0.0, 6.0, g)
        x_max[rng.random(g) < 0.1] = np.inf
        assert np.array_equal(timing._sweep(st, x_max), sweep_oracle(st, x_max))


def test_inconsistent_stage_buffers_are_refused():
    st = timing._Stages(np.linspace(0, 1, 3), np.ones(3), timing._envelopes(np.ones((2, 1)), np.ones((2, 1))),
                        timing._envelopes(np.ones((2, 1)), np.ones((2, 1))))
    bad = timing._Lines(st.back.a, st.back.b, np.array([5, 1], dtype=np.int64))
    with pytest.raises(ValueError, match="stage ends"):
        timing._sweep(timing._Stages(st.grid, st.x_limit, bad, st.forward), np.ones(3))
