"""msgpack in and out: how every payload is read into plain values, and the encoder.

Reading gives plain values (None, bool, int, float, str, bytes, list, dict, and extension objects)
that the kinds then check: every value passes through the check of the field that holds it, and no
check accepts an extension type, so none is ever part of a message. What reading itself refuses:
bytes that are not one well-formed msgpack value (truncated, trailing bytes, invalid UTF-8, a
reserved byte, nesting too deep) and a map that holds a key twice: msgpack's last-wins and another
decoder's first-wins would read two different messages from the same bytes.

Two readers, one result. msgspec's (C, no per-map work) reads the payload; if encoding what it read
gives back the payload's bytes, the bytes were this encoder's own form, which cannot hold a key
twice (a map's header counts its keys), and that is the answer. Otherwise (another encoder's header
forms, float32, a duplicate key) and for large payloads, where that re-encoding would copy their
arrays, msgpack-python reads them, refusing a duplicate key in any map as it goes; it reads every
value as msgspec's reader does.
"""

from __future__ import annotations

from typing import Any

import msgpack
import msgspec

from .errors import Reason, _got, _Invalid

__all__ = ["read", "ENCODER"]

# The encoder: maps in insertion order, every header in its shortest form, floats as float64 (the
# encoding rules of proto/README.md); so one message always encodes to the same bytes.
ENCODER = msgspec.msgpack.Encoder()
_READER = msgspec.msgpack.Decoder()
# above this many bytes a payload is read by msgpack-python directly (re-encoding it would cost a copy)
_COMPARE_MAX = 1 << 16


def _pairs_to_dict(pairs: list[tuple[Any, Any]]) -> dict:
    try:
        d = dict(pairs)
    except TypeError:  # a key msgpack-python reads as a list or dict: no map key of the contract
        key = next(k for k, _ in pairs if type(k) in (list, dict))
        raise _Invalid(Reason.TYPE, f"expected a string, got {_got(key)} (a map key)") from None
    if len(d) != len(pairs):
        seen: set = set()
        for k, _ in pairs:
            if k in seen:
                raise _Invalid(Reason.DUPLICATE_KEY, f"duplicate map key {_got(k)}")
            seen.add(k)
    return d


def _read_strictly(data: Any) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=False,
                               object_pairs_hook=_pairs_to_dict)
    except _Invalid:
        raise
    except msgpack.StackError:
        raise _Invalid(Reason.NOT_MSGPACK, "not a valid msgpack payload (nested too deeply)") from None
    except Exception as e:  # msgpack's own errors: truncated, extra data, bad UTF-8, a reserved byte
        raise _Invalid(Reason.NOT_MSGPACK, f"not a valid msgpack payload ({type(e).__name__}: {e})") from None


def read(data: Any) -> Any:
    """msgpack bytes -> plain values; raises ``_Invalid`` (reason, problem) for what reading refuses."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _Invalid(Reason.NOT_MSGPACK, f"expected bytes, got {_got(data)}")
    if len(data) <= _COMPARE_MAX:
        try:
            raw = _READER.decode(data)
        except Exception:  # malformed: the strict reader says what is wrong, in its words
            return _read_strictly(data)
        if ENCODER.encode(raw) == data:
            return raw
    return _read_strictly(data)
