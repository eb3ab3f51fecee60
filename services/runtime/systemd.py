"""systemd `Type=notify` support without libsystemd: sd_notify and the watchdog pinger.

`Notifier` speaks the sd_notify datagram protocol on `$NOTIFY_SOCKET` (a path, or
`@name` for the abstract namespace). Without `$NOTIFY_SOCKET` every call is a
no-op, so services behave the same outside systemd. Sending never raises: a lost
notification must not take a service down (systemd's timeouts catch it).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Callable, Mapping

__all__ = ["Notifier", "Watchdog"]

log = logging.getLogger(__name__)


class Notifier:
    """sd_notify(3) over a plain AF_UNIX datagram socket."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]  # abstract namespace
        self.address: str | None = addr or None
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self.watchdog_interval_s = _watchdog_interval(env)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, state: str) -> bool:
        """Send one state string (e.g. "READY=1"); True when it was sent."""
        if self.address is None:
            return False
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(state.encode(), self.address)
                return True
            except OSError as exc:
                log.warning("sd_notify %r to %r failed: %s", state, self.address, exc)
                return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


def _watchdog_interval(env: Mapping[str, str]) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None when not asked."""
    try:
        usec = int(env.get("WATCHDOG_USEC", "0"))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if usec <= 0 or (pid and pid != str(os.getpid())):
        return None  # the watchdog belongs to another process (e.g. our parent)
    return usec / 2e6


class Watchdog:
    """Background thread pinging WATCHDOG=1 every `interval_s` while `healthy()` is true.

    `healthy` lets a service tie the ping to its own loop (e.g. "the 500 Hz loop ticked
    within the last second"); a stalled service then gets restarted by systemd.
    """

    def __init__(
        self, notifier: Notifier, interval_s: float, healthy: Callable[[], bool] | None = None
    ) -> None:
        self._notifier = notifier
        self._interval_s = interval_s
        self._healthy = healthy
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)

    def start(self) -> Watchdog:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            try:
                ok = self._healthy is None or self._healthy()
            except Exception:  # a broken health check counts as unhealthy
                log.exception("watchdog health check raised")
                ok = False
            if ok:
                self._notifier.watchdog()
            else:
                log.warning("unhealthy: withholding WATCHDOG=1")

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
