"""Field kinds: each field of a message declares one, with its limits, and the kind is the field's rules.

A kind turns a constructor's argument into its wire form (``to_wire``) and checks a wire value, the
reader's or that wire form, into the message's value (``check``): the one validation, for construction
and decode alike, whose errors are worded from the kind's own limits. ``symbols`` names the shape
symbols a field binds (``("K", "L")``), ``to_meaning`` / ``from_meaning`` its JSON view (golden
vectors). Float arrays are in arrays.py.
"""

from __future__ import annotations

import base64
import binascii
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import Reason, _a, _expected, _got, _Invalid, _short_repr

__all__ = ["Kind", "Str", "Int", "Float", "Bool", "ListOf", "Json", "Record", "Bytes"]

# msgpack integers span int64 and uint64
_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1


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
                raise _Invalid(Reason.SHAPE, f"expected {what} {symbol}, got {n}")
            return
        have = self.bound.get(symbol)
        if have is None:
            lo, hi = self.limits[symbol]
            if not lo <= n <= hi:
                raise _Invalid(Reason.SHAPE, f"{what} {symbol} = {n} is outside {lo}..{hi}")
            self.bound[symbol] = n
        elif have != n:
            raise _Invalid(Reason.SHAPE, f"{what} {n} does not match {symbol} = {have} set by an earlier field")


class Kind:
    """One field's rules. Subclasses define ``check``; the rest has defaults."""

    # None: a message's own value of this kind is its wire form (``encode`` writes it as it is); else a
    # function of the value, for kinds whose Python side differs from the wire (float arrays)
    encode_value: Any = None

    def check(self, raw: Any, dims: _Dims) -> Any:
        """A wire value -> the message's value (a new object where it is mutable); raise _Invalid."""
        raise NotImplementedError

    def check_items(self, raw: Sequence, dims: _Dims) -> list:
        """``check`` of every item of a list, in a new list (``ListOf``); an error names the item's index."""
        out = []
        check = self.check
        for i, x in enumerate(raw):
            try:
                out.append(check(x, dims))
            except _Invalid as e:
                raise e.inside(f"[{i}]") from None
        return out

    def to_wire(self, value: Any) -> Any:
        """A constructor's argument -> its wire form, which ``check`` then checks; raise _Invalid for a
        Python value that has none."""
        return value

    def symbols(self) -> tuple[str, ...]:
        """The shape symbols this field binds, once per use (e.g. ("K", "L") for a (K, L) array)."""
        return ()

    def to_meaning(self, value: Any) -> Any:
        """JSON-compatible view used by golden vectors and ``Message.to_dict``."""
        return self.to_wire(value)

    def from_meaning(self, value: Any) -> Any:
        """The inverse of ``to_meaning``, for ``Message.from_dict`` (construction checks it)."""
        return value


class Str(Kind):
    """A string of ``min_len``..``max_len`` characters, matching ``pattern`` in full (an empty string
    passes where ``min_len`` is 0), or one of ``choices``."""

    def __init__(self, max_len: int = 256, *, min_len: int = 0, pattern: str | None = None,
                 choices: Sequence[str] | None = None) -> None:
        self.min_len, self.max_len = min_len, max_len
        self.pattern = re.compile(pattern) if pattern else None
        self.choices = tuple(choices) if choices else None
        self._choices = frozenset(self.choices or ())

    def check(self, raw: Any, dims: _Dims) -> str:
        if type(raw) is not str:
            raise _expected("a string", raw)
        if self.choices is not None:
            if raw in self._choices:
                return raw
            raise _Invalid(Reason.VALUE, f"expected one of {', '.join(map(repr, self.choices))}, "
                                         f"got {_short_repr.repr(raw)}")
        n = len(raw)
        if n > self.max_len:
            raise _Invalid(Reason.VALUE, f"expected a string of length <= {self.max_len}, got {n} characters")
        if n < self.min_len:
            raise _Invalid(Reason.VALUE, f"expected a string of length >= {self.min_len}, got {n} characters")
        if n and self.pattern is not None and self.pattern.fullmatch(raw) is None:
            raise _Invalid(Reason.VALUE, f"expected a string matching regex {self.pattern.pattern!r}, "
                                         f"got {_short_repr.repr(raw)}")
        return raw


