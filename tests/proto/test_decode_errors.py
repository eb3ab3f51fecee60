"""decode's refusals name the message, the field and the problem, with a reason that says which rule.

For every message, the golden payload and many payloads broken one field at a time: each decodes to a
message that construction builds alike, or is refused with a ProtoError whose text names the field that
was broken and whose reason fits what was done to it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import pytest

from curvvae_proto import MESSAGES, ProtoError
from curvvae_proto.codec import Float, Floats, Reason, Str

GOLDEN = Path(__file__).resolve().parents[2] / "proto" / "golden"

BAD_FLOATS = [math.nan, math.inf, -math.inf, -1e300, 1e300, -1.0, 0.0, 1.5, 1e-320, 7, True, None, "x"]


def _variants(fields: dict):
    """(field, what was done, the payload with that one field changed): bad scalars in its place, bad
    elements inside float lists, other lengths, non-numbers, and the field left out."""
    for name, value in fields.items():
        for bad in BAD_FLOATS:
            yield name, ("scalar", bad), {**fields, name: bad}
        if isinstance(value, list) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                     for v in value):
            for bad in BAD_FLOATS:
                for at in (0, len(value) - 1):
                    yield name, ("element", bad), {**fields, name: [bad if i == at else v for i, v in enumerate(value)]}
            for other in (value[:-1], value + [0.0], [], [float(v) * 1e200 for v in value],
                          [-float(v) for v in value], sorted(value, reverse=True)):
                yield name, ("list", None), {**fields, name: other}
        yield name, ("drop", None), {k: v for k, v in fields.items() if k != name}


def _reasons(kind, change) -> set[str] | None:
    """The reasons a refusal of this change may give (None: any, the rules are the message's)."""
    how, bad = change
    if how == "drop":
        return {Reason.MISSING_FIELD, Reason.RULE}
    non_finite = isinstance(bad, float) and not math.isfinite(bad)
    if how == "element" and isinstance(kind, Floats):
        if non_finite:
            return {Reason.NON_FINITE}
        if bad is None or bad is True or bad == "x":
            return {Reason.TYPE}
        return {Reason.RANGE, Reason.VALUE, Reason.SHAPE, Reason.RULE}
    if how == "scalar":
        if isinstance(kind, Float) and non_finite:
            return {Reason.NON_FINITE}
        if bad == "x" and not isinstance(kind, Str):
            return {Reason.TYPE}
        if isinstance(kind, (Floats, Str)) and not isinstance(bad, str):
            return {Reason.TYPE}
    return None


@pytest.mark.parametrize("path", sorted(GOLDEN.glob("*.msgpack")), ids=lambda p: p.stem)
def test_every_refusal_names_the_field_and_its_reason(path):
    data = path.read_bytes()
    fields = msgpack.unpackb(data, raw=False)
    cls = MESSAGES[json.loads(path.with_suffix(".json").read_text())["message"]]
    kinds = dict(cls._FIELDS)
    assert cls.decode(data).encode() == data
    refused = 0
    for name, change, variant in _variants(fields):
        payload = msgpack.packb(variant, use_bin_type=True)
        try:
            msg = cls.decode(payload)
        except ProtoError as e:
            refused += 1
            text, reason = str(e), e.reason
            assert reason in Reason.ALL, text
            if name == "schema_version":
                assert text.startswith(f"{cls.__name__}.schema_version: ") and reason == Reason.SCHEMA_VERSION, text
                continue
            if change[0] == "drop":  # a required field; one with a default may break a rule when left out
                assert name in cls._REQUIRED or reason == Reason.RULE, text
                assert name not in cls._REQUIRED or text == f"{cls.__name__}: missing field(s) {name!r}", text
            elif reason != Reason.RULE and "set by an earlier field" not in text:  # those may name another field
                assert text.startswith(f"{cls.__name__}.{name}"), (text, name)
            allowed = _reasons(kinds.get(name), change)
            assert allowed is None or reason in allowed, (text, reason, change)
            continue
        assert cls(**vars(msg)) == msg  # accepted: construction takes the same values
        assert change[0] != "drop" or name not in cls._REQUIRED
    assert refused > 10


def test_a_reason_is_one_of_the_codecs():
    with pytest.raises(ValueError, match="unknown reason 'odd'"):
        ProtoError("x", "odd")
    assert ProtoError("Keys.prefix: expected ...").reason == Reason.VALUE  # the parsers' default


def test_a_refusal_keeps_its_reason_through_pickling():
    import pickle

    with pytest.raises(ProtoError) as e:
        MESSAGES["RobotEffort"].decode(b"\xc1")
    back = pickle.loads(pickle.dumps(e.value))
    assert (str(back), back.reason) == (str(e.value), Reason.NOT_MSGPACK)


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1", Reason.NOT_MSGPACK),
    (b"\x91" * 100_000, Reason.NOT_MSGPACK),  # nested too deeply
    (msgpack.packb([1, 2]), Reason.NOT_MSGPACK),
    (msgpack.packb(msgpack.ExtType(3, b"x")), Reason.NOT_MSGPACK),
    (msgpack.packb({"schema_version": 1, "tau_nm": [msgpack.ExtType(3, b"x")] * 7, "stamp_s": 0.0, "seq": 0}), Reason.NOT_MSGPACK),
    (msgpack.packb({"schema_version": 1, "tau_nm": [msgpack.Timestamp(1, 0)] * 7, "stamp_s": 0.0, "seq": 0}), Reason.NOT_MSGPACK),
    (b"\x82\xaeschema_version\x01\xaeschema_version\x01", Reason.DUPLICATE_KEY),
    (msgpack.packb({"schema_version": 2}), Reason.SCHEMA_VERSION),
    (msgpack.packb({"seq": 1}), Reason.SCHEMA_VERSION),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 7, "stamp_s": 0.0, "seq": 0, "x": 1}), Reason.UNKNOWN_FIELD),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 7, "stamp_s": 0.0}), Reason.MISSING_FIELD),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 7, "stamp_s": "0", "seq": 0}), Reason.TYPE),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 7, "stamp_s": -1.0, "seq": 0}), Reason.RANGE),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 7, "stamp_s": math.nan, "seq": 0}), Reason.NON_FINITE),
    (msgpack.packb({"schema_version": 1, "tau_nm": [0.0] * 6, "stamp_s": 0.0, "seq": 0}), Reason.SHAPE),
])
def test_each_reason_from_a_payload(payload, reason):
    with pytest.raises(ProtoError) as e:
        MESSAGES["RobotEffort"].decode(payload)
    assert e.value.reason == reason, str(e.value)


