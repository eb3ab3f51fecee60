"""Property: decode of anything returns a valid message or raises ProtoError, nothing else.

Four sources of input for every message class: arbitrary bytes, arbitrary
msgpack-encoded structures, real messages with one field replaced, added
or dropped (which reach the per-field checks), and real messages with a typed
array's dtype, shape or data changed.  Warnings count as failures.  A refusal
names its message and carries one of the codec's reasons; what decodes is what
construction builds from the same values.
"""

import os
import warnings

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae_proto import MESSAGES, Message, ProtoError, parse_latent_command
from curvvae_proto.codec import Reason
from curvvae_proto.examples import message_examples

CLASSES = list(MESSAGES.values())
EXAMPLES = message_examples()
FIELD_NAMES = sorted({name for cls in CLASSES for name, _ in cls._FIELDS} | {"schema_version"})
# PROTO_FUZZ_EXAMPLES=20000 for a deeper run; the default keeps the suite fast
SETTINGS = settings(max_examples=int(os.environ.get("PROTO_FUZZ_EXAMPLES", "300")), deadline=None, suppress_health_check=[HealthCheck.too_slow])

typed_arrays = st.fixed_dictionaries({
    "dtype": st.sampled_from(["<f8", "<f4", "<i4", ">f8"]),
    "shape": st.lists(st.integers(-1, 8), max_size=4),
    "data": st.binary(max_size=512),
})
leaves = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20)
          | st.binary(max_size=40) | typed_arrays)
keys = st.sampled_from(FIELD_NAMES + ["dtype", "shape", "data", ""]) | st.text(max_size=8)
structures = st.recursive(
    leaves, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(keys, inner, max_size=6), max_leaves=24)


def decode_all(data: bytes) -> None:
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        for cls in CLASSES:
            decided(cls, data)


def decided(cls, data: bytes):
    """decode's outcome: the message, or the refusal's text; either checked for what every outcome owes."""
    try:
        msg = cls.decode(data)
    except ProtoError as e:
        assert e.reason in Reason.ALL, e
        assert str(e).startswith((f"{cls.__name__}.", f"{cls.__name__}:")), e
        return f"ProtoError({e.reason}): {e}"
    # anything that decodes is a valid message that survives its own round trip, and construction
    # from its values (the same checks) builds the same message
    assert isinstance(msg, Message)
    assert type(msg).decode(msg.encode()) == msg
    assert cls(**vars(msg)) == msg
    return msg


@SETTINGS
@given(st.binary(max_size=600))
def test_decode_of_arbitrary_bytes(data):
    decode_all(data)


@SETTINGS
@given(structures)
def test_decode_of_arbitrary_msgpack(obj):
    decode_all(msgpack.packb(obj, use_bin_type=True))


@SETTINGS
@given(st.sampled_from(sorted(EXAMPLES)), st.data())
def test_decode_of_mutated_messages(name, data):
    wire = msgpack.unpackb(EXAMPLES[name].encode(), raw=False)
    action = data.draw(st.sampled_from(["replace", "add", "drop"]))
    key = data.draw(st.sampled_from(sorted(wire)) if action != "add" else keys)
    if action == "drop":
        del wire[key]
    else:
        wire[key] = data.draw(structures)
    decode_all(msgpack.packb(wire, use_bin_type=True))


