"""An installed CurvVAE (scripts/install.sh into a temporary tree) and its units running (test support).

`Installation.create(tmp)` runs the real install command with a temporary prefix,
sysconfdir and unit directory, pointing the prefix at this checkout's .venv
(`--venv-from`), so every path written into the units and the settings is a real one.
`Units` runs some of the installed units' ExecStart as systemd would (`unitrun`),
starting a unit once the units it is `After=` are ready and stopping them in reverse,
as systemd orders them. `Deployment` runs all of them on free loopback ports, given
the way a site could - CURVVAE_* lines in /etc/curvvae/curvvae.env and
/etc/curvvae/<service>.env.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import subprocess
import time
import urllib.request
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from prometheus_client.parser import text_string_to_metric_families

from services.runtime.config import ServiceSettings, ZenohSettings
from services.runtime.session import open_session
from tests.services.runtime.helpers import REPO, free_port

from .unitrun import RunningUnit, load_unit

SERVICES = ("router", "model_server", "sim_robot", "rt_controller", "planner", "console", "recorder")
ROLES = ("model_server", "planner", "rt_controller", "sim_robot", "operator", "observer", "recorder")
INSTALL = REPO / "scripts" / "install.sh"


def settings_class(service: str) -> type:
    """The service's settings dataclass (services.<service>.config.<Service>Settings)."""
    module = importlib.import_module(f"services.{service}.config")
    return getattr(module, "".join(p.title() for p in service.split("_")) + "Settings")


def unit_name(service: str) -> str:
    return "curvvae-" + service.replace("_", "-") + ".service"


@dataclasses.dataclass
class Installation:
    root: Path
    prefix: Path
    sysconfdir: Path
    unitdir: Path
    output: str

    @classmethod
    def create(cls, root: Path, *extra: str) -> Installation:
        prefix, sysconf, unitdir = root / "opt" / "curvvae", root / "etc" / "curvvae", root / "systemd"
        out = run_install("--prefix", str(prefix), "--sysconfdir", str(sysconf), "--unitdir", str(unitdir),
                          "--sysusersdir", str(root / "sysusers.d"), "--venv-from", str(REPO / ".venv"),
                          "--no-user", "--no-systemctl", *extra)
        return cls(root, prefix, sysconf, unitdir, out)

    def credentials(self, role: str) -> Path:
        return self.sysconfdir / "zenoh" / "credentials" / role