def test_value_and_rule_reasons():
    from curvvae_proto.examples import message_examples

    ex = message_examples()
    with pytest.raises(ProtoError) as e:
        type(ex["event"])(**{**vars(ex["event"]), "level": "debug"})
    assert e.value.reason == Reason.VALUE
    with pytest.raises(ProtoError) as e:
        type(ex["latent_command"])(latent=[0.0], fastest=True, duration_s=2.0)
    assert e.value.reason == Reason.RULE


@pytest.mark.parametrize("k", [1, 1681])  # a small payload and one above the size read by msgpack-python directly
def test_a_duplicate_key_is_refused_whichever_reader_reads_it(k):
    import numpy as np

    cls = MESSAGES["TrajectoryReply"]
    msg = cls(model="m", t_s=[0.0, 1.0], poses=np.zeros((k, 2, 3)), pose_names=("x_m", "y_m", "z_m"),
              flags=[[] for _ in range(k)], latent_mahalanobis=np.ones(k))
    data = msg.encode()
    assert cls.decode(data) == msg
    assert data[0] == 0x88  # a fixmap of 8 pairs: one more, the same key again
    twice = bytes([0x89]) + data[1:] + msgpack.packb("request_id") + msgpack.packb("other")
    with pytest.raises(ProtoError) as e:
        cls.decode(twice)
    assert (str(e.value), e.value.reason) == ("TrajectoryReply: duplicate map key str 'request_id'",
                                              Reason.DUPLICATE_KEY)
