"""Service lifecycle: systemd notify, signals, liveliness, events, exit codes.

In-process tests use an isolated session (no endpoints); the end-to-end ones run
`tiny_service` as a subprocess on 127.0.0.1 with free ports and scouting off.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
import urllib.request

import pytest
import zenoh
from prometheus_client import CollectorRegistry

from curvvae_proto.keys import KEYS
from curvvae_proto.messages import Event
from services.runtime.config import ConfigError
from services.runtime.lifecycle import EXIT_CONFIG, EXIT_STARTUP, Service, run_service
from services.runtime.session import StartupError, open_session

from .helpers import free_port, isolated_flags, isolated_settings, isolated_zenoh, spawn, wait_until

TINY = "tests.services.runtime.tiny_service"




def recv_until(sock: socket.socket, wanted: str) -> list[str]:
    """Datagrams up to and including `wanted` (times out via the socket's timeout)."""
    seen = []
    while not seen or seen[-1] != wanted:
        seen.append(sock.recv(4096).decode())
    return seen


def test_notifies_ready_watchdog_and_stopping(notify_socket):
    path, sock = notify_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"}  # ping every 50 ms
    with Service(isolated_settings(), env=env, registry=CollectorRegistry()) as svc:
        svc.ready()
        assert "READY=1" in recv_until(sock, "READY=1")[-1]
        t0 = time.monotonic()
        recv_until(sock, "WATCHDOG=1")
        assert time.monotonic() - t0 < 0.1 + 0.5  # within the interval (+ scheduling slack)
    assert recv_until(sock, "STOPPING=1")[-1] == "STOPPING=1"


def test_waiting_marks_ready_and_sigterm_sets_the_stop_flag(notify_socket):
    path, sock = notify_socket
    before = signal.getsignal(signal.SIGTERM)
    with Service(isolated_settings(), env={"NOTIFY_SOCKET": path}, registry=CollectorRegistry()) as svc:
        assert svc.should_run() and sock.recv(4096) == b"READY=1"
        os.kill(os.getpid(), signal.SIGTERM)
        assert svc.wait(2.0) and not svc.should_run()
    assert signal.getsignal(signal.SIGTERM) == before  # handlers restored


def test_metrics_endpoint_serves_on_the_reported_port():
    registry = CollectorRegistry()
    with Service(isolated_settings(), env={}, registry=registry) as svc:
        port = svc.metrics.port
        assert port and svc.metrics.url == f"http://127.0.0.1:{port}/metrics"
        with urllib.request.urlopen(svc.metrics.url, timeout=2) as resp:
            assert resp.status == 200


def test_session_and_metrics_are_closed_even_when_the_body_raises():
    with pytest.raises(RuntimeError, match="boom"):
        with Service(isolated_settings(), env={}, registry=CollectorRegistry()) as svc:
            session = svc.session
            raise RuntimeError("boom")
    assert session.is_closed() and svc.metrics.port is None
    with pytest.raises(RuntimeError, match="only available inside"):
        svc.session


def test_unbindable_endpoint_is_a_startup_error_naming_it():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        with pytest.raises(StartupError, match="Address already in use") as err:
            with open_session(isolated_zenoh(listen=[endpoint]), "tiny"):
                pass
        assert endpoint in str(err.value) and " at /" not in str(err.value)


def test_run_service_maps_failures_to_exit_codes(capsys):
    def bad_config(argv):
        raise ConfigError("invalid setting x = 1 (from flag --x): must be 2")

    def bad_start(argv):
        raise StartupError("cannot open Zenoh session")

    assert run_service(lambda argv: None, prog="t") == 0
    assert run_service(bad_config, prog="t") == EXIT_CONFIG
    assert capsys.readouterr().err == "t: config error: invalid setting x = 1 (from flag --x): must be 2\n"
    assert run_service(bad_start, prog="t") == EXIT_STARTUP
    assert capsys.readouterr().err == "t: start-up failed: cannot open Zenoh session\n"


def test_service_is_alive_publishes_events_and_exits_cleanly_on_sigterm():
    """Scenario: a tiny service (subprocess) connects to the test's session; its liveliness
    token appears, its events decode, and SIGTERM stops it within 2 s with exit 0 and the
    token withdrawn."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(isolated_zenoh(listen=[endpoint]), "observer") as session:
        alive = session.liveliness().declare_subscriber(KEYS.alive_all, zenoh.handlers.FifoChannel(64))
        events = session.declare_subscriber(KEYS.events("tiny"), zenoh.handlers.FifoChannel(256))
        proc = spawn(TINY, "--name", "tiny", *isolated_flags(connect=[endpoint]), "--log-level", "warning")
        try:
            sample = wait_until(lambda: alive.try_recv(), 10.0)
            assert str(sample.key_expr) == KEYS.alive("tiny") and sample.kind == zenoh.SampleKind.PUT
            event = Event.decode(wait_until(lambda: events.try_recv(), 5.0).payload.to_bytes())
            assert (event.service, event.code, event.level) == ("tiny", "tick", "info")
            assert [str(r.ok.key_expr) for r in session.liveliness().get(KEYS.alive_all, timeout=2)] == [KEYS.alive("tiny")]

            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=2.0)
            assert rc == 0, proc.stderr.read()
            assert time.monotonic() - t0 < 2.0
            gone = wait_until(lambda: alive.try_recv(), 2.0)
            assert gone.kind == zenoh.SampleKind.DELETE and str(gone.key_expr) == KEYS.alive("tiny")
            assert list(session.liveliness().get(KEYS.alive_all, timeout=0.5)) == []
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate()
            alive.undeclare()
            events.undeclare()


def _run_to_exit(*args: str) -> subprocess.CompletedProcess:
    proc = spawn(TINY, *args)
    out, err = proc.communicate(timeout=20)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_unbindable_listen_endpoint_exits_non_zero_with_one_clear_line():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        done = _run_to_exit("--name", "tiny", *isolated_flags(listen=[endpoint]), "--log-level", "error")
    assert done.returncode == EXIT_STARTUP
    assert done.stderr.strip().splitlines()[-1].startswith("tiny: start-up failed: cannot open Zenoh session")
    assert "Address already in use" in done.stderr and "Traceback" not in done.stderr


def test_bad_config_value_exits_2_without_traceback():
    done = _run_to_exit("--name", "tiny", "--zenoh-mode", "bogus")
    assert done.returncode == EXIT_CONFIG
    assert done.stderr == (
        "tiny: config error: invalid setting zenoh.mode = 'bogus' (from flag --zenoh-mode): "
        "must be one of peer, client, router\n"
    )
