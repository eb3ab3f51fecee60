"""The codec: every message validated, encoded and decoded from its one declaration.

A message is a frozen dataclass whose fields each carry a *kind* (``Str``, ``Int``, ``Float``,
``Bool``, ``Floats``, ``ListOf``, ``Json``, ``Record``, ``Bytes``).  From the declaration,
``@message`` derives the message's wire schema, a msgspec Struct: field names and order, each
field's msgpack type and the limits msgspec checks in C (string lengths, patterns and choices,
integer ranges, list lengths, typed-array maps, unknown and missing fields).  What a msgpack
type cannot say the kind checks on the decoded values, once, in Python (``Kind.from_wire``):
finite floats and their ranges, array shapes bound across fields, increasing times, unit
vectors, JSON trees, the message's cross-field rules.

Construction and decoding run the same checks: ``Message(...)`` turns each value into its wire
form (``Kind.to_wire``), validates that with ``msgspec.convert`` against the same schema and
finishes with the same ``from_wire`` step as ``decode``.  So a message object that exists is a
valid message, and both name a problem the same way.  ``decode`` first tries a stricter schema
from the same kinds (``Kind.strict_type``: finite floats and their ranges, fixed vector lengths,
float64 typed arrays with every axis within the message's DIMS, checked by msgspec too) and then
needs only what is left (``Kind.from_strict``); bytes the strict schema refuses take the path
above, which decides and names the problem, in the same words either path would use.

Wire form: one msgpack map, ``schema_version`` first, then the fields in declaration order
(deterministic bytes, see proto/README.md).  Float arrays are plain msgpack float lists (small
vectors) or a typed binary map ``{"dtype": "<f4"|"<f8", "shape": [...], "data": <bin>}`` read
with ``numpy.frombuffer``.

This module must never unpickle, evaluate or import anything named by a payload, accept
msgpack extension types, or let any exception other than ``ProtoError`` out of ``decode``.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import math
import re
import reprlib
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar, Literal, Self, Union

import msgpack
import msgspec
import numpy as np
from msgspec import UNSET, Meta, UnsetType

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


# msgpack integers span int64 and uint64; msgspec checks bounds that fit int64, the kind the rest
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1
_I64_MIN, _I64_MAX = -(2**63), 2**63 - 1

# msgspec's validation messages end in " - at `$.field[0]`" (or "`key` in `$.field`" for a map key)
_AT = re.compile(r" - at `(key` in `)?\$(.*)`$")
_MISSING = re.compile(r"^Object missing required field `(.*)`$")
_UNKNOWN = re.compile(r"^Object contains unknown field `(.*)`$")
_FIELD_PATH = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)(.*)$")


def _schema_problem(e: msgspec.ValidationError) -> tuple[str, str]:
    """msgspec's message -> (problem in this codec's words, path such as '.latents.shape[0]')."""
    text = str(e)
    m = _AT.search(text)
    path = ""
    if m:
        text, path = text[:m.start()], m.group(2)
        if m.group(1):
            text = f"{text} (a map key)"
    if mm := _MISSING.match(text):
        text = f"missing field(s) {mm.group(1)!r}"
    elif mm := _UNKNOWN.match(text):
        text = f"unknown field(s) {mm.group(1)!r}"
    else:
        text = text[:1].lower() + text[1:]
        for word, plain in _WORDS.items():
            text = text.replace(word, plain)
    return text, path


def _enum_words(problem: str, choices: Sequence[str] | None) -> str:
    """msgspec's 'invalid enum value' (a Literal) says what the value may be, where that is known."""
    if choices and problem.startswith("invalid enum value "):
        return f"expected one of {', '.join(map(repr, choices))}, got {problem[19:]}"
    return problem


