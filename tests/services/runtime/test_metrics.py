"""Prometheus exporter: loopback by default, port 0 reports the real port, clean stop."""

from __future__ import annotations

import urllib.request

import pytest
from prometheus_client import CollectorRegistry, Counter

from services.runtime.metrics import MetricsExporter, metric_name


def scrape(url: str) -> str:
    with urllib.request.urlopen(url, timeout=2) as resp:
        return resp.read().decode()


def test_names_follow_curvvae_service_what_unit():
    assert metric_name("rt_controller", "loop_jitter", "seconds") == "curvvae_rt_controller_loop_jitter_seconds"
    for bad in (("Planner", "x", "seconds"), ("planner", "x-y", "seconds"), ("planner", "x", "")):
        with pytest.raises(ValueError):
            metric_name(*bad)


def test_serves_metrics_on_the_reported_port_and_stops():
    registry = CollectorRegistry()
    exporter = MetricsExporter("demo", registry=registry)
    plans = Counter(exporter.name("plans", "total"), "plans accepted", registry=registry)
    with exporter:
        assert exporter.port and exporter.port > 0 and exporter.host == "127.0.0.1"
        plans.inc(3)
        body = scrape(exporter.url)
        assert "curvvae_demo_plans_total 3.0" in body
        url = exporter.url
    assert exporter.port is None
    with pytest.raises(OSError):
        scrape(url)


def test_default_registry_is_private_and_has_process_metrics():
    a, b = MetricsExporter("a"), MetricsExporter("b")
    assert a.registry is not b.registry
    with a:
        assert "process_cpu_seconds_total" in scrape(a.url) or "python_info" in scrape(a.url)


def test_a_taken_port_fails_to_start():
    with MetricsExporter("a", registry=CollectorRegistry()) as a:
        with pytest.raises(OSError):
            MetricsExporter("b", port=a.port, registry=CollectorRegistry()).start()
