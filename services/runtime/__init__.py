"""Shared service runtime: settings, the Zenoh session helper, lifecycle, events, metrics.

    from services.runtime import Service, ServiceSettings, load_settings, run_service

Submodules, one concern each:

- `config`    layered settings (defaults → TOML → CURVVAE_* env → flags); no zenoh import
- `session`   `zenoh_config` / `open_session`: the one place Zenoh sessions are opened
- `lifecycle` `Service` (signals, liveliness token, systemd notify) and `run_service`
- `systemd`   sd_notify over AF_UNIX and the watchdog pinger
- `events`    `EventLog`: accept/reject/fault events on `curvvae/events/<service>`
- `metrics`   `MetricsExporter` and `metric_name`

Names are resolved lazily, so `import services.runtime.config` (what a service's own
config.py and pure core use) never imports zenoh.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ConfigError": "config",
    "EMBEDDED_PORTS": "config",
    "ServiceSettings": "config",
    "ZenohSettings": "config",
    "add_arguments": "config",
    "load_settings": "config",
    "setting": "config",
    "settings_as_dict": "config",
    "StartupError": "session",
    "open_session": "session",
    "zenoh_config": "session",
    "Service": "lifecycle",
    "configure_logging": "lifecycle",
    "run_service": "lifecycle",
    "Notifier": "systemd",
    "Watchdog": "systemd",
    "EventLog": "events",
    "MetricsExporter": "metrics",
    "metric_name": "metrics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)


def __dir__() -> list[str]:
    return __all__
