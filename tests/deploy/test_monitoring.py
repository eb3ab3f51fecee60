"""Prometheus and Grafana: the shipped scrape config, alert rules and dashboard against the running services.

Scenario: promtool checks the config and the rules and runs the rules' unit tests
(tests/deploy/prometheus/alerts_test.yml). Then Debian's prometheus binary scrapes the
installed units, running as systemd would run them, through the shipped scrape config
with the test's ports in place of the well-known ones; every target must be up, the
controller's loop metrics must be queryable, every rule must evaluate and every
dashboard query must be valid PromQL. Every metric the dashboard and the alerts name
must exist in the /metrics output of the service it belongs to.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from services.runtime.config import load_settings
from tests.services.runtime.helpers import REPO, free_port, wait_until

from .installed import SERVICES, settings_class

PROMETHEUS = REPO / "deploy" / "prometheus"
GRAFANA = REPO / "deploy" / "grafana"
ALERT_TESTS = Path(__file__).parent / "prometheus" / "alerts_test.yml"
JOBS = {f"curvvae-{s.replace('_', '-')}": s for s in SERVICES}  # job name -> service
needs_promtool = pytest.mark.skipif(shutil.which("promtool") is None,
                                    reason="promtool is not installed (sudo apt-get install prometheus; scripts/setup.sh installs it when run as root)")
needs_prometheus = pytest.mark.skipif(shutil.which("prometheus") is None,
                                      reason="prometheus is not installed (sudo apt-get install prometheus; scripts/setup.sh installs it when run as root)")


def _promtool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["promtool", *args], capture_output=True, text=True, timeout=60)


def alert_exprs() -> dict[str, str]:
    """alert name -> expr, read from the rules file (plain `expr:` or a `>-` folded block)."""
    out, lines = {}, (PROMETHEUS / "curvvae-alerts.yml").read_text().splitlines()
    name = None
    for i, line in enumerate(lines):
        if m := re.match(r"\s*- alert: (\w+)", line):
            name = m.group(1)
        elif (m := re.match(r"(\s*)expr: (.*)", line)) and name:
            if m.group(2).strip() == ">-":
                indent, block = len(m.group(1)), []
                for follow in lines[i + 1:]:
                    if len(follow) - len(follow.lstrip()) <= indent:
                        break
                    block.append(follow.strip())
                out[name] = " ".join(block)
            else:
                out[name] = m.group(2).strip()
    return out


def dashboard() -> dict:
    return json.loads((GRAFANA / "dashboards" / "curvvae.json").read_text())


def dashboard_panels() -> list[dict]:
    panels = []
    for p in dashboard()["panels"]:
        panels += [p, *p.get("panels", [])]
    return panels


def dashboard_exprs() -> dict[str, str]:
    """'<panel title> / <refId>' -> expr, with Grafana's $__rate_interval as Prometheus sees it."""
    return {f"{p['title']} / {t['refId']}": t["expr"].replace("$__rate_interval", "15s")
            for p in dashboard_panels() for t in p.get("targets", [])}


# ------------------------------------------------------------------------------ static checks


@needs_promtool
def test_promtool_accepts_the_scrape_config_and_the_alert_rules():
    config = _promtool("check", "config", str(PROMETHEUS / "prometheus.yml"))
    assert config.returncode == 0, config.stdout + config.stderr
    rules = _promtool("check", "rules", str(PROMETHEUS / "curvvae-alerts.yml"))
    assert rules.returncode == 0 and f"SUCCESS: {len(alert_exprs())} rules found" in rules.stdout, rules.stdout


@needs_promtool
def test_every_alert_fires_on_its_condition_and_stays_quiet_otherwise():
    """promtool's rule unit tests: one failing and one healthy series per alert."""
    result = _promtool("test", "rules", str(ALERT_TESTS))
    assert result.returncode == 0, result.stdout + result.stderr
    tested = set(re.findall(r"alertname: (\w+)", ALERT_TESTS.read_text()))
    assert tested == set(alert_exprs()), f"alerts without a unit test: {set(alert_exprs()) - tested}"


