"""The codec: one table-driven way to validate, encode and decode every message.

A message is a frozen dataclass whose fields each carry a *kind* (``Str``,
``Int``, ``Float``, ``Floats``, ``ListOf``, ``Json``, ``Record``, ``Bytes``).  The kind
says how the value is checked and normalised, how it looks on the wire and
how it is read back.  Construction and decoding run the same checks, so a
message object that exists is a valid message.

Wire form: one msgpack map, ``schema_version`` first, then the fields in
declaration order (deterministic bytes, see proto/README.md).  Float arrays
are either plain msgpack float lists (small vectors) or a typed binary map
``{"dtype": "<f4"|"<f8", "shape": [...], "data": <bin>}`` read with
``numpy.frombuffer``.

This module must never unpickle, evaluate or import anything named by a
payload, accept msgpack extension types, or let any exception other than
``ProtoError`` out of ``decode``.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import math
import re
import reprlib
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

__all__ = [
    "ProtoError", "Kind", "Str", "Int", "Float", "Bool", "Floats", "ListOf", "Json", "Record", "Bytes",
    "Message", "message", "wire", "unpack",
]


class ProtoError(ValueError):
    """The one error of the wire contract: a message names the field and the problem."""


class _Invalid(ProtoError):
    """A field-level problem on its way up to the message, which prefixes the field name.

    ``where`` accumulates the index path (``[0][2]``, ``['name']``) as containers re-raise.
    """

    def __init__(self, problem: str, where: str = "") -> None:
        super().__init__(problem)
        self.problem = problem
        self.where = where

    def inside(self, part: str) -> _Invalid:
        self.where = part + self.where
        return self


_short_repr = reprlib.Repr()
_short_repr.maxstring = 40
_short_repr.maxother = 40


def _got(value: Any) -> str:
    """'float 4.0', "str 'abc'", 'NoneType None': what a type error says it received."""
    return f"{type(value).__name__} {_short_repr.repr(value)}"


def _index(idx: Sequence[int]) -> str:
    return "".join(f"[{int(i)}]" for i in idx)


# msgpack integers span int64 and uint64; anything outside cannot be encoded.
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1


# ---------------------------------------------------------------------------
# dimension symbols: shapes such as ("K", "n", "D") bind across a message's fields


class _Dims:
    """Binds shape symbols while one message is checked, against the message's DIMS limits."""

    __slots__ = ("limits", "bound")

    def __init__(self, limits: Mapping[str, tuple[int, int]]) -> None:
        self.limits = limits
        self.bound: dict[str, int] = {}

    def bind(self, symbol: str | int | None, n: int, what: str) -> None:
        if symbol is None:
            return
        if type(symbol) is int:
            if n != symbol:
                raise _Invalid(f"expected {what} {symbol}, got {n}")
            return
        have = self.bound.get(symbol)
        if have is None:
            lo, hi = self.limits[symbol]
            if not lo <= n <= hi:
                raise _Invalid(f"{what} {symbol} = {n} is outside {lo}..{hi}")
            self.bound[symbol] = n
        elif have != n:
            raise _Invalid(f"{what} {n} does not match {symbol} = {have} set by an earlier field")


# ---------------------------------------------------------------------------
# kinds


class Kind:
    """How one field is checked (``check``), written (``to_wire``) and read (``from_wire``)."""

    def check(self, value: Any, dims: _Dims) -> Any:
        """Validate and normalise a Python-side value; raise _Invalid."""
        raise NotImplementedError

    def from_wire(self, raw: Any) -> Any:
        """Turn a decoded msgpack value into something ``check`` accepts (structure only)."""
        return raw

    def to_wire(self, value: Any) -> Any:
        return value

    def to_meaning(self, value: Any) -> Any:
        """JSON-compatible view used by golden vectors and ``Message.to_dict``."""
        return self.to_wire(value)

    def from_meaning(self, value: Any) -> Any:
        """The inverse of ``to_meaning``, for ``Message.from_dict`` (structure only; ``check`` follows)."""
        return value