def _mutated_typed_array(data, arr: dict) -> dict:
    """A message's typed array with its dtype, shape or data changed a little (or not at all)."""
    arr = dict(arr)
    what = data.draw(st.sampled_from(["dtype", "shape", "data", "nan", "none"]))
    if what == "dtype":
        arr["dtype"] = data.draw(st.sampled_from(["<f4", "<f8", ">f8"]))
    elif what == "shape":
        shape = list(arr["shape"])
        i = data.draw(st.integers(0, len(shape) - 1))
        shape[i] = data.draw(st.integers(-1, shape[i] + 2))
        arr["shape"] = shape
    elif what == "data":
        arr["data"] = arr["data"][:data.draw(st.integers(0, len(arr["data"]) + 8))]
    elif what == "nan" and len(arr["data"]) >= 8:
        i = data.draw(st.integers(0, len(arr["data"]) // 8 - 1)) * 8
        arr["data"] = arr["data"][:i] + data.draw(st.sampled_from([b"\x00" * 6 + b"\xf8\x7f", b"\x00" * 6 + b"\xf0\x7f"])) \
            + arr["data"][i + 8:]
    return arr


@SETTINGS
@given(st.sampled_from(sorted(EXAMPLES)), st.data())
def test_decode_of_messages_with_changed_typed_arrays(name, data):
    cls = type(EXAMPLES[name])
    wire = msgpack.unpackb(EXAMPLES[name].encode(), raw=False)
    for _ in range(data.draw(st.integers(1, 2))):
        arrays = sorted(k for k, v in wire.items() if isinstance(v, dict) and v.keys() == {"dtype", "shape", "data"}
                        and isinstance(v["shape"], list) and v["shape"] and all(type(n) is int for n in v["shape"])
                        and isinstance(v["data"], bytes))
        if arrays and data.draw(st.booleans()):
            key = data.draw(st.sampled_from(arrays))
            wire[key] = _mutated_typed_array(data, wire[key])
        else:
            wire[data.draw(st.sampled_from(sorted(wire)))] = data.draw(structures)
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        decided(cls, msgpack.packb(wire, use_bin_type=True))


@SETTINGS
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode),
       st.sampled_from([None, "zenoh/bytes", "application/json", "application/msgpack", "x/y"]))
def test_parse_latent_command_of_anything(payload, encoding):
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        try:
            parse_latent_command(payload, encoding)
        except ProtoError:
            pass


# --- bytes other encoders write: the same values in other msgpack forms read alike

from tests.proto.msgpack_forms import pack_any  # noqa: E402


@SETTINGS
@given(st.sampled_from(sorted(EXAMPLES)), st.randoms(use_true_random=False), st.sampled_from([1.0, 0.9, 0.5, 0.0]))
def test_any_msgpack_form_of_a_message_decodes_to_the_same_message(name, rnd, p_shortest):
    # longer headers, float32 where exact, ints where floats are meant: the schema decoder reads them,
    # the strict second reading finds nothing to refuse, and the message is the one encoded
    msg = EXAMPLES[name]
    wire = msgpack.unpackb(msg.encode(), raw=False)
    data, shortest = pack_any(wire, rnd, p_shortest)
    assert type(msg).decode(data) == msg
    assert shortest == (data == msg.encode())


@SETTINGS
@given(st.sampled_from(sorted(EXAMPLES)), st.data())
def test_a_duplicate_map_key_at_any_depth_is_refused(name, data):
    msg = EXAMPLES[name]
    wire = msgpack.unpackb(msg.encode(), raw=False)
    maps = []  # every map in the message, with its path

    def walk(v):
        if isinstance(v, dict):
            if v:
                maps.append(v)
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
    walk(wire)
    target = data.draw(st.sampled_from(range(len(maps))))
    key = data.draw(st.sampled_from(sorted(maps[target])))

    def pack_dup(v):  # msgpack with `key` written twice in the target map
        if isinstance(v, dict):
            items = list(v.items()) + ([(key, v[key])] if v is maps[target] else [])
            head = bytes([0x80 | len(items)]) if len(items) < 16 else b"\xde" + len(items).to_bytes(2, "big")
            return head + b"".join(msgpack.packb(k) + pack_dup(x) for k, x in items)
        if isinstance(v, list):
            head = bytes([0x90 | len(v)]) if len(v) < 16 else b"\xdc" + len(v).to_bytes(2, "big")
            return head + b"".join(pack_dup(x) for x in v)
        return msgpack.packb(v, use_bin_type=True)

    with pytest.raises(ProtoError, match=f"duplicate map key str {key!r}"):
        type(msg).decode(pack_dup(wire))
