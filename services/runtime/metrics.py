"""Per-service Prometheus exporter and the metric naming rule.

Names are `curvvae_<service>_<what>_<unit>` (`metric_name`). Each exporter owns a
`CollectorRegistry` (injectable, so tests never share the process-global one) and
serves `/metrics` from a background thread on 127.0.0.1 unless configured
otherwise; port 0 picks a free port and `port` reports the real one.

Never used inside a realtime tick: updating a metric takes a lock.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
from socketserver import ThreadingMixIn
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import (
    CollectorRegistry,
    GCCollector,
    PlatformCollector,
    ProcessCollector,
    make_wsgi_app,
)

__all__ = ["MetricsExporter", "metric_name"]

log = logging.getLogger(__name__)

_PART = re.compile(r"[a-z][a-z0-9_]*")


_POLL_S = 0.05  # serve_forever's shutdown check; the stdlib's 0.5 s would slow every stop


class _Server(ThreadingMixIn, WSGIServer):
    daemon_threads = True


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format: str, *args: object) -> None:  # scrapes are not news
        pass


def metric_name(service: str, what: str, unit: str) -> str:
    """`curvvae_<service>_<what>_<unit>`; raises ValueError on a malformed part.

    Units are SI (`seconds`, `bytes`, `rad`, `nm`) or `total` for counters
    (prometheus_client then exposes `..._total` once, not twice).
    """
    for label, part in (("service", service), ("what", what), ("unit", unit)):
        if not _PART.fullmatch(part):
            raise ValueError(f"metric {label} {part!r} must be lower_snake_case")
    return f"curvvae_{service}_{what}_{unit}"


class MetricsExporter:
    """Serves one registry at `http://host:port/metrics`; `start()` / `stop()` or `with`."""

    def __init__(
        self,
        service: str,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        registry: CollectorRegistry | None = None,
    ) -> None:
        self.service = service
        self.host = host
        self._requested_port = port
        if registry is None:
            registry = CollectorRegistry()
            # process_* / python_* metrics, on our registry rather than the global one
            ProcessCollector(registry=registry)
            PlatformCollector(registry=registry)
            GCCollector(registry=registry)
        self.registry = registry
        self._server: WSGIServer | None = None
        self._thread: threading.Thread | None = None

    def name(self, what: str, unit: str) -> str:
        """`metric_name` for this exporter's service."""
        return metric_name(self.service, what, unit)

    @property
    def port(self) -> int | None:
        """The port actually bound (None until started)."""
        return self._server.server_address[1] if self._server else None

    @property
    def url(self) -> str | None:
        if self._server is None:
            return None
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    def start(self) -> int:
        """Bind and serve; returns the real port. Raises OSError if it cannot bind."""
        if self._server is None:
            server_class = type("_Server", (_Server,), {
                "address_family": socket.AF_INET6 if ":" in self.host else socket.AF_INET,
            })
            server = make_server(
                self.host, self._requested_port, make_wsgi_app(self.registry),
                server_class=server_class, handler_class=_QuietHandler,
            )
            self._server = server
            self._thread = threading.Thread(
                target=server.serve_forever, kwargs={"poll_interval": _POLL_S},
                name=f"metrics-{self.service}", daemon=True,
            )
            self._thread.start()
            log.info("metrics at %s", self.url)
        return self.port  # type: ignore[return-value]

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            if self._thread is not None:
                self._thread.join(timeout=5)
            self._server = self._thread = None

    def __enter__(self) -> MetricsExporter:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
