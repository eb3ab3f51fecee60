"""curvvae-recorder: config -> recorder core (its folder checked) -> Zenoh adapter -> wait. Wiring only."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from services.runtime.config import load_settings
from services.runtime.lifecycle import Service, run_service
from services.runtime.session import StartupError

from .adapter import RecorderAdapter
from .config import RecorderSettings
from .core import Recorder, RecorderError
from .metrics import RecorderMetrics

log = logging.getLogger("curvvae.recorder")


def _run(argv: Sequence[str] | None) -> int:
    settings = load_settings(RecorderSettings, argv)
    config = settings.recorder_config()
    with Service(settings) as svc:
        metrics = RecorderMetrics(svc.metrics.registry)
        live = None
        if settings.live_port:
            from .live import LiveView

            try:
                live = LiveView(settings.live_host, settings.live_port)
            except Exception as e:
                raise StartupError(f"cannot serve the live view on {settings.live_host}:{settings.live_port}: {e}") from None

        def factory(event, hold_ended):
            try:
                return Recorder(config, event=event, on_hold_end=hold_ended, live=live)
            except RecorderError as e:
                raise StartupError(str(e)) from None

        adapter = RecorderAdapter(svc.session, factory, settings, svc.events, metrics, svc.keys)
        try:
            log.info("recording into %s (budget %.0f MB)%s; metrics at %s", config.directory, settings.disk_budget_mb,
                     f", live view on ws://{settings.live_host}:{live.port}" if live else "", svc.metrics.url)
            svc.wait()
        finally:
            adapter.close()
            if live is not None:
                live.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(_run, argv, prog="curvvae-recorder")


if __name__ == "__main__":
    sys.exit(main())
