"""The controller's per-tick arithmetic in C (`_tick.c`, built at install time as `services.rt_controller._tick`),
and the one block of memory it works on.

`Kernel()` makes one `_tick.State` (a C struct holding every array and scalar of the tick, inline) and
numpy views onto it, one per field, so the state machine (core.py), the follower (interpolation.py), the
PID (pid.py) and the state check (safety.py) read and write the memory the C functions work on: one
owner, one layout. `LAYOUT` is what this side expects of that struct; `load()` checks the module's own
table (`_tick.layout()`: names, offsets, types, shapes, from offsetof/sizeof) against it field by field
before anything touches the memory, and raises `NativeUnavailable` naming the first difference.

The per-tick methods are the C ones themselves (bound methods of the State: no Python layer); the two
of more than one argument take them by name only, so no call can swap them:

    bind(q_rad=, time_to_goal_s=)   the trajectory to follow, (n, 7) and (n,) float64; both None: none
    sample(t) -> arrived            the reference at t (and the PID's hand-over on a new segment), progress
    start(t)                        begin the bound trajectory at t from the measured angles
    rebase()                        the PID's hand-over absorbs `jump`
    check_state() -> int            -1, j (angle out of bounds) or 7 + j (speed above the fault threshold)
    path_check() -> int             -1, or the joint beyond the path tolerance
    configure()                     Pinocchio's configuration vector `qp` from `q`
    effort(dt_s=, g=, M=) -> ok     the PID effort into `tau` (g (7,), M (7, 7)); False when it is not finite

Calls keep the GIL and allocate nothing. Without the module, or with one built from other sources, the
controller does not start: `load()` raises NativeUnavailable naming it. Never imports zenoh.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from curvvae.native import NativeUnavailable, require

__all__ = ["LAYOUT", "Kernel", "check_layout", "load", "MODULE", "NJ"]

MODULE = "services.rt_controller._tick"
NJ = 7
_F8, _I8, _B1 = np.float64, np.int64, np.bool_

# _tick.c's ctl_t as this side expects it (align=True: numpy places fields as a C compiler does)
LAYOUT = np.dtype([
    # the controller (core.py): err, q_ref, tau, q adjacent (Controller.reported's rows)
    ("err", _F8, NJ), ("q_ref", _F8, NJ), ("tau", _F8, NJ), ("q", _F8, NJ),
    ("dq", _F8, NJ), ("dq_ref", _F8, NJ), ("tau_ff", _F8, NJ), ("sat_ticks", _I8, NJ), ("progress", _F8),
    # the follower (interpolation.py)
    ("t0", _F8), ("t_start", _F8), ("t_goal", _F8), ("index", _I8),
    ("arrived", _B1), ("rebased", _B1),
    ("jump", _F8, NJ), ("q_start", _F8, NJ), ("q_goal", _F8, NJ), ("slope", _F8, NJ),
    # the PID (pid.py): gains, then state
    ("kp", _F8, NJ), ("ki", _F8, NJ), ("kd", _F8, NJ), ("ilim", _F8, NJ), ("elim", _F8, NJ),
    ("vff", _F8), ("handover_s", _F8), ("ff_filter_s", _F8),
    ("integral", _F8, NJ), ("handover", _F8, NJ), ("dq_ff", _F8, NJ), ("u", _F8, NJ), ("raw", _F8, NJ),
    ("saturated", _B1, NJ),
    # the state check (safety.py) and the path tolerance
    ("lo", _F8, NJ), ("hi", _F8, NJ), ("vfault", _F8), ("path_tol", _F8),
    # Pinocchio's configuration vector and where the angles go in it
    ("qp", _F8, 2 * NJ), ("n_cont", _I8), ("n_rev", _I8),
    ("cont_j", _I8, NJ), ("cos_k", _I8, NJ), ("sin_k", _I8, NJ), ("rev_j", _I8, NJ), ("rev_k", _I8, NJ),
], align=True)

_checked: set[int] = set()  # id of each module object whose layout passed


def _describe(dtype: np.dtype, offset: int) -> tuple[int, str, tuple[int, ...]]:
    base, shape = (dtype.subdtype if dtype.subdtype is not None else (dtype, ()))
    return offset, f"{base.kind}{base.itemsize}", tuple(shape)


def check_layout(table, size: int, expected: np.dtype = LAYOUT) -> None:
    """The module's table of (name, offset, type, shape) rows against `expected`, field by field, and
    the struct's size; NativeUnavailable naming the first field that differs."""
    rows = [(str(name), int(offset), str(kind), tuple(int(n) for n in shape)) for name, offset, kind, shape in table]
    names = [r[0] for r in rows]
    if names != list(expected.names):
        raise NativeUnavailable(f"{MODULE}'s state has the fields {names}, this side expects {list(expected.names)}")
    for name, offset, kind, shape in rows:
        want = _describe(*expected.fields[name][:2])
        if (offset, kind, shape) != want:
            raise NativeUnavailable(f"{MODULE}'s field {name!r} is at offset {offset}, type {kind}, shape {shape}; "
                                    f"this side expects offset {want[0]}, type {want[1]}, shape {want[2]}")
    if size != expected.itemsize:
        raise NativeUnavailable(f"{MODULE}'s state is {size} bytes, this side expects {expected.itemsize}")


def load() -> ModuleType:
    """The extension module, its layout checked (once); NativeUnavailable naming it when it is missing."""
    module = require(MODULE, "the realtime controller (its tick)")
    if id(module) not in _checked:
        check_layout(module.layout(), module.SIZE)
        _checked.add(id(module))
    return module


class Kernel:
    """One controller's state block and its per-tick methods (see the module docstring).

    Every field of `LAYOUT` is an attribute: arrays as (n,) views, scalars as (1,) views (read `[0]`).
    """

    def __init__(self) -> None:
        self.state = load().State()
        record = np.frombuffer(self.state, dtype=LAYOUT)  # (1,): a view, writable, keeps the State alive
        for name in LAYOUT.names:
            view = record[name]
            setattr(self, name, view if view.ndim == 1 else view[0])
        base = LAYOUT.fields["err"][1]
        self.reported = np.ndarray((4, NJ), np.float64, self.state, base)  # err, q_ref, tau, q
        s = self.state
        self.bind, self.start, self.sample, self.rebase = s.bind, s.start, s.sample, s.rebase
        self.check_state, self.path_check, self.configure, self.effort = (s.check_state, s.path_check, s.configure,
                                                                          s.effort)
