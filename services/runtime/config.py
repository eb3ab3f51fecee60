"""The settings every service has, and the names every service's config.py imports.

A service's `config.py` declares its own settings as a dataclass of `setting(...)` fields that
subclasses `ServiceSettings`, and its main loads them with `load_settings` (`layering`: defaults
→ TOML file section → CURVVAE_* environment → CLI flags, converted and bounded by msgspec).

Embedded one-machine default (`ZenohSettings.embedded_mesh`): every service is a Zenoh peer on
loopback with multicast scouting off and no router. Each known service owns one well-known
loopback port (`EMBEDDED_PORTS`), listens on it and lists every other service's port in its
connect endpoints. Peers retry absent endpoints in the background, so start order does not
matter and there is nothing extra to run. A deployment that outgrows one host switches
`embedded_mesh` off and names its routers in `connect` (mode `client` or `peer`).

This module never touches the network and never imports zenoh.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

from .layering import (CONFIG_ENV, ENV_PREFIX, SERVICES, ConfigError, add_arguments, load_settings, setting,
                       settings_as_dict, settings_from_args)

__all__ = ["CONFIG_ENV", "EMBEDDED_PORTS", "ENV_PREFIX", "RT_PRIORITY_MAX", "ConfigError", "ServiceSettings",
           "ZenohSettings", "add_arguments", "is_loopback_host", "load_settings", "setting", "settings_from_args",
           "settings_as_dict"]

#: Well-known loopback ports of the embedded mesh, one per service (in `SERVICES` order: router
#: 7447, model_server 7451, planner 7452, rt_controller 7453, sim_robot 7454, console 7455, recorder 7456).
#: 7447 is Zenoh's own router port, so a router started on the host is joined by the local peers.
EMBEDDED_PORTS: Mapping[str, int] = types.MappingProxyType(
    dict(zip(SERVICES, (7447, 7451, 7452, 7453, 7454, 7455, 7456), strict=True)))
#: The highest SCHED_FIFO priority (99 on Linux), the bound of every service's realtime priorities.
RT_PRIORITY_MAX = os.sched_get_priority_max(os.SCHED_FIFO)


_ENDPOINT = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")


def _endpoints(values: Sequence[str]) -> str | None:
    bad = [v for v in values if not _ENDPOINT.match(v)]
    return f"not a Zenoh endpoint (expected e.g. tcp/127.0.0.1:7447): {bad[0]!r}" if bad else None


def _existing_file(path: Path | None) -> str | None:
    return f"no such file: {str(path)!r}" if path is not None and not path.is_file() else None


def _service_name(name: str) -> str | None:
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        return "must be lower_snake_case (it becomes a key expression and a metric prefix)"
    return None


@dataclasses.dataclass(frozen=True)
class ZenohSettings:
    """How a process joins the Zenoh network (read by `services.runtime.session`)."""

    mode: Literal["peer", "client", "router"] = setting(
        "peer", help="Zenoh mode: peer (embedded default), client (via a router) or router")
    connect: tuple[str, ...] = setting(
        (), help="endpoints to connect to, e.g. tcp/10.0.0.2:7447 (retried in the background)",
        check=_endpoints, aliases=("--connect",))
    listen: tuple[str, ...] = setting(
        (), help="endpoints to listen on; empty = none besides the embedded-mesh port "
        "(never Zenoh's all-interfaces default)", check=_endpoints)
    embedded_mesh: bool = setting(
        True, help="one-machine default: listen on this service's well-known loopback port "
        "and connect to every other service's (see EMBEDDED_PORTS)")
    embedded_port_offset: int = setting(
        0, help="added to every well-known mesh port (and the metrics and console ports of "
        "`curvvae up`), to run a second stack on one host", min=0, max=50000, aliases=("--port-offset",))
    connect_timeout_s: float = setting(
        0.0, help="client mode: how long opening the session keeps trying the connect endpoints "
        "(0: it fails at once when no router answers)", min=0.0, max=3600.0)
    multicast_scouting: bool = setting(
        False, help="discover peers by UDP multicast (off: loopback and explicit endpoints only)")
    gossip: bool = setting(True, help="let peers tell each other about further peers (gossip scouting)")
    config_file: Path | None = setting(
        None, help="Zenoh JSON5 config to start from (a router's access control, a person's "
        "operator-client.json5); the settings here override it", check=_existing_file)
    credentials_file: Path | None = setting(
        None, help="file holding this process's 'user:password' for Zenoh user/password auth",
        check=_existing_file)
    auth_dictionary_file: Path | None = setting(
        None, help="file of accepted 'user:password' lines (routers / listening peers)", check=_existing_file)
    tls_root_ca: Path | None = setting(None, help="PEM root CA used to verify TLS peers", check=_existing_file)
    tls_cert: Path | None = setting(
        None, help="PEM certificate of this process (TLS listen and mTLS connect)", check=_existing_file)
    tls_key: Path | None = setting(None, help="PEM private key matching tls_cert", check=_existing_file)
    tls_mtls: bool = setting(False, help="mutual TLS: a listener requires client certificates, a client "
                             "presents tls_cert")

    def __post_init__(self) -> None:
        if self.mode == "client" and self.listen:
            raise ValueError("zenoh.listen must be empty in client mode (clients do not listen)")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("zenoh.tls_cert and zenoh.tls_key must be given together")

    def endpoints_for(self, service: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(listen, connect) for `service`, with the embedded mesh added when enabled."""
        listen, connect = list(self.listen), list(self.connect)
        if self.embedded_mesh:
            for name, port in EMBEDDED_PORTS.items():
                endpoint = f"tcp/127.0.0.1:{port + self.embedded_port_offset}"
                if name != service:
                    connect.append(endpoint)
                elif self.mode != "client":
                    listen.append(endpoint)
        return tuple(dict.fromkeys(listen)), tuple(dict.fromkeys(connect))


@dataclasses.dataclass(frozen=True)
class ServiceSettings:
    """Settings every service has. A service subclasses this and adds its own fields."""

    name: str = setting("service", help="service name: liveliness key, event key and metric prefix",
                        check=_service_name)
    zenoh: ZenohSettings = setting(default_factory=ZenohSettings, help="Zenoh network")
    log_level: Literal["debug", "info", "warning", "error"] = setting("info", help="Python log level")
    metrics_enabled: bool = setting(True, help="serve Prometheus /metrics")
    metrics_host: str = setting("127.0.0.1", help="address the metrics endpoint binds to (loopback by default)")
    metrics_port: int = setting(0, help="metrics port; 0 = pick a free one and log it", min=0, max=65535)
    watchdog: bool = setting(True, help="send WATCHDOG=1 to systemd at half of WATCHDOG_USEC when the unit asks")


def is_loopback_host(name: str) -> bool:
    """Whether a host name (no port, no brackets) names this machine's loopback: localhost, 127/8, ::1."""
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False
