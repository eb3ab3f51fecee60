"""Fixtures of the deployment tests: one installed tree and, on demand, its units running.

The running deployment is shared by the tests that only observe it or send it harmless
traffic (start-up costs ~10 s on two cores); the test that stops it runs last
(test_systemd_units.py), and a later test would get a fresh one.
"""

from __future__ import annotations

import pytest

from .installed import Deployment, Installation

# On a shared 2-core test machine robot state through the router is sometimes later than
# the realtime PC's 10 ms; a stale-state FAULT would abort the motions these tests make.
LOADED_HOST = {"rt_controller": {"CURVVAE_STALE_TIMEOUT_S": "0.1"}}


class Lab:
    def __init__(self, installation: Installation, tmp_path_factory) -> None:
        self.installation, self._tmp = installation, tmp_path_factory
        self.deployment: Deployment | None = None

    def running(self) -> Deployment:
        if self.deployment is None:
            d = Deployment(self.installation, self._tmp.mktemp("units"), env=LOADED_HOST)
            try:
                d.start()
            except BaseException:
                d.close()
                raise
            self.deployment = d
        return self.deployment

    def stopped(self) -> Deployment:
        """Stop the running deployment and hand it over (its exit codes are the caller's to check)."""
        d = self.running()
        self.deployment = None
        return d

    def close(self) -> None:
        if self.deployment is not None:
            self.deployment.stop()
            self.deployment.close()


@pytest.fixture(scope="session")
def installation(tmp_path_factory) -> Installation:
    return Installation.create(tmp_path_factory.mktemp("installed"))


@pytest.fixture(scope="session")
def lab(installation, tmp_path_factory):
    lab = Lab(installation, tmp_path_factory)
    yield lab
    lab.close()


@pytest.fixture
def deployment(lab) -> Deployment:
    return lab.running()
