"""Time-to-goal per joint waypoint: the fastest time law along the joint path, jerk-bounded, checked.

    joint waypoints --JointPath--> q(s): natural cubic spline, s = chord length in joint space
      --_stages, _sweep--> fastest path speed under speed_fraction * v_max, acceleration_fraction *
                    a_max, jerk_share * jerk for the path's own curvature, and, where a duration
                    was requested, the requested timing's speed
      --TimeLaw: box filter of width w in time--> s(t) with continuous acceleration
      --_checked at check_hz--> slowed down locally where a joint passes speed_fraction * v_max,
                    a_max or the jerk limit (a uniform stretch for what a fastest motion keeps)
      --> time-to-goal of each waypoint (the time the law passes it)

The sweeps are the discrete time-optimal parameterisation of TOPP-RA (Pham & Pham 2018) reduced
to its two passes. A joint's acceleration q'(s) s'' + q''(s) s'^2 is affine in the path
acceleration s'' for a given squared speed x = s'^2, so each grid stage's admissible s'' is an
interval whose ends are affine in x; the backward pass (the largest x from which the end is still
reachable) and the forward pass (the greatest acceleration that stays inside that set) are each a
minimum of a few lines per stage: no LP and no solver.

A time-optimal profile switches the path acceleration instantly (infinite jerk). The box filter
averages s(t) over a window of width w, so every acceleration change ramps over w and the path
jerk is that change divided by w; w comes from the largest acceleration change a profile makes and
the filter's share of the jerk limit, and the speed limit's low points are widened by w/2 first so
the filter averages over plateaus, not across dips. What the filter and the path's own curvature
still put over a limit, sampled at `check_hz`, is slowed down where it happens (the speed limit
lowered there by what it went over); a fastest motion's small remainders are removed by stretching
time uniformly instead: velocity scales as 1/k, acceleration as 1/k^2 and jerk as 1/k^3.

A requested timing (the learned motion's waypoints at the times the model gave, scaled to the
requested duration) caps the path speed on that stretch: where the limits allow it the law follows
it, and the stretch lasts as long as requested; where they do not, the law is as fast as they allow
there. The rest of the path (the approach) is always as fast as the limits allow. A longer request
only lowers caps, and no request is faster than the fastest motion.

Why not Ruckig, or toppra, here: Ruckig's free version plans state to state, so following a path
means chaining one segment per waypoint with invented waypoint velocities, and each segment must
be long enough for its own jerk-limited profile; on dense waypoints that made motions 2 to 14 times
slower than the time-optimal parameterisation of the same path. toppra computes that
parameterisation but not a jerk bound, and takes longer per plan than the whole plan's 20 ms budget
(docs/benchmarks.md, "Planning"). Both are references in the tests and benchmarks
(tests/services/planner/timing_reference.py): toppra for the time-optimal duration of the same path
and limits, Ruckig for what a jerk-limited straight joint move takes.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from curvvae.native import require

_native = require("services.planner._native", "the planner's time law")


class TimingError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class TimingConfig:
    speed_fraction: float = 0.9  # of each joint's velocity limit: the most the plan uses
    acceleration_fraction: float = 0.85  # of each joint's acceleration limit, for the time-optimal profile
    # every joint's jerk limit; the Gen3's documentation gives none: MoveIt's reference limits for a 7-DoF
    # arm of its size and accelerations (moveit_resources, panda_moveit_config/config/joint_limits.yaml)
    jerk_rad_s3: float = 300.0
    jerk_share: float = 0.45  # of the jerk limit, for the path's own curvature (q''' s'^3) in the profile
    filter_share: float = 0.5  # of the jerk limit, for the box filter's ramps (sets its width)
    grid_per_segment: int = 2  # profile grid points per waypoint segment
    check_hz: float = 250.0  # the timed trajectory is checked against the limits at this rate
    # a check that needs a longer stretch than this slows the motion down only where it went over instead:
    # the fastest motion, and a requested one (whose pace a stretch would change)
    stretch_tolerance: float = 0.02
    requested_tolerance: float = 0.01


@dataclasses.dataclass(frozen=True)
class RequestedTiming:
    """A stretch of the path with a requested timing: from waypoint `first`, `dt_s[i]` from each to the next."""

    first: int  # index into the waypoints q
    dt_s: np.ndarray  # (m,) > 0: waypoint first + i + 1 is requested dt_s[i] after waypoint first + i

    @property
    def duration_s(self) -> float:
        return float(np.sum(self.dt_s))


class JointPath:
    """q(s): the natural cubic spline through joint waypoints Q (N+1, d), s = chord length in joint space.

    Twice continuously differentiable, so a law s(t) with a bounded third derivative gives bounded
    joint jerk. A waypoint within `MIN_SPACING` of the previous one adds no knot (it would force a
    kink): it shares the previous one's s (`waypoint_s`).
    """

    MIN_SPACING = 1e-7  # rad

    def __init__(self, Q: np.ndarray):
        Q = np.ascontiguousarray(Q, dtype=np.float64)
        if Q.ndim != 2 or len(Q) < 2:
            raise TimingError(f"a joint path needs (>= 2, d) waypoints, got shape {Q.shape}")
        step = np.linalg.norm(np.diff(Q, axis=0), axis=1)
        self.moves = step >= self.MIN_SPACING  # (N,) waypoint segments that add a knot
        if not self.moves.any():
            raise TimingError("the joint waypoints do not move")
        self.waypoint_s = np.concatenate([[0.0], np.cumsum(np.where(self.moves, step, 0.0))])
        Q = Q[np.concatenate([[True], self.moves])]
        h = step[self.moves]
        n = len(h)
        M = np.zeros_like(Q)  # second derivatives at the knots; 0 at the ends (natural)
        if n > 1:  # the tridiagonal system of the inner knots' second derivatives
            A = np.zeros((n - 1, n - 1))
            i = np.arange(n - 1)
            A[i, i] = 2.0 * (h[:-1] + h[1:])
            A[i[1:], i[:-1]] = h[1:-1]
            A[i[:-1], i[1:]] = h[1:-1]
            M[1:-1] = np.linalg.solve(A, 6.0 * np.diff(np.diff(Q, axis=0) / h[:, None], axis=0))
        self.knots = np.concatenate([[0.0], np.cumsum(h)])
        self.h, self.Q = h, Q
        # per segment, q = c0 + c1 a + c2 a^2 + c3 a^3 with a = s - knot: (4, n, d)
        hh = h[:, None]
        self._coef = np.stack([Q[:-1], (Q[1:] - Q[:-1]) / hh - hh * (2 * M[:-1] + M[1:]) / 6, M[:-1] / 2,
                               (M[1:] - M[:-1]) / (6 * hh)])
        self._bounds: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def length(self) -> float:
        return float(self.knots[-1])

    @property
    def dof(self) -> int:
        return self.Q.shape[1]

    def segment_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The largest |q'|, |q''| and |q'''| of each joint on each segment: three (n, d) arrays."""
        if self._bounds is None:
            c0, c1, c2, c3 = self._coef
            h = self.h[:, None]
            vertex = np.where(np.abs(c3) > 0, -c2 / np.where(np.abs(c3) > 0, 3 * c3, 1.0), -1.0)
            inside = (vertex > 0) & (vertex < h)
            b1 = np.maximum(np.abs(c1), np.abs(c1 + 2 * c2 * h + 3 * c3 * h * h))
            b1 = np.where(inside, np.maximum(b1, np.abs(c1 + 2 * c2 * vertex + 3 * c3 * vertex * vertex)), b1)
            self._bounds = (b1, np.maximum(np.abs(2 * c2), np.abs(2 * c2 + 6 * c3 * h)), np.abs(6 * c3))
        return self._bounds

    def derivatives(self, s: np.ndarray, orders: tuple[int, ...] = (0, 1, 2, 3)) -> list[np.ndarray]:
        """q, q', q'' or q''' at path positions s (k,), one (k, d) array per entry of `orders`."""
        s = np.asarray(s, dtype=np.float64)
        i = np.clip(np.searchsorted(self.knots, s, side="right") - 1, 0, len(self.h) - 1)
        a = (s - self.knots[i])[:, None]
        c = {k: self._coef[k][i] for k in range(min(orders), 4)}  # the coefficients the orders need
        ways = {0: lambda: c[0] + a * (c[1] + a * (c[2] + a * c[3])), 1: lambda: c[1] + a * (2 * c[2] + 3 * a * c[3]),
                2: lambda: 2 * c[2] + 6 * a * c[3], 3: lambda: 6 * c[3]}
        return [ways[k]() for k in orders]


