"""fork/latent: what a person types with z_put, JSON objects, and msgpack LatentCommands."""

import pytest

from curvvae_proto import LatentCommand, ProtoError, parse_latent_command

WANT = [0.0, -1.2, 0.1]


@pytest.mark.parametrize("text", [
    "[0,-1.2,0.1]", "[0, -1.2, 0.1]", " [ 0 , -1.2 , 0.1 ] \n", "[0 -1.2 0.1]",
    "0,-1.2,0.1", "0,-1.2,0.1\n", "0, -1.2, 0.1", "0 -1.2 0.1", "0\t-1.2\n 0.1", "0  -1.2   0.1\r\n",
    "0e0,-12e-1,1E-1", "+0 -1.20 .1", "0., -1.2, 0.1",
])
@pytest.mark.parametrize("encoding", ["zenoh/bytes", None, "text/plain", "text/plain;charset=utf-8", "zenoh/string",
                                      "application/json"])
def test_text_forms(text, encoding):
    cmd = parse_latent_command(text.encode(), encoding)
    assert cmd.latent.tolist() == WANT
    assert (cmd.model, cmd.duration_s, cmd.command_id) == ("", None, "")


def test_single_number_and_64_numbers():
    assert parse_latent_command(b"3", None).latent.tolist() == [3.0]
    assert parse_latent_command(" ".join(["1"] * 64).encode(), None).latent.shape == (64,)


def test_json_object():
    cmd = parse_latent_command(b'{"latent": [0, -1.2, 0.1], "model": "curvvae", "duration_s": 6.4, "id": "d1"}',
                               "zenoh/bytes")
    assert cmd == LatentCommand(latent=WANT, model="curvvae", duration_s=6.4, command_id="d1")
    assert parse_latent_command(b'{"latent": [1], "duration_s": null}', None).duration_s is None


def test_msgpack_when_the_encoding_says_so():
    cmd = LatentCommand(latent=WANT, model="pca", duration_s=2.0, command_id="x")
    for enc in ("application/msgpack", "application/x-msgpack", "APPLICATION/MSGPACK;v1"):
        assert parse_latent_command(cmd.encode(), enc) == cmd
    with pytest.raises(ProtoError, match="LatentCommand"):
        parse_latent_command(b"[0,1]", "application/msgpack")  # text sent as msgpack is not msgpack


@pytest.mark.parametrize("payload,encoding,fragment", [
    (b"\xff\xfe0,1", None, "not UTF-8"),
    (b"", None, "empty payload"),
    (b"  \n", None, "empty payload"),
    (b"[]", None, "empty latent"),
    (b"[0,1", None, "without a closing"),
    (b"0,abc,1", None, "entry [1] 'abc' is not a number"),
    (b"0,1,,2", None, "entry [2] is empty"),
    (b"0,1,", None, "entry [2] is empty"),
    (b"0x10", None, "'0x10' is not a number"),
    (b"1_000", None, "'1_000' is not a number"),
    (b"0,nan", None, "entry [1] is 'nan'; NaN and inf are not allowed"),
    (b"inf", None, "NaN and inf are not allowed"),
    (b"-Infinity", None, "NaN and inf are not allowed"),
    (b"1e400", None, "overflows to inf"),
    (",".join(["0"] * 65).encode(), None, "more than 64 entries (65)"),
    (b"1" * 20000, None, "exceeds 16384"),
    (b"{latent: [1]}", None, "invalid JSON"),
    (b'{"latent": [NaN]}', None, "NaN is not allowed"),
    (b'{"latent": [1], "speed": 2}', None, "unknown JSON field(s) 'speed'"),
    (b'{"model": "m"}', None, "without 'latent'"),
    (b'{"latent": [1], "latent": [2]}', None, "duplicate JSON field 'latent'"),
    (b'{"latent": "1,2"}', None, "LatentCommand.latent: expected an array of numbers"),
    (b'{"latent": [1, "2"]}', None, "LatentCommand.latent: expected a number, got a string at [1]"),
    (b'{"latent": [1, true]}', None, "LatentCommand.latent: expected a number, got a bool"),
    (b'{"latent": [[1, 2]]}', None, "LatentCommand.latent: expected a number, got an array"),
    (b'{"latent": [1], "duration_s": 0}', None, "LatentCommand.duration_s: expected a number in (0, 3600]"),
    (b'{"latent": [1], "duration_s": "6"}', None, "LatentCommand.duration_s: expected a number or nil, got a string"),
    (b'{"latent": [1], "duration_s": 1e9}', None, "LatentCommand.duration_s"),
    (b'{"latent": [1], "model": "a/b"}', None, "LatentCommand.model"),
    (b'{"latent": [1], "id": 5}', None, "LatentCommand.command_id: expected a string, got an integer"),
    (b"0,1", "image/png", "unsupported encoding 'image/png'"),
])
def test_rejects(payload, encoding, fragment):
    with pytest.raises(ProtoError) as e:
        parse_latent_command(payload, encoding)
    assert fragment in str(e.value)


def test_rejects_non_bytes():
    with pytest.raises(ProtoError, match="expected bytes"):
        parse_latent_command("0,1", None)
