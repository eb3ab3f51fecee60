"""The codec's one error, ``ProtoError``, its machine-readable ``reason``, and the words errors use.

A problem found inside a field travels up as ``_Invalid`` (reason, problem, index path); the message
that owns the field turns it into a ``ProtoError`` whose text starts with ``Message.field``.
"""

from __future__ import annotations

import datetime
import reprlib
from collections.abc import Sequence
from typing import Any

import msgpack
import msgspec

__all__ = ["ProtoError", "Reason"]


class Reason:
    """What a ``ProtoError`` says went wrong, as a short fixed label (``ProtoError.reason``).

    Services use it as is: metric labels, event details. The set is closed; ``ALL`` lists it.
    """

    NOT_MSGPACK = "not_msgpack"  # not bytes, or not one msgpack map: malformed, truncated, trailing bytes,
    #                              invalid UTF-8, nesting too deep, a msgpack extension type
    DUPLICATE_KEY = "duplicate_key"  # a map holds a key twice (decoders could disagree on which one counts)
    SCHEMA_VERSION = "schema_version"  # schema_version missing or not one this decoder reads
    UNKNOWN_FIELD = "unknown_field"  # a field (or typed-array key) the declaration does not have
    MISSING_FIELD = "missing_field"  # a required field (or typed-array key, record key) is absent
    TYPE = "type"  # a value of the wrong msgpack type (a string where a number is declared, ...)
    NON_FINITE = "non_finite"  # nan or inf where a float is declared
    RANGE = "range"  # a number outside its declared bounds
    SHAPE = "shape"  # an array's or list's length or shape off its declaration (or the message's DIMS)
    VALUE = "value"  # any other value its kind refuses: a string's length, pattern or choices, order,
    #                  unit norm, JSON nesting; also the text parsers' and key names' problems
    RULE = "rule"  # a rule across fields of one message (Message._check_message)

    ALL = frozenset({NOT_MSGPACK, DUPLICATE_KEY, SCHEMA_VERSION, UNKNOWN_FIELD, MISSING_FIELD, TYPE, NON_FINITE,
                     RANGE, SHAPE, VALUE, RULE})


class ProtoError(ValueError):
    """The one error of the wire contract: its text names the message, the field and the problem;
    ``reason`` (a ``Reason``) says the kind of problem for code that sorts errors."""

    def __init__(self, message: str, reason: str = Reason.VALUE) -> None:
        if reason not in Reason.ALL:
            raise ValueError(f"ProtoError: unknown reason {reason!r} (one of {', '.join(sorted(Reason.ALL))})")
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):  # pickles with its reason (ValueError's default would drop it)
        return type(self), (str(self), self.reason)


class _Invalid(Exception):
    """A field-level problem on its way up to the message, which prefixes the field name.

    ``where`` accumulates the index path (``[0][2]``, ``['name']``, ``.shape``) as containers re-raise.
    """

    __slots__ = ("reason", "problem", "where")

    def __init__(self, reason: str, problem: str, where: str = "") -> None:
        self.reason, self.problem, self.where = reason, problem, where

    def inside(self, part: str) -> _Invalid:
        self.where = part + self.where
        return self


_short_repr = reprlib.Repr()
_short_repr.maxstring = 40
_short_repr.maxother = 40


def _got(value: Any) -> str:
    """'float 4.0', "str 'abc'", 'NoneType None': what a Python value is, for errors about Python arguments."""
    return f"{type(value).__name__} {_short_repr.repr(value)}"


# the contract's names of the msgpack types (proto/README.md), for errors about wire values
_WIRE_NAMES = {type(None): "nil", bool: "a bool", int: "an integer", float: "a number", str: "a string",
               bytes: "bytes (msgpack bin)", list: "an array", tuple: "an array", dict: "a map"}
# what the readers make of msgpack extension types (reader.py): no kind accepts one
_EXTENSIONS = (msgpack.ExtType, msgpack.Timestamp, msgspec.msgpack.Ext, datetime.datetime)


def _a(value: Any) -> str:
    """'a string', 'an integer', 'nil': the msgpack type of a wire value (else what the Python value is)."""
    name = _WIRE_NAMES.get(type(value))
    if name is None:
        return "a msgpack extension type" if isinstance(value, _EXTENSIONS) else _got(value)
    return name


def _index(idx: Sequence[int]) -> str:
    return "".join(f"[{int(i)}]" for i in idx)


def _expected(what: str, value: Any) -> _Invalid:
    """A type error: 'expected a number, got a string'; an extension type where a value was declared is
    no msgpack this contract reads (``Reason.NOT_MSGPACK``)."""
    reason = Reason.NOT_MSGPACK if isinstance(value, _EXTENSIONS) else Reason.TYPE
    return _Invalid(reason, f"expected {what}, got {_a(value)}")