@dataclasses.dataclass
class _Lines:
    """Each stage's lines y = a_j x + b_j, stage after stage: stage k's are [ends[k-1], ends[k]) of a and b."""

    a: np.ndarray  # (m,) float64
    b: np.ndarray  # (m,) float64
    ends: np.ndarray  # (G - 1,) int64

    def stage(self, k: int) -> list[tuple[float, float]]:
        lo = int(self.ends[k - 1]) if k else 0
        return list(zip(self.a[lo:self.ends[k]].tolist(), self.b[lo:self.ends[k]].tolist()))


@dataclasses.dataclass
class _Stages:
    """The profile's constraints on a grid: the limit curve and each stage's affine reach (lists, for the sweeps)."""

    grid: np.ndarray  # (G,) path positions
    x_limit: np.ndarray  # (G,) the largest squared path speed the joint limits allow at each point
    back: _Lines  # per stage, (a_j, b_j): x_k <= min_j (K_{k+1} a_j + b_j)
    forward: _Lines  # per stage, (a_j, b_j): x_{k+1} <= min_j (x_k a_j + b_j)


def _stages(path: JointPath, grid: np.ndarray, v_lim: np.ndarray, a_lim: np.ndarray, j_lim: float) -> _Stages:
    """The limit curve and the sweeps' lines on `grid` for velocity v_lim, acceleration a_lim, curvature jerk j_lim."""
    d1, d2, d3 = path.derivatives(grid, (1, 2, 3))
    ad1 = np.abs(d1)
    moving = ad1 > 1e-12
    inv = np.where(moving, 1.0 / np.where(moving, ad1, 1.0), 0.0)
    # velocity: |q'| s' <= v; a joint that does not move along the path only limits x through q'' x
    x_max = np.min(np.where(moving, (v_lim * inv) ** 2, np.inf), axis=1)
    still = ~moving & (np.abs(d2) > 1e-12)
    x_max = np.minimum(x_max, np.min(np.where(still, a_lim / np.where(still, np.abs(d2), 1.0), np.inf), axis=1))
    # jerk: the path's own third derivative alone gives q''' s'^3 (the rest is left to the filter and check)
    ad3 = np.abs(d3)
    curved = ad3 > 1e-12
    x_max = np.minimum(x_max, np.min(np.where(curved, (j_lim / np.where(curved, ad3, 1.0)) ** (2 / 3), np.inf),
                                     axis=1))
    # acceleration: s'' in [-g_j + b_j x, g_j + b_j x] for each moving joint j (g = a/|q'|, b = -q''/q');
    # some s'' exists only where every lower end is below every upper end: x (b_j - b_i) <= g_i + g_j
    g = a_lim * inv
    b = np.where(moving, -d2 / np.where(moving, d1, 1.0), 0.0)
    db = b[:, None, :] - b[:, :, None]
    pair = moving[:, :, None] & moving[:, None, :] & (db > 1e-12)
    x_pair = np.where(pair, (g[:, :, None] + g[:, None, :]) / np.where(pair, db, 1.0), np.inf)
    x_max = np.minimum(x_max, x_pair.min(axis=(1, 2)))
    # stage k: x_{k+1} = x_k + 2 D_k s''_k
    D2 = 2.0 * np.diff(grid)[:, None]
    c = 1.0 + D2 * b[:-1]
    m = moving[:-1]
    back = m & (c > 0)  # x_k + 2D lower(x_k) <= K_{k+1}  <=>  x_k <= (K_{k+1} + 2D g) / c
    # and some s'' must keep x_{k+1} > 0: x_k + 2D upper_j(x_k) > 0 bounds x_k where c < 0 (a joint that
    # barely moves along a sharp bend); at half that bound the next point keeps half its own speed room
    turn = m & (c < 0)
    x_max[:-1] = np.minimum(x_max[:-1], np.min(np.where(turn, 0.5 * D2 * g[:-1] / np.where(turn, -c, 1.0), np.inf),
                                               axis=1))
    return _Stages(grid, x_max,
                   _envelopes(np.where(back, 1.0 / np.where(back, c, 1.0), 0.0),
                              np.where(back, D2 * g[:-1] / np.where(back, c, 1.0), np.inf)),
                   _envelopes(np.where(m, c, 0.0), np.where(m, D2 * g[:-1], np.inf)))


