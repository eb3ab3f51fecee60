"""Property: decode of anything returns a valid message or raises ProtoError, nothing else.

Three sources of input for every message class: arbitrary bytes, arbitrary
msgpack-encoded structures, and real messages with one field replaced, added
or dropped (which reach the per-field checks).  Warnings count as failures.
"""

import os
import warnings

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from curvvae_proto import MESSAGES, Message, ProtoError, parse_latent_command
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
            try:
                msg = cls.decode(data)
            except ProtoError:
                continue
            # anything that decodes is a valid message that survives its own round trip
            assert isinstance(msg, Message)
            assert type(msg).decode(msg.encode()) == msg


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


# --- TrajectoryRequest's accept-only fast path must never accept what the generic decoder refuses

from curvvae_proto.messages import TrajectoryRequest, _fast_trajectory_request  # noqa: E402
from tests.proto.msgpack_forms import pack_any  # noqa: E402


def _generic(data: bytes):
    try:
        return Message.decode.__func__(TrajectoryRequest, data)
    except ProtoError:
        return None


def _agrees(data: bytes) -> None:
    fast = _fast_trajectory_request(data)
    if fast is not None:
        assert fast == _generic(data), data


request_fields = st.fixed_dictionaries({
    "schema_version": st.sampled_from([1, 1, 1, 2, True, 1.0]),
    "latents": st.fixed_dictionaries({
        "dtype": st.sampled_from(["<f8", "<f8", "<f4"]),
        "shape": st.lists(st.integers(0, 4), min_size=1, max_size=3),
        "data": st.binary(max_size=96)}),
}, optional={
    "model": st.sampled_from(["", "curvvae", "a/b", "x" * 129]) | st.text(max_size=6),
    "n_waypoints": st.integers(0, 5000) | st.booleans() | st.floats(),
    "duration_s": st.floats() | st.integers(-2, 5),
    "request_id": st.text(max_size=140),
    "extra": st.integers(-(2**63), 2**63 - 1),
})


@SETTINGS
@given(request_fields)
def test_trajectory_request_fast_path_agrees_on_structures(fields):
    _agrees(msgpack.packb(fields, use_bin_type=True))


@SETTINGS
@given(st.binary(max_size=200))
def test_trajectory_request_fast_path_agrees_on_bytes(data):
    _agrees(data)


@SETTINGS
@given(st.lists(st.floats(-1e300, 1e300), min_size=2, max_size=6),  # a sum that overflows is declined too
       st.randoms(use_true_random=False), st.sampled_from([1.0, 0.9, 0.5]))
def test_trajectory_request_fast_path_takes_only_the_shortest_encoding(z, rnd, p_shortest):
    # the same values in other header forms: the generic decoder reads them all alike, the fast path
    # only msgpack-python's own (shortest) bytes
    fields = {"schema_version": 1, "latents": {"dtype": "<f8", "shape": [1, len(z)], "data": np.array(z).tobytes()},
              "model": "curvvae", "n_waypoints": 300, "duration_s": 2.5, "request_id": "r" * 40}
    data, shortest = pack_any(fields, rnd, p_shortest)
    fast, generic = _fast_trajectory_request(data), _generic(data)
    assert generic is not None and (fast is not None) == shortest
    if fast is not None:
        assert fast == generic


def test_trajectory_request_fast_path_takes_the_common_request():
    for name in ("trajectory_request", "trajectory_request_defaults"):
        data = EXAMPLES[name].encode()
        assert _fast_trajectory_request(data) == EXAMPLES[name] == TrajectoryRequest.decode(data)
