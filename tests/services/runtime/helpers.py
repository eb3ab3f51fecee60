"""Test helpers: free loopback ports, deadline polling, isolated Zenoh sessions, subprocesses.

Every Zenoh session here is on 127.0.0.1 with multicast scouting and the embedded
mesh off, so parallel test runs never meet each other or a running stack.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from services.runtime.config import ServiceSettings, ZenohSettings

REPO = Path(__file__).resolve().parents[3]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], Any], timeout_s: float = 5.0, poll_s: float = 0.01) -> Any:
    """Poll until `predicate()` is truthy; return it, or raise AssertionError at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = predicate()
        if result:
            return result
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)


def isolated_zenoh(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer") -> ZenohSettings:
    return ZenohSettings(
        mode=mode, listen=tuple(listen), connect=tuple(connect), embedded_mesh=False,
        multicast_scouting=False,
    )


def isolated_settings(name: str = "tiny", **zenoh: Any) -> ServiceSettings:
    return ServiceSettings(name=name, zenoh=isolated_zenoh(**zenoh))


def isolated_flags(connect: Sequence[str] = (), listen: Sequence[str] = ()) -> list[str]:
    """CLI flags giving a service the same isolation as `isolated_zenoh`."""
    flags = ["--no-zenoh-embedded-mesh", "--no-zenoh-multicast-scouting"]
    for c in connect:
        flags += ["--zenoh-connect", c]
    for endpoint in listen:
        flags += ["--zenoh-listen", endpoint]
    return flags


def spawn(module: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Run `python -m module args` from the repository root with a clean CURVVAE_* environment."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("CURVVAE_", "NOTIFY_", "WATCHDOG_"))}
    return subprocess.Popen(
        [sys.executable, "-m", module, *args], cwd=REPO, env={**base, **(env or {})},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
