"""The ``Message`` base and the ``@message`` decorator: a message's schema is its declaration.

A message is a frozen dataclass whose fields are each declared with ``wire(kind, default)``. From the
declaration ``@message`` derives what the codec runs on: the field names in order, the required ones,
each field's kind and wire-form default, and the shape symbols' limits (``DIMS``).

Construction and decoding run the same checks: ``Message(...)`` turns each argument into its wire form
(``Kind.to_wire``) and checks that with ``Kind.check``; ``decode`` reads the bytes (reader.py) and
checks each wire value with the same ``Kind.check``, then both run the message's cross-field rules
(``_check_message``). So a message object that exists is a valid message, and both name a problem the
same way. This module must never unpickle, evaluate or import anything named by a payload, or let any
exception other than ``ProtoError`` out of ``decode``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar, Self

import numpy as np

from .arrays import Floats
from .errors import ProtoError, Reason, _a, _got, _Invalid
from .kinds import Kind, _Dims
from .reader import ENCODER, read

__all__ = ["Message", "message", "wire"]

_NO_DEFAULT = object()  # a required field's place in Message._TEMPLATE (trusted checks it is given)
_NO_DIMS = _Dims({})  # a message without shape symbols: no field binds one, so nothing is ever stored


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
    _FIELDS: ClassVar[tuple[tuple[str, Kind], ...]]  # every field and its kind, in declaration order
    _REQUIRED: ClassVar[frozenset[str]]
    _NAMES: ClassVar[frozenset[str]]
    _WIRE_KEYS: ClassVar[frozenset[str]]  # the keys of a payload that gives every field: the names and schema_version
    # decode, per field: name, its kind's check, and its wire-form default (_NO_DEFAULT: required; a
    # function: made per message)
    _PLAN: ClassVar[tuple[tuple[str, Any, Any], ...]]
    # encode: the fields whose Python value is not its wire form, with their Kind.encode_value
    _ENCODE: ClassVar[tuple[tuple[str, Any], ...]]
    # trusted: every field in order with its default (_NO_DEFAULT where there is none), the fields whose
    # default is made per message, and the float arrays (made read-only)
    _TEMPLATE: ClassVar[dict[str, Any]]
    _FACTORIES: ClassVar[tuple[tuple[str, Any], ...]]
    _ARRAYS: ClassVar[tuple[str, ...]]

    def __post_init__(self) -> None:
        cls = type(self)
        dims = _Dims(cls.DIMS) if cls.DIMS else _NO_DIMS
        values = {}
        for name, kind in cls._FIELDS:
            try:
                values[name] = kind.check(kind.to_wire(getattr(self, name)), dims)
            except _Invalid as e:
                raise cls._error(name, e) from None
        self.__dict__.update(values)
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
        if e.where.startswith("."):  # sub-key of a typed array map, e.g. latents.data
            return ProtoError(f"{cls.__name__}.{field}{e.where}: {e.problem}", e.reason)
        where = f" at {e.where}" if e.where else ""
        return ProtoError(f"{cls.__name__}.{field}: {e.problem}{where}", e.reason)

    def _fail(self, field: str, problem: str, where: str = "") -> None:
        raise self._error(field, _Invalid(Reason.RULE, problem, where))

    # --- wire

    def encode(self) -> bytes:
        # a message's __dict__ is its fields in declaration order (construction, decode and trusted set
        # them so; a frozen dataclass takes no other attribute)
        out: dict[str, Any] = {"schema_version": self.SCHEMA_VERSION, **self.__dict__}
        for name, convert in self._ENCODE:
            out[name] = convert(out[name])
        return ENCODER.encode(out)

    @classmethod
    def decode(cls, data: bytes) -> Self:
        try:
            raw = read(data)
        except _Invalid as e:
            raise ProtoError(f"{cls.__name__}: {e.problem}", e.reason) from None
        if type(raw) is not dict:
            raise ProtoError(f"{cls.__name__}: expected a msgpack map, got {_a(raw)}", Reason.NOT_MSGPACK)
        dims = _Dims(cls.DIMS) if cls.DIMS else _NO_DIMS
        values = {}
        if raw.keys() == cls._WIRE_KEYS:  # every field given: the common case
            version = raw["schema_version"]
            if type(version) is not int or version not in cls.SUPPORTED_VERSIONS:
                raise cls._version_error(version)
            try:
                for name, check, _ in cls._PLAN:
                    values[name] = check(raw[name], dims)
            except _Invalid as e:
                raise cls._error(name, e) from None
        else:
            cls._check_keys(raw)
            for name, check, default in cls._PLAN:
                value = raw.get(name, _NO_DEFAULT)
                if value is _NO_DEFAULT:  # left out: its default, in wire form, checked as a sent value would be
                    value = default() if callable(default) else default  # a wire value is never callable
                try:
                    values[name] = check(value, dims)
                except _Invalid as e:
                    raise cls._error(name, e) from None
        self = object.__new__(cls)
        self.__dict__.update(values)
        self._check_message()
        return self

    @classmethod
    def _check_keys(cls, raw: dict) -> None:
        """A payload whose keys are not exactly every field's: say why, unless it may leave those out."""
        for k in raw:
            if type(k) is not str:
                raise ProtoError(f"{cls.__name__}: expected a string, got {_a(k)} (a map key)", Reason.TYPE)
        if "schema_version" not in raw:
            raise cls._version_error(None)
        version = raw["schema_version"]
        if type(version) is not int or version not in cls.SUPPORTED_VERSIONS:
            raise cls._version_error(version)  # another version's fields are not this one's: say that first
        unknown = [k for k in raw if k not in cls._WIRE_KEYS]
        if unknown:
            raise ProtoError(f"{cls.__name__}: unknown field(s) {', '.join(map(repr, unknown))}", Reason.UNKNOWN_FIELD)
        missing = [name for name, _ in cls._FIELDS if name in cls._REQUIRED and name not in raw]
        if missing:
            raise ProtoError(f"{cls.__name__}: missing field(s) {', '.join(map(repr, missing))}", Reason.MISSING_FIELD)

    @classmethod
    def _version_error(cls, version: Any) -> ProtoError:
        known = ", ".join(map(str, cls.SUPPORTED_VERSIONS))
        problem = "missing" if version is None else f"unsupported version {_got(version)}"
        return ProtoError(f"{cls.__name__}.schema_version: {problem} (this decoder reads {known})", Reason.SCHEMA_VERSION)

    # --- JSON-compatible meaning (golden vectors, logs)

    def to_dict(self) -> dict[str, Any]:
        return {name: kind.to_meaning(getattr(self, name)) for name, kind in self._FIELDS}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        if not isinstance(d, Mapping):
            raise ProtoError(f"{cls.__name__}: expected a dict, got {_got(d)}", Reason.TYPE)
        unknown = [k for k in d if k not in cls._NAMES]
        if unknown:
            raise ProtoError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(map(repr, unknown)))}",
                             Reason.UNKNOWN_FIELD)
        missing = [k for k, _ in cls._FIELDS if k in cls._REQUIRED and k not in d]
        if missing:
            raise ProtoError(f"{cls.__name__}: missing field(s) {', '.join(map(repr, missing))}", Reason.MISSING_FIELD)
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
    """Class decorator: a frozen dataclass, plus the plan the codec runs on."""
    cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
    fields = dataclasses.fields(cls)
    for f in fields:
        if "kind" not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name}: declare fields with wire(kind)")
    if "schema_version" in {f.name for f in fields}:
        raise TypeError(f"{cls.__name__}: schema_version is the codec's, not a field")
    cls._FIELDS = tuple((f.name, f.metadata["kind"]) for f in fields)
    cls._NAMES = frozenset(f.name for f in fields)
    cls._WIRE_KEYS = cls._NAMES | {"schema_version"}
    cls._REQUIRED = frozenset(f.name for f in fields
                              if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
    if cls.STREAM and not {"stamp_s", "seq"} <= cls._NAMES:
        raise TypeError(f"{cls.__name__}: a stream message needs stamp_s and seq")
    uses = [n for _, kind in cls._FIELDS for n in kind.symbols()]
    unknown = sorted(set(uses) - set(cls.DIMS))
    if unknown:
        raise TypeError(f"{cls.__name__}: shape symbol(s) {', '.join(unknown)} have no limits in DIMS")
    plan = []
    for f in fields:
        kind = f.metadata["kind"]
        if f.default_factory is not dataclasses.MISSING:
            default = (lambda make=f.default_factory, kind=kind: kind.to_wire(make()))
        elif f.default is not dataclasses.MISSING:
            default = kind.to_wire(f.default)
        else:
            default = _NO_DEFAULT  # never used: a payload without it was refused by _check_keys
        plan.append((f.name, kind.check, default))
    cls._PLAN = tuple(plan)
    cls._ENCODE = tuple((name, kind.encode_value) for name, kind in cls._FIELDS if kind.encode_value is not None)
    cls._TEMPLATE = {f.name: f.default if f.default is not dataclasses.MISSING else _NO_DEFAULT for f in fields}
    cls._FACTORIES = tuple((f.name, f.default_factory) for f in fields if f.default_factory is not dataclasses.MISSING)
    cls._ARRAYS = tuple(name for name, kind in cls._FIELDS if isinstance(kind, Floats))
    return cls
