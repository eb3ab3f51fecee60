"""The recorder's Zenoh side: read-only subscriptions to every key of the wire contract, one writer thread.

  fork/latent, fork/baseline, <prefix>/controller/{trajectory,hold,state}, <prefix>/robot/{state,effort},
  <prefix>/trials/{prompt,answer}, <prefix>/events/**      subscribed; nothing is published there
  <prefix>/model/<m>/info, <prefix>/model/<m>/trajectory, <prefix>/planner/plan
                                                           queried once an execution's hold ends

Subscriber callbacks only stamp a sample and append it to a deque; one thread decodes and writes
(core.Recorder), so Zenoh's threads are never held up by the disk. The writer takes what has gathered
every few milliseconds rather than waking for each sample: at a thousand samples a second, a wake-up per
sample (a condition variable, the GIL handed back and forth) would cost more than the writing. The
queries at the end of a hold run in their own thread and hand their replies to the writer the same way.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np
import zenoh
from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import TrajectoryRequest

from services.runtime.session import undeclare_all

from .core import Execution, Recorder
from .schemas import WIRE_CHANNELS, topic_of

log = logging.getLogger("curvvae.recorder")

_FINISH, _QUERIED = object(), object()
MAX_BACKLOG = 200_000  # ~3 min of every stream; past it samples are dropped and counted
WRITER_PERIOD_S = 0.005


class RecorderAdapter:
    def __init__(self, session, recorder_factory, settings, events, metrics, keys) -> None:
        self.session, self.settings, self.events, self.metrics, self.keys = session, settings, events, metrics, keys
        self._q: collections.deque = collections.deque()  # append and popleft are atomic: no lock
        self._stop = threading.Event()
        self.recorder: Recorder = recorder_factory(self._event, self._hold_ended)
        self._counted = dict(self.recorder.stats)
        self._behind_logged = 0.0
        keys_to = [k for k in self._keys()]
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in keys_to]
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    def _keys(self) -> list[str]:
        k = self.keys
        rel = [r for r in WIRE_CHANNELS if r not in ("fork/latent", "fork/baseline", "events")]
        return [k.fork_latent, k.fork_baseline, k.events_all] + [f"{k.prefix}/{r}" for r in rel]

    def _event(self, level: str, code: str, message: str, details: dict) -> None:
        self.events.emit(level, code, message, details)

    def _on_sample(self, sample) -> None:
        if len(self._q) >= MAX_BACKLOG:
            self.metrics.dropped.inc()
            return
        self._q.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), time.time_ns(),
                        time.monotonic()))

    # --- the writer thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        rec = self.recorder
        next_tick = 0.0
        q = self._q
        while not self._stop.is_set():
            try:
                for _ in range(min(len(q), 2000)):  # what has gathered (a round at most 2 s of the streams)
                    self._apply(q.popleft())
                now = time.monotonic()
                if now >= next_tick:
                    next_tick = now + 0.1
                    rec.tick(None if q else now)
                    self._update_metrics()
                if not q:
                    time.sleep(WRITER_PERIOD_S)
            except OSError as e:  # the disk: say so once per problem, keep the service up
                self.events.fault("recording_failed", f"could not write a recording: {e}", error=str(e))
                time.sleep(1.0)
            except Exception as e:
                log.exception("recorder step failed")
                self.events.fault("internal_error", f"recorder step failed: {type(e).__name__}: {e}")

    def _apply(self, item) -> None:
        rec = self.recorder
        if item[0] is _FINISH:
            ex = item[1]
            outcome = ex.outcome or "unfinished"
            rec.finish(ex)
            self.metrics.executions.labels(outcome).inc()
            return
        if item[0] is _QUERIED:
            _, ex, what, payload = item
            if isinstance(payload, str):
                rec.note(ex, f"{what.replace('/', '_')}_error", payload)
            else:
                rec.add_queried(ex, what, payload)
            return
        key, payload, encoding, wall_ns, mono_s = item
        rel = topic_of(self.keys, key)
        if rel is not None:
            before = rec.stats["messages"]
            rec.handle(rel, payload, encoding, wall_ns, mono_s)
            if rec.stats["messages"] > before:
                self.metrics.messages.labels("/" + rel).inc()

    def _update_metrics(self) -> None:
        s = self.recorder.stats
        c = self._counted
        for name, metric in (("bytes", self.metrics.bytes), ("bad", self.metrics.bad), ("seq_gaps", self.metrics.seq_gaps),
                             ("files", self.metrics.files), ("rotated", self.metrics.rotated)):
            if s[name] > c[name]:
                metric.inc(s[name] - c[name])
        self._counted = dict(s)
        backlog = len(self._q)
        self.metrics.backlog.set(backlog)
        now = time.monotonic()
        if backlog > 2000 and now - self._behind_logged > 10.0:  # the CPU it needs goes elsewhere
            self._behind_logged = now
            log.warning("writer behind by %d samples (%.1f s of the streams)", backlog, backlog / 1050)

    # --- the end of a hold: what only a query can tell ------------------------------------------------

    def _hold_ended(self, ex: Execution) -> None:
        threading.Thread(target=self._ask_all, args=(ex,), name="recorder-queries", daemon=True).start()

    def _ask(self, key: str, payload: bytes | None, encoding=None) -> bytes | str:
        timeout = self.settings.query_timeout_s
        try:
            kwargs = {"payload": payload} if payload is not None else {}
            if encoding:
                kwargs["encoding"] = encoding
            for r in self.session.get(key, timeout=timeout, **kwargs):
                if r.ok is not None:
                    return r.ok.payload.to_bytes()
                return f"{key} answered with an error: {r.err.payload.to_bytes()[:300].decode('utf-8', 'replace')}"
        except Exception as e:
            return f"{key}: {type(e).__name__}: {e}"
        return f"no answer on {key} within {timeout:g} s"

    def _ask_all(self, ex: Execution) -> None:
        try:
            put = self._q.append
            cmd, rep = ex.command, ex.report
            if ex.kind == "latent":
                model = str(rep.get("model") or cmd.get("model") or "")
                if model:
                    put((_QUERIED, ex, "model/info", self._ask(self.keys.model_info(model), None)))
                    n = int(rep.get("waypoints", 0)) - int(rep.get("n_approach", 0))
                    duration = rep.get("requested_duration_s") or cmd.get("duration_s")
                    try:
                        req = TrajectoryRequest(latents=np.asarray([cmd["latent"]], dtype=np.float64), model=model,
                                                n_waypoints=n, request_id=ex.command_id,
                                                **({"duration_s": float(duration)} if duration else {}))
                        put((_QUERIED, ex, "model/trajectory", self._ask(self.keys.model_trajectory(model),
                                                                          req.encode())))
                    except (ProtoError, KeyError, TypeError, ValueError) as e:
                        put((_QUERIED, ex, "model/trajectory", f"no request could be made: {e}"))
            if ex.trajectory_id:
                if ex.payload is not None:
                    payload, encoding = ex.payload
                    put((_QUERIED, ex, "planner/plan", self._ask(self.keys.planner_plan, payload,
                                                                  zenoh.Encoding(encoding) if encoding else None)))
        finally:
            self._q.append((_FINISH, ex))

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs = []
        self._stop.set()
        self._thread.join(timeout=10.0)
        # what is still queued goes in, then the files are finished
        while True:
            try:
                item = self._q.popleft()
            except IndexError:
                break
            try:
                self._apply(item)
            except Exception as e:
                log.warning("recording a queued sample failed: %s", e)
        self.recorder.close()
