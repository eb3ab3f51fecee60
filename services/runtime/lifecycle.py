"""The life of a service process: start, run until asked to stop, always clean up.

    def main(argv=None) -> int:
        return run_service(_run, argv)

    def _run(argv) -> int:
        settings = load_settings(PlannerSettings, argv)
        with Service(settings) as svc:          # session, liveliness, metrics, signals
            adapter = PlannerAdapter(svc.session, svc.events, ...)
            svc.ready()                          # READY=1 once wiring is done
            while not svc.wait(0.5):             # True once SIGTERM/SIGINT arrived
                ...
        return 0

`Service` installs SIGTERM/SIGINT handlers that only set a stop flag (a second
signal interrupts with KeyboardInterrupt), opens the Zenoh session, declares
`curvvae/alive/<service>` once ready (wiring done) until it stops, and talks to systemd (READY, WATCHDOG,
STOPPING) when `$NOTIFY_SOCKET` is set. Leaving the `with` block always undeclares
the token and closes the session, whatever happened inside.

`run_service` turns start-up failures into one clear line on stderr and a non-zero
exit code; config errors never print a traceback.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import types
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from prometheus_client import CollectorRegistry

from curvvae_proto.keys import KEYS, Keys

from .config import ConfigError, ServiceSettings, settings_as_dict
from .events import EventLog
from .metrics import MetricsExporter
from .session import StartupError, open_session
from .systemd import Notifier, Watchdog

__all__ = ["EXIT_CONFIG", "EXIT_STARTUP", "Service", "configure_logging", "run_service"]

log = logging.getLogger(__name__)

EXIT_STARTUP = 1  # could not start (port in use, no router, crash)
EXIT_CONFIG = 2  # bad settings; same code argparse uses for bad flags
EXIT_INTERRUPTED = 130  # forced by a second signal


def configure_logging(level: str, env: Mapping[str, str] | None = None) -> None:
    """Log to stderr at `level`; without timestamps under journald (it adds its own).

    Leaves an already configured root logger (pytest, an embedding app) alone
    apart from the level.
    """
    env = os.environ if env is None else env
    root = logging.getLogger()
    if not root.handlers:
        fmt = "%(levelname)s %(name)s: %(message)s"
        if "JOURNAL_STREAM" not in env:
            fmt = "%(asctime)s " + fmt
        logging.basicConfig(format=fmt, stream=sys.stderr)
    root.setLevel(level.upper())


class Service:
    """Context manager holding a running service's session, token, events and metrics."""

    def __init__(
        self,
        settings: ServiceSettings,
        *,
        healthy: Callable[[], bool] | None = None,
        registry: CollectorRegistry | None = None,
        env: Mapping[str, str] | None = None,
        handle_signals: bool = True,
        keys: Keys = KEYS,
    ) -> None:
        """`healthy` gates the systemd watchdog ping; `registry` and `keys` are injectable."""
        self.settings = settings
        self.keys = keys
        self.name = settings.name
        self.stopping = threading.Event()
        self.notifier = Notifier(env)
        self.metrics = MetricsExporter(
            settings.name, host=settings.metrics_host, port=settings.metrics_port,
            registry=registry,
        )
        self._healthy = healthy
        self._handle_signals = handle_signals
        self._stack = contextlib.ExitStack()
        self._old_handlers: dict[int, Any] = {}
        self._ready = False
        self._session: Any = None
        self._events: EventLog | None = None

    # -- what the main uses ---------------------------------------------------------

    @property
    def session(self) -> Any:
        """The open `zenoh.Session` (only inside the `with` block)."""
        if self._session is None:
            raise RuntimeError("Service.session is only available inside `with Service(...)`")
        return self._session

    @property
    def events(self) -> EventLog:
        if self._events is None:
            raise RuntimeError("Service.events is only available inside `with Service(...)`")
        return self._events

    def ready(self, status: str = "") -> None:
        """Wiring is done: declare the liveliness token, tell systemd and the log. Idempotent.

        The token comes only now, so a peer that sees `curvvae/alive/<service>` can rely on
        the service's subscribers and queryables being declared.
        """
        if not self._ready:
            self._ready = True
            if self._session is not None:
                token = self._session.liveliness().declare_token(self.keys.alive(self.name))
                self._stack.callback(_quietly, token.undeclare)
            self.notifier.ready(status)
            log.info("%s ready", self.name)

    def should_run(self) -> bool:
        """False once a stop was requested. Marks the service ready on first call."""
        self.ready()
        return not self.stopping.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block up to `timeout` s; True when a stop was requested (like Event.wait).

        Marks the service ready on first call: entering the run loop means wiring is done.
        """
        self.ready()
        return self.stopping.wait(timeout)

    def request_stop(self, reason: str = "requested") -> None:
        if not self.stopping.is_set():
            log.info("%s stopping: %s", self.name, reason)
        self.stopping.set()

    # -- enter / exit ----------------------------------------------------------------

    def __enter__(self) -> Service:
        configure_logging(self.settings.log_level)
        log.info("%s starting with %s", self.name, settings_as_dict(self.settings))
        try:
            self._install_signals()
            if self.settings.metrics_enabled:
                try:
                    self.metrics.start()
                except OSError as exc:
                    raise StartupError(
                        f"cannot serve metrics on {self.settings.metrics_host}:"
                        f"{self.settings.metrics_port}: {exc.strerror or exc}"
                    ) from None
                self._stack.callback(self.metrics.stop)
            self._session = self._stack.enter_context(open_session(self.settings))
            self._events = EventLog(self._session, self.name, keys=self.keys)
            self._stack.callback(self._events.close)
            interval = self.notifier.watchdog_interval_s
            if self.settings.watchdog and interval:
                watchdog = Watchdog(self.notifier, interval, self._healthy).start()
                self._stack.callback(watchdog.stop)
        except BaseException:
            self._close()
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        self._close()

    def _close(self) -> None:
        self.stopping.set()
        self.notifier.stopping()
        try:
            self._stack.close()  # watchdog, events, token, session, metrics: reverse order
        finally:
            self._session = None
            self._events = None
            self._restore_signals()
            self.notifier.close()
            log.info("%s stopped", self.name)

    def _install_signals(self) -> None:
        if not self._handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old_handlers[sig] = signal.signal(sig, self._on_signal)

    def _restore_signals(self) -> None:
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
        self._old_handlers.clear()

    def _on_signal(self, signum: int, frame: types.FrameType | None) -> None:
        if self.stopping.is_set():
            raise KeyboardInterrupt  # second signal: stop waiting for a clean drain
        self.request_stop(signal.Signals(signum).name)


def _quietly(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception as exc:  # e.g. the session is already gone
        log.debug("cleanup step failed: %s", exc)


def run_service(
    main_fn: Callable[[Sequence[str] | None], int | None],
    argv: Sequence[str] | None = None,
    *,
    prog: str | None = None,
) -> int:
    """Run `main_fn(argv)` and map how it ended to an exit code (use as `return run_service(...)`).

    0 on a clean return (e.g. after SIGTERM), 2 on ConfigError, 1 on StartupError or
    any other exception (traceback only for the unexpected), 130 on a forced stop.
    """
    prog = prog or Path(sys.argv[0]).name
    try:
        rc = main_fn(argv)
        return 0 if rc is None else int(rc)
    except ConfigError as exc:
        print(f"{prog}: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except StartupError as exc:
        print(f"{prog}: start-up failed: {exc}", file=sys.stderr)
        return EXIT_STARTUP
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        log.exception("%s crashed", prog)
        print(f"{prog}: crashed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_STARTUP
