"""Prometheus metrics of the recorder (names curvvae_recorder_<what>_<unit>)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge

from services.runtime.metrics import metric_name


def _n(what: str, unit: str) -> str:
    return metric_name("recorder", what, unit)


class RecorderMetrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry if registry is not None else CollectorRegistry()
        self.messages = Counter(_n("messages", "total"), "Messages written, by topic", ["topic"], registry=r)
        self.bytes = Counter(_n("written", "bytes"), "Message bytes written (before compression)", registry=r)
        self.bad = Counter(_n("bad_messages", "total"), "Samples that did not decode (not written)", registry=r)
        self.seq_gaps = Counter(_n("seq_gaps", "total"), "Messages missing from a stream's sequence numbers",
                                registry=r)
        self.dropped = Counter(_n("dropped", "total"), "Samples dropped because the writer fell behind", registry=r)
        self.files = Counter(_n("files", "total"), "Recording files opened", registry=r)
        self.rotated = Counter(_n("rotated_files", "total"), "Recordings deleted to stay within the disk budget",
                               registry=r)
        self.executions = Counter(_n("executions", "total"), "Execution files closed, by outcome", ["outcome"],
                                  registry=r)
        self.backlog = Gauge(_n("backlog", "messages"), "Samples waiting for the writer", registry=r)
        self.folder = Gauge(_n("folder", "bytes"), "Size of the recordings folder", registry=r)
