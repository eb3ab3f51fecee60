"""Per-joint PID with gravity feed-forward, scaled by the joint-space inertia, for the 500 Hz tick.

Each joint has its own PID on its own error; its output is a joint
*acceleration*, which the arm's joint-space inertia M(q) turns into efforts:

    u   = Kp·e + h + I + Kd·(ff·v_ff − dq)          (rad/s², one PID per joint)
    I  += Ki·e·dt                                   (clamped to ±i_limit)
    tau = clip( g(q) + M(q)·u,  ±effort_limit )     (N·m, applied and published)
    e   = q_ref − q,  v_ff = the reference's slope dq_ref, low-passed;  h = hand-over, fading

Why M(q): the simulated Gen3 (like any rigid-body model without actuator
inertia) is badly conditioned for independent torque loops. Joints 1, 3 and 5
are nearly parallel at the home pose, so their joint-space inertia has strong
off-diagonal terms (M[0,2] = 0.44 kg·m² against M[2,2] = 0.27) and modes as
light as 0.007 kg·m²; the wrist's last joint is 0.0014 kg·m². Torque gains high
enough for the heavy modes make the light ones unstable at 500 Hz, and gains
stable for the light ones leave the heavy ones sluggish (measured: > 0.2 rad
errors on the 64-waypoint test trajectory). Scaling the per-joint PID outputs
by M(q) from Pinocchio gives every joint the same closed-loop dynamics at every
pose, so one set of gains holds everywhere. The identity for M gives the textbook
per-joint torque PID (gains are then in N·m units).

- Derivative on measurement: the D term acts on the measured joint velocity
  `dq`, never on a differentiated reference, so reference steps (a new segment
  starting from the measured angles, a new hold pose) never kick. `ff·v_ff` is
  a velocity feed-forward of the reference's known slope (`ff` = 1 by
  default): without it the damping drags every moving joint behind its
  reference by Kd·v/Kp. The slope is piecewise constant and steps at every
  waypoint (and from rest at a start, to rest at the end, at a preemption), so
  it goes through a first-order filter (`feedforward_filter_s`) before it
  reaches the effort: Kd·M·Δv would otherwise be a torque step of tens of N·m.
- Anti-windup by clamping: the integral is bounded by `i_limit`, and where a
  joint's effort is clipped at its limit the integral of that joint is not
  moved further in the direction that pushes into the limit (conditional
  integration).
- Bumpless re-basing: when the reference jumps by Δ (the paper's re-basing onto
  the measured angles, a preemption, a new hold pose), `rebase(Δ)` puts −Kp·Δ
  into the hand-over term `h`, which then fades with time constant
  `handover_s`: the effort does not step, and the P action moves to the new
  reference smoothly. (Not into the integral: it would stay there, and the
  integral's clamp would cut it.)

The per-tick step is C (`_tick.c`, through kernel.py); this module holds the
gains and the transitions. Never imports zenoh.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PidGains", "JointPid"]


class PidGains:
    """Per-joint gains and limits as float64 arrays (index i = joint_{i+1}); validated once, at load.

    Units with an inertia: kp 1/s², ki 1/s³, kd 1/s, i_limit rad/s² (the PID's output is an
    acceleration). With the identity for M, multiply by N·m·s²/rad.
    """

    def __init__(self, kp, ki, kd, i_limit, effort_limit_nm, velocity_feedforward: float = 1.0,
                 handover_s: float = 0.0, feedforward_filter_s: float = 0.0) -> None:
        arrays = {}
        for name, values in (("kp", kp), ("ki", ki), ("kd", kd), ("i_limit", i_limit),
                             ("effort_limit_nm", effort_limit_nm)):
            a = np.array(values, dtype=np.float64).reshape(-1)
            if not np.isfinite(a).all() or (a < 0).any():
                bad = int(np.flatnonzero(~np.isfinite(a) | (a < 0))[0])
                raise ValueError(f"PID {name} of joint_{bad + 1}: must be finite and >= 0, got {a[bad]!r}")
            arrays[name] = a
        lengths = {k: len(a) for k, a in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"PID gains and limits must all have one value per joint, got lengths {lengths}")
        if not np.isfinite(velocity_feedforward) or not 0.0 <= velocity_feedforward <= 1.0:
            raise ValueError(f"velocity_feedforward must be in [0, 1], got {velocity_feedforward!r}")
        self.kp, self.ki, self.kd = arrays["kp"], arrays["ki"], arrays["kd"]
        self.i_limit, self.effort_limit_nm = arrays["i_limit"], arrays["effort_limit_nm"]
        for name, value in (("handover_s", handover_s), ("feedforward_filter_s", feedforward_filter_s)):
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        self.velocity_feedforward = float(velocity_feedforward)
        self.handover_s = float(handover_s)
        self.feedforward_filter_s = float(feedforward_filter_s)
        self.n_joints = len(self.kp)

    @classmethod
    def from_bandwidth(cls, bandwidth_rad_s, i_limit, effort_limit_nm, **options):
        """Gains that put each joint's three closed-loop poles at −ω: (s + ω)³ = s³ + 3ω s² + 3ω² s + ω³."""
        w = np.asarray(bandwidth_rad_s, dtype=np.float64)
        return cls(3 * w**2, w**3, 3 * w, i_limit, effort_limit_nm, **options)


