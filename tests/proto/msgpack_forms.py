"""msgpack with a chosen header form per value, for tests of decoders that accept only canonical bytes.

msgpack-python writes every header in its shortest form; other encoders may write the same values with
longer ones (a uint16 for 5, a str8 for "abc", a float32 for 2.5). `pack_any` writes either, at random.
"""

from __future__ import annotations

import struct

import msgpack


def pack_any(obj, rnd, p_shortest: float) -> tuple[bytes, bool]:
    """msgpack of obj (None, bools, non-negative ints, floats, str, bytes, lists, dicts), each header the
    shortest with probability p_shortest, else any valid form; True where every header is the shortest
    (then the bytes are msgpack.packb's)."""
    def head(n: int, forms: list[tuple[int, int, int]]) -> tuple[bytes, bool]:
        ok = [(i, f) for i, f in enumerate(forms) if n <= f[2]]
        i, (code, size, _) = ok[0] if rnd.random() < p_shortest else rnd.choice(ok)
        raw = bytes([code | n]) if size == 0 else bytes([code]) + n.to_bytes(size, "big")
        return raw, i == ok[0][0]

    if isinstance(obj, bool) or obj is None:
        return msgpack.packb(obj), True
    if isinstance(obj, int):
        forms = [(0x00, 0, 0x7f), (0xcc, 1, 0xff), (0xcd, 2, 0xffff), (0xce, 4, 2**32 - 1), (0xcf, 8, 2**64 - 1)]
        return head(obj, forms)
    if isinstance(obj, float):
        if rnd.random() > p_shortest and struct.unpack(">f", struct.pack(">f", obj))[0] == obj:
            return b"\xca" + struct.pack(">f", obj), False
        return b"\xcb" + struct.pack(">d", obj), True
    if isinstance(obj, str):
        b = obj.encode()
        raw, shortest = head(len(b), [(0xa0, 0, 31), (0xd9, 1, 0xff), (0xda, 2, 0xffff), (0xdb, 4, 2**32 - 1)])
        return raw + b, shortest
    if isinstance(obj, bytes):
        raw, shortest = head(len(obj), [(0xc4, 1, 0xff), (0xc5, 2, 0xffff), (0xc6, 4, 2**32 - 1)])
        return raw + obj, shortest
    if isinstance(obj, list):
        raw, shortest = head(len(obj), [(0x90, 0, 15), (0xdc, 2, 0xffff), (0xdd, 4, 2**32 - 1)])
        parts = [pack_any(v, rnd, p_shortest) for v in obj]
    else:
        raw, shortest = head(len(obj), [(0x80, 0, 15), (0xde, 2, 0xffff), (0xdf, 4, 2**32 - 1)])
        parts = [pack_any(x, rnd, p_shortest) for kv in obj.items() for x in kv]
    return raw + b"".join(p for p, _ in parts), shortest and all(s for _, s in parts)