class Int(Kind):
    """An integer in lo..hi (msgpack's: int64 and uint64); bools are not integers."""

    def __init__(self, lo: int = _INT_MIN, hi: int = _INT_MAX) -> None:
        self.lo, self.hi = lo, hi

    def check(self, raw: Any, dims: _Dims) -> int:
        if type(raw) is not int:
            raise _expected("an integer", raw)
        if raw < self.lo:
            raise _Invalid(Reason.RANGE, f"expected an integer >= {self.lo}, got {raw}")
        if raw > self.hi:
            raise _Invalid(Reason.RANGE, f"expected an integer <= {self.hi}, got {raw}")
        return raw

    def check_items(self, raw: Sequence, dims: _Dims) -> list:
        # a list of plain ints in range (e.g. a feasibility map's verdicts) in a few C-level passes
        if all(type(x) is int for x in raw) and (not raw or (self.lo <= min(raw) and max(raw) <= self.hi)):
            return list(raw)
        return super().check_items(raw, dims)

    def to_wire(self, value: Any) -> Any:
        return int(value) if isinstance(value, np.integer) else value


class Bool(Kind):
    def check(self, raw: Any, dims: _Dims) -> bool:
        if type(raw) is not bool:
            raise _expected("a bool", raw)
        return raw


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

    def to_wire(self, value: Any) -> Any:
        if isinstance(value, np.floating):
            return float(value)
        return int(value) if isinstance(value, np.integer) else value

    def check(self, raw: Any, dims: _Dims) -> float | None:
        t = type(raw)
        if t is not float:
            if t is int:
                try:
                    raw = float(raw)
                except OverflowError:  # a constructor's int beyond any float
                    raise _Invalid(Reason.RANGE, f"expected a number in "
                                                 f"{_range_text(self.lo, self.hi, self.lo_open)}, got {raw}") from None
            elif raw is None and self.optional:
                return None
            else:
                raise _expected("a number or nil" if self.optional else "a number", raw)
        # one chained comparison accepts the common case (nan fails it, inf fails the finite test)
        if (self._lo < raw if self.lo_open else self._lo <= raw) and raw <= self._hi and raw - raw == 0.0:
            return raw
        if not math.isfinite(raw):
            raise _Invalid(Reason.NON_FINITE, f"expected a finite number, got {raw!r}")
        raise _Invalid(Reason.RANGE, f"expected a number in {_range_text(self.lo, self.hi, self.lo_open)}, "
                                     f"got {raw!r}")


class ListOf(Kind):
    """A msgpack array of items of one kind, at most ``max_items``; ``length`` may be a shape symbol
    (e.g. "K") or a fixed length. ``as_tuple``: a tuple on the Python side."""

    def __init__(self, item: Kind, *, length: str | int | None = None, max_items: int = 1024,
                 as_tuple: bool = False) -> None:
        self.item, self.length, self.max_items, self.as_tuple = item, length, max_items, as_tuple

    def symbols(self) -> tuple[str, ...]:
        return ((self.length,) if type(self.length) is str else ()) + self.item.symbols()

    def to_wire(self, value: Any) -> Any:
        if type(value) is not list and type(value) is not tuple:
            raise _Invalid(Reason.TYPE, f"expected a list, got {_got(value)}")
        if type(self.item).to_wire is Kind.to_wire:
            return value
        out = []
        for i, x in enumerate(value):
            try:
                out.append(self.item.to_wire(x))
            except _Invalid as e:
                raise e.inside(f"[{i}]") from None
        return out

    def check(self, raw: Any, dims: _Dims) -> list | tuple:
        if type(raw) is not list and type(raw) is not tuple:  # a tuple only from a constructor
            raise _expected("an array", raw)
        n = len(raw)
        if n > self.max_items:
            raise _Invalid(Reason.SHAPE, f"expected an array of length <= {self.max_items}, got {n}")
        dims.bind(self.length, n, "length")
        out = self.item.check_items(raw, dims)
        return tuple(out) if self.as_tuple else out

    def to_meaning(self, value: Sequence) -> list:
        return [self.item.to_meaning(x) for x in value]


