"""sd_notify over AF_UNIX datagrams and the watchdog pinger (no systemd needed)."""

from __future__ import annotations

import os
import socket
import time
import uuid

import pytest

from services.runtime.systemd import Notifier, Watchdog




def recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_without_notify_socket_everything_is_a_no_op():
    n = Notifier(env={})
    assert not n.enabled and n.ready() is False and n.watchdog_interval_s is None


def test_sends_ready_and_stopping_to_a_path_socket(notify_socket):
    path, sock = notify_socket
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.ready("serving")
    assert recv(sock) == "READY=1\nSTATUS=serving"
    assert n.stopping()
    assert recv(sock) == "STOPPING=1"
    n.close()


def test_abstract_namespace_address():
    name = f"curvvae-test-{uuid.uuid4().hex}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2.0)
        n = Notifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.notify("READY=1")
        assert recv(sock) == "READY=1"
        n.close()


def test_unreachable_socket_is_logged_not_raised(tmp_path):
    assert Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone")}).ready() is False


def test_watchdog_interval_is_half_of_watchdog_usec_and_respects_watchdog_pid():
    assert Notifier(env={"WATCHDOG_USEC": "3000000"}).watchdog_interval_s == 1.5
    assert Notifier(env={"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}).watchdog_interval_s == 1.5
    assert Notifier(env={"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert Notifier(env={"WATCHDOG_USEC": "junk"}).watchdog_interval_s is None


def test_watchdog_pings_within_its_interval_and_stops(notify_socket):
    path, sock = notify_socket
    n = Notifier(env={"NOTIFY_SOCKET": path})
    t0 = time.monotonic()
    w = Watchdog(n, 0.05).start()
    assert recv(sock) == "WATCHDOG=1"
    assert recv(sock) == "WATCHDOG=1"
    assert time.monotonic() - t0 < 1.0
    w.stop()
    sock.settimeout(0.2)
    with pytest.raises(TimeoutError):
        while True:  # drain a ping that raced stop(); then nothing more may come
            recv(sock)
    n.close()


def test_unhealthy_service_withholds_the_watchdog_ping(notify_socket):
    path, sock = notify_socket
    healthy = {"ok": False, "checked": 0}

    def check() -> bool:
        healthy["checked"] += 1
        return healthy["ok"]

    n = Notifier(env={"NOTIFY_SOCKET": path})
    w = Watchdog(n, 0.02, check).start()
    sock.settimeout(0.15)
    with pytest.raises(TimeoutError):
        recv(sock)
    assert healthy["checked"] >= 2
    healthy["ok"] = True
    sock.settimeout(2.0)
    assert recv(sock) == "WATCHDOG=1"
    w.stop()
    n.close()