def run_install(*args: str) -> str:
    proc = subprocess.run(["bash", str(INSTALL), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"install.sh {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}{proc.stdout}"
    return proc.stdout


@dataclasses.dataclass
class Ports:
    zenoh: int
    metrics: dict[str, int]
    console_http: int = 0

    @classmethod
    def free(cls) -> Ports:
        return cls(free_port(), {s: free_port() for s in SERVICES}, free_port())


class Units:
    """Some of the installed units, run as systemd would run them; `wrap` prefixes each command.

    `start(services)` starts each unit once the units it is `After=` (of those running or
    being started) are ready; `stop(services)` stops in reverse, as systemd orders them.
    """

    def __init__(self, inst: Installation, workdir: Path, *,
                 wrap: Mapping[str, Sequence[str]] | Sequence[str] = ()) -> None:
        self.inst, self.workdir = inst, workdir
        per_service = wrap if isinstance(wrap, Mapping) else {s: wrap for s in SERVICES}
        self.units = {s: RunningUnit(load_unit(inst.unitdir, unit_name(s)), workdir / s,
                                     tuple(per_service.get(s, ())))
                      for s in SERVICES}

    def running(self) -> list[str]:
        return [s for s in SERVICES if self.units[s].alive()]

    def start(self, services: Sequence[str] = SERVICES, timeout_s: float = 90.0) -> None:
        """Start `services` (in systemd's order for Type=notify) and wait until all are ready."""
        deadline = time.monotonic() + timeout_s
        names = {unit_name(s): s for s in SERVICES}
        wanted = [s for s in SERVICES if s in services]
        pending = [s for s in wanted if not self.units[s].alive()]
        while True:
            for s in list(pending):
                deps = [names[u] for u in self.units[s].unit.after() if u in names]
                if all(self.units[d].ready() for d in deps if d in wanted or self.units[d].alive()):
                    self.units[s].start()
                    pending.remove(s)
            for s in wanted:
                u = self.units[s]
                if u.proc is not None and not u.alive():
                    raise RuntimeError(f"{u.name} exited with {u.proc.returncode} before it was ready:\n{u.log_tail()}")
            if not pending and all(self.units[s].ready() for s in wanted):
                return
            if time.monotonic() > deadline:
                late = [self.units[s].name for s in wanted if not self.units[s].ready()]
                raise RuntimeError(f"not ready within {timeout_s:g} s: {late}\n" +
                                   "\n".join(f"--- {self.units[s].name}\n{self.units[s].log_tail(8)}" for s in wanted))
            time.sleep(0.05)

    def stop(self, services: Sequence[str] = SERVICES) -> dict[str, int | None]:
        """SIGTERM in reverse dependency order (systemd stops a unit before the ones it is After=)."""
        codes = {}
        for s in reversed(SERVICES):  # SERVICES lists every unit after the ones it is After=
            if s in services:
                codes[s] = self.units[s].stop()
        return codes

    def close(self) -> None:
        for u in self.units.values():
            u.close()


class Deployment(Units):
    """The six installed units on free loopback ports, running; `env` adds per-service CURVVAE_* overrides.

    The ports are set the way a site could override its settings files (env files win
    over TOML), so tests beside each other and beside a real install never collide.
    """

    def __init__(self, inst: Installation, workdir: Path, *, ports: Ports | None = None,
                 env: Mapping[str, Mapping[str, str]] | None = None) -> None:
        super().__init__(inst, workdir)
        self.ports = ports or Ports.free()
        self.endpoint = f"tcp/127.0.0.1:{self.ports.zenoh}"
        # the router's endpoint, where the services find it, their metrics ports
        files: dict[str, dict[str, str]] = {
            "router": {"CURVVAE_ZENOH_LISTEN": self.endpoint,
                       "CURVVAE_METRICS_PORT": str(self.ports.metrics["router"])},
            "curvvae": {"CURVVAE_ZENOH_CONNECT": self.endpoint},
        }
        for s in SERVICES[1:]:
            files[s] = {"CURVVAE_METRICS_PORT": str(self.ports.metrics[s])}
        files["console"]["CURVVAE_HTTP_PORT"] = str(self.ports.console_http or free_port())
        for s, extra in (env or {}).items():
            files.setdefault(s, {}).update(extra)
        for name, values in files.items():
            (inst.sysconfdir / f"{name}.env").write_text(
                "# written by tests/deploy/installed.py\n" + "".join(f"{k}={v}\n" for k, v in values.items()))

    # --- talking to it ----------------------------------------------------------------------------

    def zenoh(self, role: str | None, endpoint: str | None = None) -> ZenohSettings:
        """Client settings for `role` (its installed credentials file); None = no credentials."""
        return ZenohSettings(mode="client", connect=(endpoint or self.endpoint,), embedded_mesh=False,
                             multicast_scouting=False,
                             credentials_file=self.inst.credentials(role) if role else None)

    @contextlib.contextmanager
    def session(self, role: str | None) -> Iterator:
        with open_session(ServiceSettings(name=f"test_{role or 'anonymous'}", zenoh=self.zenoh(role))) as s:
            yield s

    def metrics_url(self, service: str) -> str:
        return f"http://127.0.0.1:{self.ports.metrics[service]}/metrics"

    def scrape(self, service: str) -> str:
        with urllib.request.urlopen(self.metrics_url(service), timeout=5) as r:
            return r.read().decode()

    def sample_sum(self, service: str, name: str, **labels: str) -> float:
        """Sum of the samples called `name` whose labels include `labels` (0 when none exist yet)."""
        total = 0.0
        for family in text_string_to_metric_families(self.scrape(service)):
            for s in family.samples:
                if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()):
                    total += s.value
        return total
