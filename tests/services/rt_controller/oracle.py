"""The controller's tick stated from its equations, in plain numpy: the test oracle of `_tick.c`.

The law (services/rt_controller/README.md, "The effort law"; interpolation.py, pid.py, safety.py):

    reference   heading for waypoint i, taken at tick t_s from the measured angles q_s:
                    q_ref(t) = q_s + (Q_i - q_s) (t - t_s) / (t0 + T_i - t_s),  dq_ref = its slope
                on the first tick at or after t0 + T_i: head for the first waypoint whose time has not come
                (those that passed between two ticks are skipped), from the measured angles, the hand-over
                absorbing the jump q - Q_i; after the last waypoint's time the reference stays on it
    effort      e = q_ref - q
                v = dq_ref + (v - dq_ref) exp(-dt / tau_f)                    (tau_f = 0: v = dq_ref)
                I = clip(I + Ki e dt, +-I_lim), except for a joint whose effort is clipped with e pushing
                    further into the limit: it keeps its previous I
                u = Kp e + h + I + Kd (ff v - dq),   raw = g(q) + M(q) u,   tau = clip(raw, +-tau_lim)
                h = h exp(-dt / tau_h) after each effort; re-basing by a jump: h = h - Kp jump
    state check q outside [lo, hi] (NaN too), then a NaN speed, then the fastest |dq| above v_fault
    path check  the joint with the largest |q_ref - q|, when above the path tolerance
    configure   Pinocchio's configuration: (cos, sin) of a continuous joint's angle, a revolute one's angle

Each step reads the tick's state (the kernel's fields: `k` below) and writes what it computes, written as
the equations read, in numpy's own order of evaluation. So it agrees with the C to
rounding, not to the bit: compare with `agree` (its tolerance is justified there). `LawKernel` is a
`kernel.Kernel` whose per-tick methods are these functions, so the whole controller (core.py's state
machine) can run on the law for a closed-loop comparison.

Not shipped: the C is the controller's only implementation.
"""

from __future__ import annotations

import numpy as np

from services.rt_controller.kernel import LAYOUT, NJ, Kernel

INSTANT_S = 1e-9  # a segment shorter than this is no segment: the reference is its goal at once


# -- the reference -------------------------------------------------------------------------------------


def begin_segment(k, q_traj: np.ndarray, t_traj: np.ndarray, i: int, t: float) -> None:
    """Head for waypoint i from the measured angles k.q, at control time t."""
    k.q_start[:] = k.q
    k.q_goal[:] = q_traj[i]
    k.t_start[0] = t
    k.t_goal[0] = k.t0[0] + t_traj[i]
    span = k.t_goal[0] - t
    if span > INSTANT_S:
        k.slope[:] = (k.q_goal - k.q_start) / span
    else:
        k.q_start[:] = k.q_goal
        k.slope[:] = 0.0


def rebase(k) -> None:
    """The reference jumped by k.jump: the hand-over keeps Kp e + h what it was (unless there is none)."""
    if k.handover_s[0] != 0.0:
        k.handover[:] = k.handover - k.kp * k.jump


def sample(k, q_traj: np.ndarray | None, t_traj: np.ndarray | None, t: float) -> bool:
    """The reference at control time t; True once past the last waypoint's time (or with no trajectory)."""
    k.rebased[0] = False
    bound = t_traj is not None
    if bound and not k.arrived[0] and t >= k.t_goal[0]:
        n = len(t_traj)
        # the first waypoint after the current one whose time (from the start) has not come
        i = max(int(k.index[0]) + 1, 0, int(np.searchsorted(t_traj, t - k.t0[0], side="right")))
        if i >= n:
            k.index[0], k.arrived[0] = n - 1, True
            k.q_goal[:] = q_traj[-1]
            k.slope[:] = 0.0
        else:
            k.jump[:] = k.q - k.q_goal  # the reference was on the old goal, whose time has passed
            k.index[0] = i
            begin_segment(k, q_traj, t_traj, i, t)
            k.rebased[0] = True
            rebase(k)
    if k.arrived[0] or not bound:
        k.q_ref[:] = k.q_goal
        k.dq_ref[:] = 0.0
    else:
        span = k.t_goal[0] - k.t_start[0]
        fraction = (t - k.t_start[0]) / span if span > INSTANT_S else 1.0
        k.q_ref[:] = k.q_start + (k.q_goal - k.q_start) * fraction
        k.dq_ref[:] = k.slope
    if bound:
        k.progress[0] = np.clip((t - k.t0[0]) / t_traj[-1], 0.0, 1.0)
    else:
        k.progress[0] = 1.0 if k.arrived[0] else 0.0
    return bool(k.arrived[0])


