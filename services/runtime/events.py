"""Human-readable accept / reject / fault events, on Zenoh and in the Python log.

Each event goes to `curvvae/events/<service>` as a `curvvae_proto.messages.Event`
(short message + machine-readable code + level + details, `seq` incrementing,
`stamp_s` on CLOCK_MONOTONIC) and to the log at the matching level.

Never raises into the caller once constructed: a failed encode or publish is
logged and the event is still returned. Not for the realtime tick (it allocates,
logs and may block on the network): hand events out of the loop first.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from curvvae_proto.keys import KEYS, Keys
from curvvae_proto.messages import Event

__all__ = ["EventLog"]

_MAX_MESSAGE = 4096  # the contract's limit; a longer text is cut, not dropped
_LOG_LEVEL = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


class EventLog:
    """Publishes a service's events. `session=None` logs only (pure tests, tools)."""

    ACCEPT, REJECT, FAULT = "info", "warning", "error"

    def __init__(
        self,
        session: Any,
        service: str,
        *,
        logger: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
        keys: Keys = KEYS,
    ) -> None:
        self.service = service
        self.key = keys.events(service)
        self._log = logger or logging.getLogger(f"curvvae.{service}.events")
        self._clock = clock
        self._lock = threading.Lock()
        self._seq = 0  # of the next event
        self._publisher = session.declare_publisher(self.key) if session is not None else None

    def accept(self, code: str, message: str, **details: Any) -> Event | None:
        """Something was accepted and acted on (e.g. a plan sent to the controller)."""
        return self.emit(self.ACCEPT, code, message, details)

    def reject(self, code: str, message: str, **details: Any) -> Event | None:
        """Bad input was refused; nothing moved."""
        return self.emit(self.REJECT, code, message, details)

    def fault(self, code: str, message: str, **details: Any) -> Event | None:
        """The service itself went wrong (stale state, lost peer, exception)."""
        return self.emit(self.FAULT, code, message, details)

    def emit(
        self, level: str, code: str, message: str, details: dict[str, Any] | None = None
    ) -> Event | None:
        """Log and publish one event; returns it (None if it could not even be built)."""
        details = dict(details or {})
        message = message[:_MAX_MESSAGE]
        with self._lock:
            seq = self._seq
            self._seq += 1
        self._log.log(
            _LOG_LEVEL.get(level, logging.WARNING), "%s: %s%s", code, message,
            f" {details}" if details else "",
        )
        try:
            event = Event(
                service=self.service, code=code, level=level, message=message,
                stamp_s=self._clock(), seq=seq, details=details,
            )
            payload = event.encode()
        except Exception as exc:  # bad details must not crash the caller
            self._log.error("event %s not published: cannot encode: %s", code, exc)
            return None
        if self._publisher is not None:
            try:
                self._publisher.put(payload)
            except Exception as exc:
                self._log.error("event %s not published on %s: %s", code, self.key, exc)
        return event

    def close(self) -> None:
        if self._publisher is not None:
            try:
                self._publisher.undeclare()
            except Exception:  # the session may already be closed
                pass
            self._publisher = None


class RejectLimiter:
    """At most one event per `interval_s` per code; `offer` says whether to emit now and how many it covers."""

    def __init__(self, interval_s: float = 1.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.interval_s = interval_s
        self._clock = clock
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._pending: dict[str, int] = {}  # occurrences not yet reported, per code

    def offer(self, code: str, count: int = 1) -> int | None:
        """Count `count` occurrences of `code`; return the number to report if an event is due now, else None."""
        now = self._clock()
        with self._lock:
            pending = self._pending.get(code, 0) + count
            last = self._last.get(code)
            if last is not None and now - last < self.interval_s:
                self._pending[code] = pending
                return None
            self._last[code] = now
            self._pending[code] = 0
            return pending

    def due(self) -> dict[str, int]:
        """Codes with unreported occurrences whose interval has passed (marked reported)."""
        now = self._clock()
        out = {}
        with self._lock:
            for code, pending in self._pending.items():
                if pending and now - self._last.get(code, -1e18) >= self.interval_s:
                    out[code] = pending
                    self._pending[code] = 0
                    self._last[code] = now
        return out