def _envelopes(a: np.ndarray, b: np.ndarray) -> _Lines:
    """Per stage, the lines y = a_j x + b_j (x >= 0) that can be the lowest there: none lies below one of them
    in both slope and intercept (which puts it below everywhere on x >= 0)."""
    below = (a[:, :, None] <= a[:, None, :]) & (b[:, :, None] <= b[:, None, :])  # [k, i, j]: i under j
    strictly = (a[:, :, None] < a[:, None, :]) | (b[:, :, None] < b[:, None, :])
    n = a.shape[1]
    first = np.arange(n)[:, None] < np.arange(n)[None, :]  # of two equal lines the first is kept
    dominated = (below & (strictly | first[None])).any(axis=1) & np.isfinite(b)
    rows, cols = np.nonzero(np.isfinite(b) & ~dominated)
    ends = np.searchsorted(rows, np.arange(1, len(a) + 1)).astype(np.int64)
    return _Lines(np.ascontiguousarray(a[rows, cols], dtype=np.float64),
                  np.ascontiguousarray(b[rows, cols], dtype=np.float64), ends)


def _sweep(st: _Stages, x_max: np.ndarray) -> np.ndarray:
    """The largest squared path speeds (G,), rest to rest, under x_max and the stages' accelerations.

    Backward, K_k = min(x_max_k, min_j K_{k+1} a_j + b_j) over stage k's back lines (K at the end is 0):
    the largest x from which the end, at rest, is still reachable. Forward from rest, x_{k+1} =
    max(0, min(K_{k+1}, min_j x_k a_j + b_j)) over its forward lines. In C (_native.c, `sweep`); the tests
    hold its result to these properties (rest to rest, under the limit curve, every stage feasible both ways,
    no point raisable alone), not to a second copy of the code.
    """
    x = np.empty(len(x_max))
    _native.sweep(x_max=np.ascontiguousarray(x_max, dtype=np.float64), back_a=st.back.a, back_b=st.back.b,
                  back_ends=st.back.ends, forward_a=st.forward.a, forward_b=st.forward.b,
                  forward_ends=st.forward.ends, out_x=x)
    return x