class JointPid:
    """The controller's effort law. Its gains (copied in once) and its state (integral, hand-over, fed-forward
    slope, output) live in the controller's kernel (kernel.py), and so does its per-tick step:
    `update(dt_s, g, M)` is `_tick.c`'s effort (e = kernel.q_ref - kernel.q, the law above, into
    `kernel.tau`; M (7, 7) symmetric, the identity for a plain torque PID); it returns False when the
    effort is not finite. Here: the transitions (`reset`, `rebase`)."""

    def __init__(self, gains: PidGains, kernel) -> None:
        if gains.n_joints != len(kernel.kp):
            raise ValueError(f"{gains.n_joints} PID gains for the kernel's {len(kernel.kp)} joints")
        self.gains = gains
        self._k = k = kernel
        for name, values in (("kp", gains.kp), ("ki", gains.ki), ("kd", gains.kd), ("ilim", gains.i_limit),
                             ("elim", gains.effort_limit_nm)):
            np.copyto(getattr(k, name), values)
        k.vff[0], k.handover_s[0], k.ff_filter_s[0] = (gains.velocity_feedforward, gains.handover_s,
                                                       gains.feedforward_filter_s)
        self.integral = k.integral  # the I term (rad/s² with an inertia)
        self.handover = k.handover  # P action carried over a reference jump, fading out (rad/s²)
        self.dq_ff = k.dq_ff  # the filtered reference slope fed forward (rad/s)
        self.u = k.u  # the PID's output before the inertia
        self.raw_nm = k.raw  # g + M·u before clipping
        self.saturated = k.saturated
        self.update = k.effort

    def reset(self, dq_ref_rad_s: np.ndarray | None = None) -> None:
        """Forget the integral and any hand-over (a fault, a fresh start); the feed-forward restarts at
        `dq_ref_rad_s` (default 0)."""
        self.integral.fill(0.0)
        self.handover.fill(0.0)
        if dq_ref_rad_s is None:
            self.dq_ff.fill(0.0)
        else:
            np.copyto(self.dq_ff, dq_ref_rad_s)

    def rebase(self, jump_rad: np.ndarray) -> None:
        """The reference jumped by `jump_rad` (written to `kernel.jump`): Kp·e + hand-over stays continuous
        across the jump (a no-op when `handover_s` is 0: the effort then steps with the reference)."""
        np.copyto(self._k.jump, jump_rad)
        self._k.rebase()
