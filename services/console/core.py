"""The console's Zenoh-free part: what a request may say, and what the page is shown.

- `RequestError`: a refused request, with the HTTP status and a message naming what was wrong.
- `check_request_origin`: the Host / Origin check against DNS rebinding and cross-site posts.
- `json_body` and the `*_request` readers: a request body -> checked values (or RequestError).
- `ModelView`: one served model as the page needs it: its latent box (one slider range per latent),
  its stored tilt latents, its out-of-distribution limit.
- `preview`: a model server TrajectoryReply and the planner's dry-run answer -> the preview (fork-tip
  path, per-axis, the fork glyph at the start pose, tilt / azimuth / prong line, OOD, verdict).
- `PreviewBook`: the previews this console has shown, so Execute runs only a latent a page shows.
- `feasibility_view`, `state_view`, `event_view`: wire messages -> JSON for the page.

Never imports zenoh or aiohttp, never touches the network and never moves anything.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import math
import threading
from collections.abc import Iterable
from typing import Any

import numpy as np

from curvvae import fork
from curvvae_proto.codec import ProtoError
from curvvae_proto.keys import check_name
from curvvae_proto.messages import (ControllerState, ErrorReply, Event, FeasibilityReply, LatentSearchReply,
                                    PlanReply, TrajectoryReply)
from services.runtime.config import is_loopback_host

__all__ = ["RequestError", "check_request_origin", "json_body", "ModelView", "preview", "PreviewBook",
           "feasibility_view", "state_view", "event_view", "BOX_STDS"]

# A slider spans the model's latent Gaussian (latent_stats: the training latents', or the prior N(0, I)) to
# +-3 standard deviations per latent, widened to hold every stored tilt latent: the planner's 5-sigma
# out-of-distribution limit lies beyond the box's corners, and a prior model's box is latent_search's |z_i| <= 3.
BOX_STDS = 3.0
MAX_BODY_BYTES = 65536
GLYPH_HANDLE_M = 0.05  # the fork's handle drawn shorter than Fig. 5's 0.12 m: the path (a few cm) stays readable


class RequestError(Exception):
    """A request the console refuses: `status` (HTTP) and a message naming what was wrong."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message


# --- who may ask ------------------------------------------------------------------------------------


def _host_name(host: str) -> str:
    """'127.0.0.1:8470' -> '127.0.0.1', '[::1]:8470' -> '::1', 'localhost' -> 'localhost'."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def check_request_origin(host: str | None, origin: str | None, allowed_hosts: Iterable[str] = ()) -> None:
    """Refuse (403) a request whose Host is not a loopback name or an allowed one (DNS rebinding: a page of
    another site that resolves its own name to 127.0.0.1), or whose Origin, when sent, is another site's."""
    allowed = {h.lower() for h in allowed_hosts}
    if not host:
        raise RequestError(403, "request refused: no Host header")
    name = _host_name(host)
    if not (is_loopback_host(name) or name in allowed):
        raise RequestError(403, f"request refused: Host {host!r} is neither a loopback address nor in the "
                                "console's allowed_hosts setting")
    if origin is not None and origin != "null":
        scheme, sep, rest = origin.partition("://")
        if not sep or scheme not in ("http", "https") or rest.lower() != host.strip().lower():
            raise RequestError(403, f"request refused: Origin {origin!r} is not this console ({host!r})")
    elif origin == "null":
        raise RequestError(403, "request refused: Origin 'null' (a sandboxed or file page)")


# --- request bodies -----------------------------------------------------------------------------------


