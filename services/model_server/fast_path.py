"""One latent -> one trajectory reply in one C call (`_fast_trajectory.c`), for the commonest query.

Inside the server's Zenoh callback every Python-level step runs cold (about three times its
warm-loop cost on a small VM), so the single-latent query's few hundred Python operations
(decode the request, decode the trajectory, distance, flags, build and encode the reply) are
replaced by one ctypes call that takes the request's bytes and writes the reply's bytes.

The Python path (`TrajectoryRequest.decode` + `ModelService.trajectory` + `TrajectoryReply.encode`)
stays the reference and the fallback: `FastTrajectory.__call__` returns None for anything it does
not answer itself (a non-canonical encoding, several latents, a wrong latent size, non-ASCII
strings, anything that would be refused or flagged as internal), and the caller then runs the
Python path, whose answer or error message is unchanged. Where it answers, the bytes are those
the Python path writes (the tests compare them on random requests).

Never raises on a request; `build` returns None where the fast path cannot run (no C compiler,
a big-endian machine, a model whose decoder is not the fused kernel).
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import sys
import threading
from pathlib import Path

import msgpack
import numpy as np

from curvvae import native
from curvvae.model import LatentModel
from curvvae.models import fused
from curvvae_proto.keys import NAME_PATTERN
from curvvae_proto.messages import TrajectoryReply, TrajectoryRequest

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("_fast_trajectory.c")
# Plain IEEE arithmetic (no -ffast-math, no fused multiply-add) so the distance, the times and the
# flags come out bit for bit as in Python; the heavy part is the fused kernel, built with its own flags.
_FLAGS = ["-O2", "-std=c11", "-ffp-contract=off"]

# what the C parser hard-codes about TrajectoryRequest; build() refuses to run if the message changes
_REQUEST_FIELDS = ("latents", "model", "n_waypoints", "duration_s", "request_id")


def _flag_lists(far: str, outside: str) -> tuple[tuple[str, ...], ...]:
    """The reply's flag list for each value of the C flag bits (1: beyond the distance limit, 2: out of range)."""
    return (), (far,), (outside,), (far, outside)


class _Piece(ctypes.Structure):
    _fields_ = [("p", ctypes.c_void_p), ("n", ctypes.c_int64)]


class _Context(ctypes.Structure):
    """The C `Context`, field for field."""

    _fields_ = [
        ("decode", ctypes.c_void_p),
        *[(name, ctypes.c_void_p) for name in ("wz_t", "wt", "b1", "w2", "b2", "metric", "mean", "prec", "lo", "hi")],
        *[(name, ctypes.c_int32) for name in ("n_lat", "hidden", "out_dim", "schema_version", "n_min", "n_max",
                                              "n_default", "str_max")],
        ("duration_max", ctypes.c_double), ("duration_default", ctypes.c_double),
        *[(name, _Piece) for name in ("head", "poses_key", "names_flags", "dist_key", "id_key", "array_keys",
                                      "data_key")],
        ("flags", _Piece * 4),
    ]


_LIB = native.Library(_SOURCE, _FLAGS, {
    "trajectory_one": (ctypes.c_int64, [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int64, ctypes.c_double,
                                        ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p]),
})


def _request_contract_unchanged() -> bool:
    """TrajectoryRequest still has the fields, limits and defaults `_fast_trajectory.c` was written for."""
    fields = {f.name: f for f in dataclasses.fields(TrajectoryRequest)}
    kinds = dict(TrajectoryRequest._FIELDS)
    return (tuple(fields) == _REQUEST_FIELDS and TrajectoryRequest.DIMS == {"K": (1, 10000), "L": (1, 64)}
            and TrajectoryRequest.SUPPORTED_VERSIONS == (TrajectoryRequest.SCHEMA_VERSION,)
            and kinds["model"].max_len == 128 and kinds["request_id"].max_len == 128
            and kinds["request_id"].pattern is None and kinds["n_waypoints"].lo == 2
            and kinds["duration_s"].lo == 0.0 and kinds["duration_s"].lo_open
            and kinds["model"].pattern.pattern == NAME_PATTERN == r"[A-Za-z0-9_.\-]{1,128}"
            and fields["model"].default == "" and fields["request_id"].default == "")


def _pack(*values) -> bytes:
    return b"".join(msgpack.packb(v, use_bin_type=True) for v in values)