def test_the_scrape_config_has_one_job_per_service_on_its_installed_metrics_port(installation):
    config = (PROMETHEUS / "prometheus.yml").read_text()
    jobs = dict(re.findall(r"job_name: (\S+)\n\s+static_configs:\n\s+- targets: \[\"127\.0\.0\.1:(\d+)\"\]", config))
    assert set(jobs) == set(JOBS)
    for job, service in JOBS.items():
        settings = load_settings(settings_class(service), ["--config", str(installation.sysconfdir / f"{service}.toml")],
                                 env={})
        assert int(jobs[job]) == settings.metrics_port, job


def test_grafana_provisioning_wires_the_dashboard_to_the_provisioned_datasource():
    ds = (GRAFANA / "provisioning" / "datasources" / "curvvae.yaml").read_text()
    (uid,) = re.findall(r"^\s+uid: (\S+)$", ds, re.M)
    assert re.search(r"^\s+type: prometheus$", ds, re.M)
    provider = (GRAFANA / "provisioning" / "dashboards" / "curvvae.yaml").read_text()
    assert re.search(r"^\s+type: file$", provider, re.M) and re.search(r"^\s+path: /\S+$", provider, re.M)
    panels = dashboard_panels()
    assert len({p["id"] for p in panels}) == len(panels), "panel ids must be unique"
    for p in panels:
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] == uid and p["targets"], p["title"]
        assert all(t["datasource"]["uid"] == uid and t["expr"] for t in p["targets"]), p["title"]
    titles = " ".join(p["title"].lower() for p in panels)
    for topic in ("loop period", "jitter", "overruns", "tracking error", "model server latency", "planning time",
                  "services up"):
        assert topic in titles, f"the dashboard has no {topic!r} panel"


# ------------------------------------------------------------------------------ against the services


def _names_in(expr: str) -> set[str]:
    return set(re.findall(r"\b(curvvae_[a-z0-9_]+)\b", expr))


def _exposed(text: str) -> dict[str, set[str]]:
    """sample name -> label names, for every metric a /metrics page declares (with or without samples)."""
    suffixes = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_count", "_sum", "_created"),
                "summary": ("_count", "_sum", "_created"), "gauge": ("",), "stateset": ("",), "info": ("_info",)}
    out: dict[str, set[str]] = {}
    for family in text_string_to_metric_families(text):
        for suffix in suffixes.get(family.type, ("",)):
            out.setdefault(family.name + suffix, set())
        for s in family.samples:
            out.setdefault(s.name, set()).update(s.labels)
    return out


def test_every_metric_the_dashboard_and_the_alerts_use_exists_in_its_services_metrics(deployment):
    exposed = {s: _exposed(deployment.scrape(s)) for s in SERVICES}
    exprs = {**{f"alert {k}": v for k, v in alert_exprs().items()},
             **{f"panel {k}": v for k, v in dashboard_exprs().items()}}
    used = set()
    for where, expr in exprs.items():
        for name in _names_in(expr):
            owner = next((s for s in SERVICES if name.startswith(f"curvvae_{s}_")), None)
            assert owner, f"{where}: {name} is named after no service"
            assert name in exposed[owner], f"{where}: {owner} exposes no {name}"
            used.add(name)
            # label matchers on it must name labels it has (when it has samples to tell)
            for selector in re.findall(rf"\b{name}\{{([^}}]*)\}}", expr):
                labels = set(re.findall(r"(\w+)\s*(?:=~|!~|!=|=)", selector))
                if exposed[owner][name]:
                    assert labels <= exposed[owner][name], f"{where}: {name} has no label {labels - exposed[owner][name]}"
    assert len(used) >= 20, sorted(used)


def _query(base: str, expr: str) -> dict:
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        return json.loads(e.read())


def _get(base: str, path: str) -> dict:
    with urllib.request.urlopen(base + path, timeout=10) as r:
        return json.loads(r.read())


