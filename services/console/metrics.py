"""Prometheus metrics of the console (names curvvae_console_<what>_<unit>)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

# a preview: two loopback queries (model server, planner's dry run) of a few to tens of ms; a map: seconds
LATENCY_BUCKETS_S = (1e-3, 2.5e-3, 5e-3, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class ConsoleMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.requests = Counter("curvvae_console_http_requests", "HTTP requests answered, by route and status",
                                ["route", "status"], registry=r)
        self.latency = Histogram("curvvae_console_http_request_seconds", "Time to answer an HTTP request, by route",
                                 ["route"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.query = Histogram("curvvae_console_query_seconds", "Round trip of a Zenoh query, by service asked",
                               ["service"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.executions = Counter("curvvae_console_executions", "Execute requests, by outcome (sent, refused, "
                                  "done, failed)", ["outcome"], registry=r)
        self.holds = Counter("curvvae_console_holds", "Hold requests put on the controller", registry=r)
        self.watchers = Gauge("curvvae_console_watchers", "Pages connected to the live watch", registry=r)
        self.pushed = Counter("curvvae_console_watch_messages", "Watch messages pushed to pages, by type",
                              ["type"], registry=r)
        self.snapshot_errors = Counter("curvvae_console_snapshot_errors", "Snapshot polls that got no image",
                                       registry=r)
        self.bad_messages = Counter("curvvae_console_bad_messages", "Undecodable input messages, by key", ["key"],
                                    registry=r)