class FastTrajectory:
    """The C fast path for one served model: `fast(payload, ood) -> (reply bytes, flag bits) | None`.

    The flag bits say which flags the reply carries (`flag_names`), for the caller's metrics and events.
    """

    def __init__(self, name: str, model: LatentModel, mean: np.ndarray, prec: np.ndarray, lo: np.ndarray,
                 hi: np.ndarray, flags: tuple[str, str], lib, decoder: fused.GridDecoder, metric: np.ndarray):
        fn_addr, (L, H, D), weights = decoder.kernel()
        self._keep = [decoder, metric]  # what the context points into stays alive with it
        stats = [np.ascontiguousarray(a, dtype=np.float64) for a in (mean, prec, lo, hi)]
        self._keep += stats
        kinds = dict(TrajectoryRequest._FIELDS)
        defaults = {f.name: f.default for f in dataclasses.fields(TrajectoryRequest)}
        p = msgpack.Packer(use_bin_type=True)
        pieces = {
            "head": p.pack_map_header(8) + _pack("schema_version", TrajectoryReply.SCHEMA_VERSION, "model", name, "t_s"),
            "poses_key": _pack("poses"),
            "names_flags": _pack("pose_names", list(model.names), "flags"),
            "dist_key": _pack("latent_mahalanobis"),
            "id_key": _pack("request_id"),
            "array_keys": _pack("dtype", "<f8", "shape"),
            "data_key": _pack("data"),
        }
        self._flag_lists = _flag_lists(*flags)
        flag_lists = [_pack([list(f)]) for f in self._flag_lists]
        self._keep += list(pieces.values()) + flag_lists
        ctx = _Context(
            decode=fn_addr, wz_t=weights[0], wt=weights[1], b1=weights[2], w2=weights[3], b2=weights[4],
            metric=metric.ctypes.data, mean=stats[0].ctypes.data, prec=stats[1].ctypes.data,
            lo=stats[2].ctypes.data, hi=stats[3].ctypes.data, n_lat=L, hidden=H, out_dim=D,
            schema_version=TrajectoryRequest.SCHEMA_VERSION, n_min=kinds["n_waypoints"].lo,
            n_max=kinds["n_waypoints"].hi, n_default=defaults["n_waypoints"], str_max=kinds["request_id"].max_len,
            duration_max=kinds["duration_s"].hi, duration_default=defaults["duration_s"],
            **{k: _Piece(ctypes.cast(ctypes.c_char_p(v), ctypes.c_void_p), len(v)) for k, v in pieces.items()},
            flags=(_Piece * 4)(*[_Piece(ctypes.cast(ctypes.c_char_p(v), ctypes.c_void_p), len(v))
                                 for v in flag_lists]),
        )
        self._ctx = ctx
        self._ctx_addr = ctypes.addressof(ctx)
        self._fn = lib.trajectory_one
        # room for the longest one-latent reply: 4,096 waypoints of D numbers, times, the fixed parts
        self._cap = 8 * (kinds["n_waypoints"].hi * (D + 1) + 1) + sum(map(len, pieces.values())) \
            + sum(map(len, flag_lists)) + 4 * kinds["request_id"].max_len + 1024
        self._local = threading.local()  # one output buffer per callback thread

    @classmethod
    def build(cls, name: str, model: LatentModel, mean, prec, lo, hi, *, flags: tuple[str, str]
              ) -> "FastTrajectory | None":
        """The fast path for this model, or None (logged once per model) where it cannot run.

        flags: the model's names for (beyond the distance limit, outside the range), as the Python path
        writes them (services.model_server.core: they depend on the model's latent statistics).
        """
        why = None
        lib = _LIB.get()
        if sys.byteorder != "little":
            why = "a big-endian machine ('<f8' arrays are copied as they are)"
        elif lib is None:
            why = _LIB.error
        elif not _request_contract_unchanged():
            why = "TrajectoryRequest changed since _fast_trajectory.c was written"
        elif not model.is_trajectory_model or not 1 <= model.latent_dim <= 64:
            why = "not a trajectory model with 1..64 latents"
        elif (grid := model.fused_decoder()) is None:
            why = "its decoder is not the fused C kernel"
        if why is not None:
            log.info("model %r: one-latent queries take the Python path (%s)", name, why)
            return None
        return cls(name, model, mean, prec, lo, hi, tuple(flags), lib, *grid)

    def __call__(self, payload: bytes, ood: float) -> tuple[bytearray, int] | None:
        """(reply bytes, flag bits: 1 outside the distribution, 2 outside the range), or None: use the Python path.

        ood: this model's distance limit (`ModelService.ood_limit`), so both paths flag alike.
        """
        if type(payload) is not bytes:
            return None
        local = self._local
        buf = getattr(local, "buf", None)
        if buf is None:
            buf = local.buf = bytearray(self._cap)
            local.view = ctypes.c_char.from_buffer(buf)  # pins buf (it can never be resized or moved)
            local.addr = ctypes.addressof(local.view)
            local.flags = ctypes.c_int32(0)
            local.flags_addr = ctypes.addressof(local.flags)
        n = self._fn(self._ctx_addr, payload, len(payload), ood, local.addr, self._cap, local.flags_addr)
        return (buf[:n], local.flags.value) if n else None

    def flag_names(self, bits: int) -> tuple[str, ...]:
        return self._flag_lists[bits]
