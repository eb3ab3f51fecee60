"""decode's fast path (the strict schema, Kind.strict_type) decides exactly as the full path does.

The full path (the schema, then every kind's from_wire) is the contract; the strict schema only checks
some of it in C first. For every message, the golden payload and many payloads broken one field at a
time must give the same message, or the same error word for word, both ways.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import msgspec
import pytest

from curvvae_proto import MESSAGES, ProtoError

GOLDEN = Path(__file__).resolve().parents[2] / "proto" / "golden"


class _Refuse:
    """Stands in for a strict decoder that refuses everything: decode takes its full path."""

    def decode(self, data):
        raise msgspec.ValidationError("forced")


def _outcome(cls, data: bytes, full: bool, monkeypatch) -> tuple:
    with monkeypatch.context() as m:
        if full:
            m.setattr(cls, "_STRICT_DECODER", _Refuse())
        try:
            return ("ok", cls.decode(data).to_dict())
        except ProtoError as e:
            return ("error", str(e))


BAD_FLOATS = [math.nan, math.inf, -math.inf, -1e300, 1e300, -1.0, 0.0, 1.5, 1e-320, 7, True, None, "x"]


def _variants(fields: dict):
    """The payload with one field replaced: by bad scalars, and inside float lists by bad elements,
    other lengths and non-numbers."""
    for name, value in fields.items():
        for bad in BAD_FLOATS:
            yield {**fields, name: bad}
        if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                     for v in value):
            for bad in BAD_FLOATS:
                for at in (0, len(value) - 1):
                    yield {**fields, name: [bad if i == at else v for i, v in enumerate(value)]}
            yield {**fields, name: value[:-1]}
            yield {**fields, name: value + [0.0]}
            yield {**fields, name: []}
            yield {**fields, name: [float(v) * 1e200 for v in value]}
            yield {**fields, name: [-float(v) for v in value]}
            yield {**fields, name: sorted(value, reverse=True)}
        yield {k: v for k, v in fields.items() if k != name}


@pytest.mark.parametrize("path", sorted(GOLDEN.glob("*.msgpack")), ids=lambda p: p.stem)
def test_the_strict_path_decides_as_the_full_path(path, monkeypatch):
    data = path.read_bytes()
    fields = msgpack.unpackb(data, raw=False)
    cls = MESSAGES[json.loads(path.with_suffix(".json").read_text())["message"]]
    assert _outcome(cls, data, False, monkeypatch) == _outcome(cls, data, True, monkeypatch)
    seen = 0
    for variant in _variants(fields):
        payload = msgpack.packb(variant, use_bin_type=True)
        strict, full = _outcome(cls, payload, False, monkeypatch), _outcome(cls, payload, True, monkeypatch)
        assert strict == full, (cls.__name__, variant)
        seen += 1
    assert seen > 10

