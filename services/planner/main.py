"""curvvae-planner: config -> kinematics -> planner -> Zenoh adapter -> wait. Wiring only."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from curvvae.robot.kinematics import Kinematics
from services.runtime.config import load_settings
from services.runtime.lifecycle import Service, run_service

from .adapter import PlannerAdapter
from .config import PlannerSettings
from .core import Planner
from .metrics import PlannerMetrics

log = logging.getLogger("curvvae.planner")


def _run(argv: Sequence[str] | None) -> int:
    settings = load_settings(PlannerSettings, argv)
    planner = Planner(Kinematics(settings.robot.mount()), settings.planner_config())
    with Service(settings) as svc:
        metrics = PlannerMetrics(svc.metrics.registry)
        adapter = PlannerAdapter(svc.session, planner, settings, svc.events, metrics, svc.keys)
        try:
            log.info("planning for model %r, food at %s; metrics at %s", settings.model, settings.food_xyz_m,
                     svc.metrics.url)
            svc.wait()  # until SIGTERM/SIGINT
        finally:
            adapter.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(_run, argv, prog="curvvae-planner")


if __name__ == "__main__":
    sys.exit(main())
