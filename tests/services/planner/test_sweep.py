"""The time law's sweeps (timing._sweep, in C: _native.c) against what the profile is, not how it is computed.

The profile x (squared path speeds on the grid) starts and ends at rest, stays under the limit curve x_max,
and every stage is feasible both ways: some admissible path acceleration takes x_k to x_{k+1}
(x_{k+1} <= a_j x_k + b_j over the stage's forward lines) and the hardest braking allowed gets to x_{k+1}
or below (x_k <= a_j x_{k+1} + b_j over its back lines). Where every line's slope is >= 0, the maximum of
two feasible profiles is feasible too, so there is a greatest one, and it is what the sweeps must give: the
profile that maximises the sum of x under those linear constraints, a linear programme (scipy's HiGHS),
solved independently of the sweeps. A stage where a joint barely moves along a sharp bend has a forward
line of negative slope; there the greatest profile need not exist, and the sweeps' profile is held to
feasibility only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

import curvvae
from curvvae import artifact
from curvvae.robot import HOME_Q_RAD
from curvvae.robot.kinematics import Kinematics
from services.planner import timing
from services.planner.core import Planner

MODEL = Path(curvvae.__file__).parent / "default_models" / "curvvae"
# HiGHS keeps each constraint to 1e-7 (its primal feasibility tolerance), in the profile's own units (x is
# O(1), up to ~5 here), so the greatest profile it finds is within a few 1e-7 of the exact one; the sweeps
# are exact to rounding (1e-16 of x). 1e-6 covers the solver and is 1e-4 of the smallest step in x a wrong
# line or a missing stage makes on these profiles.
LP_ATOL = 1e-6
FEASIBLE_ATOL = 1e-12  # the sweeps' own rounding, a few ulps of x


def _lines(lines: timing._Lines, k: int) -> list[tuple[float, float]]:
    return lines.stage(k)


def violations(st, x_max: np.ndarray, x: np.ndarray) -> dict[str, float]:
    """How far the profile x goes past each of its constraints (0 where it keeps them)."""
    n = len(x)
    forward = max((x[k + 1] - min(a * x[k] + b for a, b in _lines(st.forward, k)) for k in range(n - 1)
                   if _lines(st.forward, k)), default=0.0)
    back = max((x[k] - min(a * x[k + 1] + b for a, b in _lines(st.back, k)) for k in range(n - 1)
                if _lines(st.back, k)), default=0.0)
    return {"rest": max(abs(x[0]), abs(x[-1])), "negative": max(0.0, -x.min()),
            "limit": max(0.0, float(np.max(x - x_max))), "forward": max(0.0, forward), "back": max(0.0, back)}


def greatest_profile(st, x_max: np.ndarray) -> np.ndarray:
    """The feasible profile with the largest sum of x, by linear programming."""
    n = len(x_max)
    rows, rhs = [], []
    for lines, later in ((st.forward, True), (st.back, False)):
        for k in range(n - 1):
            for a, b in _lines(lines, k):
                row = np.zeros(n)
                hi, lo = (k + 1, k) if later else (k, k + 1)  # x_hi <= a x_lo + b
                row[hi], row[lo] = 1.0, -a
                rows.append(row)
                rhs.append(b)
    bounds = [(0.0, 0.0)] + [(0.0, float(m) if np.isfinite(m) else None) for m in x_max[1:-1]] + [(0.0, 0.0)]
    result = linprog(-np.ones(n), A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")
    assert result.status == 0, result.message
    return result.x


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


def test_the_profile_of_a_plan_is_feasible_and_where_a_greatest_one_exists_it_is_that():
    cases = _stages_of_plans()
    assert len(cases) >= 6
    for st, x_max in cases:
        x = timing._sweep(st, x_max)
        assert max(violations(st, x_max, x).values()) <= FEASIBLE_ATOL, violations(st, x_max, x)
        # no point can be raised alone: each is at its limit, or at what a neighbour's stage allows
        for k in range(1, len(x) - 1):
            room = min([x_max[k]] + [a * x[k - 1] + b for a, b in _lines(st.forward, k - 1)]
                       + [a * x[k + 1] + b for a, b in _lines(st.back, k)])
            assert x[k] >= room - FEASIBLE_ATOL * max(1.0, room), (k, x[k], room)
        if (st.forward.a >= 0).all() and (st.back.a >= 0).all():
            np.testing.assert_allclose(x, greatest_profile(st, x_max), rtol=0, atol=LP_ATOL)


def test_random_monotone_stages_give_the_greatest_feasible_profile():
    """Random stages of physically consistent lines: for each stage, D > 0 and per joint g > 0 and b, the
    stage's forward lines (1 + 2 D b, 2 D g) and back lines (1 / (1 + 2 D b), 2 D g / (1 + 2 D b)), slopes
    kept > 0, under a limit curve that keeps every stage's lower acceleration below its upper one."""
    rng = np.random.default_rng(3)
    for _ in range(30):
        n, joints = int(rng.integers(3, 40)), int(rng.integers(1, 4))
        D2 = 2.0 * rng.uniform(0.01, 0.1, (n - 1, 1))
        g, b = rng.uniform(0.5, 5.0, (n - 1, joints)), rng.uniform(-4.0, 4.0, (n - 1, joints))
        c = 1.0 + D2 * b  # > 0 with these ranges
        assert (c > 0).all()
        # some s'' exists at x only where every lower end is below every upper end: x (b_j - b_i) <= g_i + g_j
        db = b[:, None, :] - b[:, :, None]
        pair = np.where(db > 0, (g[:, :, None] + g[:, None, :]) / np.where(db > 0, db, 1.0), np.inf)
        x_max = np.concatenate([rng.uniform(0.2, 5.0, n - 1), [0.0]])
        x_max[:-1] = np.minimum(x_max[:-1], pair.min(axis=(1, 2)))
        st = timing._Stages(np.linspace(0.0, 1.0, n), x_max, timing._envelopes(1.0 / c, D2 * g / c),
                            timing._envelopes(c, D2 * g))
        x = timing._sweep(st, x_max)
        assert max(violations(st, x_max, x).values()) <= FEASIBLE_ATOL, violations(st, x_max, x)
        np.testing.assert_allclose(x, greatest_profile(st, x_max), rtol=0, atol=LP_ATOL)


def test_inconsistent_stage_buffers_are_refused():
    st = timing._Stages(np.linspace(0, 1, 3), np.ones(3), timing._envelopes(np.ones((2, 1)), np.ones((2, 1))),
                        timing._envelopes(np.ones((2, 1)), np.ones((2, 1))))
    bad = timing._Lines(st.back.a, st.back.b, np.array([5, 1], dtype=np.int64))
    with pytest.raises(ValueError, match="stage ends"):
        timing._sweep(timing._Stages(st.grid, st.x_limit, bad, st.forward), np.ones(3))