# -- the effort ----------------------------------------------------------------------------------------


def effort(k, dt: float, g: np.ndarray, M: np.ndarray) -> bool:
    """The effort law, one tick: into k.tau; False when an effort is not finite."""
    e = k.q_ref - k.q
    k.err[:] = e
    if k.ff_filter_s[0] > 0.0:
        k.dq_ff[:] = k.dq_ref + (k.dq_ff - k.dq_ref) * np.exp(-dt / k.ff_filter_s[0])
    else:
        k.dq_ff[:] = k.dq_ref
    lim = k.elim

    def output(integral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = k.kp * e + k.handover + integral + k.kd * (k.vff[0] * k.dq_ff - k.dq)
        return u, g + M @ u

    before = k.integral.copy()
    integral = np.clip(before + k.ki * e * dt, -k.ilim, k.ilim)
    u, raw = output(integral)
    pushing_out = ((raw > lim) & (e > 0.0)) | ((raw < -lim) & (e < 0.0))
    if pushing_out.any():
        integral = np.where(pushing_out, before, integral)
        u, raw = output(integral)
    tau = np.clip(raw, -lim, lim)
    k.integral[:], k.u[:], k.raw[:], k.tau[:] = integral, u, raw, tau
    k.saturated[:] = tau != raw
    k.sat_ticks[:] += k.saturated
    k.tau_ff[:] = g
    if k.handover_s[0] > 0.0:
        k.handover[:] = k.handover * np.exp(-dt / k.handover_s[0])
    return bool(np.isfinite(tau).all())


# -- the checks and the configuration --------------------------------------------------------------------


def check_state(k) -> int:
    """-1, j (joint j's angle out of bounds, NaN included) or NJ + j (joint j's speed: NaN, or the fastest above
    the fault threshold)."""
    outside = ~((k.q >= k.lo) & (k.q <= k.hi))
    if outside.any():
        return int(np.argmax(outside))
    if np.isnan(k.dq).any():
        return NJ + int(np.argmax(np.isnan(k.dq)))
    speed = np.abs(k.dq)
    return NJ + int(np.argmax(speed)) if speed.max() > k.vfault[0] else -1


def path_check(k) -> int:
    """-1, or the joint furthest from its reference when that is beyond the path tolerance."""
    off = np.abs(k.q_ref - k.q)
    return int(np.argmax(off)) if off.max() > k.path_tol[0] else -1


def configure(k) -> None:
    """Pinocchio's configuration vector from the angles, as the layout fields place them."""
    cont, rev = slice(0, int(k.n_cont[0])), slice(0, int(k.n_rev[0]))
    angle = k.q[k.cont_j[cont]]
    k.qp[k.cos_k[cont]], k.qp[k.sin_k[cont]] = np.cos(angle), np.sin(angle)
    k.qp[k.rev_k[rev]] = k.q[k.rev_j[rev]]


# -- comparing with the C ------------------------------------------------------------------------------

# Each float the tick computes is a short chain of roundings: at most a few dozen products and sums (the
# longest, raw = g + M u, is 7 products of terms that are themselves sums of 5). Two orders of evaluation of
# such a chain differ by at most n·eps·(sum of the terms' magnitudes), eps = 2**-53 ~ 1.1e-16, so by well
# under 1e-13 of the magnitude. RTOL = 1e-12 is that bound with a margin of ten; it is still 1e-8 of the
# smallest deliberate change a wrong law makes in these tests (a term missing, a gain on the wrong joint,
# a sign). The magnitude is the field's own largest value, or 1 (the tick's quantities are O(1) to O(1e4)
# in rad, s, N·m), so a field that is exactly 0 on one side (an error re-based to 0) still has room for the
# other side's rounding. Integers and flags (indices, counts, saturation, arrival) must be equal.
RTOL = 1e-12


def _fields() -> tuple[list, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The block's float fields as indices of its 8-byte words (every float64 field is aligned), each field's
    first index and length, and the bytes of every other field (integers and flags)."""
    floats, words, other = [], [], []
    for name in LAYOUT.names:
        dtype, offset = LAYOUT.fields[name][:2]
        base, shape = dtype.subdtype if dtype.subdtype is not None else (dtype, ())
        n = int(np.prod(shape))
        if base.kind == "f":
            floats.append((name, len(words), n))
            words.extend(range(offset // 8, offset // 8 + n))
        else:
            other.extend(range(offset, offset + base.itemsize * n))
    return (floats, np.array(words), np.array([f[1] for f in floats]), np.array([f[2] for f in floats]),
            np.array(other))


_FLOATS, _WORDS, _STARTS, _LENGTHS, _OTHER = _fields()


def agree(c: Kernel, law: Kernel, what: str, rtol: float = RTOL) -> None:
    """Every float field of the C kernel `c` within `rtol` of the law's (RTOL's comment says why), NaN where the
    law has NaN, integers and flags equal; AssertionError naming the fields that are not."""
    raw_c, raw_law = np.frombuffer(c.state, np.uint8), np.frombuffer(law.state, np.uint8)
    a = raw_c[:len(raw_c) // 8 * 8].view(np.float64)[_WORDS]
    b = raw_law[:len(raw_law) // 8 * 8].view(np.float64)[_WORDS]
    nan = np.isnan(a) | np.isnan(b)
    size = np.where(nan, 0.0, np.maximum(np.abs(a), np.abs(b)))
    scale = np.repeat(np.maximum(1.0, np.maximum.reduceat(size, _STARTS)), _LENGTHS)
    ok = np.where(nan, np.isnan(a) == np.isnan(b), np.abs(a - b) <= rtol * scale)
    if ok.all() and np.array_equal(raw_c[_OTHER], raw_law[_OTHER]):
        return
    bad = [name for name, first, n in _FLOATS if not ok[first:first + n].all()]
    bad += [name for name in LAYOUT.names if np.asarray(getattr(c, name)).dtype.kind != "f"
            and not np.array_equal(getattr(c, name), getattr(law, name))]
    raise AssertionError(f"after {what}: " + "; ".join(
        f"{name}: C {np.asarray(getattr(c, name)).tolist()} law {np.asarray(getattr(law, name)).tolist()}"
        for name in bad))


class LawKernel(Kernel):
    """A `kernel.Kernel` (the same block of C memory, the same views) whose per-tick methods are the law above,
    with the C methods' signatures."""

    def __init__(self) -> None:
        super().__init__()
        self._q_traj: np.ndarray | None = None
        self._t_traj: np.ndarray | None = None
        self.bind, self.start, self.sample, self.rebase = self._bind, self._start, self._sample, self._rebase
        self.check_state, self.path_check = (lambda: check_state(self)), (lambda: path_check(self))
        self.configure, self.effort = (lambda: configure(self)), self._effort

    def _bind(self, *, q_rad, time_to_goal_s) -> None:
        self._q_traj, self._t_traj = q_rad, time_to_goal_s

    def _start(self, t_s: float) -> None:
        self.t0[0], self.arrived[0], self.index[0] = t_s, False, 0
        begin_segment(self, self._q_traj, self._t_traj, 0, t_s)

    def _sample(self, t_s: float) -> bool:
        return sample(self, self._q_traj, self._t_traj, t_s)

    def _rebase(self) -> None:
        rebase(self)

    def _effort(self, *, dt_s: float, g: np.ndarray, M: np.ndarray) -> bool:
        return effort(self, dt_s, np.asarray(g), np.asarray(M))