class Str(Kind):
    def __init__(self, max_len: int = 256, *, min_len: int = 0, pattern: str | None = None,
                 choices: Sequence[str] | None = None) -> None:
        self.min_len, self.max_len = min_len, max_len
        self.pattern = re.compile(pattern) if pattern else None
        self.choices = tuple(choices) if choices else None

    def check(self, value: Any, dims: _Dims) -> str:
        if type(value) is not str:
            raise _Invalid(f"expected a string, got {_got(value)}")
        if self.choices is not None:
            if value not in self.choices:
                raise _Invalid(f"expected one of {', '.join(map(repr, self.choices))}, got {_got(value)}")
            return value
        if not self.min_len <= len(value) <= self.max_len:
            raise _Invalid(f"expected {self.min_len}..{self.max_len} characters, got {len(value)}")
        # empty is always allowed when min_len is 0 (e.g. model "" = the default model)
        if self.pattern is not None and value and self.pattern.fullmatch(value) is None:
            raise _Invalid(f"expected a string matching {self.pattern.pattern}, got {_got(value)}")
        return value


class Int(Kind):
    def __init__(self, lo: int = _INT_MIN, hi: int = _INT_MAX) -> None:
        self.lo, self.hi = lo, hi

    def check(self, value: Any, dims: _Dims) -> int:
        # bool is an int subclass in Python but never a count on the wire
        if type(value) is not int:
            if isinstance(value, np.integer):
                value = int(value)
            else:
                raise _Invalid(f"expected an integer, got {_got(value)}")
        if not self.lo <= value <= self.hi:
            raise _Invalid(f"expected an integer in {self.lo}..{self.hi}, got {value}")
        return value


class Bool(Kind):
    def check(self, value: Any, dims: _Dims) -> bool:
        if type(value) is not bool:
            raise _Invalid(f"expected a bool, got {_got(value)}")
        return value


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    left = "(" if lo_open else "["
    return f"{left}{'-inf' if lo is None else format(lo, 'g')}, {'inf' if hi is None else format(hi, 'g')}]"


class Float(Kind):
    """A finite float in [lo, hi] (or (lo, hi] with lo_open); ``optional`` allows None (msgpack nil)."""

    def __init__(self, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 optional: bool = False) -> None:
        self.lo, self.hi, self.lo_open, self.optional = lo, hi, lo_open, optional

    def check(self, value: Any, dims: _Dims) -> float | None:
        if value is None and self.optional:
            return None
        if type(value) is not float:
            # ints are accepted (another encoder may write 6 for 6.0); bools are not numbers here
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise _Invalid(f"expected a number, got {_got(value)}")
            try:
                value = float(value)
            except OverflowError:
                raise _Invalid(f"expected a finite number, got {_got(value)}") from None
        if not math.isfinite(value):
            raise _Invalid(f"expected a finite number, got {value!r}")
        lo, hi = self.lo, self.hi
        if (lo is not None and (value <= lo if self.lo_open else value < lo)) or (hi is not None and value > hi):
            raise _Invalid(f"expected a number in {_range_text(lo, hi, self.lo_open)}, got {value!r}")
        return value


_BIN_KEYS = frozenset(("dtype", "shape", "data"))
_BIN_DTYPES = {"<f8": np.dtype("<f8"), "<f4": np.dtype("<f4")}
_F64 = np.dtype(np.float64)


