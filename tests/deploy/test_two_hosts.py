"""More than one machine: the model server on a "GPU box", everything else on the "realtime PC".

Scenario: two fresh network namespaces joined by a veth pair stand for the two hosts
(10.77.0.2 the GPU box, 10.77.0.1 the realtime PC). The installed units run as systemd
would run them: the model server in the GPU box's namespace, the router, sim robot,
controller and planner in the realtime PC's. The router listens on the PC's loopback
and on its veth address; the model server's only way to the others is
CURVVAE_ZENOH_CONNECT=tcp/10.77.0.1:<port> in its env file - the one line a site
changes on the GPU box. Authentication and the access control apply across the link.
An operator in the PC's namespace sends a latent: the planner gets its trajectory from
the model server across the link, the controller tracks it and the arm moves.

Needs root and iproute2 (`ip netns`); skipped with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest

from tests.services.runtime.helpers import REPO

from .conftest import LOADED_HOST
from .installed import SERVICES, Deployment

PC_IP, GPU_IP = "10.77.0.1", "10.77.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@contextlib.contextmanager
def two_hosts():
    """Namespaces (gpu, pc) joined by veth; removed afterwards whatever happened."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2 (ip netns)")
    tag = uuid.uuid4().hex[:6]
    gpu, pc = f"curvvae-gpu-{tag}", f"curvvae-pc-{tag}"
    made = []
    try:
        for ns in (gpu, pc):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {r.stderr.strip()}")
            made.append(ns)
        steps = [("link", "add", f"cvg{tag}", "type", "veth", "peer", "name", f"cvp{tag}"),
                 ("link", "set", f"cvg{tag}", "netns", gpu), ("link", "set", f"cvp{tag}", "netns", pc),
                 ("-n", gpu, "addr", "add", f"{GPU_IP}/24", "dev", f"cvg{tag}"),
                 ("-n", pc, "addr", "add", f"{PC_IP}/24", "dev", f"cvp{tag}")]
        for ns, dev in ((gpu, f"cvg{tag}"), (pc, f"cvp{tag}")):
            steps += [("-n", ns, "link", "set", "lo", "up"), ("-n", ns, "link", "set", dev, "up")]
        for step in steps:
            r = _ip(*step)
            assert r.returncode == 0, f"ip {' '.join(step)}: {r.stderr}"
        yield gpu, pc
    finally:
        for ns in made:  # deleting a namespace deletes its end of the veth pair, and with it the pair
            _ip("netns", "del", ns)


def test_a_latent_runs_end_to_end_with_the_model_server_on_another_host(installation, tmp_path):
    with two_hosts() as (gpu, pc):
        wrap = {s: ("ip", "netns", "exec", gpu if s == "model_server" else pc) for s in SERVICES}
        d = Deployment(installation, tmp_path / "units", wrap=wrap, env=LOADED_HOST,
                       router_listen=[f"tcp/{PC_IP}:{{port}}"], connect={"model_server": f"tcp/{PC_IP}:{{port}}"})
        try:
            d.start()
            probe = subprocess.run(
                ["ip", "netns", "exec", pc, sys.executable, "-m", "tests.deploy.arm", "--endpoint", d.endpoint,
                 "--credentials", str(installation.credentials("operator")), "--expect", *SERVICES],
                cwd=REPO, capture_output=True, text=True, timeout=120)
            assert probe.returncode == 0, probe.stderr[-3000:]
            result = json.loads(probe.stdout)
            assert set(result["alive"]) >= set(SERVICES)
            assert result["moved_rad"] > 0.02 and result["trajectory_id"]
            # the model server's only link is the veth: its router session is to the PC's address
            log = d.units["model_server"].log_path.read_text()
            assert f"'zenoh.connect': ['tcp/{PC_IP}:{d.ports.zenoh}']" in log
        finally:
            codes = d.stop()
            d.close()
        assert codes == {s: 0 for s in SERVICES}, codes
