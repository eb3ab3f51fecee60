"""The whole system on one machine: four service processes, started, watched and stopped together.

`Stack` starts model_server, sim_robot, rt_controller and planner as separate
processes (`python -m services.<name>.main`), each a Zenoh peer on the
embedded loopback mesh (no router), with its stderr in a log file. It waits
until every liveliness token `curvvae/alive/<service>` is up, and stops
everything - planner first, the model server last - on `stop()`, or when
one service dies (`watch()` says which and why). The recorder (services/recorder) starts after them and
writes one MCAP file per execution; its end (a folder it cannot write, say) stops nothing else:
`dead_optional()` says that it ended.

`port_offset` moves every mesh port (and the metrics ports) so a second stack,
a test or the demo never meets a stack that is already running.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from curvvae_proto.keys import KEYS, Keys
from services.runtime.config import EMBEDDED_PORTS, ServiceSettings, ZenohSettings
from services.runtime.session import open_session

SERVICES = ("model_server", "sim_robot", "rt_controller", "planner")  # start order; stopped in reverse
CONSOLE = "console"  # the latent console (web page), started after the four when a stack asks for it
RECORDER = "recorder"  # the MCAP recorder, started last; its end stops nothing else (OPTIONAL)
OPTIONAL = (RECORDER,)
METRICS_BASE_PORT = 9460  # + 1..4 in SERVICES order, + 5 the console, + 6 the recorder: what deploy/prometheus scrapes


class StackError(RuntimeError):
    pass


def metrics_ports(base: int, services: Sequence[str] = SERVICES) -> dict[str, int]:
    """Metrics port per service for a base port (0: each picks a free one)."""
    return {name: (base + i + 1 if base else 0) for i, name in enumerate((*SERVICES, CONSOLE, RECORDER))
            if name in services}


def console_url(port_offset: int = 0, http_port: int | None = None) -> str:
    """Where a stack's console serves its page (loopback, its port shifted with the mesh's)."""
    from services.console.config import HTTP_PORT

    return f"http://127.0.0.1:{HTTP_PORT + port_offset if http_port is None else http_port}/"


def free_offset(candidates: Sequence[int] = range(100, 20000, 97)) -> int:
    """A port offset whose mesh ports (and metrics ports) are all free on loopback now."""
    from services.console.config import HTTP_PORT

    for off in candidates:
        ports = ([p + off for p in EMBEDDED_PORTS.values()] + [METRICS_BASE_PORT + off + i for i in range(7)]
                 + [HTTP_PORT + off])
        if all(_port_free(p) for p in ports):
            return off
    raise StackError("no free port offset for a private stack")


def _port_free(port: int) -> bool:
    """No socket listens on `port`. SO_REUSEADDR as the services' listeners bind: the connections a stopped
    stack leaves in TIME_WAIT do not keep its successor off the port, a listener does."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def port_holder(port: int) -> str | None:
    """Which process listens on TCP `port` ("pid 123: python -m services.planner.main ..."), where /proc says.

    Linux only; None where it cannot tell (another user's process without root, no /proc).
    """
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(table).read_text().splitlines()[1:]:
                f = line.split()
                if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                    inodes.add(f"socket:[{f[9]}]")
    if not inodes:
        return None
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            if any(os.readlink(fd) in inodes for fd in (proc / "fd").iterdir()):
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
                return f"pid {proc.name}: {cmd[:160]}"
    return None


def realtime_permitted() -> bool:
    """Whether this process may give threads SCHED_FIFO (root, or an rtprio limit above 0)."""
    import resource

    try:
        return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0
    except (AttributeError, ValueError, OSError):
        return False