# msgspec's type names in the contract's words (proto/README.md)
_WORDS = {"`object`": "a map", "`array`": "an array", "`float | null`": "a number or nil", "`float`": "a number",
          "`int`": "an integer", "`str`": "a string", "`bytes`": "bytes (msgpack bin)", "`bool`": "a bool",
          "`None`": "nil", "`null`": "nil", "`ext`": "a msgpack extension type"}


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
    """One field's rules: its wire schema (``wire_type``), the Python value's wire form (``to_wire``),
    the checks msgpack types cannot say (``from_wire``), and its JSON meaning (golden vectors)."""

    # False where the schema says everything and ``from_wire`` returns its input (the decoder skips it)
    residual: ClassVar[bool] = True

    def wire_type(self) -> Any:
        """The msgspec annotation of this field on the wire, limits included."""
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        """A Python-side value (a constructor's argument or a message's own) -> its wire form; raise _Invalid
        for what has none. The result is checked against ``wire_type`` (msgspec) before ``from_wire``."""
        return value

    def from_wire(self, raw: Any, dims: _Dims) -> Any:
        """A wire value that passed ``wire_type`` -> the message's value; raise _Invalid."""
        return raw

    # None: a message's own value of this kind is its wire form (``encode`` writes it as it is); else
    # a function of the value, for kinds whose Python side differs from the wire (float arrays)
    encode_value: Any = None

    # --- decode's fast path: a stricter schema that checks in C what ``from_wire`` checks in Python

    def strict_type(self, limits: Mapping[str, tuple[int, int]]) -> Any:
        """The msgspec annotation for decode's fast path: ``wire_type`` plus whatever of ``from_wire``'s
        checks msgspec can make (finite floats and their ranges, fixed lengths, the bounds of a typed
        array's shape from the message's DIMS ``limits``). It accepts a subset of what ``wire_type`` +
        ``from_wire`` accept, never more; a payload it refuses takes the full path, which has the last
        word and names the problem."""
        return self.wire_type()

    # False where ``strict_type`` says everything and the decoder keeps the value as it is
    strict_residual: ClassVar[bool] = True

    def from_strict(self, raw: Any, dims: _Dims | None) -> Any:
        """A wire value that passed ``strict_type`` -> the message's value (what ``strict_type`` left).
        ``dims`` is None only for a kind whose ``strict_binds`` is false."""
        return self.from_wire(raw, dims)

    def symbols(self) -> tuple[str, ...]:
        """The shape symbols this field binds, once per use (e.g. ("K", "L") for a (K, L) array)."""
        return ()

    def strict_binds(self, shared: frozenset[str]) -> bool:
        """Whether ``from_strict`` needs the message's dims: False where the strict schema checked this
        field's shape symbols against their limits and no other field of the message uses them
        (``shared``: the symbols used more than once)."""
        return True

    def to_meaning(self, value: Any) -> Any:
        """JSON-compatible view used by golden vectors and ``Message.to_dict``."""
        return self.to_wire(value)

    def from_meaning(self, value: Any) -> Any:
        """The inverse of ``to_meaning``, for ``Message.from_dict`` (construction checks it)."""
        return value


def _anchored(pattern: str, allow_empty: bool) -> str:
    # msgspec searches; the contract means the whole string (empty allowed where min_len is 0)
    return rf"\A(?:{pattern}){'?' if allow_empty else ''}\Z"


class Str(Kind):
    residual = strict_residual = False

    def __init__(self, max_len: int = 256, *, min_len: int = 0, pattern: str | None = None,
                 choices: Sequence[str] | None = None) -> None:
        self.min_len, self.max_len = min_len, max_len
        self.pattern = re.compile(pattern) if pattern else None
        self.choices = tuple(choices) if choices else None

    def wire_type(self) -> Any:
        if self.choices is not None:
            return Literal[self.choices]
        meta = {"max_length": self.max_len}
        if self.min_len:
            meta["min_length"] = self.min_len
        if self.pattern is not None:
            # empty is always allowed when min_len is 0 (e.g. model "" = the default model)
            meta["pattern"] = _anchored(self.pattern.pattern, self.min_len == 0)
        return Annotated[str, Meta(**meta)]


class Int(Kind):
    def __init__(self, lo: int = _INT_MIN, hi: int = _INT_MAX) -> None:
        self.lo, self.hi = lo, hi
        # msgspec checks bounds within int64; a bound beyond (uint64's top) is checked here
        self.residual = self.strict_residual = not (_I64_MIN <= lo and hi <= _I64_MAX)

    def wire_type(self) -> Any:
        meta = {}
        if _I64_MIN <= self.lo <= _I64_MAX:
            meta["ge"] = self.lo
        if _I64_MIN <= self.hi <= _I64_MAX:
            meta["le"] = self.hi
        return Annotated[int, Meta(**meta)] if meta else int

    def to_wire(self, value: Any) -> Any:
        return int(value) if isinstance(value, np.integer) else value

    def from_wire(self, raw: int, dims: _Dims) -> int:
        if not self.lo <= raw <= self.hi:
            raise _Invalid(f"expected an integer in {self.lo}..{self.hi}, got {raw}")
        return raw


class Bool(Kind):
    residual = strict_residual = False

    def wire_type(self) -> Any:
        return bool


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    left = "(" if lo_open else "["
    return f"{left}{'-inf' if lo is None else format(lo, 'g')}, {'inf' if hi is None else format(hi, 'g')}]"


