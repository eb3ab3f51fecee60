"""`curvvae up --port-offset N` as an operator runs it, and every client command against it.

Scenario: `up` starts the services on a free port offset and prints each one's Zenoh endpoint.
A second `up` on the same offset exits non-zero before starting anything, naming the busy port.
`query`, `latent-search --model` and `send --wait` reach the stack with `--port-offset N` alone,
and the first stack is untouched throughout; Ctrl-C (SIGINT) stops it with every service's exit 0.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
import warnings

import pytest

from services.system.stack import free_offset
from tests.services.runtime.helpers import REPO

from .test_system import TIMING_FAULTS

CLI = [sys.executable, "-m", "services.system.cli"]


def _client(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def up(tmp_path_factory):
    offset = free_offset()
    logs = tmp_path_factory.mktemp("up")
    proc = subprocess.Popen([*CLI, "up", "--port-offset", str(offset), "--metrics-base-port", "0", "--log-dir",
                             str(logs), "--no-console", "--timeout", "120"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=REPO)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 150
    while not any(ln.startswith("try:") for ln in lines) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    try:
        assert any(ln.startswith("try:") for ln in lines), "".join(lines)
        yield offset, proc, lines
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        reader.join(timeout=5)


def test_up_prints_every_services_zenoh_endpoint(up):
    offset, _, lines = up
    out = "".join(lines)
    for name, port in (("model_server", 7451), ("planner", 7452), ("rt_controller", 7453), ("sim_robot", 7454)):
        assert f"{name:<14} zenoh tcp/127.0.0.1:{port + offset} " in out, out
    assert f"z_put -e tcp/127.0.0.1:{7452 + offset} -k fork/latent" in out


def test_a_second_up_on_the_same_offset_refuses_before_starting_anything(up, tmp_path):
    offset, first, _ = up
    proc = _client("up", "--port-offset", str(offset), "--metrics-base-port", "0", "--no-console", "--log-dir",
                   str(tmp_path), timeout=60)
    assert proc.returncode != 0
    assert "all services up" not in proc.stdout and "starting" not in proc.stdout
    assert f"port {7451 + offset} (model_server's Zenoh endpoint, port offset {offset}) is already in use" in proc.stderr
    assert "services.model_server.main" in proc.stderr  # who holds it
    assert not list(tmp_path.iterdir())  # no log written: nothing started
    assert first.poll() is None  # the first stack is untouched: still up, and it answers below


def test_query_and_latent_search_reach_the_stack_by_its_offset(up):
    offset = str(up[0])
    q = _client("query", "0", "-1.2", "0.1", "--port-offset", offset, "--json")
    assert q.returncode == 0, q.stderr
    assert json.loads(q.stdout.splitlines()[-1])["waypoints"] == 64
    ls = _client("latent-search", "--model", "curvvae", "--tilt", "45", "--port-offset", offset, "--json")
    assert ls.returncode == 0, ls.stderr
    (target,) = json.loads(ls.stdout.splitlines()[-1])["targets"]
    assert target["reached"] and abs(target["tilt_deg"] - 45) <= 1


def test_send_wait_executes_on_the_stack_by_its_offset(up):
    offset, first, _ = up
    for attempt in (1, 2):  # a stalled host may fault the controller once (test_system.py says why)
        proc = _client("send", "0.315", "-0.013", "-0.442", "--wait", "--port-offset", str(offset), "--timeout",
                       "90", "--json", timeout=150)
        stalled = proc.returncode != 0 and any(words in proc.stdout + proc.stderr for words in TIMING_FAULTS)
        if not stalled or attempt == 2:
            break
        warnings.warn(f"curvvae send, attempt {attempt}: the host stalled the loops: {proc.stderr.strip()[-300:]}")
        time.sleep(1.0)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(proc.stdout.splitlines()[-1])
    assert summary["ok"] and summary["trajectory_id"] and summary["executed_s"] > 1
    assert first.poll() is None


def test_ctrl_c_stops_every_service_cleanly(up):
    _, proc, lines = up
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0
    time.sleep(0.5)
    stopped = [ln for ln in lines if ln.startswith("stopped:")]
    assert stopped and all("(0)" in part for part in stopped[0].split(":", 1)[1].split(",")), "".join(lines)


def test_a_killed_up_takes_its_services_with_it(tmp_path):
    """kill -9 of `up` (no chance to stop anything): every service gets SIGTERM from the kernel (their
    parent-death signal) and exits, so nothing keeps driving the sim or holding the offset's ports."""
    from services.system.stack import Stack

    offset = free_offset()
    proc = subprocess.Popen([*CLI, "up", "--port-offset", str(offset), "--metrics-base-port", "0", "--log-dir",
                             str(tmp_path), "--no-console", "--timeout", "120"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=REPO)
    try:
        out = ""
        for line in iter(proc.stdout.readline, ""):
            out += line
            if line.startswith("try:"):
                break
        assert "try:" in out, out
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) == 5, out  # the four services and the recorder
    finally:
        proc.kill()
        proc.wait(timeout=10)
    deadline = time.monotonic() + 30
    alive = children
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [pid for pid in children if subprocess.run(["ps", "-o", "stat=", "-p", pid], capture_output=True,
                                                           text=True).stdout.strip() not in ("", "Z")]
    assert not alive, f"services still running 30 s after their `up` was killed: {alive}"
    Stack(port_offset=offset, metrics_base_port=0, log_dir=tmp_path).check_ports()  # the offset is free again
