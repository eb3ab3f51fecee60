"""One private stack for every console test: the four services and the console (operator), plus a second,
read-only console (observer) on the same mesh. Started once for the package, stopped at its end."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from curvvae_proto.codec import ProtoError
from curvvae_proto.messages import RobotState
from services.system.stack import Stack, free_offset


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Http:
    """A JSON client of one console; every answer as (status, decoded JSON)."""

    def __init__(self, base: str):
        self.base = base

    def request(self, method: str, path: str, body=None, *, content_type: str | None = "application/json",
                headers: dict | None = None, raw: bytes | None = None) -> tuple[int, dict]:
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        req = urllib.request.Request(self.base + path, data=data, method=method)
        if content_type and data is not None:
            req.add_header("Content-Type", content_type)
        for k, v in (headers or {}).items():
            req.add_header(k, v)
        try:
            with urllib.request.urlopen(req, timeout=90) as r:
                return r.status, json.loads(r.read() or b"{}")
        except urllib.error.HTTPError as e:
            text = e.read()
            try:
                return e.code, json.loads(text)
            except ValueError:
                return e.code, {"error": text.decode(errors="replace")}

    def post(self, path: str, body=None, **kw) -> tuple[int, dict]:
        return self.request("POST", path, body, **kw)

    def get(self, path: str, **kw) -> tuple[int, dict]:
        return self.request("GET", path, **kw)

    def wait_ready(self, timeout_s: float) -> None:
        """Until the console answers and sees the model server."""
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                status, body = self.get("/api/models")
                if status == 200 and body["models"]:
                    return
                last = body
            except (urllib.error.URLError, ConnectionError) as e:
                last = e
            time.sleep(0.25)
        raise AssertionError(f"console at {self.base} not ready: {last}")


class Arm:
    """The arm's latest joint angles (robot/state)."""

    def __init__(self, session, keys):
        self.q: np.ndarray | None = None
        self._sub = session.declare_subscriber(keys.robot_state, self._on)

    def _on(self, sample) -> None:
        try:
            self.q = RobotState.decode(sample.payload.to_bytes()).q_rad
        except ProtoError:
            pass

    def close(self) -> None:
        self._sub.undeclare()


class ConsoleStack:
    def __init__(self, stack: Stack, session, operator: Http, observer: Http, arm: Arm, log_dir: Path):
        self.stack, self.session, self.operator, self.observer, self.arm = stack, session, operator, observer, arm
        self.log_dir = log_dir


@pytest.fixture(scope="package")
def console_stack(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("console-logs")
    port, observer_port = free_port(), free_port()
    # maps of 11 x 11 (121 plans): what the page does with a map, in a few seconds of CI's two cores; the
    # planner's 41 x 41 figure is bench/feasibility_map.py's
    st = Stack(port_offset=free_offset(), metrics_base_port=0, log_dir=log_dir, console=True, console_port=port,
               args={"console": ["--feasibility-n", "11"]})
    observer_log = open(log_dir / "console_observer.log", "w")
    observer = None
    st.start()
    try:
        observer = subprocess.Popen(
            [sys.executable, "-m", "services.console.main", "--name", "console_observer", "--role", "observer",
             "--http-port", str(observer_port), "--zenoh-embedded-port-offset", str(st.port_offset),
             "--metrics-port", "0"], stdout=observer_log, stderr=subprocess.STDOUT)
        with st.session("test_console") as session:
            st.wait_ready(session, 120)
            arm = Arm(session, st.keys)
            operator_http, observer_http = Http(f"http://127.0.0.1:{port}"), Http(f"http://127.0.0.1:{observer_port}")
            operator_http.wait_ready(60)
            observer_http.wait_ready(60)
            deadline = time.monotonic() + 10
            while arm.q is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert arm.q is not None, "no robot state"
            yield ConsoleStack(st, session, operator_http, observer_http, arm, log_dir)
            arm.close()
    finally:
        codes = st.stop()
        if observer is not None:
            observer.terminate()
            try:
                codes["console_observer"] = observer.wait(10)
            except subprocess.TimeoutExpired:
                observer.kill()
                codes["console_observer"] = observer.wait()
        observer_log.close()
        assert all(c == 0 for c in codes.values()), codes


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