class Float(Kind):
    """A finite float in [lo, hi] (or (lo, hi] with lo_open); ``optional`` allows None (msgpack nil).

    msgpack ints are accepted (another encoder may write 6 for 6.0) and become floats; bools are not numbers.
    """

    def __init__(self, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 optional: bool = False) -> None:
        self.lo, self.hi, self.lo_open, self.optional = lo, hi, lo_open, optional
        self._lo = -math.inf if lo is None else lo
        self._hi = math.inf if hi is None else hi

    def wire_type(self) -> Any:
        return Union[float, None] if self.optional else float

    strict_residual = False

    def strict_type(self, limits: Mapping[str, tuple[int, int]]) -> Any:
        t = Annotated[float, _float_meta(self.lo, self.hi, self.lo_open)]
        return Union[t, None] if self.optional else t

    def to_wire(self, value: Any) -> Any:
        if isinstance(value, np.floating):
            return float(value)
        return int(value) if isinstance(value, np.integer) else value

    def from_wire(self, raw: float | None, dims: _Dims) -> float | None:
        # one chained comparison accepts the common case (nan fails it, inf fails the finite test)
        if raw is None or ((self._lo < raw if self.lo_open else self._lo <= raw) and raw <= self._hi
                           and raw - raw == 0.0):
            return raw
        if not math.isfinite(raw):
            raise _Invalid(f"expected a finite number, got {raw!r}")
        raise _Invalid(f"expected a number in {_range_text(self.lo, self.hi, self.lo_open)}, got {raw!r}")


def _float_meta(lo: float | None, hi: float | None, lo_open: bool) -> Meta:
    """msgspec's bounds for a finite float in the range: nan fails every bound, ±inf the largest float's."""
    low = {"gt": lo} if lo is not None and lo_open else {"ge": -_FLOAT_MAX if lo is None else lo}
    return Meta(**low, le=_FLOAT_MAX if hi is None else hi)


_FLOAT_MAX = 1.7976931348623157e308


class _TypedArray(msgspec.Struct, forbid_unknown_fields=True):
    """The wire form of a large float array (proto/README.md, "Array encoding")."""

    dtype: Literal["<f8", "<f4"]
    shape: list[int]
    data: bytes