class Floats(Kind):
    """A float64 array of a symbolic shape, e.g. ("K", "n", "D") or ("N", 7).

    ``wire="list"`` (1-D, at most 64 numbers): a plain msgpack float array.
    ``wire="bin"``: the typed binary map, decoded with numpy.frombuffer (no per-element work).
    The Python side is always a read-only float64 ndarray, so a frozen message stays valid.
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
        # a shape of plain ints (e.g. (7,)) is checked by one tuple comparison on the fast path
        self._fixed_shape = shape if all(type(n) is int for n in shape) else None

    # --- Python side

    def check(self, value: Any, dims: _Dims) -> np.ndarray:
        finite_known = owned = False
        if type(value) is list and self._ndim == 1:
            a, finite_known, owned = self._from_list(value), True, True
        elif type(value) is np.ndarray and value.dtype == _F64:
            a = value  # decoded '<f8' arrays arrive here, read-only views of the payload
        else:
            a, owned = self._to_array(value), True
        if a.shape != self._fixed_shape:
            self._bind_shape(a.shape, dims)
        if not self._values_ok(a, finite_known):
            self._explain(a)
        if owned:
            a.setflags(write=False)
        elif a.flags.writeable:
            # never share a caller's mutable buffer: the message must stay as validated
            a = a.copy()
            a.setflags(write=False)
        return a

    def _bind_shape(self, shape: tuple[int, ...], dims: _Dims) -> None:
        if len(shape) != self._ndim:
            raise _Invalid(f"expected shape ({', '.join(map(str, self.shape))}), got {shape}")
        what = "length" if self._ndim == 1 else "dimension"
        for axis, (symbol, n) in enumerate(zip(self.shape, shape)):
            try:
                dims.bind(symbol, n, what)
            except _Invalid as e:
                raise _Invalid(e.problem if self._ndim == 1 else f"{e.problem} (axis {axis})") from None
        if self.wire == "list" and math.prod(shape) > 64:
            raise _Invalid(f"expected at most 64 numbers, got {math.prod(shape)}")

    def _from_list(self, value: list) -> np.ndarray:
        # the small-vector wire case: exact element types (no bools, no strings) and finiteness,
        # in plain Python, which beats numpy's per-call overhead for a handful of numbers
        for i, x in enumerate(value):
            tx = type(x)
            if tx is float:
                if x - x != 0.0:  # nan or +-inf
                    raise _Invalid(f"expected a finite number, got {x!r}", f"[{i}]")
            elif tx is not int:
                raise _Invalid(f"expected a number, got {_got(x)}", f"[{i}]")
        try:
            return np.array(value, dtype=np.float64)
        except (OverflowError, ValueError):
            raise _Invalid(f"expected a finite number, got {_got(value)}") from None

    def _to_array(self, value: Any) -> np.ndarray:
        try:
            a = np.asarray(value)
        except (ValueError, TypeError, OverflowError):
            raise _Invalid(f"expected an array of numbers, got {_got(value)}") from None
        if a.dtype.kind not in "iuf":
            raise _Invalid(f"expected an array of numbers, got an array of {a.dtype} from {_got(value)}")
        return a.astype(np.float64)

    def _values_ok(self, a: np.ndarray, finite_known: bool) -> bool:
        """Fast accept: as few numpy reductions as possible. False means 'look closer' (_explain)."""
        if a.size == 0:
            return True
        if self.increasing:
            # strictly increasing (nan fails every comparison) with finite ends => all finite,
            # and the ends are the extremes
            first, last = float(a[0]), float(a[-1])
            ok = bool((a[1:] > a[:-1]).all()) and self._in_range(first, last)
        elif self.lo is not None or self.hi is not None:
            if a.size <= 16:
                # numpy's per-call cost dominates tiny arrays (e.g. K = 1): plain Python;
                # a finite sum rules out nan/inf, which Python's min/max would not notice
                vals = a.ravel().tolist()
                ok = math.isfinite(sum(vals)) and self._in_range(min(vals), max(vals))
            else:
                # nan propagates through numpy's min and max, inf shows in one of them
                ok = self._in_range(float(a.min()), float(a.max()))
        else:
            # a finite sum implies finite elements (a false alarm on overflow is cleared by _explain)
            ok = finite_known or math.isfinite(float(a.sum()))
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
        """The rules in order, element by element, for the error message (slow path only)."""
        finite = np.isfinite(a)
        if not finite.all():
            idx = np.argwhere(~finite)[0]
            raise _Invalid(f"expected a finite number, got {float(a[tuple(idx)])!r}", _index(idx))
        lo, hi = self.lo, self.hi
        if lo is not None or hi is not None:
            bad = np.zeros(a.shape, bool)
            if lo is not None:
                bad |= (a <= lo) if self.lo_open else (a < lo)
            if hi is not None:
                bad |= a > hi
            if bad.any():
                idx = np.argwhere(bad)[0]
                raise _Invalid(f"expected values in {_range_text(lo, hi, self.lo_open)}, "
                               f"got {float(a[tuple(idx)])!r}", _index(idx))
        if self.increasing:
            steps = np.diff(a)
            if not (steps > 0).all():
                i = int(np.flatnonzero(steps <= 0)[0]) + 1
                raise _Invalid(f"expected strictly increasing values, got {float(a[i])!r} after "
                               f"{float(a[i - 1])!r}", f"[{i}]")
        if self.unit_norm_tol is not None:
            norm = math.sqrt(float(a.reshape(-1) @ a.reshape(-1)))
            if abs(norm - 1.0) > self.unit_norm_tol:
                raise _Invalid(f"expected a unit vector (|norm - 1| <= {self.unit_norm_tol:g}), got norm {norm!r}")

    # --- wire side

    def to_wire(self, value: np.ndarray) -> Any:
        if self.wire == "list":
            return value.tolist()
        return {"dtype": "<f8", "shape": list(value.shape), "data": value.astype("<f8", copy=False).tobytes()}

    def to_meaning(self, value: np.ndarray) -> Any:
        return value.tolist()

    def from_wire(self, raw: Any) -> Any:
        if self.wire == "list":
            if type(raw) is not list:
                raise _Invalid(f"expected a msgpack array of numbers, got {_got(raw)}")
            if len(raw) > 64:
                raise _Invalid(f"expected at most 64 numbers, got {len(raw)}")
            return raw
        if type(raw) is not dict or raw.keys() != _BIN_KEYS:
            raise _Invalid(f"expected a typed array map {{dtype, shape, data}}, got {_got(raw)}")
        dtype_name, shape, data = raw["dtype"], raw["shape"], raw["data"]
        dtype = _BIN_DTYPES.get(dtype_name) if type(dtype_name) is str else None
        if dtype is None:
            raise _Invalid(f"expected dtype '<f8' or '<f4', got {_got(dtype_name)}", ".dtype")
        if type(shape) is not list or len(shape) != len(self.shape) or \
                any(type(n) is not int or n < 0 for n in shape):
            raise _Invalid(f"expected a shape of {len(self.shape)} non-negative integers, got {_got(shape)}",
                           ".shape")
        if type(data) is not bytes:
            raise _Invalid(f"expected bytes, got {_got(data)}", ".data")
        count = math.prod(shape)
        if count * dtype.itemsize != len(data):
            raise _Invalid(f"expected {count * dtype.itemsize} bytes for shape {shape} {dtype_name}, "
                           f"got {len(data)}", ".data")
        a = np.frombuffer(data, dtype).reshape(shape)
        return a if dtype == _F64 else a.astype(np.float64)


class ListOf(Kind):
    """A msgpack array of items of one kind; ``length`` may be a shape symbol (e.g. "K")."""

    def __init__(self, item: Kind, *, length: str | int | None = None, max_items: int = 1024,
                 as_tuple: bool = False) -> None:
        self.item, self.length, self.max_items, self.as_tuple = item, length, max_items, as_tuple

    def check(self, value: Any, dims: _Dims) -> list | tuple:
        if type(value) not in (list, tuple):
            raise _Invalid(f"expected a list, got {_got(value)}")
        if len(value) > self.max_items:
            raise _Invalid(f"expected at most {self.max_items} items, got {len(value)}")
        dims.bind(self.length, len(value), "length")
        out = []
        for i, x in enumerate(value):
            try:
                out.append(self.item.check(x, dims))
            except _Invalid as e:
                raise e.inside(f"[{i}]") from None
        return tuple(out) if self.as_tuple else out

    def from_wire(self, raw: Any) -> Any:
        if type(raw) is not list:
            raise _Invalid(f"expected a msgpack array, got {_got(raw)}")
        out = []
        for i, x in enumerate(raw):
            try:
                out.append(self.item.from_wire(x))
            except _Invalid as e:
                raise e.inside(f"[{i}]") from None
        return out

    def to_wire(self, value: Sequence) -> list:
        return [self.item.to_wire(x) for x in value]

    def to_meaning(self, value: Sequence) -> list:
        return [self.item.to_meaning(x) for x in value]


class Json(Kind):
    """A JSON-compatible tree: dict (str keys) / list / str / int / finite float / bool / None.

    Normalised to lists and key-sorted dicts, so equal trees encode to equal bytes.
    """

    def __init__(self, *, max_depth: int = 16, max_str: int = 65536, top: type | None = dict) -> None:
        self.max_depth, self.max_str, self.top = max_depth, max_str, top

    def check(self, value: Any, dims: _Dims) -> Any:
        if self.top is dict and not isinstance(value, Mapping):
            raise _Invalid(f"expected a {self.top.__name__}, got {_got(value)}")
        return self._tree(value, 1)

    def _tree(self, v: Any, depth: int) -> Any:
        t = type(v)
        if v is None or t is bool:
            return v
        if t is str:
            if len(v) > self.max_str:
                raise _Invalid(f"expected a string of at most {self.max_str} characters, got {len(v)}")
            return v
        if isinstance(v, (int, np.integer)):  # bool was handled above
            v = int(v)
            if not _INT_MIN <= v <= _INT_MAX:
                raise _Invalid(f"expected an integer that fits 64 bits, got {v}")
            return v
        if isinstance(v, (float, np.floating)):
            v = float(v)
            if not math.isfinite(v):
                raise _Invalid(f"expected a finite number, got {v!r}")
            return v
        is_map = isinstance(v, Mapping)
        if is_map or t is list or t is tuple:
            if depth > self.max_depth:
                raise _Invalid(f"expected nesting of at most {self.max_depth} levels")
            if is_map:
                out = {}
                for k in sorted(v, key=lambda k: (type(k) is not str, str(k))):
                    if type(k) is not str:
                        raise _Invalid(f"expected string keys, got {_got(k)}")
                    try:
                        out[k] = self._tree(v[k], depth + 1)
                    except _Invalid as e:
                        raise e.inside(f"[{k!r}]") from None
                return out
            out_list = []
            for i, x in enumerate(v):
                try:
                    out_list.append(self._tree(x, depth + 1))
                except _Invalid as e:
                    raise e.inside(f"[{i}]") from None
            return out_list
        raise _Invalid(f"expected a JSON value (dict, list, str, number, bool, None), got {_got(v)}")


class Record(Json):
    """A JSON dict with some typed, required keys; other keys are free JSON values."""

    def __init__(self, required: Mapping[str, Kind], **json_options: Any) -> None:
        super().__init__(**json_options)
        self.required = dict(required)

    def check(self, value: Any, dims: _Dims) -> dict:
        out = super().check(value, dims)
        missing = [k for k in self.required if k not in out]
        if missing:
            raise _Invalid(f"missing key(s) {', '.join(map(repr, missing))}")
        for k, kind in self.required.items():
            try:
                out[k] = kind.check(out[k], dims)
            except _Invalid as e:
                raise e.inside(f"[{k!r}]") from None
        return out


class Bytes(Kind):
    """Opaque bytes (e.g. a PNG): msgpack bin on the wire, ``bytes`` in Python, base64 text in the meaning."""

    def __init__(self, max_len: int, *, min_len: int = 0) -> None:
        self.min_len, self.max_len = min_len, max_len

    def check(self, value: Any, dims: _Dims) -> bytes:
        if type(value) is not bytes:
            if not isinstance(value, (bytearray, memoryview)):
                raise _Invalid(f"expected bytes, got {_got(value)}")
            value = bytes(value)  # never keep a caller's mutable buffer
        if not self.min_len <= len(value) <= self.max_len:
            raise _Invalid(f"expected {self.min_len}..{self.max_len} bytes, got {len(value)}")
        return value

    def from_wire(self, raw: Any) -> Any:
        if type(raw) is not bytes:
            raise _Invalid(f"expected msgpack bin, got {_got(raw)}")
        return raw

    def to_meaning(self, value: bytes) -> str:
        return base64.b64encode(value).decode("ascii")

    def from_meaning(self, value: Any) -> bytes:
        if type(value) is not str:
            raise _Invalid(f"expected base64 text, got {_got(value)}")
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise _Invalid(f"expected base64 text, got {_got(value)}") from None


# ---------------------------------------------------------------------------
# msgpack


def _pairs_to_dict(pairs: list[tuple[Any, Any]]) -> dict:
    d = dict(pairs)
    if len(d) != len(pairs):
        # another decoder might keep the first duplicate, this one the last: refuse the ambiguity
        seen: set = set()
        for k, _ in pairs:
            if k in seen:
                raise _Invalid(f"duplicate map key {_got(k)}")
            seen.add(k)
    return d


def _no_ext(code: int, data: bytes) -> Any:
    raise _Invalid(f"msgpack extension type {code} is not part of the contract")


def unpack(data: Any, what: str) -> Any:
    """msgpack bytes -> plain Python values; every failure becomes ProtoError naming ``what``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtoError(f"{what}: expected bytes, got {_got(data)}")
    try:
        return msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True,
                               object_pairs_hook=_pairs_to_dict, ext_hook=_no_ext)
    except _Invalid as e:
        raise ProtoError(f"{what}: {e.problem}") from None
    except Exception as e:  # msgpack's own errors (truncated, extra data, bad UTF-8, key types, ...)
        raise ProtoError(f"{what}: not a valid msgpack payload ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------------
# messages


def wire(kind: Kind, default: Any = dataclasses.MISSING, default_factory: Any = dataclasses.MISSING) -> Any:
    """Declare a message field: its kind plus an optional default."""
    return dataclasses.field(default=default, default_factory=default_factory, metadata={"kind": kind})


class Message:
    """Base of every message: validation on construction, ``encode``/``decode``, golden views."""

    SCHEMA_VERSION: ClassVar[int] = 1
    # versions this decoder reads; any change of fields or meaning bumps SCHEMA_VERSION
    SUPPORTED_VERSIONS: ClassVar[tuple[int, ...]] = (1,)
    # limits of the shape symbols used by this message's fields
    DIMS: ClassVar[dict[str, tuple[int, int]]] = {}
    # stream messages carry stamp_s (monotonic seconds) and seq
    STREAM: ClassVar[bool] = False
    _FIELDS: ClassVar[tuple[tuple[str, Kind], ...]]
    _REQUIRED: ClassVar[frozenset[str]]
    _NAMES: ClassVar[frozenset[str]]

    def __post_init__(self) -> None:
        dims = _Dims(self.DIMS)
        for name, kind in self._FIELDS:
            value = getattr(self, name)
            try:
                checked = kind.check(value, dims)
            except _Invalid as e:
                raise self._error(name, e) from None
            if checked is not value:
                object.__setattr__(self, name, checked)
        self._check_message()

    @classmethod
    def trusted(cls, **values: Any) -> Self:
        """Build a message *without* validating it, for a producer whose values are valid by construction.

        For hot paths only (the model server's replies: ~30 µs of checks per reply
        otherwise). The caller guarantees what `__post_init__` would check; arrays
        must be float64 and are made read-only here. Decoding is never trusted:
        whatever this sends is checked again by the receiver's `decode`.
        """
        self = object.__new__(cls)
        for name, kind in cls._FIELDS:
            if name in values:
                value = values.pop(name)
            else:
                f = cls.__dataclass_fields__[name]
                if f.default is not dataclasses.MISSING:
                    value = f.default
                elif f.default_factory is not dataclasses.MISSING:
                    value = f.default_factory()
                else:
                    raise TypeError(f"{cls.__name__}.trusted: missing field {name!r}")
            if type(value) is np.ndarray and value.flags.writeable:
                value.setflags(write=False)
            object.__setattr__(self, name, value)
        if values:
            raise TypeError(f"{cls.__name__}.trusted: unknown field(s) {', '.join(sorted(values))}")
        return self

    def _check_message(self) -> None:
        """Cross-field rules that shapes cannot say; raise with ``self._fail``."""

    @classmethod
    def _error(cls, field: str, e: _Invalid) -> ProtoError:
        where = f" at {e.where.lstrip('.')}" if e.where else ""
        if e.where.startswith("."):  # sub-key of a typed array map, e.g. latents.data
            return ProtoError(f"{cls.__name__}.{field}{e.where}: {e.problem}")
        return ProtoError(f"{cls.__name__}.{field}: {e.problem}{where}")

    def _fail(self, field: str, problem: str, where: str = "") -> None:
        raise self._error(field, _Invalid(problem, where))

    # --- wire

    def encode(self) -> bytes:
        out: dict[str, Any] = {"schema_version": self.SCHEMA_VERSION}
        for name, kind in self._FIELDS:
            out[name] = kind.to_wire(getattr(self, name))
        return msgpack.packb(out, use_bin_type=True)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        name = cls.__name__
        obj = unpack(data, name)
        if type(obj) is not dict:
            raise ProtoError(f"{name}: expected a msgpack map, got {_got(obj)}")
        version = obj.pop("schema_version", None)
        if type(version) is not int or version not in cls.SUPPORTED_VERSIONS:
            known = ", ".join(map(str, cls.SUPPORTED_VERSIONS))
            problem = "missing" if version is None else f"unsupported version {_got(version)}"
            raise ProtoError(f"{name}.schema_version: {problem} (this decoder reads {known})")
        cls._check_keys(obj)
        return cls._from_fields(obj, "from_wire")

    @classmethod
    def _from_fields(cls, obj: Mapping, convert: str) -> Self:
        """Build from a checked field map, each value through its kind's `convert` (from_wire/from_meaning)."""
        values = {}
        for field, kind in cls._FIELDS:
            if field in obj:
                try:
                    values[field] = getattr(kind, convert)(obj[field])
                except _Invalid as e:
                    raise cls._error(field, e) from None
        return cls(**values)

    @classmethod
    def _check_keys(cls, obj: Mapping) -> None:
        unknown = [k for k in obj if k not in cls._NAMES]
        if unknown:
            raise ProtoError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(map(repr, unknown)))}")
        missing = [k for k, _ in cls._FIELDS if k in cls._REQUIRED and k not in obj]
        if missing:
            raise ProtoError(f"{cls.__name__}: missing field(s) {', '.join(map(repr, missing))}")

    # --- JSON-compatible meaning (golden vectors, logs)

    def to_dict(self) -> dict[str, Any]:
        return {name: kind.to_meaning(getattr(self, name)) for name, kind in self._FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        if not isinstance(d, Mapping):
            raise ProtoError(f"{cls.__name__}: expected a dict, got {_got(d)}")
        cls._check_keys(d)
        return cls._from_fields(d, "from_meaning")

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name, _ in self._FIELDS:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # holds arrays and lists


def message(cls: type) -> type:
    """Class decorator: a frozen dataclass plus the compiled field table the codec runs on."""
    cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
    fields = dataclasses.fields(cls)
    for f in fields:
        if "kind" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name}: declare fields with wire(kind)")
    cls._FIELDS = tuple((f.name, f.metadata["kind"]) for f in fields)
    cls._NAMES = frozenset(f.name for f in fields)
    cls._REQUIRED = frozenset(f.name for f in fields
                              if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
    if cls.STREAM and not {"stamp_s", "seq"} <= cls._NAMES:
        raise TypeError(f"{cls.__name__}: a stream message needs stamp_s and seq")
    return cls
