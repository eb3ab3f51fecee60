"""A tiny service built on `Service`, for the integration tests.

It publishes an `accept` event with code `tick` every 50 ms until SIGTERM, so a
test can await an event instead of racing a single one-shot publication.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from services.runtime.config import ServiceSettings, load_settings
from services.runtime.lifecycle import Service, run_service


def _run(argv: Sequence[str] | None) -> int:
    settings = load_settings(ServiceSettings, argv)
    with Service(settings) as svc:
        svc.ready()
        n = 0
        while not svc.wait(0.05):
            svc.events.accept("tick", f"tick {n}", n=n)
            n += 1
    return 0


if __name__ == "__main__":
    sys.exit(run_service(_run, prog="tiny"))