class Json(Kind):
    """A JSON-compatible object: a map (str keys) of maps / arrays / str / int / finite float / bool / nil.

    Normalised to lists and key-sorted dicts, so equal trees encode to equal bytes.
    """

    def __init__(self, *, max_depth: int = 16, max_str: int = 65536) -> None:
        self.max_depth, self.max_str = max_depth, max_str

    def to_wire(self, value: Any) -> Any:
        if type(value) is dict:
            return value
        if not isinstance(value, Mapping):
            raise _Invalid(Reason.TYPE, f"expected a dict, got {_got(value)}")
        return dict(value)

    def check(self, raw: Any, dims: _Dims) -> dict:
        if type(raw) is not dict:
            raise _expected("a map", raw)
        return self._tree(raw, 1)

    def _tree(self, v: Any, depth: int) -> Any:
        t = type(v)
        if v is None or t is bool:
            return v
        if t is str:
            if len(v) > self.max_str:
                raise _Invalid(Reason.VALUE, f"expected a string of at most {self.max_str} characters, got {len(v)}")
            return v
        if isinstance(v, (int, np.integer)):  # bool was handled above
            v = int(v)
            if not _INT_MIN <= v <= _INT_MAX:
                raise _Invalid(Reason.RANGE, f"expected an integer that fits 64 bits, got {v}")
            return v
        if isinstance(v, (float, np.floating)):
            v = float(v)
            if not math.isfinite(v):
                raise _Invalid(Reason.NON_FINITE, f"expected a finite number, got {v!r}")
            return v
        is_map = isinstance(v, Mapping)
        if is_map or t is list or t is tuple:
            if depth > self.max_depth:
                raise _Invalid(Reason.VALUE, f"expected nesting of at most {self.max_depth} levels")
            if is_map:
                out = {}
                for k in sorted(v, key=lambda k: (type(k) is not str, str(k))):
                    if type(k) is not str:
                        raise _Invalid(Reason.TYPE, f"expected a string, got {_a(k)} (a map key)")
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
        raise _expected("a JSON value (a map, an array, a string, a number, a bool or nil)", v)


class Record(Json):
    """A JSON map with some typed, required keys; other keys are free JSON values."""

    def __init__(self, required: Mapping[str, Kind], **json_options: Any) -> None:
        super().__init__(**json_options)
        self.required = dict(required)

    def symbols(self) -> tuple[str, ...]:
        return tuple(n for kind in self.required.values() for n in kind.symbols())

    def check(self, raw: Any, dims: _Dims) -> dict:
        out = super().check(raw, dims)
        missing = [k for k in self.required if k not in out]
        if missing:
            raise _Invalid(Reason.MISSING_FIELD, f"missing key(s) {', '.join(map(repr, missing))}")
        for k, kind in self.required.items():
            try:
                out[k] = kind.check(kind.to_wire(out[k]), dims)
            except _Invalid as e:
                raise e.inside(f"[{k!r}]") from None
        return out


class Bytes(Kind):
    """Opaque bytes (e.g. a PNG): msgpack bin on the wire, ``bytes`` in Python, base64 text in the meaning."""

    def __init__(self, max_len: int, *, min_len: int = 0) -> None:
        self.min_len, self.max_len = min_len, max_len

    def to_wire(self, value: Any) -> Any:
        if type(value) is bytes:
            return value
        if not isinstance(value, (bytearray, memoryview)):
            raise _Invalid(Reason.TYPE, f"expected bytes, got {_got(value)}")
        return bytes(value)  # never keep a caller's mutable buffer

    def check(self, raw: Any, dims: _Dims) -> bytes:
        if type(raw) is not bytes:
            raise _expected("bytes (msgpack bin)", raw)
        n = len(raw)
        if n < self.min_len:
            raise _Invalid(Reason.VALUE, f"expected bytes (msgpack bin) of length >= {self.min_len}, got {n}")
        if n > self.max_len:
            raise _Invalid(Reason.VALUE, f"expected bytes (msgpack bin) of length <= {self.max_len}, got {n}")
        return raw

    def to_meaning(self, value: bytes) -> str:
        return base64.b64encode(value).decode("ascii")

    def from_meaning(self, value: Any) -> bytes:
        if type(value) is not str:
            raise _Invalid(Reason.TYPE, f"expected base64 text, got {_got(value)}")
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise _Invalid(Reason.VALUE, f"expected base64 text, got {_got(value)}") from None