_F64 = np.dtype(np.float64)
_F32 = np.dtype("<f4")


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

    def wire_type(self) -> Any:
        return Annotated[list[float], Meta(max_length=64)] if self.wire == "list" else _TypedArray

    def strict_type(self, limits: Mapping[str, tuple[int, int]]) -> Any:
        if self.wire == "bin":
            # float64 only (float32 is converted on the full path), a shape of the right rank with every
            # axis within its limits
            axes = tuple(Annotated[int, Meta(ge=n, le=n)] if type(n) is int else Annotated[int, Meta(ge=0)]
                         if n is None else Annotated[int, Meta(ge=limits[n][0], le=limits[n][1])]
                         for n in self.shape)
            return msgspec.defstruct("StrictFloat64Array", [("dtype", Literal["<f8"]), ("shape", tuple[axes]),
                                                             ("data", bytes)], forbid_unknown_fields=True)
        n = self._fixed_shape[0] if self._fixed_shape is not None else None
        length = Meta(min_length=n, max_length=n) if n is not None and n <= 64 else Meta(max_length=64)
        return Annotated[list[Annotated[float, _float_meta(self.lo, self.hi, self.lo_open)]], length]

    def symbols(self) -> tuple[str, ...]:
        return tuple(n for n in self.shape if type(n) is str)

    def strict_binds(self, shared: frozenset[str]) -> bool:
        return self.wire != "bin" or any(n in shared for n in self.symbols())

    def from_strict(self, raw: Any, dims: _Dims | None) -> np.ndarray:
        if self.wire == "bin":  # float64, its shape's rank and bounds checked (strict_type)
            shape, data = raw.shape, raw.data
            count = math.prod(shape)
            if 8 * count != len(data):
                raise _Invalid(f"expected {8 * count} bytes for shape {list(shape)} <f8, got {len(data)}", ".data")
            try:
                a = np.ndarray(shape, _F64, data)  # read-only: a view of the payload's bytes
            except ValueError:  # e.g. a zero-size array with an axis beyond numpy's limits
                raise _Invalid(f"expected a shape numpy can hold, got {_got(list(shape))}", ".shape") from None
            if dims is not None and shape != self._fixed_shape:
                self._bind_shape(shape, dims)
            if not self._values_ok(a):
                self._explain(a)
            return a
        # finite, in range and (for a fixed shape) of its length: what is left is the shape symbols,
        # increasing values and unit norm
        if self._fixed_shape is None:
            self._bind_shape((len(raw),), dims)
        if ((self.increasing and not all(a < b for a, b in zip(raw, raw[1:])))
                or (self.unit_norm_tol is not None and raw and abs(math.hypot(*raw) - 1.0) > self.unit_norm_tol)):
            self._explain(np.array(raw, dtype=np.float64))
        a = np.array(raw, dtype=np.float64)
        a.setflags(write=False)
        return a

    # --- Python side -> wire form

    def to_wire(self, value: Any) -> Any:
        if type(value) is np.ndarray and value.dtype == _F64:
            a = value
        elif self.wire == "list" and (type(value) is list or type(value) is tuple):
            return value  # msgspec checks the element types
        else:
            a = self._to_array(value)
        if a.ndim != self._ndim:
            raise _Invalid(f"expected shape ({', '.join(map(str, self.shape))}), got {a.shape}")
        if self.wire == "list":
            return a.tolist()
        return _TypedArray("<f8", list(a.shape), a.tobytes())

    def _to_array(self, value: Any) -> np.ndarray:
        try:
            a = np.asarray(value)
        except (ValueError, TypeError, OverflowError):
            raise _Invalid(f"expected an array of numbers, got {_got(value)}") from None
        if a.dtype.kind not in "iuf":
            raise _Invalid(f"expected an array of numbers, got an array of {a.dtype} from {_got(value)}")
        return a.astype(np.float64)

    # --- wire form -> checked array

    def encode_value(self, value: np.ndarray) -> Any:
        if type(value) is not np.ndarray or value.dtype is not _F64:
            return self.to_wire(value)  # a trusted caller's other array type: convert, never mislabel
        if self.wire == "list":
            return value.tolist()
        return _TypedArray("<f8", list(value.shape), value.tobytes())

    def from_wire(self, raw: Any, dims: _Dims) -> np.ndarray:
        if self.wire == "list":
            return self._from_list(raw, dims)
        a = self._from_bin(raw)
        if a.shape != self._fixed_shape:
            self._bind_shape(a.shape, dims)
        if not self._values_ok(a):
            self._explain(a)
        if a.flags.writeable:
            a.setflags(write=False)
        return a

    def _from_list(self, raw: list[float], dims: _Dims) -> np.ndarray:
        # a handful of Python floats: the checks in plain Python beat numpy's per-call cost
        n = len(raw)
        if self._fixed_shape is None or n != self._fixed_shape[0]:
            self._bind_shape((n,), dims)
        ok = True
        if n:
            total = sum(raw)
            ok = total - total == 0.0  # finite (a false alarm on overflow is cleared by _explain)
            if ok and (self.lo is not None or self.hi is not None):
                ok = self._in_range(min(raw), max(raw))
            if ok and self.increasing:
                ok = all(a < b for a, b in zip(raw, raw[1:]))
            if ok and self.unit_norm_tol is not None:
                ok = abs(math.hypot(*raw) - 1.0) <= self.unit_norm_tol
        a = np.array(raw, dtype=np.float64)
        if not ok:
            self._explain(a)
        a.setflags(write=False)
        return a

    def _from_bin(self, raw: _TypedArray) -> np.ndarray:
        shape, data = raw.shape, raw.data
        if len(shape) != self._ndim or any(n < 0 for n in shape):
            raise _Invalid(f"expected a shape of {self._ndim} non-negative integers, got {_got(shape)}", ".shape")
        dtype = _F64 if raw.dtype == "<f8" else _F32
        count = math.prod(shape)
        if count * dtype.itemsize != len(data):
            raise _Invalid(f"expected {count * dtype.itemsize} bytes for shape {shape} {raw.dtype}, "
                           f"got {len(data)}", ".data")
        try:
            a = np.frombuffer(data, dtype).reshape(shape)  # read-only: a view of the payload's bytes
        except ValueError:  # e.g. a zero-size array with an axis beyond numpy's limits
            raise _Invalid(f"expected a shape numpy can hold, got {_got(shape)}", ".shape") from None
        return a if dtype is _F64 else a.astype(np.float64)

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
            norm = math.hypot(*a.reshape(-1).tolist())  # no overflow for huge entries
            if abs(norm - 1.0) > self.unit_norm_tol:
                raise _Invalid(f"expected a unit vector (|norm - 1| <= {self.unit_norm_tol:g}), got norm {norm!r}")

    def to_meaning(self, value: np.ndarray) -> Any:
        return value.tolist()


