"""The Zenoh side of the trials: place a slice, execute the strategy, judge, record; one trial after another.

For each trial the plan still needs, in plan order:

1. wait until the controller holds (not FAULT, not moving) and the planner listens on fork/latent;
2. write an attempt line (the trial has started: a runner killed from here on leaves an attempt with no
   record, and a resumed run starts the trial again as its next attempt);
3. place the slice: the sim's food `place` queryable with the plate, the plan's jitter and the block's
   seed, or (operator judge) a person puts a fresh slice on the plate's mark and presses Enter;
4. execute the strategy with a command id of its own (`<trial id>.<attempt>`), followed by send.Execution
   to its outcome: a latent on fork/latent as z_put sends it (the JSON form naming the model), or a
   baseline;
5. when the motion ran to its end, wait HOLD_S (5 s) with the fork held still at the top of its lift, then
   judge: the sim's food state (is the slice still on the fork?), or the operator's answer;
6. append the record (strategy, model and its served weights sha256, latent or baseline parameters,
   trajectory id, plate, the slice's pose placed and after, outcome, reason, the sim's food events,
   timings, and the recorder's MCAP file of the execution where the stack records) with fsync, and go on.

A controller fault is recorded, not judged (it says nothing about the strategy), counted, and the trial
is tried again up to `retries` more times; before the next trial the runner waits for the controller to
hold again. The served models' weights must be the plan's: a run never mixes two models under one name.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from curvvae_proto.codec import ProtoError
from curvvae_proto.keys import KEYS, Keys
from curvvae_proto.messages import ControllerState, ErrorReply, Event, ModelInfo
from services.runtime.session import undeclare_all

from .judge import (HOLD_S, NO_FOOD_STATE, PLACEMENT_FAILED, OperatorJudge, Verdict, execution_verdict)
from .plan import Plan, Strategy, Trial
from .records import CONTROLLER_FAULT, NOT_JUDGED, SCHEMA, RunFolder, attempts_by_trial, pending

SIM, OPERATOR = "sim", "operator"
JUDGES = (SIM, OPERATOR)


class RunError(RuntimeError):
    """The run cannot go on (the stack does not answer, the served model is not the plan's): says what to do."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    judge: str = SIM
    retries: int = 1  # more attempts for a trial that was not judged (a controller fault, say)
    timeout_s: float = 90.0  # one execution, from the put to its end
    hold_s: float = HOLD_S
    ready_timeout_s: float = 120.0  # for the controller to hold again (after a fault: its recovery)
    query_timeout_s: float = 10.0
    recording_timeout_s: float = 20.0  # for the recorder's file of an execution (it ends with the hold)
    limit: int | None = None  # stop after this many attempts (None: the whole plan)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


class Link:
    """What the runner watches and asks on a stack: controller state, events, queryables."""

    def __init__(self, session, keys: Keys = KEYS):
        self.session, self.keys = session, keys
        self._lock = threading.Lock()
        self._state: tuple[float, ControllerState] | None = None  # (arrival monotonic, state)
        self._held_since: float | None = None
        self._events: list[tuple[float, Event]] = []
        self._subs = [session.declare_subscriber(keys.controller_state, self._on_state),
                      session.declare_subscriber(keys.events_all, self._on_event)]

    def close(self) -> None:
        undeclare_all(self._subs)
        self._subs = []

    def _on_state(self, sample) -> None:
        try:
            st = ControllerState.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        now = time.monotonic()
        with self._lock:
            holding = st.mode in ("IDLE", "HOLD")
            if not holding:
                self._held_since = None
            elif self._held_since is None:
                self._held_since = now
            self._state = (now, st)

    def _on_event(self, sample) -> None:
        try:
            ev = Event.decode(sample.payload.to_bytes())
        except ProtoError:
            return
        with self._lock:
            self._events.append((time.monotonic(), ev))
            del self._events[:-2000]

    def events_since(self, t: float, service: str | None = None) -> list[tuple[float, Event]]:
        with self._lock:
            return [(s, e) for s, e in self._events if s >= t and (service is None or e.service == service)]

    def recording(self, command_id: str, since: float, timeout_s: float) -> str:
        """The recorder's file of `command_id` (its recording_written event after `since`), "" when no recorder
        names one within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            for _, e in self.events_since(since, "recorder"):
                if e.code == "recording_written" and e.details.get("command_id") == command_id:
                    return str(e.details.get("file", ""))
            if time.monotonic() > deadline:
                return ""
            time.sleep(0.1)

    def recorder_alive(self, timeout_s: float = 2.0) -> bool:
        """Whether a recorder holds its liveliness token on this stack."""
        for reply in self.session.liveliness().get(self.keys.alive("recorder"), timeout=timeout_s):
            if reply.ok is not None:
                return True
        return False

    def controller(self) -> ControllerState | None:
        with self._lock:
            return None if self._state is None else self._state[1]

    def wait_ready(self, timeout_s: float, listen_key: str, settle_s: float = 0.3) -> None:
        """Until the controller has held (IDLE or HOLD, fresh state) for `settle_s` and the planner listens on
        `listen_key`; RunError naming the controller's mode and reason when that does not come in `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = time.monotonic()
            with self._lock:
                fresh = self._state is not None and now - self._state[0] < 1.0
                held = fresh and self._held_since is not None and now - self._held_since >= settle_s
                st = None if self._state is None else self._state[1]
            if held:
                break
            if now > deadline:
                what = ("no controller state" if st is None else
                        f"controller in {st.mode} ({st.reason})" + ("" if fresh else ", its state stale"))
                raise RunError(f"the controller did not hold within {timeout_s:g} s: {what}")
            time.sleep(0.05)
        from services.system.send import planner_subscribed

        if not planner_subscribed(self.session, max(1.0, deadline - time.monotonic()), self.keys, key=listen_key):
            raise RunError(f"no planner subscribed to {listen_key}")

    def ask(self, key: str, payload: bytes | None, timeout_s: float) -> bytes:
        """The first answer's payload on `key`; RunError with the ErrorReply's words, or when none came."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            kwargs = {} if payload is None else {"payload": payload}
            for r in self.session.get(key, timeout=max(0.1, deadline - time.monotonic()), **kwargs):
                if r.ok is not None:
                    return r.ok.payload.to_bytes()
                try:
                    err = ErrorReply.decode(r.err.payload.to_bytes())
                    raise RunError(f"{key} refused ({err.code}): {err.message}")
                except ProtoError:
                    raise RunError(f"{key} refused: {r.err.payload.to_bytes()[:200]!r}") from None
            time.sleep(0.1)
        raise RunError(f"no answer on {key} within {timeout_s:g} s")

    def model_info(self, model: str, timeout_s: float) -> dict:
        return ModelInfo.decode(self.ask(self.keys.model_info(model), None, timeout_s)).info


def check_models(plan: Plan, link: Link, timeout_s: float) -> dict[str, str]:
    """Served weights sha256 by model; RunError where a served model is not the one the plan was made with."""
    served = {}
    for s in plan.strategies:
        if not s.learned or s.model in served:
            continue
        info = link.model_info(s.model, timeout_s)
        sha = str(info.get("weights_sha256", ""))
        if sha != s.weights_sha256:
            raise RunError(f"the served model {s.model!r} ({info.get('path', '?')}) has weights sha256 "
                           f"{sha[:12]}…, the plan's {s.name} was made with {s.weights_sha256[:12]}…: serve the "
                           "plan's artifact, or make a new plan (`curvvae trials plan --models-dir ...`)")
        served[s.model] = sha
    return served


def command_id(trial: Trial, attempt: int) -> str:
    return f"{trial.id}.{attempt}"


def put_strategy(session, strategy: Strategy, cid: str, keys: Keys = KEYS) -> str:
    """Put one strategy's command as a person would type it with z_put; returns what was put: a latent on
    fork/latent in its JSON form naming the model, a baseline by name on fork/baseline."""
    from services.system.send import baseline_text, latent_text, put_latent

    if strategy.learned:
        text = latent_text(strategy.latent, strategy.model, command_id=cid)
        put_latent(session, text, keys)
    else:
        text = baseline_text(strategy.name, command_id=cid)
        put_latent(session, text, keys, key=keys.fork_baseline)
    return text


class Runner:
    """Runs a plan's pending trials on one stack, recording each in the run folder."""

    def __init__(self, plan: Plan, run: RunFolder, link: Link, config: RunConfig, food=None,
                 operator: OperatorJudge | None = None, say: Callable[[str], None] = print,
                 stop: Callable[[], bool] = lambda: False):
        if config.judge == SIM and food is None:
            raise ValueError("the sim judge needs the sim's food link")
        if config.judge == OPERATOR and operator is None:
            raise ValueError("the operator judge needs an operator")
        self.plan, self.run_folder, self.link, self.config = plan, run, link, config
        self.food, self.operator, self.say, self.stop = food, operator, say, stop
        self.served: dict[str, str] = {}
        self.recording = False  # whether a recorder runs on the stack (checked at the start of a run)

    def run(self) -> dict:
        """Every pending trial (or `limit` of them); a summary of what this call did."""
        records = self.run_folder.read_records(self.plan.sha256)
        todo = pending([t.id for t in self.plan.trials], records, self.config.retries)
        by_id = {t.id: t for t in self.plan.trials}
        self.served = check_models(self.plan, self.link, self.config.query_timeout_s)
        self.recording = self.link.recorder_alive()
        done = faults = 0
        started = time.monotonic()
        self.say(f"{len(self.plan.trials) - len(todo)} of {len(self.plan.trials)} trials done; {len(todo)} to run")
        quit_ = False
        while todo and not quit_:
            tid = todo[0]
            if self.stop() or (self.config.limit is not None and done >= self.config.limit):
                break
            rec = self._trial(by_id[tid])
            if rec is None:  # the operator stopped
                quit_ = True
                break
            done += 1
            faults += rec["reason"] == CONTROLLER_FAULT
            records.append(rec)
            todo = pending([t.id for t in self.plan.trials], records, self.config.retries)
        return {"attempts": done, "controller_faults": faults, "remaining": len(todo),
                "wall_s": time.monotonic() - started, "stopped_by_operator": quit_}

    def _trial(self, trial: Trial) -> dict | None:
        cfg, strategy = self.config, self.plan.strategy(trial.strategy)
        t_wait = time.monotonic()
        keys = self.link.keys
        self.link.wait_ready(cfg.ready_timeout_s, keys.fork_latent if strategy.learned else keys.fork_baseline)
        attempt = attempts_by_trial(self.run_folder.attempts.read()).get(trial.id, 0) + 1
        position = f"{trial.index + 1}/{len(self.plan.trials)}"
        if cfg.judge == OPERATOR and not self.operator.place(trial.id, trial.plate, position, attempt,
                                                             strategy.name):
            return None
        t0 = time.monotonic()
        self.run_folder.attempts.append({"trial_id": trial.id, "attempt": attempt, "started": _now(),
                                         "pid": os.getpid(), "host": socket.gethostname()})
        cid = command_id(trial, attempt)
        rec: dict[str, Any] = {
            "schema": SCHEMA, "plan_sha256": self.plan.sha256, "trial_id": trial.id, "index": trial.index,
            "attempt": attempt, "plate": trial.plate, "slice": trial.slice, "order": trial.order,
            "seed": trial.seed, "strategy": strategy.name, "kind": strategy.kind, "model": strategy.model,
            "weights_sha256": self.served.get(strategy.model, ""), "tilt_deg": strategy.tilt_deg,
            "latent": list(strategy.latent), "baseline": strategy.baseline, "command_id": cid, "judge": cfg.judge,
            "started": _now(), "placed": None, "after": None, "food_events": [], "trajectory_id": "",
            "planner_report": {}}
        timings = {"ready_wait_s": t0 - t_wait}
        verdict: Verdict | None = None
        if cfg.judge == SIM:
            try:
                rec["placed"] = self.food.place(trial.plate, self.plan.jitter_m, trial.seed, cfg.query_timeout_s,
                                                request_id=cid)
            except RunError as e:
                verdict = Verdict(NOT_JUDGED, PLACEMENT_FAILED, str(e))
        t_placed = time.monotonic()
        timings["place_s"] = t_placed - t0
        if verdict is None:
            verdict = self._execute(trial, strategy, cid, rec, timings, t0)
        rec["food_events"] = self._food_events(t0)
        # the execution's MCAP file, where the stack records (services/recorder): it ends with the hold
        rec["recording"] = (self.link.recording(cid, t0, cfg.recording_timeout_s)
                            if self.recording and rec["trajectory_id"] else "")
        rec["outcome"], rec["reason"], rec["detail"] = verdict.outcome, verdict.reason, verdict.detail
        timings["total_s"] = time.monotonic() - t0
        rec["timings"] = {k: round(v, 3) for k, v in timings.items()}
        rec["finished"] = _now()
        self.run_folder.records.append(rec)
        word = verdict.outcome.replace("_", " ") + (f" ({verdict.reason})" if verdict.reason else "")
        self.say(f"[{position}] {trial.id} (attempt {attempt}): {word} in {timings['total_s']:.1f} s")
        return rec

    def _food_events(self, since: float) -> list[dict]:
        """The sim's events about the slice since `since` (monotonic), with their time from it."""
        if self.food is None:
            return []
        return [{"t_s": round(t - since, 3), "code": e.code, "message": e.message, "details": _jsonable(e.details)}
                for t, e in self.link.events_since(since, "sim_robot") if self.food.is_food(e)]

    def _execute(self, trial: Trial, strategy: Strategy, cid: str, rec: dict, timings: dict, t0: float) -> Verdict:
        from services.system.send import Execution

        cfg = self.config
        t_sent = time.monotonic()
        with Execution(self.link.session, cid, self.link.keys) as ex:
            ex.mark_sent()
            rec["put"] = put_strategy(self.link.session, strategy, cid, self.link.keys)
            out = ex.wait(cfg.timeout_s)
        rec["trajectory_id"], rec["planner_report"] = out.trajectory_id, _jsonable(out.plan)
        rec["execution"] = {"ok": out.ok, "stage": out.stage, "code": out.code, "message": out.message}
        timings["planned_duration_s"] = out.planned_duration_s or 0.0
        if out.started_at_s is not None:
            timings["plan_s"] = out.started_at_s - t_sent
        timings["execute_s"] = (out.finished_at_s or time.monotonic()) - t_sent
        verdict = execution_verdict(out.ok, out.stage, out.code, out.message)
        if verdict is not None:
            if cfg.judge == SIM:
                try:
                    rec["after"] = self.food.state(cfg.query_timeout_s)
                except RunError:
                    pass
            return verdict
        hold_until = out.finished_at_s + cfg.hold_s
        if cfg.judge == SIM:
            time.sleep(max(0.0, hold_until - time.monotonic()))  # the paper's criterion: 5 s on the fork
            timings["hold_s"] = time.monotonic() - out.finished_at_s
            try:
                rec["after"] = self.food.state(cfg.query_timeout_s)
            except RunError as e:
                return Verdict(NOT_JUDGED, NO_FOOD_STATE, str(e))
            time.sleep(0.1)  # an event of the last physics steps is on its way
            return self.food.verdict(rec["placed"], rec["after"], self._food_events(t0))
        left = hold_until - time.monotonic()
        if left > 0:
            self.say(f"  holding {left:.0f} s ...")
            time.sleep(left)
        timings["hold_s"] = time.monotonic() - out.finished_at_s
        return self.operator.judge(trial.id, rec["attempt"], strategy.name, trial.plate,
                                   f"{trial.index + 1}/{len(self.plan.trials)}")


def _jsonable(d: Any) -> Any:
    """An event's details as plain JSON (tuples to lists; non-finite numbers to None)."""
    import json
    import math

    def fix(x):
        if isinstance(x, dict):
            return {str(k): fix(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [fix(v) for v in x]
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return x

    return json.loads(json.dumps(fix(d), default=str))