# Where realtime scheduling is permitted, the two 500 Hz processes get it (their loop threads only):
# on a small machine the other services, the client and Zenoh's threads otherwise preempt them for
# longer than the controller's 10 ms stale-state limit. The sim, standing in for the arm, comes first.
# With SCHED_FIFO a wake-up is precise enough for short spin tails, and short tails matter: long ones
# starve Zenoh's own (normal-priority) threads on a small machine into delivery gaps longer than the
# stale-state limit.
# Zenoh's threads in those two processes get SCHED_FIFO too, below the loops: a burst of other work
# (a snapshot render, a plan) otherwise delays the 500 Hz messages themselves.
# On two or more CPUs the two loops are pinned apart (the sim, at the higher priority, would otherwise
# preempt a controller tick on the same CPU: on the real system it is another computer).
# keep_cpu_awake (an idle-priority spinner on each loop's CPU) is not among them: on a virtual machine
# it makes typical wake-ups faster but brings longer stalls (a vCPU that never idles gets descheduled
# by the host) and stale-state faults. A stack that must work first time does without; pass
# --keep-cpu-awake to try it. Figures: docs/benchmarks.md, "Realtime settings on one machine".
_TWO_CPUS = (os.cpu_count() or 1) >= 2
REALTIME_ARGS = {"sim_robot": ["--rt-priority", "81", "--io-rt-priority", "70", "--spin-us", "50",
                               *(["--cpu-affinity", "0"] if _TWO_CPUS else [])],
                 "rt_controller": ["--rt-priority", "80", "--io-rt-priority", "70", "--spin-tail-us", "100",
                                   *(["--cpu-affinity", "1"] if _TWO_CPUS else [])]}


# The controller's stale-state limit on one machine. Its default, 10 ms, is the real robot's (a Gen3
# that stops sending state is faulted within a tick of that). Here the "robot" is a process sharing the
# CPUs with everything else, and a small virtual machine stalls for longer than 10 ms on its own
# (docs/benchmarks.md, "Realtime settings on one machine"). 50 ms still faults within 25 ticks when the
# sim dies, equal to the sim's own brake timeout; the deployment units keep the 10 ms default.
ONE_MACHINE_ARGS = {"rt_controller": ["--stale-timeout-s", "0.05"]}


_LIBC = ctypes.CDLL(None, use_errno=True)
_PR_SET_PDEATHSIG = 1


def _die_with(parent_pid: int) -> None:
    """In a service's child process, before its exec: SIGTERM when the process that started it dies, even by
    kill -9, so that a stack never outlives its owner (holding its ports, driving the sim). Linux's parent-death
    signal follows the thread that forked; `Stack.start` runs in its owner's main thread."""
    _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:  # the owner died before the prctl took effect
        os._exit(1)


