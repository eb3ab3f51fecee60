"""Settings of the console (layered: defaults -> TOML [console] -> CURVVAE_* env -> flags)."""

from __future__ import annotations

import dataclasses
import ipaddress
from typing import Literal

from curvvae_proto.messages import WAYPOINTS_RANGE
from services.planner.config import DURATION_RANGE_S, PlannerSettings
from services.runtime.config import ServiceSettings, setting

# what a preview asks of the model server and the planner: the planner's own defaults, so the preview
# shows the motion a latent sent without options becomes
PLANNER = PlannerSettings()
HTTP_PORT = 8470  # + the embedded mesh's port offset for a private stack (curvvae up --port-offset)


def _host(value: str) -> str | None:
    if value == "localhost":
        return None
    try:
        ipaddress.ip_address(value)
    except ValueError:
        return "expected an IP address to bind (e.g. 127.0.0.1) or 'localhost'"
    return None


@dataclasses.dataclass(frozen=True)
class ConsoleSettings(ServiceSettings):
    """curvvae-console: the latent console, a web page that previews, checks and executes latents."""

    name: str = setting("console", help="service name: liveliness key, event key and metric prefix")
    http_host: str = setting("127.0.0.1", help="address the web page is served on (loopback by default: anyone "
                             "who reaches the page can move the arm)", check=_host)
    http_port: int = setting(HTTP_PORT, help="port of the web page; 0 = pick a free one and log it",
                             min=0, max=65535)
    allowed_hosts: tuple[str, ...] = setting((), help="host names (besides loopback ones) a request's Host and "
                                             "Origin may name: set them when http_host is not loopback (a "
                                             "request naming any other host is refused: DNS rebinding)")
    role: Literal["operator", "observer"] = setting("operator", help="operator: may execute and hold; observer: "
                                                    "read-only (Execute and Hold refused and disabled); in the "
                                                    "secured deployment also the Zenoh identity it connects as")
    model: str = setting(PLANNER.model, help="model the page opens with (the planner's default)")
    n_waypoints: int = setting(PLANNER.n_waypoints, help="fork-tip waypoints of a preview (the planner's)",
                               min=WAYPOINTS_RANGE[0], max=WAYPOINTS_RANGE[1])
    duration_s: float = setting(PLANNER.duration_s, help="duration of a previewed motion when the page gives "
                                "none (the planner's)", min=DURATION_RANGE_S[0], max=DURATION_RANGE_S[1])
    query_timeout_s: float = setting(2.0, help="how long a preview waits for the model server and the planner",
                                     min=0.05, max=60.0)
    feasibility_timeout_s: float = setting(120.0, help="how long a feasibility map waits for the planner",
                                           min=1.0, max=600.0)
    feasibility_n: int = setting(41, help="grid points per axis of a feasibility map", min=2, max=81)
    watch_rate_hz: float = setting(25.0, help="controller state pushed to each page, at most this often",
                                   min=1.0, max=100.0)
    snapshot_rate_hz: float = setting(4.0, help="sim camera snapshots per second while a page watches (the "
                                      "sim renders each in a child process; 0 = none)", min=0.0, max=30.0)
    events_kept: int = setting(200, help="latest events a page gets on connecting", min=0, max=10000)
    previews_kept: int = setting(256, help="previews remembered for Execute's check that the page shows the "
                                 "latent it asks to execute", min=1, max=100000)
