"""Settings of the router: the common service settings with router defaults."""

from __future__ import annotations

import dataclasses

from services.runtime.config import ServiceSettings, ZenohSettings, setting


def _router_zenoh() -> ZenohSettings:
    # Listens on the well-known 7447 on loopback via the embedded mesh; a multi-host
    # deployment adds its LAN endpoint with --zenoh-listen plus TLS/auth or an ACL.
    return ZenohSettings(mode="router")


@dataclasses.dataclass(frozen=True)
class RouterSettings(ServiceSettings):
    """curvvae-router: a Zenoh router for multi-host deployments."""

    name: str = setting("router", help="service name (liveliness key, metric prefix)")
    zenoh: ZenohSettings = setting(default_factory=_router_zenoh, help="Zenoh network")

    def __post_init__(self) -> None:
        if self.zenoh.mode != "router":
            raise ValueError(f"zenoh.mode must be 'router' for the router, not {self.zenoh.mode!r}")
