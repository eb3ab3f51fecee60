"""The test oracle of the controller's tick: `_tick.c`'s arithmetic written again in numpy.

`NumpyKernel` is a `kernel.Kernel` (the same block of C memory, the same numpy views) whose per-tick
methods are numpy instead of C: the reference along the paper's segment (with the PID's hand-over
re-basing and the progress), the state check, the path tolerance, Pinocchio's configuration vector and
the PID effort scaled by M(q) plus g(q). `Controller(config, dynamics, kernel=NumpyKernel())` runs the
whole state machine on it, so tests can hold the C tick to it: the same steps, operation for
operation in the same order (M·u column by column, the C library's cos and sin), so the results agree
to the last bit.

Not shipped: the C is the controller's only implementation.
"""

from __future__ import annotations

import math

import numpy as np

from services.rt_controller.kernel import NJ, Kernel


class NumpyKernel(Kernel):
    def __init__(self) -> None:
        super().__init__()
        self._q_traj: np.ndarray | None = None
        self._t_traj: np.ndarray | None = None
        self._tmp = np.zeros(NJ)
        self._a = np.zeros(NJ)
        self._col = np.zeros(NJ)
        self._prev_i = np.zeros(NJ)
        self._m = [np.zeros(NJ, dtype=bool) for _ in range(3)]
        # the C methods bound by Kernel, replaced by this file's
        self.bind, self.start, self.sample, self.rebase = self._bind, self._start, self._sample, self._rebase
        self.check_state, self.path_check, self.configure, self.effort = (self._check_state, self._path_check,
                                                                          self._configure, self._effort)

    # -- the follower (interpolation.py's WaypointFollower) ------------------------------------

    def _bind(self, q_rad, time_to_goal_s) -> None:
        self._q_traj, self._t_traj = q_rad, time_to_goal_s

    def _start(self, t_s: float) -> None:
        self.t0[0] = t_s
        self.arrived[0] = False
        self.index[0] = 0
        self._begin_segment(0, t_s)

    def _begin_segment(self, i: int, t_s: float) -> None:
        np.copyto(self.q_start, self.q)
        np.copyto(self.q_goal, self._q_traj[i])
        self.t_start[0] = t_s
        self.t_goal[0] = self.t0[0] + float(self._t_traj[i])
        span = self.t_goal[0] - t_s
        if span > 1e-9:
            np.subtract(self.q_goal, self.q_start, out=self.slope)
            np.divide(self.slope, span, out=self.slope)
        else:  # a goal at this very instant: the reference is the goal itself
            np.copyto(self.q_start, self.q_goal)
            self.slope.fill(0.0)

    def _sample(self, t_s: float) -> bool:
        self.rebased[0] = False
        times = self._t_traj
        if times is not None and not self.arrived[0] and t_s >= self.t_goal[0]:
            n = times.shape[0]
            i = max(int(self.index[0]) + 1, 0)
            rel = t_s - self.t0[0]
            while i < n and times[i] <= rel:  # skip waypoints whose time already passed (dense or late)
                i += 1
            if i >= n:
                self.index[0] = n - 1
                self.arrived[0] = True
                np.copyto(self.q_goal, self._q_traj[n - 1])
                self.slope.fill(0.0)
            else:
                # the reference at this instant was the old goal (its time has passed): jump = q - old goal
                np.subtract(self.q, self.q_goal, out=self.jump)
                self.index[0] = i
                self._begin_segment(i, t_s)
                self.rebased[0] = True
                self._rebase()
        if self.arrived[0] or times is None:
            np.copyto(self.q_ref, self.q_goal)
            self.dq_ref.fill(0.0)
        else:  # q_ref = q_start + slope * (t - t_start)
            np.multiply(self.slope, t_s - self.t_start[0], out=self._tmp)
            np.add(self.q_start, self._tmp, out=self.q_ref)
            np.copyto(self.dq_ref, self.slope)
        if times is None:
            self.progress[0] = 1.0 if self.arrived[0] else 0.0
        else:
            self.progress[0] = min(1.0, max(0.0, (t_s - self.t0[0]) / float(times[-1])))
        return bool(self.arrived[0])

    # -- the PID (pid.py's JointPid) -----------------------------------------------------------

    def _rebase(self) -> None:
        if self.handover_s[0] == 0.0:
            return
        np.multiply(self.kp, self.jump, out=self._a)
        np.subtract(self.handover, self._a, out=self.handover)

    def _effort(self, dt_s: float, g: np.ndarray, M: np.ndarray) -> bool:
        np.subtract(self.q_ref, self.q, out=self.err)
        if self.ff_filter_s[0] > 0.0:
            np.subtract(self.dq_ref, self.dq_ff, out=self._a)
            self._a *= -math.expm1(-dt_s / self.ff_filter_s[0])
            self.dq_ff += self._a
        else:
            np.copyto(self.dq_ff, self.dq_ref)
        np.copyto(self._prev_i, self.integral)
        np.multiply(self.ki, self.err, out=self._a)  # I += Ki * e * dt, clamped
        self._a *= dt_s
        self.integral += self._a
        np.clip(self.integral, -self.ilim, self.ilim, out=self.integral)
        self._output(g, M)
        hi, lo, tmp = self._m
        np.greater(self.raw, self.elim, out=hi)
        np.greater(self.err, 0.0, out=tmp)
        np.logical_and(hi, tmp, out=hi)
        np.less(self.raw, -self.elim, out=lo)
        np.less(self.err, 0.0, out=tmp)
        np.logical_and(lo, tmp, out=lo)
        np.logical_or(hi, lo, out=hi)
        if hi.any():
            np.copyto(self.integral, self._prev_i, where=hi)
            self._output(g, M)
        np.clip(self.raw, -self.elim, self.elim, out=self.tau)
        np.not_equal(self.tau, self.raw, out=self.saturated)
        self.sat_ticks += self.saturated
        np.copyto(self.tau_ff, g)
        if self.handover_s[0] > 0.0:  # fades from the next tick on
            self.handover *= math.exp(-dt_s / self.handover_s[0])
        return math.isfinite(float(self.tau.sum()))

    def _output(self, g: np.ndarray, M: np.ndarray) -> None:
        u, a = self.u, self._a
        np.multiply(self.kp, self.err, out=u)  # P
        u += self.handover
        u += self.integral  # I
        np.multiply(self.dq_ff, self.vff[0], out=a)  # D on measurement + velocity feed-forward
        np.subtract(a, self.dq, out=a)
        a *= self.kd
        u += a
        # M·u column by column (the C's order of additions; np.matmul adds in its own order)
        self.raw.fill(0.0)
        for j in range(NJ):
            np.multiply(M[:, j], u[j], out=self._col)
            self.raw += self._col
        self.raw += g

    # -- the checks (safety.py's StateCheck, core.py's path tolerance) ------------------------------

    def _check_state(self) -> int:
        bad = ~((self.q >= self.lo) & (self.q <= self.hi))
        if bad.any():
            return int(np.flatnonzero(bad)[0])
        if np.isnan(self.dq).any():
            return NJ + int(np.flatnonzero(np.isnan(self.dq))[0])
        speed = np.abs(self.dq)
        return NJ + int(np.argmax(speed)) if float(speed.max()) > self.vfault[0] else -1

    def _path_check(self) -> int:
        e = np.abs(self.q_ref - self.q)
        return int(np.argmax(e)) if float(e.max()) > self.path_tol[0] else -1

    # -- Pinocchio's configuration vector (curvvae.robot.kinematics.Kinematics.configuration) -----------

    def _configure(self) -> None:
        nc, nr = int(self.n_cont[0]), int(self.n_rev[0])
        for k in range(nc):  # the C library's cos and sin, as the C calls them (numpy's round differently)
            a = float(self.q[self.cont_j[k]])
            self.qp[self.cos_k[k]], self.qp[self.sin_k[k]] = math.cos(a), math.sin(a)
        self.qp[self.rev_k[:nr]] = self.q[self.rev_j[:nr]]
