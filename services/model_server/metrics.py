"""Prometheus metrics of the model server (names curvvae_model_server_<what>_<unit>)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

# Request latency inside the server, decode included: tens of microseconds to a few milliseconds
# (a latent search that misses the cache: tens to hundreds of milliseconds).
LATENCY_BUCKETS_S = (25e-6, 50e-6, 75e-6, 100e-6, 150e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 50e-3, 0.25, 1.0)


class ModelServerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.requests = Counter("curvvae_model_server_requests", "Queries answered, by endpoint and outcome",
                                ["endpoint", "outcome"], registry=r)
        self.latency = Histogram("curvvae_model_server_request_seconds", "Time from query to reply, by endpoint",
                                 ["endpoint"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.trajectories = Counter("curvvae_model_server_trajectories", "Trajectories decoded", registry=r)
        self.flagged = Counter("curvvae_model_server_flagged_latents",
                               "Latents answered with a warning flag, by flag", ["flag"], registry=r)
        self.search_targets = Counter("curvvae_model_server_latent_search_targets",
                                      "Target tilts searched, by outcome (reached, unreachable)", ["outcome"],
                                      registry=r)
        self.models = Gauge("curvvae_model_server_models", "Models being served", registry=r)
        self.reloads = Counter("curvvae_model_server_reloads", "Artifact (re)loads, by outcome", ["outcome"],
                               registry=r)