def _erode(s: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """x with every low point widened to half the window either side, in time at its own speed.

    out_k = min x_j over the points j with |s_k - s_j| <= window/2 * sqrt(x_j): the box filter then
    averages over a plateau at the low point's speed rather than across the dip.
    """
    r = 0.5 * window_s * np.sqrt(x)
    out = x.copy()
    for d in range(1, len(s)):
        gap = s[d:] - s[:-d]
        ahead, behind = r[d:] >= gap, r[:-d] >= gap  # point k + d reaches k; point k reaches k + d
        if not (ahead.any() or behind.any()):
            break
        np.minimum(out[:-d], np.where(ahead, x[d:], np.inf), out=out[:-d])
        np.minimum(out[d:], np.where(behind, x[:-d], np.inf), out=out[d:])
    return out


class TimeLaw:
    """s(tau) for plan time tau in [0, duration_s]: the profile's law, box-filtered over `window_s`, stretched.

    The profile's law s*(t) has a constant path acceleration between grid points. With t = tau/k - w/2
    and S* = integral of s* (s* = 0 before the start and the path's length after the end),
    s(tau) = (S*(t + w/2) - S*(t - w/2)) / w, so each derivative of s is a difference of the next
    lower derivative of s* across the window, all exact.
    """

    def __init__(self, grid: np.ndarray, x: np.ndarray, window_s: float):
        sd = np.sqrt(np.maximum(x, 0.0))
        dt = 2.0 * np.diff(grid) / np.maximum(sd[:-1] + sd[1:], 1e-300)
        if not (np.isfinite(dt) & (dt > 0)).all():
            raise TimingError("the time-optimal profile stalls (zero path speed inside the path)")
        self.t = np.concatenate([[0.0], np.cumsum(dt)])
        self.s, self.sd = grid, sd
        self.u = np.diff(sd) / dt  # (G-1,) path acceleration per interval
        # S* at the grid times: the integral of s* over an interval is s dt + s' dt^2/2 + u dt^3/6
        self.S = np.concatenate([[0.0], np.cumsum(grid[:-1] * dt + sd[:-1] * dt ** 2 / 2 + self.u * dt ** 3 / 6)])
        self.window_s = float(window_s)
        self.stretch = 1.0
        self.raw_duration_s = float(self.t[-1])

    @property
    def duration_s(self) -> float:
        return self.stretch * (self.raw_duration_s + self.window_s)

    def _raw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """S*, s*, s*', s*'' at raw times t (any real)."""
        T, L = self.raw_duration_s, float(self.s[-1])
        tc = np.clip(t, 0.0, T)
        i = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.u) - 1)
        a = tc - self.t[i]
        u, sd0, s0 = self.u[i], self.sd[i], self.s[i]
        S = np.where(t >= T, self.S[-1] + L * (t - T),
                     np.where(t <= 0.0, 0.0, self.S[i] + s0 * a + sd0 * a ** 2 / 2 + u * a ** 3 / 6))
        inside = (t > 0.0) & (t < T)
        return S, s0 + sd0 * a + u * a ** 2 / 2, np.where(inside, sd0 + u * a, 0.0), np.where(inside, u, 0.0)

    def derivatives(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """s, s', s'', s''' at plan times tau (k,)."""
        k, w = self.stretch, self.window_s
        t = np.asarray(tau, dtype=np.float64) / k - w / 2
        hi, lo = self._raw(t + w / 2), self._raw(t - w / 2)
        return ((hi[0] - lo[0]) / w, (hi[1] - lo[1]) / (w * k), (hi[2] - lo[2]) / (w * k * k),
                (hi[3] - lo[3]) / (w * k ** 3))


@dataclasses.dataclass
class TimedTrajectory:
    """The planned motion as a function of time: q(tau) = path(s(tau)), with its first three derivatives."""

    path: JointPath
    law: TimeLaw

    @property
    def duration_s(self) -> float:
        return self.law.duration_s

    def sample(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Joint position, velocity, acceleration and jerk at times tau (k,): four (k, d) arrays."""
        s, sd, sdd, sddd = self.law.derivatives(tau)
        q = self.path.derivatives(np.clip(s, 0.0, self.path.length), (0,))[0]
        return (q, *self._motion(s, sd, sdd, sddd))

    def _motion(self, s, sd, sdd, sddd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint velocity, acceleration and jerk from the law's s and its derivatives (chain rule)."""
        q1, q2, q3 = self.path.derivatives(np.clip(s, 0.0, self.path.length), (1, 2, 3))
        sd, sdd, sddd = sd[:, None], sdd[:, None], sddd[:, None]
        return q1 * sd, q2 * (sd * sd) + q1 * sdd, q3 * (sd * sd * sd) + 3.0 * q2 * (sd * sdd) + q1 * sddd

    def waypoint_times(self, tau: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The time the law passes each waypoint (N+1,), from its dense samples s(tau).

        0 at the start and the duration at the end; a waypoint that shares the previous one's s is
        reached 1 µs after it, so the times stay strictly increasing.
        """
        t = np.interp(self.path.waypoint_s, np.maximum.accumulate(s), tau)
        s_t, sd_t = self.law.derivatives(t)[:2]  # one Newton step on s(t) = waypoint_s
        moving = sd_t > 1e-9
        t = np.where(moving, t - (s_t - self.path.waypoint_s) / np.where(moving, sd_t, 1.0), t)
        t = np.clip(t, 0.0, self.duration_s)
        t[0], t[-1] = 0.0, self.duration_s
        same = np.concatenate([[False], ~self.path.moves])
        if same.any():
            t = np.maximum.accumulate(t + 1e-6 * np.cumsum(same))
        return t


@dataclasses.dataclass
class Timing:
    time_to_goal_s: np.ndarray  # (n,) cumulative from the start, strictly increasing
    trajectory: TimedTrajectory  # the motion the times come from (its law's stretch: what the check applied)
    requested_met: bool  # the requested timing was followed within 2 % (False when none was requested)
    timing_s: float  # time spent computing this


def time_path(q_start: np.ndarray, q: np.ndarray, v_max: np.ndarray, a_max: np.ndarray,
              config: TimingConfig = TimingConfig(), requested: RequestedTiming | None = None) -> Timing:
    """Timing for joint waypoints q (n, d) from q_start (d,), rest to rest.

    `requested`: a stretch of q with a requested timing, followed where the limits allow it; None:
    every part as fast as the limits allow.
    """
    t0 = time.perf_counter()
    q = np.asarray(q, dtype=np.float64)
    n = len(q)
    path = JointPath(np.vstack([np.asarray(q_start, dtype=np.float64)[None, :], q]))
    per = max(int(config.grid_per_segment), 1)
    f = np.arange(per) / per
    grid = np.concatenate([(path.knots[:-1, None] + f[None, :] * path.h[:, None]).ravel(), path.knots[-1:]])
    v_lim = config.speed_fraction * np.asarray(v_max, dtype=np.float64)
    a_lim = np.asarray(a_max, dtype=np.float64)
    st = _stages(path, grid, v_lim, config.acceleration_fraction * a_lim, config.jerk_share * config.jerk_rad_s3)
    # the filter ramps the largest acceleration change the profile makes, a joint's from or to rest, within
    # its share of the jerk limit; the limits' dips are widened by it, so it averages over plateaus, not
    # across dips. The same for every request: a longer request only lowers caps.
    window = float(np.clip(config.acceleration_fraction * a_lim.max() / (config.filter_share * config.jerk_rad_s3),
                           0.005, 0.5))
    x_limit = _erode(grid, st.x_limit, window)
    no_cap = np.full(len(grid), np.inf)
    if requested is None:
        result, _ = _checked(st, path, grid, x_limit, no_cap, window, v_lim, a_lim, config)
    else:
        cap = _requested_caps(path, grid, per, requested, n)
        cap, x = _settle_on_request(st, grid, x_limit, cap, _sweep(st, np.minimum(x_limit, cap)), window, path,
                                    requested)
        # a stretch would slow the requested pace too: slow down only where it goes over, until (nearly)
        # nothing does
        result, _ = _checked(st, path, grid, x_limit, cap, window, v_lim, a_lim, config, x,
                             tolerance=config.requested_tolerance, rounds=3)
        if result.traj.duration_s < 1.25 * (TimeLaw(grid, _sweep(st, x_limit), window).raw_duration_s + window):
            # near the fastest motion: take the fastest's slow-downs too, and never be faster than it (its
            # check may have slowed it where this one's did not)
            fastest, x_limit = _checked(st, path, grid, x_limit, no_cap, window, v_lim, a_lim, config)
            result, _ = _checked(st, path, grid, x_limit, cap, window, v_lim, a_lim, config,
                                 tolerance=config.requested_tolerance, rounds=3)
            law = result.traj.law
            law.stretch = max(law.stretch, fastest.traj.duration_s / (law.raw_duration_s + law.window_s))
    traj = result.traj
    times = traj.waypoint_times(result.tau * traj.law.stretch, result.s)
    requested_met = False
    if requested is not None:
        a0 = requested.first + 1  # waypoint `first` is knot first + 1 (knot 0 is the start)
        requested_met = bool(abs(times[a0 + len(requested.dt_s)] - times[a0] - requested.duration_s)
                             <= 0.02 * requested.duration_s)
    times = times[1:]
    if not (times[0] > 0.0 and (np.diff(times) > 0.0).all()):  # never hand the controller such a trajectory
        raise TimingError("the waypoints' times are not strictly increasing")
    return Timing(times, traj, requested_met, time.perf_counter() - t0)


@dataclasses.dataclass
class _Checked:
    traj: TimedTrajectory  # its law's stretch set by the check
    tau: np.ndarray  # the check's sample times before the stretch
    s: np.ndarray  # the law's s at them


def _checked(st: _Stages, path: JointPath, grid: np.ndarray, x_limit: np.ndarray, cap: np.ndarray, window: float,
             v_lim: np.ndarray, a_lim: np.ndarray, config: TimingConfig, x: np.ndarray | None = None,
             tolerance: float | None = None, rounds: int = 1) -> tuple[_Checked, np.ndarray]:
    """The law under x_limit and cap, checked against the limits, and the x_limit it ended with.

    Where the law goes over a limit by more than `tolerance` (default `stretch_tolerance`), x_limit
    is lowered around that place by what it went over and the law is made again, up to `rounds`
    times; what still goes over is a uniform stretch (`law.stretch`).
    """
    tolerance = config.stretch_tolerance if tolerance is None else tolerance
    if x is None:
        x = _sweep(st, np.minimum(x_limit, cap))
    traj = TimedTrajectory(path, TimeLaw(grid, x, window))
    for attempt in range(rounds + 1):
        ratio, tau, s = _limit_ratios(traj, v_lim, a_lim, config)
        if ratio.max() <= 1.0 + tolerance or attempt == rounds:
            break
        near = _dilate(ratio, int(math.ceil(window * config.check_hz)))
        r_grid = np.interp(grid, s, near)
        x_limit = np.minimum(x_limit, np.where(r_grid > 1.0, x / (r_grid * 1.01) ** 2, np.inf))
        x = _sweep(st, np.minimum(x_limit, cap))
        traj = TimedTrajectory(path, TimeLaw(grid, x, window))
    traj.law.stretch = max(1.0, float(ratio.max()))
    return _Checked(traj, tau, s), x_limit


def _settle_on_request(st: _Stages, grid: np.ndarray, x_limit: np.ndarray, cap: np.ndarray, x: np.ndarray,
                       window: float, path: JointPath, requested: RequestedTiming) -> tuple[np.ndarray, np.ndarray]:
    """Caps and profile whose requested stretch lasts as requested, where the caps set its pace.

    Stopping at the end, and the filter's half window there, make the stretch last longer than its caps
    say; where the caps, not the limits, hold the profile (nearly everywhere on the stretch), the caps
    are raised by that much once.
    """
    k0 = int(np.searchsorted(grid, path.waypoint_s[requested.first + 1]))
    on = slice(k0, len(grid) - 1)
    if np.mean(x[on] >= 0.97 * cap[on]) < 0.9:
        return cap, x  # the limits set the pace: it is as fast as they allow
    law = TimeLaw(grid, x, window)
    longer = law.raw_duration_s - law.t[k0] + window / 2 - requested.duration_s
    if longer <= 1e-3 * requested.duration_s:
        return cap, x
    gain = requested.duration_s / max(requested.duration_s - longer, 0.8 * requested.duration_s)
    cap = cap * gain ** 2
    return cap, _sweep(st, np.minimum(x_limit, cap))


def _limit_ratios(traj: TimedTrajectory, v_lim: np.ndarray, a_lim: np.ndarray, config: TimingConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per sample at check_hz: the time stretch that sample needs to stay within every limit; tau; s.

    Between samples dt apart a velocity (smooth, its second derivative the jerk) can peak at most
    j dt^2 / 8 above its samples and an acceleration (continuous, its slope the jerk) j dt / 2, with j
    the largest jerk of the sample and its neighbours; the jerk gets 2 %. Stretching time by k divides
    velocity by k, acceleration by k^2 and jerk by k^3. Each sample is first judged by bounds (the
    path's largest derivatives on its segment times the law's): only where those do not already keep
    it within the limits are the joints evaluated exactly.
    """
    dt = 1.0 / config.check_hz
    tau = np.linspace(0.0, traj.duration_s, max(int(math.ceil(traj.duration_s * config.check_hz)), 2) + 1)
    s, sd, sdd, sddd = traj.law.derivatives(tau)
    asdd, asddd = np.abs(sdd), np.abs(sddd)  # s' >= 0: the law never goes back
    path = traj.path
    i = np.clip(np.searchsorted(path.knots, s, side="right") - 1, 0, len(path.h) - 1)
    b1, b2, b3 = path.segment_bounds()
    v_min, a_min, jerk = float(v_lim.min()), float(a_lim.min()), config.jerk_rad_s3

    def ratio(r_v: np.ndarray, r_a: np.ndarray, j_near: np.ndarray) -> np.ndarray:
        return np.maximum(np.maximum(r_v + j_near * (dt * dt / 8 / v_min), np.sqrt(r_a + j_near * (dt / 2 / a_min))),
                          np.cbrt(j_near * (1.02 / jerk)))

    j_row = b3.max(axis=1)[i] * sd ** 3 + 3.0 * b2.max(axis=1)[i] * sd * asdd + b1.max(axis=1)[i] * asddd
    r = ratio((b1 / v_lim).max(axis=1)[i] * sd, (b2 / a_lim).max(axis=1)[i] * sd * sd + (b1 / a_lim).max(axis=1)[i] * asdd,
              _near(j_row))
    # exactly where the bounds do not settle it, and next to it (so those samples' margins use exact jerks)
    hot = _near((r > 0.999).astype(np.float64)) > 0
    if hot.any():
        v, a, j = traj._motion(s[hot], sd[hot], sdd[hot], sddd[hot])
        j_row[hot] = np.abs(j).max(axis=1)
        exact = ratio((np.abs(v) / v_lim).max(axis=1), (np.abs(a) / a_lim).max(axis=1), _near(j_row)[hot])
        r[hot] = np.minimum(r[hot], exact)  # both bound the sample: the bounds' and the exact values' ratio
    return r, tau, s


def _near(r: np.ndarray) -> np.ndarray:
    """The largest of each sample and its two neighbours."""
    out = r.copy()
    np.maximum(out[1:], r[:-1], out=out[1:])
    np.maximum(out[:-1], r[1:], out=out[:-1])
    return out


def _dilate(r: np.ndarray, half: int) -> np.ndarray:
    """The running maximum of r over +-half samples."""
    padded = np.pad(r, half, mode="edge")
    return np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).max(axis=1)


def _requested_caps(path: JointPath, grid: np.ndarray, per: int, requested: RequestedTiming, n: int) -> np.ndarray:
    """Squared path-speed caps on the grid (G,): the requested timing's speed on its stretch, inf elsewhere.

    Each waypoint of the stretch gets the mean speed of its two segments (the ends, their one), and the
    cap runs linearly in s between them, so the profile follows the requested pace without steps.
    """
    dt = np.asarray(requested.dt_s, dtype=np.float64)
    first = int(requested.first)
    if first < 0 or first + len(dt) > n - 1 or not (np.isfinite(dt) & (dt > 0)).all():
        raise TimingError(f"requested timing: {len(dt)} positive intervals from waypoint {first} do not fit "
                          f"{n} waypoints")
    s = path.waypoint_s[first + 1:first + 2 + len(dt)]  # waypoint `first` is knot first + 1
    seg = np.maximum(np.diff(s) / dt, 1e-6)  # a waypoint repeating the last one must not stall the profile
    at = np.concatenate([seg[:1], (seg[:-1] + seg[1:]) / 2, seg[-1:]])
    cap = np.full(len(grid), np.inf)
    inside = (grid >= s[0]) & (grid <= s[-1])
    cap[inside] = np.interp(grid[inside], s, at) ** 2
    return cap