class Stack:
    def __init__(self, *, port_offset: int = 0, metrics_base_port: int = METRICS_BASE_PORT,
                 args: Mapping[str, Sequence[str]] | None = None, log_dir: str | os.PathLike = ".",
                 log_level: str = "info", keys: Keys = KEYS, env: Mapping[str, str] | None = None,
                 realtime: bool = True, console: bool = False, console_port: int | None = None,
                 recorder: bool = True, recordings_dir: str | os.PathLike | None = None):
        """`console`: start the latent console too, on `console_port` (default its own port + the offset;
        0 = a free one, which its log names). `recorder`: the recorder too, writing into `recordings_dir`
        (default `log_dir`/recordings)."""
        self.port_offset, self.keys = port_offset, keys
        self.services = (*SERVICES, *((CONSOLE,) if console else ()), *((RECORDER,) if recorder else ()))
        self.metrics = metrics_ports(metrics_base_port + port_offset if metrics_base_port else 0, self.services)
        rt = REALTIME_ARGS if realtime and realtime_permitted() else {}
        self.args = {name: [*rt.get(name, ()), *ONE_MACHINE_ARGS.get(name, ()), *(args or {}).get(name, ())]
                     for name in self.services}
        if console:
            from services.console.config import HTTP_PORT

            self.console_port = HTTP_PORT + port_offset if console_port is None else console_port
            self.args[CONSOLE] = ["--http-port", str(self.console_port), *self.args[CONSOLE]]
        self.log_dir = Path(log_dir)
        if recorder:
            self.recordings_dir = Path(recordings_dir) if recordings_dir is not None else self.log_dir / "recordings"
            self.args[RECORDER] = ["--directory", str(self.recordings_dir), *self.args[RECORDER]]
        self.log_level = log_level
        self.env = dict(os.environ if env is None else env)
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: dict[str, object] = {}
        self._reported: set[str] = set()

    def endpoint(self, name: str) -> str:
        """The Zenoh endpoint service `name` listens on (what `z_put -e` or `--connect` names)."""
        return ZenohSettings(embedded_port_offset=self.port_offset).endpoints_for(name)[0][0]

    def ports(self) -> dict[int, str]:
        """Every fixed port this stack will bind on loopback, and what for."""
        out = {int(self.endpoint(name).rsplit(":", 1)[1]): f"{name}'s Zenoh endpoint" for name in self.services}
        out.update({port: f"{name}'s metrics" for name, port in self.metrics.items() if port})
        if CONSOLE in self.services and self.console_port:
            out[self.console_port] = "the console's web page"
        return out

    def check_ports(self) -> None:
        """StackError naming the first port that is already taken, what it is for and who holds it."""
        busy = [(port, what) for port, what in self.ports().items() if not _port_free(port)]
        if busy:
            port, what = busy[0]
            holder = port_holder(port)
            others = f" (and {len(busy) - 1} more of its ports)" if len(busy) > 1 else ""
            raise StackError(
                f"port {port} ({what}, port offset {self.port_offset}) is already in use"
                f"{f' by {holder}' if holder else ''}{others}: is a stack already running on this offset? "
                f"Stop it, or start this one with another --port-offset")

    # --- the client side -----------------------------------------------------------------------

    def zenoh(self) -> ZenohSettings:
        """Settings for a client process (CLI, tests, demo) joining this stack's mesh."""
        return ZenohSettings(embedded_port_offset=self.port_offset)

    @contextlib.contextmanager
    def session(self, name: str = "cli") -> Iterator:
        with open_session(ServiceSettings(name=name, zenoh=self.zenoh())) as s:
            yield s

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    # --- life ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start every service; StackError, with nothing started, where one of its ports is taken."""
        self.check_ports()
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env = {k: v for k, v in self.env.items() if not k.startswith(("NOTIFY_", "WATCHDOG_"))}
        env["PYTHONUNBUFFERED"] = "1"
        for name in self.services:
            cmd = [sys.executable, "-m", f"services.{name}.main", "--zenoh-embedded-port-offset",
                   str(self.port_offset), "--metrics-port", str(self.metrics[name]), "--log-level", self.log_level,
                   *self.args[name]]
            log = open(self.log_path(name), "w")
            self._logs[name] = log
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                                start_new_session=True,  # Ctrl-C reaches only `up`, which stops us
                                                preexec_fn=functools.partial(_die_with, os.getpid()))

    def wait_ready(self, session, timeout_s: float = 60.0) -> None:
        """Block until every service's liveliness token is up; StackError if one dies or time runs out."""
        deadline = time.monotonic() + timeout_s
        missing = set(self.services)
        while missing:
            died = self.dead()
            if died:
                raise StackError(self.death_report(died))
            missing -= set(self.dead_optional(report=False))  # a recorder that cannot start stops nothing
            for reply in session.liveliness().get(self.keys.alive_all, timeout=0.5):
                if reply.ok is not None:
                    with contextlib.suppress(Exception):
                        missing.discard(self.keys.service_name(str(reply.ok.key_expr)))
            if missing and time.monotonic() > deadline:
                raise StackError(f"not up within {timeout_s:g} s: {', '.join(sorted(missing))} "
                                 f"(logs in {self.log_dir})")
            if missing:
                time.sleep(0.1)

    def dead(self) -> str | None:
        """The first service whose process has exited, if any (an OPTIONAL one's end is `dead_optional`'s)."""
        for name, p in self.procs.items():
            if p.poll() is not None and name not in OPTIONAL:
                return name
        return None

    def dead_optional(self, report: bool = True) -> list[str]:
        """The OPTIONAL services that have exited (with `report`: each only the first time it is asked)."""
        out = [n for n, p in self.procs.items() if n in OPTIONAL and p.poll() is not None
               and n not in self._reported]
        if report:
            self._reported.update(out)
        return out

    def death_report(self, name: str) -> str:
        code = self.procs[name].returncode
        tail = ""
        with contextlib.suppress(OSError):
            tail = "".join(self.log_path(name).read_text(errors="replace").splitlines(True)[-15:])
        return f"{name} exited with code {code}; last lines of {self.log_path(name)}:\n{tail}"

    def stop(self, timeout_s: float = 10.0) -> dict[str, int | None]:
        """SIGTERM in reverse start order, SIGKILL what is left after `timeout_s`; exit codes by service."""
        for name in reversed(self.services):
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=timeout_s / len(self.services))
        deadline = time.monotonic() + timeout_s
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            if p.poll() is None:
                p.kill()
                p.wait()
        for log in self._logs.values():
            log.close()
        return {name: p.returncode for name, p in self.procs.items()}

    def __enter__(self) -> Stack:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
