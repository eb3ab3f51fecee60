"""Settings of the recorder (layered: defaults -> TOML [recorder] -> CURVVAE_* env -> flags)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from services.runtime.config import ServiceSettings, setting
from services.trials.judge import HOLD_S

from .core import RecorderConfig
from .schemas import DERIVED_CHANNELS, QUERIED_CHANNELS, WIRE_CHANNELS

# The recorder core's configuration is the one source of every default below that it reads (in the
# setting's units); `recorder_config` gives back the core's own values where nothing is set.
CORE = RecorderConfig(directory=Path("runs/recordings"), hold_s=HOLD_S)
_TOPICS = ({c.topic for c in (*WIRE_CHANNELS.values(), *QUERIED_CHANNELS.values(), *DERIVED_CHANNELS.values())}
           - {"/events"})


def _topics(values: tuple[str, ...]) -> str | None:
    bad = [v for v in values if v not in _TOPICS and not v.startswith("/events/")]
    return (f"unknown topic {bad[0]!r}; topics are {', '.join(sorted(_TOPICS))} and /events/<service>"
            if bad else None)


@dataclasses.dataclass(frozen=True)
class RecorderSettings(ServiceSettings):
    """curvvae-recorder: every execution (from a fork/latent to the end of its hold) as one MCAP file, the rest in
    a rolling file; read-only on the network."""

    name: str = setting("recorder", help="service name: liveliness key, event key and metric prefix")
    directory: Path = setting(CORE.directory, help="folder of the recordings (created; must be writable)")
    disk_budget_mb: float = setting(CORE.disk_budget_bytes / 1e6, help="most the folder's .mcap files may take "
                                    "(MB); past it the oldest are deleted and an event says which",
                                    min=1.0, max=1e8)
    exclude: tuple[str, ...] = setting((), help="topics left out of the files, e.g. /robot/effort", check=_topics)
    compression: Literal["zstd", "lz4", "none"] = setting(CORE.compression, help="MCAP chunk compression")
    chunk_kb: int = setting(CORE.chunk_bytes >> 10, help="MCAP chunk size (KiB): at most this much of a file is "
                            "lost when the recorder is killed", min=16, max=65536)
    hold_s: float = setting(CORE.hold_s, help="how long after the motion's end an execution file goes on "
                            "(the hold; the acquisition trials judge after as long)", min=0.0, max=600.0)
    plan_timeout_s: float = setting(CORE.plan_timeout_s, help="a command that has become no trajectory after "
                                    "this long ends its file", min=0.1, max=600.0)
    rolling_s: float = setting(CORE.rolling_s, help="a new rolling file (what happens between executions) "
                               "this often", min=1.0, max=86400.0)
    frames_hz: float = setting(CORE.frames_hz, help="link frames for the 3D view per second, from the robot state "
                               "(0: none)", min=0.0, max=500.0)
    query_timeout_s: float = setting(5.0, help="how long to wait for the model server and the planner when an "
                                     "execution's hold ends", min=0.1, max=120.0)
    live_port: int = setting(0, help="serve the channels live to the Foxglove app over its WebSocket protocol on "
                             "this port (0: off)", min=0, max=65535)
    live_host: str = setting("127.0.0.1", help="address the live view binds to (loopback by default)")

    def recorder_config(self) -> RecorderConfig:
        return dataclasses.replace(CORE, directory=self.directory, disk_budget_bytes=int(self.disk_budget_mb * 1e6),
                                   exclude=tuple(self.exclude), compression=self.compression,
                                   chunk_bytes=self.chunk_kb << 10, hold_s=self.hold_s,
                                   plan_timeout_s=self.plan_timeout_s, rolling_s=self.rolling_s,
                                   frames_hz=self.frames_hz)