class ListOf(Kind):
    """A msgpack array of items of one kind; ``length`` may be a shape symbol (e.g. "K")."""

    def __init__(self, item: Kind, *, length: str | int | None = None, max_items: int = 1024,
                 as_tuple: bool = False) -> None:
        self.item, self.length, self.max_items, self.as_tuple = item, length, max_items, as_tuple
        self.residual = item.residual or length is not None or as_tuple
        self.strict_residual = item.strict_residual or length is not None or as_tuple

    def wire_type(self) -> Any:
        return Annotated[list[self.item.wire_type()], Meta(max_length=self.max_items)]

    def strict_type(self, limits: Mapping[str, tuple[int, int]]) -> Any:
        return Annotated[list[self.item.strict_type(limits)], Meta(max_length=self.max_items)]

    def symbols(self) -> tuple[str, ...]:
        return ((self.length,) if type(self.length) is str else ()) + self.item.symbols()

    def from_strict(self, raw: list, dims: _Dims) -> list | tuple:
        return self._items(raw, dims, self.item.from_strict if self.item.strict_residual else None)

    def to_wire(self, value: Any) -> Any:
        if type(value) is not list and type(value) is not tuple:
            raise _Invalid(f"expected a list, got {_got(value)}")
        if type(self.item).to_wire is Kind.to_wire:
            return value
        out = []
        for i, x in enumerate(value):
            try:
                out.append(self.item.to_wire(x))
            except _Invalid as e:
                raise e.inside(f"[{i}]") from None
        return out

    def from_wire(self, raw: list, dims: _Dims) -> list | tuple:
        return self._items(raw, dims, self.item.from_wire if self.item.residual else None)

    def _items(self, raw: list, dims: _Dims, check) -> list | tuple:
        """The length bound, then `check(item, dims)` on each item (None: the items are final as they are)."""
        dims.bind(self.length, len(raw), "length")
        if check is not None:
            out = []
            for i, x in enumerate(raw):
                try:
                    out.append(check(x, dims))
                except _Invalid as e:
                    raise e.inside(f"[{i}]") from None
            raw = out
        return tuple(raw) if self.as_tuple else raw

    def to_meaning(self, value: Sequence) -> list:
        return [self.item.to_meaning(x) for x in value]


class Json(Kind):
    """A JSON-compatible object: dict (str keys) of dict / list / str / int / finite float / bool / None.

    Normalised to lists and key-sorted dicts, so equal trees encode to equal bytes.
    """

    def __init__(self, *, max_depth: int = 16, max_str: int = 65536) -> None:
        self.max_depth, self.max_str = max_depth, max_str

    def wire_type(self) -> Any:
        return dict[str, Any]

    def to_wire(self, value: Any) -> Any:
        if type(value) is dict:
            return value
        if not isinstance(value, Mapping):
            raise _Invalid(f"expected a dict, got {_got(value)}")
        return dict(value)

    def from_wire(self, raw: dict, dims: _Dims) -> dict:
        return self._tree(raw, 1)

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
        self._types = {k: kind.wire_type() for k, kind in self.required.items()}

    def symbols(self) -> tuple[str, ...]:
        return tuple(n for kind in self.required.values() for n in kind.symbols())

    def from_wire(self, raw: dict, dims: _Dims) -> dict:
        out = super().from_wire(raw, dims)
        missing = [k for k in self.required if k not in out]
        if missing:
            raise _Invalid(f"missing key(s) {', '.join(map(repr, missing))}")
        for k, kind in self.required.items():
            try:
                value = msgspec.convert(kind.to_wire(out[k]), self._types[k])
                out[k] = kind.from_wire(value, dims) if kind.residual else value
            except msgspec.ValidationError as e:
                problem, path = _schema_problem(e)
                raise _Invalid(_enum_words(problem, getattr(kind, "choices", None)), f"[{k!r}]{path}") from None
            except _Invalid as e:
                raise e.inside(f"[{k!r}]") from None
        return out


