"""curvvae-router: starts, accepts a client session, stops on SIGTERM."""

from __future__ import annotations

import signal

import pytest
import zenoh

from curvvae_proto.keys import KEYS
from services.router.config import RouterSettings
from services.runtime.config import ConfigError, load_settings
from services.runtime.session import zenoh_config

from .helpers import free_port, isolated_flags, isolated_zenoh, spawn, wait_until


def test_router_defaults_to_router_mode_on_the_well_known_loopback_port():
    s = load_settings(RouterSettings, [], env={})
    assert s.name == "router" and s.zenoh.mode == "router"
    assert s.zenoh.endpoints_for("router")[0] == ("tcp/127.0.0.1:7447",)
    with pytest.raises(ConfigError, match="zenoh.mode must be 'router'"):
        load_settings(RouterSettings, ["--zenoh-mode", "peer"], env={})


def test_router_accepts_a_client_and_stops_on_sigterm():
    """Scenario: the router listens on a free loopback port; a client-mode session (which
    needs a router to open at all) connects, sees the router's liveliness token and its
    zid; SIGTERM then stops the router with exit 0."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = spawn("services.router.main", *isolated_flags(listen=[endpoint]), "--log-level", "warning")
    try:
        def connect():
            try:  # a client cannot open until a router answers
                return zenoh.open(zenoh_config(isolated_zenoh(connect=[endpoint], mode="client"), "client"))
            except zenoh.ZError:
                assert proc.poll() is None, proc.communicate()[1]
                return None

        session = wait_until(connect, 10.0, 0.05)
        try:
            assert list(session.info.routers_zid())
            replies = wait_until(lambda: list(session.liveliness().get(KEYS.alive("router"), timeout=1)), 5.0)
            assert str(replies[0].ok.key_expr) == KEYS.alive("router")
        finally:
            session.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=2.0) == 0, proc.communicate()[1]
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
