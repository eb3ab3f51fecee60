"""Entry point of `curvvae-router`: config → a router-mode session → wait for SIGTERM.

Only wiring lives here; routing is Zenoh's own. Exits 0 on SIGTERM/SIGINT and
non-zero (with one line on stderr) when it cannot start, e.g. its port is taken.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from prometheus_client import Gauge

from services.runtime.config import load_settings
from services.runtime.lifecycle import Service, run_service

from .config import RouterSettings

log = logging.getLogger(__name__)

_POLL_S = 1.0  # how often the transport gauge is refreshed


def _run(argv: Sequence[str] | None) -> int:
    settings = load_settings(RouterSettings, argv)
    with Service(settings) as svc:
        transports = Gauge(
            svc.metrics.name("transports", "count"),
            "Zenoh sessions (peers, clients, routers) connected to this router",
            registry=svc.metrics.registry,
        )
        svc.ready(f"router {svc.session.zid()}")
        while not svc.wait(_POLL_S):
            transports.set(len(list(svc.session.info.transports())))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(_run, argv, prog="curvvae-router")


if __name__ == "__main__":
    raise SystemExit(main())