def json_body(raw: bytes, content_type: str | None, fields: dict[str, bool]) -> dict[str, Any]:
    """A JSON object body with only `fields` (name -> required); 415 / 400 naming what was wrong."""
    kind = (content_type or "").split(";", 1)[0].strip().lower()
    if kind != "application/json":
        raise RequestError(415, f"expected a JSON body (Content-Type application/json), got "
                                f"{content_type or 'no Content-Type'!r}")
    if len(raw) > MAX_BODY_BYTES:
        raise RequestError(413, f"body of {len(raw)} bytes exceeds {MAX_BODY_BYTES}")
    try:
        obj = json.loads(raw.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise RequestError(400, "body is not UTF-8") from None
    except json.JSONDecodeError as e:
        raise RequestError(400, f"body is not JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except ValueError as e:
        raise RequestError(400, f"body: {e}") from None
    if not isinstance(obj, dict):
        raise RequestError(400, f"expected a JSON object, got {type(obj).__name__}")
    unknown = sorted(set(obj) - set(fields))
    if unknown:
        raise RequestError(400, f"unknown field(s) {', '.join(map(repr, unknown))} (allowed: {', '.join(fields)})")
    missing = [k for k, required in fields.items() if required and k not in obj]
    if missing:
        raise RequestError(400, f"missing field(s) {', '.join(map(repr, missing))}")
    return obj


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


def model_field(obj: dict, key: str = "model") -> str:
    value = obj.get(key)
    try:
        return check_name(value, key)
    except ProtoError as e:
        raise RequestError(400, str(e)) from None


def latent_field(obj: dict, dim: int, key: str = "latent") -> np.ndarray:
    """A list of `dim` finite numbers."""
    value = obj.get(key)
    if not isinstance(value, list):
        raise RequestError(400, f"{key}: expected a list of {dim} numbers, got {type(value).__name__}")
    if len(value) != dim:
        raise RequestError(400, f"{key}: expected {dim} numbers (the model's latent size), got {len(value)}")
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RequestError(400, f"{key}[{i}]: expected a finite number, got {v!r}")
    return np.asarray(value, dtype=np.float64)


def number_field(obj: dict, key: str, lo: float, hi: float) -> float | None:
    value = obj.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo < value <= hi:
        raise RequestError(400, f"{key}: expected a number in ({lo:g}, {hi:g}], got {value!r}")
    return float(value)


def bool_field(obj: dict, key: str) -> bool:
    value = obj.get(key, False)
    if not isinstance(value, bool):
        raise RequestError(400, f"{key}: expected true or false, got {value!r}")
    return value


def int_field(obj: dict, key: str, lo: int, hi: int, default: int) -> int:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise RequestError(400, f"{key}: expected a whole number from {lo} to {hi}, got {value!r}")
    return value


def text_field(obj: dict, key: str, max_len: int) -> str:
    value = obj.get(key, "")
    if not isinstance(value, str) or len(value) > max_len:
        raise RequestError(400, f"{key}: expected text of at most {max_len} characters, got {value!r:.80}")
    return value


# --- models -------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ModelView:
    """What the page needs of one served model."""

    name: str
    family: str
    latent_dim: int
    default: bool
    source: str
    latent_stats: str  # "training" or "prior"
    lo: tuple[float, ...]  # the latent box, per latent
    hi: tuple[float, ...]
    mean: tuple[float, ...]
    tilt_latents: dict[str, list[float]]  # stored target tilt (deg, as text) -> latent
    mahalanobis_limit: float | None
    weights_sha256: str  # which weights: a preview of other weights is stale

    @classmethod
    def from_info(cls, entry: dict, info: dict) -> ModelView:
        """A ModelList entry and the model's ModelInfo.info."""
        dim = int(entry["latent_dim"])
        stats = info.get("latent_stats") or {}
        mean = np.asarray(stats.get("mean") or np.zeros(dim), dtype=np.float64)
        std = np.asarray(stats.get("std") or np.ones(dim), dtype=np.float64)
        if mean.shape != (dim,) or std.shape != (dim,):
            raise ValueError(f"model {entry['name']!r}: latent_stats mean {mean.shape} / std {std.shape} do not fit "
                             f"its latent size {dim}")
        lo, hi = mean - BOX_STDS * std, mean + BOX_STDS * std
        tilts = {str(k): [float(x) for x in v] for k, v in (info.get("tilt_latents") or {}).items()
                 if len(v) == dim}
        for z in tilts.values():
            lo, hi = np.minimum(lo, z), np.maximum(hi, z)
        ood = info.get("out_of_distribution") or {}
        limit = ood.get("mahalanobis_limit")
        return cls(name=entry["name"], family=entry["family"], latent_dim=dim, default=bool(entry["default"]),
                   source=entry["source"], latent_stats=entry["latent_stats"],
                   lo=tuple(np.round(lo, 3).tolist()), hi=tuple(np.round(hi, 3).tolist()),
                   mean=tuple(mean.tolist()), tilt_latents=tilts,
                   mahalanobis_limit=None if limit is None else float(limit),
                   weights_sha256=str(info.get("weights_sha256", "")))

    def as_json(self) -> dict:
        return dataclasses.asdict(self)


# --- the preview ----------------------------------------------------------------------------------------


def _positions_and_quats(traj: TrajectoryReply) -> tuple[np.ndarray, np.ndarray | None]:
    names = list(traj.pose_names)
    poses = traj.poses[0]
    try:
        ix = [names.index(n) for n in ("x_m", "y_m", "z_m")]
    except ValueError:
        raise ValueError(f"model {traj.model!r} decodes no fork-tip position (pose names {names})") from None
    quat = [names.index(n) for n in ("qw", "qx", "qy", "qz")] if "qw" in names else None
    return poses[:, ix], (poses[:, quat] if quat else None)


def preview(traj: TrajectoryReply, verdict: PlanReply | ErrorReply | str, *, mahalanobis_limit: float | None,
            preview_id: str, latent: np.ndarray) -> dict:
    """The preview of one latent. `verdict`: the planner's dry run (PlanReply), its refusal (ErrorReply), or
    why there is none (text: the planner did not answer)."""
    pos_m, quats = _positions_and_quats(traj)
    start: dict[str, Any] = {"position_mm": (pos_m[0] * 1e3).tolist()}
    glyph: list[list[float] | None] = []
    if quats is not None:
        q0 = quats[0] / np.linalg.norm(quats[0])
        start.update(tilt_deg=float(fork.tilt_deg(q0)), azimuth_deg=float(fork.azimuth_deg(q0)),
                     prong_line_deg=float(fork.prong_line_deg(q0)))
        for seg in fork.fork_glyph(q0, pos_m[0], handle_m=GLYPH_HANDLE_M):  # the Fig. 5 fork (curvvae.plots)
            glyph += [(seg[0] * 1e3).tolist(), (seg[1] * 1e3).tolist(), None]
    distance = float(traj.latent_mahalanobis[0])
    return {
        "id": preview_id, "model": traj.model, "latent": latent.tolist(),
        "t_s": traj.t_s.tolist(), "tip_mm": (pos_m * 1e3).T.tolist(),  # [x[], y[], z[]] in the demonstrations' frame
        "glyph_mm": glyph, "start": start,
        "ood": {"flags": list(traj.flags[0]), "mahalanobis": distance, "limit": mahalanobis_limit,
                "outside": distance > mahalanobis_limit if mahalanobis_limit is not None else bool(traj.flags[0])},
        "verdict": verdict_view(verdict),
    }


def verdict_view(verdict: PlanReply | ErrorReply | str) -> dict:
    if isinstance(verdict, PlanReply):
        return {"planned": True, "code": "planned", "message": "the planner would execute it",
                "duration_s": verdict.duration_s, "peak_joint_speed_rad_s": verdict.peak_joint_speed_rad_s,
                "peak_joint": verdict.report.get("peak_joint"), "n_waypoints": len(verdict.q_rad),
                "min_limit_margin_rad": verdict.min_limit_margin_rad,
                "food_yaw_deg": verdict.report.get("food_yaw_deg")}
    if isinstance(verdict, ErrorReply):
        return {"planned": False, "code": verdict.code, "message": verdict.message}
    return {"planned": False, "code": "no_verdict", "message": str(verdict)}


class PreviewBook:
    """The previews shown, newest kept: Execute must name one and ask for exactly its model and latent."""

    def __init__(self, size: int):
        self._size = size
        self._shown: collections.OrderedDict[str, tuple] = collections.OrderedDict()
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def issue(self, model: str, latent: np.ndarray, weights: str, duration_s: float | None = None,
              fastest: bool = False) -> str:
        with self._lock:
            pid = f"p{next(self._ids)}"
            self._shown[pid] = (model, tuple(latent.tolist()), weights, duration_s, fastest)
            while len(self._shown) > self._size:
                self._shown.popitem(last=False)
            return pid

    def check(self, preview_id: str, model: str, latent: np.ndarray, weights_now: str | None,
              duration_s: float | None = None, fastest: bool = False) -> None:
        """409 unless `preview_id` is a preview of exactly this model (same weights), latent and timing."""
        with self._lock:
            shown = self._shown.get(preview_id)
        if shown is None:
            raise RequestError(409, f"execute refused, nothing moved: preview {preview_id!r} is not one this "
                                    "console showed (or too old): move a slider to preview again")
        m, z, w, d, f = shown
        if m != model or z != tuple(latent.tolist()):
            raise RequestError(409, f"execute refused, nothing moved: the request asks for {model!r} "
                                    f"{latent.tolist()}, but preview {preview_id!r} showed {m!r} {list(z)} "
                                    "(a stale page?)")
        if (d, f) != (duration_s, fastest):
            raise RequestError(409, f"execute refused, nothing moved: preview {preview_id!r} showed duration_s "
                                    f"{d}, fastest {f}; the request asks for {duration_s}, {fastest}")
        if weights_now is None:
            raise RequestError(409, f"execute refused, nothing moved: model {model!r} is no longer served")
        if weights_now != w:
            raise RequestError(409, f"execute refused, nothing moved: model {model!r} was reloaded with other "
                                    "weights since the preview: preview again")


# --- the watch and the map -----------------------------------------------------------------------------


def state_view(st: ControllerState) -> dict:
    err = np.abs(st.tracking_error_rad)
    return {"type": "state", "mode": st.mode, "reason": st.reason, "trajectory_id": st.trajectory_id,
            "progress": st.progress, "tracking_error_rad": st.tracking_error_rad.tolist(),
            "max_tracking_error_rad": float(err.max()), "seq": st.seq, "stamp_s": st.stamp_s}


def event_view(ev: Event) -> dict:
    return {"type": "event", "service": ev.service, "code": ev.code, "level": ev.level, "message": ev.message,
            "stamp_s": ev.stamp_s, "seq": ev.seq, "details": ev.details}


def latent_search_view(reply: LatentSearchReply) -> list[dict]:
    return [{"target_tilt_deg": float(t), "reached": bool(ok), "latent": z.tolist(), "tilt_deg": float(a),
             "mahalanobis": float(d), "note": note}
            for t, ok, z, a, d, note in zip(reply.target_tilt_deg, reply.reached, reply.latents, reply.tilt_deg,
                                            reply.latent_mahalanobis, reply.notes)]


def feasibility_view(reply: FeasibilityReply) -> dict:
    verdict = np.asarray(reply.verdict, dtype=np.int64)
    counts = {code: int((verdict == i).sum()) for i, code in enumerate(reply.verdict_codes)}
    return {"model": reply.model, "latent": reply.latent.tolist(), "axes": list(reply.axes), "n": reply.n,
            "x": reply.x.tolist(), "y": reply.y.tolist(), "verdict_codes": list(reply.verdict_codes),
            "verdict": verdict.tolist(), "tilt_deg": reply.tilt_deg.tolist(), "duration_s": reply.duration_s.tolist(),
            "mahalanobis": reply.latent_mahalanobis.tolist(), "counts": counts, "elapsed_s": reply.elapsed_s,
            "cached": reply.cached}


def axes_field(obj: dict, dim: int) -> tuple[int, int]:
    value = obj.get("axes")
    if (not isinstance(value, list) or len(value) != 2
            or any(isinstance(a, bool) or not isinstance(a, int) or not 0 <= a < dim for a in value)):
        raise RequestError(400, f"axes: expected two latent indices from 0 to {dim - 1}, got {value!r}")
    if value[0] == value[1]:
        raise RequestError(400, f"axes: expected two different latents, got {value[0]} twice")
    return int(value[0]), int(value[1])


def tilts_field(obj: dict, key: str = "tilt_deg") -> list[float]:
    value = obj.get(key)
    if not isinstance(value, list) or not 1 <= len(value) <= 16 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 180.0 for v in value):
        raise RequestError(400, f"{key}: expected 1 to 16 start tilts in degrees (0 to 180), got {value!r}")
    return [float(v) for v in value]
