"""The steady tick in C (`_tick.c`), bound to one Controller's own arrays.

`TickKernel(core)` points the C struct at the controller's, the follower's and
the PID's preallocated numpy arrays, and at Pinocchio's `data.g` / `data.M`;
both the Python code and the C code then read and write the same memory, so a
tick may take either path and the next one carries on. `Controller.tick`
calls `reference` → `dynamics` → `effort` when nothing but time moved on (see
there); everything else stays in Python. `StateReader` and `EffortEncoder`
are the wire's fast paths (canonical bytes only; the generic codec decides,
and words the errors, for anything else).

`load()` compiles the C file once per machine (curvvae.native); without a C
compiler the controller runs its numpy path (`kernel_unavailable()` says why).
The library is loaded with `PyDLL`: calls keep the GIL (a few µs each; with
`CDLL` every call would hand the GIL to whichever thread wants it).

Never imports zenoh.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import pinocchio as pin

from curvvae.native import Library, NativeUnavailable

__all__ = ["load", "kernel_unavailable", "TickKernel", "StateReader", "EffortEncoder", "NEW", "SEEN", "DECLINED",
           "OK", "BAIL"]

_SOURCE = Path(__file__).with_name("_tick.c")
_FLAGS = ["-O2", "-ffp-contract=off", "-fno-math-errno"]
NJ = 7
OK = 0
BAIL = {1: "state check", 2: "arrived", 3: "path tolerance"}  # ctl_reference's other answers: run the numpy tick

_P, _D, _I64 = ctypes.c_void_p, ctypes.c_double, ctypes.c_int64


class _Ctl(ctypes.Structure):
    """ctl_t in _tick.c, field for field."""

    _fields_ = [
        # controller (core.py)
        *[(name, _P) for name in ("q", "dq", "q_ref", "dq_ref", "err", "tau", "tau_ff", "sat_ticks")],
        # follower (interpolation.py) and the trajectory it follows
        *[(name, _P) for name in ("fs", "jump", "q_start", "q_goal", "slope", "traj_q", "traj_t")],
        ("traj_n", _I64),
        # PID (pid.py)
        *[(name, _P) for name in ("kp", "ki", "kd", "ilim", "elim")],
        ("vff", _D), ("handover_s", _D), ("ff_filter_s", _D),
        *[(name, _P) for name in ("integral", "handover", "dq_ff", "u", "raw", "saturated")],
        # state check (safety.py) and path tolerance
        ("lo", _P), ("hi", _P), ("vfault", _D), ("path_tol", _D),
        # Pinocchio's configuration vector, its layout, and its data's g(q) and M(q)
        ("qp", _P), ("n_cont", _I64), ("n_rev", _I64),
        *[(name, _I64 * NJ) for name in ("cont_j", "cos_k", "sin_k", "rev_j", "rev_k")],
        ("g", _P), ("M", _P),
    ]


def _check(lib) -> str | None:
    """The C structs and their ctypes mirrors (_Ctl, _Rd below) have the same size."""
    for c_name, size, struct in (("ctl_t", lib.ctl_abi(), _Ctl), ("rd_t_out", lib.ctl_rd_abi(), _Rd)):
        if size != ctypes.sizeof(struct):
            return f"_tick.c's {c_name} is {size} bytes, fasttick.{struct.__name__} {ctypes.sizeof(struct)}"
    return None


_LIB = Library(_SOURCE, _FLAGS, {
    "ctl_abi": (ctypes.c_int, []),
    "ctl_reference": (ctypes.c_int, [_P, _D, ctypes.c_int, _P]),
    "ctl_effort": (ctypes.c_int, [_P, _D]),
    "ctl_encode_effort": (ctypes.c_int, [_P, _D, ctypes.c_uint64, _P]),
    "ctl_rd_abi": (ctypes.c_int, []),
    "ctl_decode_state": (ctypes.c_int, [ctypes.c_char_p, _I64, _P]),
}, check=_check, py=True)


def load():
    """The library, or None (then `kernel_unavailable()` says why)."""
    return _LIB.get()


def kernel_unavailable() -> str | None:
    return _LIB.error


def _addr(a: np.ndarray, dtype=np.float64, size: int = NJ) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous or a.size != size:
        raise ValueError(f"expected a contiguous {dtype.__name__} array of {size}, got {a.dtype} {a.shape}")
    return a.ctypes.data


class TickKernel:
    """The C tick for one Controller (and its thread: Pinocchio's data is reused)."""

    def __init__(self, core) -> None:
        lib = _LIB.require()
        self._reference, self._effort = lib.ctl_reference, lib.ctl_effort
        pid, gains, follower, check = core.pid, core.pid.gains, core.follower, core.state_check
        kin = core.dynamics.kinematics
        self._model, self._data = kin.model, kin.data
        self._qp = kin.configuration(core.q_rad)  # Pinocchio's reused configuration buffer, written by ctl_reference
        g, M = core.dynamics.gravity_nm, core.dynamics.inertia  # views into Pinocchio's data (fixed addresses)
        if not (M.flags.f_contiguous or M.flags.c_contiguous):  # symmetric: either order reads the same
            raise NativeUnavailable(f"unexpected Pinocchio data layout: M is {M.strides}")
        self._follower = follower
        self._bound = None  # the trajectory whose arrays the struct points at
        c = self._c = _Ctl()
        for name, a in (("q", core.q_rad), ("dq", core.dq_rad_s), ("q_ref", core.q_ref_rad),
                        ("dq_ref", core.dq_ref_rad_s), ("err", core.error_rad), ("tau", core.tau_nm),
                        ("tau_ff", core.tau_ff_nm), ("jump", follower.jump), ("q_start", follower._q_start),
                        ("q_goal", follower._q_goal), ("slope", follower._slope), ("kp", gains.kp),
                        ("ki", gains.ki), ("kd", gains.kd), ("ilim", gains.i_limit), ("elim", gains.effort_limit_nm),
                        ("integral", pid.integral), ("handover", pid.handover), ("dq_ff", pid.dq_ff), ("u", pid.u),
                        ("raw", pid.raw_nm), ("lo", check.lo), ("hi", check.hi)):
            setattr(c, name, _addr(a))
        c.sat_ticks = _addr(core.saturated_ticks, np.int64)
        c.saturated = _addr(pid.saturated, np.bool_)
        c.fs = _addr(follower._s, size=follower._s.size)
        c.vff, c.handover_s, c.ff_filter_s = gains.velocity_feedforward, gains.handover_s, gains.feedforward_filter_s
        c.vfault, c.path_tol = check.velocity_fault_rad_s, core.config.path_tolerance_rad
        c.qp = _addr(self._qp, size=self._qp.size)
        layout = kin.configuration_layout()
        c.n_cont, c.n_rev = len(layout["cont_j"]), len(layout["rev_j"])
        for name, idx in layout.items():
            getattr(c, name)[:len(idx)] = [int(i) for i in idx]
        c.g, c.M = g.ctypes.data, M.ctypes.data
        self._ptr = ctypes.addressof(c)
        self._progress = ctypes.c_double(0.0)
        self._progress_ptr = ctypes.addressof(self._progress)
        self._arrays = (core, pid, follower, check, core.dynamics)  # the memory the struct points into stays alive

    def reference(self, t_s: float, tracking: bool) -> int:
        """The reference, checks and error at `t_s`; OK, or a BAIL code: why the general tick must run
        (then nothing was changed)."""
        traj = self._follower.trajectory
        if traj is not self._bound:
            self._bind(traj)
        return self._reference(self._ptr, t_s, tracking, self._progress_ptr)

    @property
    def progress(self) -> float:
        return self._progress.value

    def dynamics(self) -> None:
        """g(q) and M(q) into Pinocchio's data, at the configuration `reference` wrote."""
        pin.computeGeneralizedGravity(self._model, self._data, self._qp)
        pin.crba(self._model, self._data, self._qp)

    def effort(self, dt_s: float) -> bool:
        """The PID effort into the controller's tau_nm; False when it is not finite."""
        return bool(self._effort(self._ptr, dt_s))

    def _bind(self, traj) -> None:
        c = self._c
        if traj is None:
            c.traj_q = c.traj_t = None
            c.traj_n = 0
        else:
            c.traj_q, c.traj_t = traj.q_rad.ctypes.data, traj.time_to_goal_s.ctypes.data
            c.traj_n = traj.n_waypoints
        self._bound = traj


class _Rd(ctypes.Structure):
    """rd_t_out in _tick.c, field for field."""

    _fields_ = [("q", _P), ("dq", _P), ("stamp_s", _D), ("seq", ctypes.c_uint64), ("last_seq", ctypes.c_uint64),
                ("have_last", _I64)]


NEW, SEEN, DECLINED = 0, 1, -1  # StateReader.read


class StateReader:
    """RobotState's canonical bytes straight into the controller's measured-state arrays.

    `read(payload)`: NEW (a seq not seen last: `q_rad` and `dq_rad_s` written), SEEN (the seq last
    taken: nothing written) or DECLINED (not the canonical encoding: nothing written, ask
    RobotState.decode). `stamp_s` and `seq` describe the payload after NEW and SEEN. A state taken
    another way must be reported with `taken(seq)`, so the next comparison is against it.
    """

    def __init__(self, q_rad: np.ndarray, dq_rad_s: np.ndarray) -> None:
        lib = _LIB.require()
        self._decode = lib.ctl_decode_state
        self.q_rad, self.dq_rad_s = q_rad, dq_rad_s  # kept alive: written by address
        self._rd = _Rd(q=_addr(q_rad), dq=_addr(dq_rad_s))
        self._ptr = ctypes.addressof(self._rd)

    def read(self, payload: bytes) -> int:
        return self._decode(payload, len(payload), self._ptr)

    def taken(self, seq: int) -> None:
        self._rd.last_seq, self._rd.have_last = seq, 1

    @property
    def stamp_s(self) -> float:
        return self._rd.stamp_s

    @property
    def seq(self) -> int:
        return self._rd.seq


class EffortEncoder:
    """RobotEffort.encode's bytes for one effort array (the controller's tau_nm), written by C
    (identical bytes, tested)."""

    def __init__(self, tau_nm: np.ndarray) -> None:
        lib = _LIB.require()
        self._encode = lib.ctl_encode_effort
        self._tau = tau_nm  # kept alive: the C call reads it by address
        self._tau_ptr = _addr(tau_nm)
        self._buf = ctypes.create_string_buffer(128)
        self._buf_ptr = ctypes.addressof(self._buf)

    def encode(self, stamp_s: float, seq: int) -> bytes:
        return ctypes.string_at(self._buf_ptr, self._encode(self._tau_ptr, stamp_s, seq, self._buf_ptr))