@pytest.fixture(scope="module")
def prometheus(lab, tmp_path_factory):
    """Debian's prometheus on the shipped config, scraping the running units twice a second."""
    if shutil.which("prometheus") is None:
        pytest.skip("prometheus is not installed (sudo apt-get install prometheus; scripts/setup.sh installs it when run as root)")
    deployment = lab.running()
    d = tmp_path_factory.mktemp("prometheus")
    config = (PROMETHEUS / "prometheus.yml").read_text()
    for job, service in JOBS.items():  # the test's free ports in place of the well-known ones
        config, n = re.subn(rf"(job_name: {job}\n\s+static_configs:\n\s+- targets: \[\"127\.0\.0\.1:)\d+",
                            rf"\g<1>{deployment.ports.metrics[service]}", config)
        assert n == 1, job
    config = re.sub(r"scrape_interval: \S+", "scrape_interval: 500ms", config)
    config = re.sub(r"scrape_timeout: \S+", "scrape_timeout: 500ms", config)
    config = re.sub(r"evaluation_interval: \S+", "evaluation_interval: 500ms", config)
    config = config.replace("  - curvvae-alerts.yml", f"  - {PROMETHEUS / 'curvvae-alerts.yml'}")
    (d / "prometheus.yml").write_text(config)
    port = free_port()
    proc = subprocess.Popen(["prometheus", f"--config.file={d / 'prometheus.yml'}", f"--storage.tsdb.path={d / 'data'}",
                             f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn"],
                            stdout=subprocess.DEVNULL, stderr=open(d / "prometheus.log", "w"))
    base = f"http://127.0.0.1:{port}"
    try:
        def ready():
            assert proc.poll() is None, (d / "prometheus.log").read_text()
            try:
                with urllib.request.urlopen(base + "/-/ready", timeout=1) as r:
                    return r.status == 200
            except OSError:
                return False
        wait_until(ready, timeout_s=30, poll_s=0.1)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@needs_prometheus
def test_prometheus_scrapes_every_service_and_returns_the_controllers_loop_metrics(prometheus):
    def all_up():
        targets = _get(prometheus, "/api/v1/targets")["data"]["activeTargets"]
        health = {t["labels"]["job"]: t["health"] for t in targets}
        return health if set(health) == set(JOBS) and set(health.values()) == {"up"} else None
    wait_until(all_up, timeout_s=20, poll_s=0.2)

    def loop_p50():
        r = _query(prometheus, "histogram_quantile(0.5, rate(curvvae_rt_controller_loop_period_seconds_bucket[5s]))")
        values = [float(v["value"][1]) for v in r["data"]["result"]]
        return values if values and values[0] == values[0] else None  # NaN until two scrapes exist
    (p50,) = wait_until(loop_p50, timeout_s=20, poll_s=0.5)
    assert 1e-3 < p50 < 10e-3, f"the 500 Hz loop's median period is {p50 * 1e3:.2f} ms"
    ticks = _query(prometheus, "curvvae_rt_controller_ticks_total")["data"]["result"]
    assert ticks and float(ticks[0]["value"][1]) > 0 and ticks[0]["metric"]["job"] == "curvvae-rt-controller"


@needs_prometheus
def test_prometheus_evaluates_every_alert_rule_and_every_dashboard_query(prometheus):
    def evaluated():
        groups = _get(prometheus, "/api/v1/rules")["data"]["groups"]
        rules = {r["name"]: r for g in groups for r in g["rules"]}
        done = rules and all(not r.get("lastEvaluation", "0001").startswith("0001") for r in rules.values())
        return rules if done else None
    rules = wait_until(evaluated, timeout_s=20, poll_s=0.5)
    assert set(rules) == set(alert_exprs())
    assert {n: r["health"] for n, r in rules.items() if r["health"] != "ok"} == {}
    assert rules["CurvvaeServiceDown"]["state"] == "inactive", rules["CurvvaeServiceDown"]["alerts"]
    for where, expr in dashboard_exprs().items():
        r = _query(prometheus, expr)
        assert r["status"] == "success", f"{where}: {r.get('error')}"
