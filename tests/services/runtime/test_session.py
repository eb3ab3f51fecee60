"""zenoh_config / open_session: settings become the Zenoh config they promise."""

from __future__ import annotations

import json
import random
import socket

import pytest
import zenoh

from curvvae_proto.keys import KEYS
from services.runtime.config import EMBEDDED_PORTS, ConfigError, ServiceSettings, ZenohSettings
from services.runtime.session import open_session, zenoh_config

from .helpers import wait_until


def get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_listen_is_always_explicit_so_zenoh_never_binds_all_interfaces():
    conf = zenoh_config(ZenohSettings(embedded_mesh=False), "tiny")
    assert get(conf, "listen/endpoints") == [] and get(conf, "connect/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False and get(conf, "mode") == "peer"


def test_service_settings_give_the_embedded_mesh_endpoints():
    conf = zenoh_config(ServiceSettings(name="planner"))
    assert get(conf, "listen/endpoints") == [f"tcp/127.0.0.1:{EMBEDDED_PORTS['planner']}"]
    assert len(get(conf, "connect/endpoints")) == len(EMBEDDED_PORTS) - 1


def test_auth_and_tls_files_are_wired(tmp_path):
    creds = tmp_path / "creds"
    creds.write_text("# robot user\nplanner:s3cret\n")
    files = {n: tmp_path / n for n in ("dict", "ca.pem", "cert.pem", "key.pem")}
    for f in files.values():
        f.write_text("x")
    zs = ZenohSettings(
        credentials_file=creds, auth_dictionary_file=files["dict"], tls_root_ca=files["ca.pem"],
        tls_cert=files["cert.pem"], tls_key=files["key.pem"], tls_mtls=True,
    )
    conf = zenoh_config(zs, "planner")
    assert get(conf, "transport/auth/usrpwd/user") == "planner"
    assert get(conf, "transport/auth/usrpwd/password") == "s3cret"
    assert get(conf, "transport/auth/usrpwd/dictionary_file") == str(files["dict"])
    tls = get(conf, "transport/link/tls")
    assert tls["root_ca_certificate"] == str(files["ca.pem"]) and tls["enable_mtls"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == str(files["cert.pem"])


def test_malformed_credentials_file_is_a_config_error(tmp_path):
    creds = tmp_path / "creds"
    creds.write_text("no-colon-here\n")
    with pytest.raises(ConfigError, match="expected one line 'user:password'"):
        zenoh_config(ZenohSettings(credentials_file=creds), "planner")


def _free_mesh_offset() -> int:
    """An offset whose shifted mesh ports are all free now (so parallel runs do not meet)."""
    for _ in range(50):
        offset = random.randrange(1000, 40000)
        try:
            for port in EMBEDDED_PORTS.values():
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port + offset))
            return offset
        except OSError:
            continue
    pytest.skip("no free block of mesh ports")


def test_embedded_mesh_peers_find_each_other_with_no_router():
    """Scenario: two services with the default settings (peer, loopback, no multicast, no
    router) on a shifted port block; the one started second still sees the first's token."""
    offset = _free_mesh_offset()
    mesh = ZenohSettings(embedded_port_offset=offset)
    with open_session(ServiceSettings(name="planner", zenoh=mesh)) as planner:
        token = planner.liveliness().declare_token(KEYS.alive("planner"))
        with open_session(ServiceSettings(name="sim_robot", zenoh=mesh)) as robot:
            replies = wait_until(lambda: list(robot.liveliness().get(KEYS.alive_all, timeout=0.5)), 5.0)
            assert [str(r.ok.key_expr) for r in replies] == [KEYS.alive("planner")]
        token.undeclare()
