"""Float arrays: the ``Floats`` kind, a float64 array of a symbolic shape such as ("K", "n", "D") or ("N", 7).

Two wire forms (proto/README.md, "Array encoding"): small vectors (1-D, at most 64 numbers) are plain
msgpack arrays of numbers; anything that can be large is the typed binary map
``{"dtype": "<f8" | "<f4", "shape": [...], "data": <bin>}``, read with ``numpy.frombuffer`` (no
per-element work). On the Python side every array is a read-only float64 ndarray, so a frozen message
stays valid. The checks: the wire form, the shape (bound across the message's fields, within its DIMS),
finite values, the range, strictly increasing values, a unit norm.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import Reason, _a, _expected, _got, _index, _Invalid
from .kinds import Kind, _Dims, _range_text

__all__ = ["Floats"]

_F64 = np.dtype(np.float64)
_F32 = np.dtype("<f4")
_DTYPES = {"<f8": _F64, "<f4": _F32}
_BIN_KEYS = ("dtype", "shape", "data")
_BIN_KEYSET = frozenset(_BIN_KEYS)
_MAX_LIST = 64  # numbers in a plain-list vector


def typed_array(a: np.ndarray) -> dict:
    """The typed binary map of a float64 array (the encoder's form: always <f8, C order)."""
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


class Floats(Kind):
    """A float64 array of a symbolic shape, e.g. ("K", "n", "D") or ("N", 7).

    ``wire="list"`` (1-D, at most 64 numbers): a plain msgpack array of numbers.
    ``wire="bin"``: the typed binary map. ``lo``, ``hi`` (``lo_open``): every value's range;
    ``increasing``: strictly increasing (1-D); ``unit_norm_tol``: a unit vector within that.
    """

    def __init__(self, shape: tuple[str | int, ...], *, wire: str = "list", lo: float | None = None,
                 hi: float | None = None, lo_open: bool = False, increasing: bool = False,
                 unit_norm_tol: float | None = None) -> None:
        assert wire in ("list", "bin")
        assert wire == "bin" or len(shape) == 1, "plain float lists are for 1-D vectors"
        assert not increasing or len(shape) == 1
        self.shape, self.wire = shape, wire
        self.lo, self.hi, self.lo_open = lo, hi, lo_open
        self.increasing, self.unit_norm_tol = increasing, unit_norm_tol
        self._ndim = len(shape)
        # a shape of plain ints (e.g. (7,)) is checked by one comparison
        self._fixed_shape = shape if all(type(n) is int for n in shape) else None
        self._length = shape[0] if self._fixed_shape is not None and len(shape) == 1 else None
        self._unbounded = lo is None and hi is None

    def symbols(self) -> tuple[str, ...]:
        return tuple(n for n in self.shape if type(n) is str)

    # --- Python side -> wire form

    def to_wire(self, value: Any) -> Any:
        if type(value) is np.ndarray and value.dtype == _F64:
            a = value
        elif self.wire == "list" and (type(value) is list or type(value) is tuple):
            return value  # ``check`` checks the items' types
        else:
            a = self._to_array(value)
        if a.ndim != self._ndim:
            raise _Invalid(Reason.SHAPE, f"expected shape ({', '.join(map(str, self.shape))}), got {a.shape}")
        return a.tolist() if self.wire == "list" else typed_array(a)

    def _to_array(self, value: Any) -> np.ndarray:
        try:
            a = np.asarray(value)
        except (ValueError, TypeError, OverflowError):
            raise _Invalid(Reason.TYPE, f"expected an array of numbers, got {_got(value)}") from None
        if a.dtype.kind not in "iuf":
            raise _Invalid(Reason.TYPE, f"expected an array of numbers, got an array of {a.dtype} from {_got(value)}")
        return a.astype(np.float64)

    def encode_value(self, value: np.ndarray) -> Any:
        if type(value) is not np.ndarray or value.dtype is not _F64:
            return self.to_wire(value)  # a trusted caller's other array type: convert, never mislabel
        return value.tolist() if self.wire == "list" else typed_array(value)

    # --- wire form -> checked array

    def check(self, raw: Any, dims: _Dims) -> np.ndarray:
        if self.wire == "list":
            return self._from_list(raw, dims)
        a = self._from_bin(raw)
        if a.shape != self._fixed_shape:
            self._bind_shape(a.shape, dims)
        if not self._values_ok(a):
            self._explain(a)
        return a

    def _from_list(self, raw: Any, dims: _Dims) -> np.ndarray:
        # a handful of Python numbers: the checks in plain Python beat numpy's per-call cost
        if type(raw) is not list and type(raw) is not tuple:  # a tuple only from a constructor
            raise _expected("an array", raw)
        n = len(raw)
        if n > _MAX_LIST:
            raise _Invalid(Reason.SHAPE, f"expected an array of length <= {_MAX_LIST}, got {n}")
        for x in raw:  # numbers only: ints are accepted, bools (an int subclass) are not
            if type(x) is not float and type(x) is not int:
                i = next(i for i, x in enumerate(raw) if type(x) is not float and type(x) is not int)
                raise _expected("a number", raw[i]).inside(f"[{i}]")
        if n != self._length:
            self._bind_shape((n,), dims)
        if n:
            try:
                total = sum(raw)
            except OverflowError:  # a constructor's int beyond any float
                total = math.inf
            # finite (a false alarm on overflow is cleared by _explain), then the other rules
            if not (total - total == 0.0 and (self._unbounded or self._in_range(min(raw), max(raw)))
                    and (not self.increasing or all(a < b for a, b in zip(raw, raw[1:])))
                    and (self.unit_norm_tol is None or abs(math.hypot(*raw) - 1.0) <= self.unit_norm_tol)):
                self._explain(self._to_array(raw))
        try:
            a = np.array(raw, dtype=np.float64)
        except OverflowError:  # a constructor's int beyond any float
            i = next(i for i, x in enumerate(raw) if type(x) is int and not -1e308 < x < 1e308)
            raise _Invalid(Reason.RANGE, f"expected a number within float64, got {raw[i]}", f"[{i}]") from None
        a.setflags(write=False)
        return a

    def _from_bin(self, raw: Any) -> np.ndarray:
        """The typed binary map -> a read-only float64 array of its shape (not yet bound or checked)."""
        if type(raw) is not dict:
            raise _expected("a map", raw)
        if raw.keys() != _BIN_KEYSET:
            self._explain_keys(raw)
        dtype_name, shape, data = raw["dtype"], raw["shape"], raw["data"]
        dtype = _F64 if dtype_name == "<f8" else _F32 if dtype_name == "<f4" else None
        if dtype is None or type(dtype_name) is not str:
            if type(dtype_name) is not str:
                raise _expected("a string", dtype_name).inside(".dtype")
            raise _Invalid(Reason.VALUE, f"expected one of {', '.join(map(repr, _DTYPES))}, got {dtype_name!r}",
                           ".dtype")
        if type(shape) is not list or len(shape) != self._ndim:
            self._explain_shape(shape)
        for n in shape:
            if type(n) is not int or n < 0:
                self._explain_shape(shape)
        if type(data) is not bytes:
            raise _expected("bytes (msgpack bin)", data).inside(".data")
        count = math.prod(shape)
        if count * dtype.itemsize != len(data):
            raise _Invalid(Reason.SHAPE, f"expected {count * dtype.itemsize} bytes for shape {shape} {dtype_name}, "
                                         f"got {len(data)}", ".data")
        try:
            a = np.ndarray(shape, dtype, data)  # read-only: a view of the payload's bytes
        except ValueError:  # e.g. a zero-size array with an axis beyond numpy's limits
            raise _Invalid(Reason.SHAPE, f"expected a shape numpy can hold, got {_got(shape)}", ".shape") from None
        if dtype is _F64:
            return a
        a = a.astype(np.float64)
        a.setflags(write=False)
        return a

    def _explain_shape(self, shape: Any) -> None:
        if type(shape) is not list:
            raise _expected("an array", shape).inside(".shape")
        for i, n in enumerate(shape):
            if type(n) is not int:
                raise _expected("an integer", n).inside(f".shape[{i}]")
        raise _Invalid(Reason.SHAPE, f"expected a shape of {self._ndim} non-negative integers, got {_got(shape)}",
                       ".shape")

    @staticmethod
    def _explain_keys(raw: dict) -> None:
        for k in raw:
            if type(k) is not str:
                raise _Invalid(Reason.TYPE, f"expected a string, got {_a(k)} (a map key)")
        unknown = [k for k in raw if k not in _BIN_KEYS]
        if unknown:
            raise _Invalid(Reason.UNKNOWN_FIELD, f"unknown field(s) {', '.join(map(repr, unknown))}")
        missing = [k for k in _BIN_KEYS if k not in raw]
        raise _Invalid(Reason.MISSING_FIELD, f"missing field(s) {', '.join(map(repr, missing))}")

    def _bind_shape(self, shape: tuple[int, ...], dims: _Dims) -> None:
        # the common case inline (each symbol bound already to this size, or bindable): no calls
        bound, limits = dims.bound, dims.limits
        if len(shape) == self._ndim:
            for symbol, n in zip(self.shape, shape):
                if type(symbol) is str:
                    have = bound.get(symbol)
                    if have == n:
                        continue
                    if have is None:
                        lo, hi = limits[symbol]
                        if lo <= n <= hi:
                            bound[symbol] = n
                            continue
                elif symbol == n:
                    continue
                break
            else:
                return
        self._explain_shape_binding(shape, dims)

    def _explain_shape_binding(self, shape: tuple[int, ...], dims: _Dims) -> None:
        if len(shape) != self._ndim:
            raise _Invalid(Reason.SHAPE, f"expected shape ({', '.join(map(str, self.shape))}), got {shape}")
        what = "length" if self._ndim == 1 else "dimension"
        for axis, (symbol, n) in enumerate(zip(self.shape, shape)):
            try:
                dims.bind(symbol, n, what)
            except _Invalid as e:
                if self._ndim > 1:
                    e.problem = f"{e.problem} (axis {axis})"
                raise

    def _values_ok(self, a: np.ndarray) -> bool:
        """Fast accept: as few numpy reductions as possible. False means 'look closer' (_explain)."""
        if a.size == 0:
            return True
        if self.increasing:
            # strictly increasing (nan fails every comparison) with finite ends => all finite,
            # and the ends are the extremes
            first, last = float(a[0]), float(a[-1])
            ok = bool((a[1:] > a[:-1]).all()) and self._in_range(first, last)
        elif a.size <= 16:
            # numpy's per-call cost dominates tiny arrays (e.g. K = 1): plain Python;
            # a finite sum rules out nan/inf, which Python's min/max would not notice
            vals = a.ravel().tolist()
            ok = math.isfinite(sum(vals)) and (self.lo is None and self.hi is None
                                               or self._in_range(min(vals), max(vals)))
        elif self.lo is not None or self.hi is not None:
            # nan propagates through numpy's min and max, inf shows in one of them
            ok = self._in_range(float(a.min()), float(a.max()))
        else:
            # a finite sum implies finite elements (a false alarm on overflow is cleared by _explain)
            ok = math.isfinite(float(a.sum()))
        if ok and self.unit_norm_tol is not None:
            flat = a.reshape(-1)
            ok = abs(math.sqrt(float(flat @ flat)) - 1.0) <= self.unit_norm_tol
        return ok

    def _in_range(self, lo_v: float, hi_v: float) -> bool:
        if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
            return False
        lo, hi = self.lo, self.hi
        return not ((lo is not None and (lo_v <= lo if self.lo_open else lo_v < lo)) or (hi is not None and hi_v > hi))

    def _explain(self, a: np.ndarray) -> None:
        """The rules in order, element by element, for the error message (only once a check failed)."""
        finite = np.isfinite(a)
        if not finite.all():
            idx = np.argwhere(~finite)[0]
            raise _Invalid(Reason.NON_FINITE, f"expected a finite number, got {float(a[tuple(idx)])!r}", _index(idx))
        lo, hi = self.lo, self.hi
        if lo is not None or hi is not None:
            bad = np.zeros(a.shape, bool)
            if lo is not None:
                bad |= (a <= lo) if self.lo_open else (a < lo)
            if hi is not None:
                bad |= a > hi
            if bad.any():
                idx = np.argwhere(bad)[0]
                raise _Invalid(Reason.RANGE, f"expected values in {_range_text(lo, hi, self.lo_open)}, "
                                             f"got {float(a[tuple(idx)])!r}", _index(idx))
        if self.increasing:
            steps = np.diff(a)
            if not (steps > 0).all():
                i = int(np.flatnonzero(steps <= 0)[0]) + 1
                raise _Invalid(Reason.VALUE, f"expected strictly increasing values, got {float(a[i])!r} after "
                                             f"{float(a[i - 1])!r}", f"[{i}]")
        if self.unit_norm_tol is not None:
            norm = math.hypot(*a.reshape(-1).tolist())  # no overflow for huge entries
            if abs(norm - 1.0) > self.unit_norm_tol:
                raise _Invalid(Reason.VALUE, f"expected a unit vector (|norm - 1| <= {self.unit_norm_tol:g}), "
                                             f"got norm {norm!r}")

    def to_meaning(self, value: np.ndarray) -> Any:
        return value.tolist()