class Bytes(Kind):
    """Opaque bytes (e.g. a PNG): msgpack bin on the wire, ``bytes`` in Python, base64 text in the meaning."""

    residual = strict_residual = False

    def __init__(self, max_len: int, *, min_len: int = 0) -> None:
        self.min_len, self.max_len = min_len, max_len

    def wire_type(self) -> Any:
        return Annotated[bytes, Meta(min_length=self.min_len, max_length=self.max_len)]

    def to_wire(self, value: Any) -> Any:
        if type(value) is bytes:
            return value
        if not isinstance(value, (bytearray, memoryview)):
            raise _Invalid(f"expected bytes, got {_got(value)}")
        return bytes(value)  # never keep a caller's mutable buffer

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
# msgpack: the strict reading for bytes that are not this codec's own encoding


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
    """msgpack bytes -> plain Python values, refusing duplicate map keys and extension types;
    every failure becomes ProtoError naming ``what``."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtoError(f"{what}: expected bytes, got {_got(data)}")
    try:
        return msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=True,
                               object_pairs_hook=_pairs_to_dict, ext_hook=_no_ext)
    except _Invalid as e:
        raise ProtoError(f"{what}: {e.problem}") from None
    except Exception as e:  # msgpack's own errors (truncated, extra data, bad UTF-8, key types, ...)
        raise ProtoError(f"{what}: not a valid msgpack payload ({type(e).__name__}: {e})") from None


_ENCODER = msgspec.msgpack.Encoder()


class _Version(msgspec.Struct):
    """Only the version of a payload, for a clear error when the rest does not fit the schema."""

    schema_version: Any = UNSET


_VERSION_DECODER = msgspec.msgpack.Decoder(_Version)


# ---------------------------------------------------------------------------
# messages


_NO_DEFAULT = object()  # a required field's place in Message._TEMPLATE (trusted checks it is given)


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
    _WIRE: ClassVar[type[msgspec.Struct]]  # the wire schema derived from the fields (``message``)
    _DECODER: ClassVar[msgspec.msgpack.Decoder]
    # per field: name, kind (None where the schema says all), wire-form default (UNSET: required), and
    # the same kind after the strict schema (None where that says all)
    _PLAN: ClassVar[tuple[tuple[str, Kind | None, Any, Kind | None], ...]]
    # decode's fast path: the stricter schema (``Kind.strict_type``); _PLAN's last entry per field is
    # the kind whose ``from_strict`` it still needs (None: none)
    _STRICT_DECODER: ClassVar[msgspec.msgpack.Decoder]
    # decode's fast path after the strict schema, for the fields with something left to check: name, kind,
    # and whether it needs the dims (Kind.strict_binds); _STRICT_DIMS: whether any does
    _STRICT_PLAN: ClassVar[tuple[tuple[str, Kind, bool], ...]]
    _STRICT_DIMS: ClassVar[bool]
    # encode: the fields whose Python value is not its wire form, with their Kind.encode_value
    _ENCODE: ClassVar[tuple[tuple[str, Any], ...]]
    # trusted: every field in order with its default (_NO_DEFAULT where there is none), the fields whose
    # default is made per message, and the float arrays (made read-only)
    _TEMPLATE: ClassVar[dict[str, Any]]
    _FACTORIES: ClassVar[tuple[tuple[str, Any], ...]]
    _ARRAYS: ClassVar[tuple[str, ...]]

    def __post_init__(self) -> None:
        cls = type(self)
        values: dict[str, Any] = {"schema_version": cls.SCHEMA_VERSION}
        for name, kind in cls._FIELDS:
            try:
                values[name] = kind.to_wire(getattr(self, name))
            except _Invalid as e:
                raise cls._error(name, e) from None
        try:
            checked = msgspec.convert(values, cls._WIRE)
        except msgspec.ValidationError as e:
            raise cls._schema_error(e) from None
        cls._fill(self, checked)

    @classmethod
    def _fill(cls, self: Message, checked: msgspec.Struct, strict: bool = False) -> None:
        """Set the fields from a schema-checked wire struct, through each kind's remaining checks
        (``from_strict`` after the strict schema, else ``from_wire``)."""
        dims = _Dims(cls.DIMS)
        setattr_ = object.__setattr__
        for name, kind, default, strict_kind in cls._PLAN:
            raw = getattr(checked, name)
            try:
                if raw is UNSET:  # a default: a wire form no schema has seen, checked in full
                    raw = default() if callable(default) else default
                    if kind is not None:
                        raw = kind.from_wire(raw, dims)
                elif strict:
                    if strict_kind is not None:
                        raw = strict_kind.from_strict(raw, dims)
                elif kind is not None:
                    raw = kind.from_wire(raw, dims)
            except _Invalid as e:
                raise cls._error(name, e) from None
            setattr_(self, name, raw)
        self._check_message()

    @classmethod
    def trusted(cls, **values: Any) -> Self:
        """Build a message *without* validating it, for a producer whose values are valid by construction.

        For hot paths only (the model server's replies, the controller's efforts). The caller
        guarantees what construction would check; arrays must be float64 and are made read-only
        here. Decoding is never trusted: whatever this sends is checked again by the receiver's
        `decode`.
        """
        if not cls._REQUIRED <= values.keys():
            missing = sorted(cls._REQUIRED - values.keys())
            raise TypeError(f"{cls.__name__}.trusted: missing field(s) {', '.join(map(repr, missing))}")
        if not values.keys() <= cls._NAMES:
            raise TypeError(f"{cls.__name__}.trusted: unknown field(s) {', '.join(sorted(values.keys() - cls._NAMES))}")
        fields = cls._TEMPLATE.copy()  # declaration order, which encode writes
        fields.update(values)
        for name, make in cls._FACTORIES:
            if name not in values:
                fields[name] = make()
        for name in cls._ARRAYS:
            value = fields[name]
            if type(value) is np.ndarray and value.flags.writeable:
                value.setflags(write=False)
        self = object.__new__(cls)
        self.__dict__.update(fields)
        return self

    def _check_message(self) -> None:
        """Cross-field rules that shapes cannot say; raise with ``self._fail``."""

    @classmethod
    def _error(cls, field: str, e: _Invalid) -> ProtoError:
        where = f" at {e.where.lstrip('.')}" if e.where else ""
        if e.where.startswith("."):  # sub-key of a typed array map, e.g. latents.data
            return ProtoError(f"{cls.__name__}.{field}{e.where}: {e.problem}")
        return ProtoError(f"{cls.__name__}.{field}: {e.problem}{where}")

    @classmethod
    def _schema_error(cls, e: msgspec.ValidationError) -> ProtoError:
        problem, path = _schema_problem(e)
        m = _FIELD_PATH.match(path)
        if m is None:
            if problem.startswith("expected a map"):
                problem = "expected a msgpack map" + problem[len("expected a map"):]
            return ProtoError(f"{cls.__name__}: {problem}")
        field, rest = m.group(1), m.group(2)
        choices = getattr(dict(cls._FIELDS).get(field), "choices", None) or (("<f8", "<f4") if rest == ".dtype" else None)
        problem = _enum_words(problem, choices)
        return cls._error(field, _Invalid(problem, rest))

    def _fail(self, field: str, problem: str, where: str = "") -> None:
        raise self._error(field, _Invalid(problem, where))

    # --- wire

    def encode(self) -> bytes:
        # a message's __dict__ is its fields in declaration order (construction, decode and trusted set
        # them so; a frozen dataclass takes no other attribute)
        out: dict[str, Any] = {"schema_version": self.SCHEMA_VERSION, **self.__dict__}
        for name, convert in self._ENCODE:
            out[name] = convert(out[name])
        return _ENCODER.encode(out)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        if type(data) is not bytes and not isinstance(data, (bytearray, memoryview)):
            raise ProtoError(f"{cls.__name__}: expected bytes, got {_got(data)}")
        # The strict schema first: it checks in C most of what `from_wire` would check in Python. A
        # payload it refuses is read again through the schema and `from_wire`, which decide and say why.
        strict = True
        try:
            checked = cls._STRICT_DECODER.decode(data)
        except msgspec.ValidationError:
            strict = False
            try:
                checked = cls._DECODER.decode(data)
            except msgspec.ValidationError as e:
                raise cls._wire_error(data, e) from None
            except Exception as e:
                raise ProtoError(f"{cls.__name__}: not a valid msgpack payload ({type(e).__name__}: {e})") from None
        except Exception as e:  # malformed, truncated or trailing bytes, invalid UTF-8, nesting too deep
            raise ProtoError(f"{cls.__name__}: not a valid msgpack payload ({type(e).__name__}: {e})") from None
        if _ENCODER.encode(checked) != data:
            # not this codec's own bytes (another encoder, omitted defaults, another order): read them
            # strictly once more for what the schema decoder lets through, duplicate keys and extensions
            unpack(data, cls.__name__)
        if checked.schema_version not in cls.SUPPORTED_VERSIONS:
            raise cls._version_error(checked.schema_version)
        self = object.__new__(cls)
        if not strict:
            cls._fill(self, checked)
            return self
        values = msgspec.structs.asdict(checked)  # the fields in order, as the strict schema left them
        del values["schema_version"]
        if UNSET in values.values():  # a field left out: its default is checked in full (_fill)
            cls._fill(self, checked, strict)
            return self
        dims = _Dims(cls.DIMS) if cls._STRICT_DIMS else None
        for name, kind, binds in cls._STRICT_PLAN:
            try:
                values[name] = kind.from_strict(values[name], dims if binds else None)
            except _Invalid as e:
                raise cls._error(name, e) from None
        self.__dict__.update(values)
        self._check_message()
        return self

    @classmethod
    def _version_error(cls, version: Any) -> ProtoError:
        known = ", ".join(map(str, cls.SUPPORTED_VERSIONS))
        problem = "missing" if version is UNSET else f"unsupported version {_got(version)}"
        return ProtoError(f"{cls.__name__}.schema_version: {problem} (this decoder reads {known})")

    @classmethod
    def _wire_error(cls, data: bytes, e: msgspec.ValidationError) -> ProtoError:
        """A payload the schema refuses: first say so if it is another version of the message."""
        try:
            version = _VERSION_DECODER.decode(data).schema_version
        except Exception:  # not a map at all: the schema's own words say it
            version = None
        if version is UNSET or (version is not None and (type(version) is not int or
                                                         version not in cls.SUPPORTED_VERSIONS)):
            return cls._version_error(version)
        return cls._schema_error(e)

    # --- JSON-compatible meaning (golden vectors, logs)

    def to_dict(self) -> dict[str, Any]:
        return {name: kind.to_meaning(getattr(self, name)) for name, kind in self._FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        if not isinstance(d, Mapping):
            raise ProtoError(f"{cls.__name__}: expected a dict, got {_got(d)}")
        unknown = [k for k in d if k not in cls._NAMES]
        if unknown:
            raise ProtoError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(map(repr, unknown)))}")
        missing = [k for k, _ in cls._FIELDS if k in cls._REQUIRED and k not in d]
        if missing:
            raise ProtoError(f"{cls.__name__}: missing field(s) {', '.join(map(repr, missing))}")
        values = {}
        for field, kind in cls._FIELDS:
            if field in d:
                try:
                    values[field] = kind.from_meaning(d[field])
                except _Invalid as e:
                    raise cls._error(field, e) from None
        return cls(**values)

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
    """Class decorator: a frozen dataclass, plus the wire schema and the plan the codec runs on."""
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
    uses = [n for _, kind in cls._FIELDS for n in kind.symbols()]  # each shape symbol, once per use
    unknown = sorted(set(uses) - set(cls.DIMS))
    if unknown:
        raise TypeError(f"{cls.__name__}: shape symbol(s) {', '.join(unknown)} have no limits in DIMS")
    # The wire schema: schema_version first, then the fields in order. A field with a default may be
    # omitted on the wire (UNSET after decoding, then its default); encoding always writes it.
    # The strict schema (decode's fast path) is the same with each kind's `strict_type`.
    schema: list[tuple] = [("schema_version", int)]
    strict_schema: list[tuple] = [("schema_version", int)]
    plan = []
    for f in fields:
        kind = f.metadata["kind"]
        if f.name in cls._REQUIRED:
            schema.append((f.name, kind.wire_type()))
            strict_schema.append((f.name, kind.strict_type(cls.DIMS)))
            default = UNSET
        else:
            schema.append((f.name, Union[kind.wire_type(), UnsetType], UNSET))
            strict_schema.append((f.name, Union[kind.strict_type(cls.DIMS), UnsetType], UNSET))
            if f.default_factory is not dataclasses.MISSING:
                default = (lambda make=f.default_factory, kind=kind: kind.to_wire(make()))
            else:
                default = kind.to_wire(f.default)
        plan.append((f.name, kind if kind.residual else None, default, kind if kind.strict_residual else None))
    cls._WIRE = msgspec.defstruct(f"{cls.__name__}Wire", schema, kw_only=True, forbid_unknown_fields=True,
                                  module=cls.__module__)
    cls._DECODER = msgspec.msgpack.Decoder(cls._WIRE)
    cls._PLAN = tuple(plan)
    strict_wire = msgspec.defstruct(f"{cls.__name__}StrictWire", strict_schema, kw_only=True,
                                    forbid_unknown_fields=True, module=cls.__module__)
    cls._STRICT_DECODER = msgspec.msgpack.Decoder(strict_wire)
    shared = frozenset(n for n in uses if uses.count(n) > 1)
    cls._STRICT_PLAN = tuple((name, kind, kind.strict_binds(shared)) for name, kind in cls._FIELDS
                             if kind.strict_residual)
    cls._STRICT_DIMS = any(binds for _, _, binds in cls._STRICT_PLAN)
    cls._ENCODE = tuple((name, kind.encode_value) for name, kind in cls._FIELDS if kind.encode_value is not None)
    cls._TEMPLATE = {f.name: f.default if f.default is not dataclasses.MISSING else _NO_DEFAULT for f in fields}
    cls._FACTORIES = tuple((f.name, f.default_factory) for f in fields if f.default_factory is not dataclasses.MISSING)
    cls._ARRAYS = tuple(name for name, kind in cls._FIELDS if isinstance(kind, Floats))
    return cls
