"""Run a systemd unit's ExecStart the way systemd would, without systemd (test support).

`load_unit(unitdir, name)` reads a unit with its drop-ins (`curvvae-.service.d/`, the
prefix drop-in every curvvae-*.service gets, then `<name>.d/`), in systemd's order.
`RunningUnit.start()` then builds the process systemd would start:

- a clean environment (PATH, LANG, HOME) plus `Environment=` and `EnvironmentFile=` in
  order (files win over `Environment=`, as in systemd), `%d` / `%n` / `%%` expanded;
- `LoadCredential=` copied into a private credentials directory (`$CREDENTIALS_DIRECTORY`, `%d`);
- a `$NOTIFY_SOCKET` datagram socket this module listens on (every sd_notify message is
  recorded with its arrival time), `WATCHDOG_USEC` from `WatchdogSec=` and `WATCHDOG_PID`;
- `LimitRTPRIO=`, `LimitMEMLOCK=` (as far as this host lets them be raised: the process's
  real limits are read back from /proc), `UMask=`, `CPUAffinity=`;
- `CapabilityBoundingSet=` (empty: no capabilities, via util-linux setpriv) and `NoNewPrivileges=`.

What it cannot do is listed in `NOT_EMULATED` (the user switch, the sandbox, restarts,
ordering); any other key makes `load_unit` fail, so a unit cannot grow a setting that
changes how it runs without this emulation learning it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import resource
import shlex
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Mapping
from pathlib import Path

# What systemd does that this does not (the user switch: this host's Python lives under
# /root, which an unprivileged user cannot read; with an empty capability bounding set the
# process still has no more privileges than that user would, for scheduling included).
NOT_EMULATED = {
    "Unit": {"Description", "Documentation", "After", "Before", "Wants", "Requires", "PartOf",
             "StartLimitIntervalSec", "StartLimitBurst"},
    "Service": {"Restart", "RestartSec", "RestartPreventExitStatus", "TimeoutStartSec", "User", "Group",
                "StateDirectory", "StateDirectoryMode", "WorkingDirectory", "ProtectSystem", "ProtectHome",
                "PrivateTmp", "PrivateDevices", "PrivateMounts", "ProtectKernelTunables", "ProtectKernelModules",
                "ProtectKernelLogs", "ProtectControlGroups", "ProtectClock", "ProtectHostname", "ProtectProc",
                "RestrictNamespaces", "RestrictRealtime", "RestrictSUIDSGID", "LockPersonality", "RemoveIPC",
                "KeyringMode", "SystemCallArchitectures", "SystemCallFilter", "SystemCallErrorNumber",
                "RestrictAddressFamilies", "NotifyAccess"},
    "Install": {"WantedBy", "RequiredBy", "Alias", "Also"},
}
EMULATED = {"Service": {"Type", "ExecStart", "Environment", "EnvironmentFile", "LoadCredential", "WatchdogSec",
                        "TimeoutStopSec", "LimitRTPRIO", "LimitMEMLOCK", "UMask", "CPUAffinity",
                        "CapabilityBoundingSet", "AmbientCapabilities", "NoNewPrivileges"}}
_LIST_KEYS = {"Environment", "EnvironmentFile", "LoadCredential", "After", "Wants", "Requires", "WantedBy"}

_BASE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


@dataclasses.dataclass
class UnitFile:
    name: str
    files: list[Path]
    entries: list[tuple[str, str, str]]  # (section, key, value) in the order systemd applies them

    def values(self, section: str, key: str) -> list[str]:
        """Every assignment of a list-valued key; an empty one resets the list (systemd's rule)."""
        out: list[str] = []
        for s, k, v in self.entries:
            if (s, k) == (section, key):
                out = [] if v == "" else [*out, v]
        return out

    def value(self, section: str, key: str, default: str | None = None) -> str | None:
        found = [v for s, k, v in self.entries if (s, k) == (section, key)]
        return found[-1] if found else default

    def has(self, section: str, key: str) -> bool:
        return any((s, k) == (section, key) for s, k, _ in self.entries)

    def after(self) -> list[str]:
        return [u for v in self.values("Unit", "After") for u in v.split()]


def _parse(path: Path) -> list[tuple[str, str, str]]:
    entries, section, pending = [], None, ""
    for raw in path.read_text().splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        if not sep or section is None:
            raise ValueError(f"{path}: cannot parse {raw!r}")
        entries.append((section, key.strip(), value.strip()))
    return entries


def _dropin_dirs(unitdir: Path, name: str) -> list[Path]:
    stem, dot, suffix = name.rpartition(".")
    parts = stem.split("-")
    prefixes = ["-".join(parts[:i]) + "-" for i in range(1, len(parts))]
    return [unitdir / f"{p}.{suffix}.d" for p in prefixes] + [unitdir / f"{name}.d"]


def load_unit(unitdir: Path, name: str) -> UnitFile:
    """The unit and its drop-ins, checked against what this module knows how to run."""
    files = [unitdir / name]
    dropins: dict[str, Path] = {}
    for d in _dropin_dirs(unitdir, name):  # a more specific directory's file replaces one of the same name
        for f in sorted(d.glob("*.conf")) if d.is_dir() else ():
            dropins[f.name] = f
    files += [dropins[n] for n in sorted(dropins)]
    entries = [e for f in files for e in _parse(f)]
    for section, key, _ in entries:
        if key not in NOT_EMULATED.get(section, set()) | EMULATED.get(section, set()):
            raise ValueError(f"{name}: [{section}] {key}= is neither emulated nor known to be safe to skip")
    return UnitFile(name, files, entries)


def seconds(text: str) -> float:
    """A systemd time span: '5', '5s', '500ms', '1min 30s'."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0}
    total = 0.0
    for number, unit in re.findall(r"([\d.]+)\s*([a-z]*)", text):
        total += float(number) * units[unit or "s"]
    return total


def _limit(text: str) -> int:
    if text == "infinity":
        return resource.RLIM_INFINITY
    m = re.fullmatch(r"(\d+)([KMG]?)", text)
    if not m:
        raise ValueError(f"unsupported limit {text!r}")
    return int(m.group(1)) * {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30}[m.group(2)]


def read_environment_file(path: Path) -> dict[str, str]:
    """systemd EnvironmentFile= syntax: KEY=VALUE lines, # and ; comments, optional quotes."""
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        key, _, value = line.partition("=")
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        out[key.strip()] = value
    return out


class Notifications:
    """The unit's $NOTIFY_SOCKET: records every datagram as (monotonic time, field, value)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str, str]] = []
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"notify-{path.name}")
        self._thread.start()

    def _run(self) -> None:
        while not self._closed:
            try:
                data = self.sock.recv(4096)
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            now = time.monotonic()
            with self._lock:
                for line in data.decode(errors="replace").splitlines():
                    field, _, value = line.partition("=")
                    self.messages.append((now, field, value))

    def times(self, field: str, value: str = "1") -> list[float]:
        with self._lock:
            return [t for t, f, v in self.messages if f == field and v == value]

    def close(self) -> None:
        self._closed = True
        self._thread.join(timeout=2)
        self.sock.close()


@dataclasses.dataclass
class RunningUnit:
    unit: UnitFile
    workdir: Path  # this unit's private directory (credentials, notify socket, log)
    wrap: tuple[str, ...] = ()  # a command prefix, e.g. ("ip", "netns", "exec", "ns1")
    proc: subprocess.Popen | None = None
    notify: Notifications | None = None
    started_at: float = 0.0

    @property
    def name(self) -> str:
        return self.unit.name

    @property
    def log_path(self) -> Path:
        return self.workdir / "journal.log"

    @property
    def credentials_dir(self) -> Path:
        return self.workdir / "credentials"

    @property
    def watchdog_s(self) -> float | None:
        v = self.unit.value("Service", "WatchdogSec")
        return seconds(v) if v else None

    @property
    def stop_timeout_s(self) -> float:
        return seconds(self.unit.value("Service", "TimeoutStopSec", "90s"))

    def _expand(self, text: str) -> str:
        def sub(m: re.Match) -> str:
            spec = m.group(1)
            if spec == "%":
                return "%"
            if spec == "d":
                return str(self.credentials_dir)
            if spec == "n":
                return self.name
            raise ValueError(f"{self.name}: specifier %{spec} is not emulated")
        return re.sub(r"%(.)", sub, text)

    def environment(self) -> dict[str, str]:
        env = {"PATH": _BASE_PATH, "LANG": "C.UTF-8", "HOME": str(self.workdir),
               "CREDENTIALS_DIRECTORY": str(self.credentials_dir)}
        for assignment in self.unit.values("Service", "Environment"):
            for word in shlex.split(self._expand(assignment)):
                key, _, value = word.partition("=")
                env[key] = value
        for spec in self.unit.values("Service", "EnvironmentFile"):
            optional = spec.startswith("-")
            path = Path(self._expand(spec.lstrip("-")))
            if not path.exists():
                if optional:
                    continue
                raise FileNotFoundError(f"{self.name}: EnvironmentFile {path} is missing")
            env.update(read_environment_file(path))
        return env

    def argv(self) -> list[str]:
        (line,) = [self.unit.value("Service", "ExecStart")]
        if line is None or line[:1] in "-@+!:" or "$" in line:
            raise ValueError(f"{self.name}: ExecStart {line!r} uses a form this emulation does not")
        return [self._expand(w) for w in shlex.split(line)]

    def _credentials(self) -> None:
        self.credentials_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        for spec in self.unit.values("Service", "LoadCredential"):
            cred_id, _, source = self._expand(spec).partition(":")
            target = self.credentials_dir / cred_id
            shutil.copyfile(source, target)
            target.chmod(0o400)

    def privilege_prefix(self) -> list[str]:
        """The command prefix that drops what CapabilityBoundingSet= / NoNewPrivileges= drop."""
        if self.unit.value("Service", "CapabilityBoundingSet", None) not in ("", None) or \
                self.unit.value("Service", "AmbientCapabilities", "") != "":
            raise ValueError(f"{self.name}: only an empty capability set is emulated")
        prefix = []
        if self.unit.has("Service", "CapabilityBoundingSet"):
            if shutil.which("setpriv") is None:
                raise RuntimeError("util-linux setpriv is needed to drop capabilities")
            prefix = ["setpriv", "--bounding-set=-all", "--inh-caps=-all"]
            if self.unit.value("Service", "NoNewPrivileges") == "yes":
                prefix.append("--no-new-privs")
        return prefix

    def preexec(self):
        """The child-side setup before exec: resource limits, umask, CPU affinity."""
        limits = []
        for key, which in (("LimitRTPRIO", resource.RLIMIT_RTPRIO), ("LimitMEMLOCK", resource.RLIMIT_MEMLOCK)):
            v = self.unit.value("Service", key)
            if v:
                limits.append((which, _limit(v)))
        umask = self.unit.value("Service", "UMask")
        cpus = self.unit.value("Service", "CPUAffinity")

        def preexec() -> None:  # in the child, before exec: only async-signal-safe-ish work
            for which, value in limits:
                try:
                    resource.setrlimit(which, (value, value))
                except (ValueError, OSError):  # this host refuses to raise the hard limit: keep it
                    hard = resource.getrlimit(which)[1]
                    try:
                        resource.setrlimit(which, (min(value, hard) if hard != resource.RLIM_INFINITY else value,
                                                   hard))
                    except (ValueError, OSError):
                        pass
            if umask:
                os.umask(int(umask, 8))
            if cpus:
                os.sched_setaffinity(0, {int(c) for c in cpus.split()})
        return preexec

    def start(self) -> None:
        if self.unit.value("Service", "Type") != "notify":
            raise ValueError(f"{self.name}: Type={self.unit.value('Service', 'Type')} is not emulated")
        self.workdir.mkdir(parents=True, exist_ok=True)
        self._credentials()
        self.notify = Notifications(self.workdir / "notify")
        env = self.environment()
        env["NOTIFY_SOCKET"] = str(self.notify.path)
        if self.watchdog_s:
            env["WATCHDOG_USEC"] = str(int(self.watchdog_s * 1e6))
        # WATCHDOG_PID is the main process's pid: sh exports its own, then every step execs
        cmd = [*self.wrap, "/bin/sh", "-c", 'WATCHDOG_PID=$$; export WATCHDOG_PID; exec "$@"', "sh",
               *self.privilege_prefix(), *self.argv()]
        if not self.watchdog_s:
            cmd[len(self.wrap) + 2] = 'exec "$@"'
        log = open(self.log_path, "w")
        self.started_at = time.monotonic()
        self.proc = subprocess.Popen(cmd, env=env, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=self.preexec())
        log.close()

    def ready(self) -> bool:
        return bool(self.notify and self.notify.times("READY"))

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, lines: int = 30) -> str:
        with contextlib.suppress(OSError):
            return "".join(self.log_path.read_text(errors="replace").splitlines(True)[-lines:])
        return ""

    def stop(self) -> int | None:
        """SIGTERM, then what systemd does after TimeoutStopSec: SIGKILL. Returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.notify is not None:
            self.notify.close()


def proc_limits(pid: int) -> Mapping[str, str]:
    """/proc/<pid>/limits: {'Max realtime priority': '80', ...} (soft limits)."""
    out = {}
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines()[1:]:
        name, soft = line[:26].strip(), line[26:47].strip()
        out[name] = soft
    return out


def thread_policies(pid: int) -> dict[str, int]:
    """Scheduling policy per thread of `pid` ({thread name + tid: policy}, 1 = SCHED_FIFO)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            stat = (task / "stat").read_text()
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2:].split()
            out[f"{name}/{task.name}"] = int(fields[38])  # field 41 of stat(5): policy
    return out
