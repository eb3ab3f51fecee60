"""The README's two commands stay true: they name scripts that exist, CI runs the test one verbatim,
the learning pipeline runs end to end (here on a small budget); the main job itself, `curvvae demo`,
is run by tests/services/system/test_demo.py."""

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Two commands on a fresh machine\s+```bash\n(.*?)```", text, re.S)
    assert block, "README must have a 'Two commands on a fresh machine' bash block"
    return [line.split("#")[0].strip() for line in block.group(1).strip().splitlines()]


def test_readme_has_a_setup_plus_main_job_and_a_setup_plus_tests_command():
    main_job, tests = _readme_commands()
    assert main_job.startswith("bash scripts/setup.sh && ") and "curvvae demo" in main_job
    assert tests.startswith("bash scripts/setup.sh && ") and "pytest" in tests
    assert (ROOT / "scripts/setup.sh").is_file()


def test_setup_installs_every_program_a_test_skips_without():
    """A fresh machine's test run skips nothing: each program a test looks up (`shutil.which`, the browser's
    paths) is one scripts/setup.sh installs as root. `curvvae` is the project's own; `systemctl` has a stand-in."""
    setup = (ROOT / "scripts/setup.sh").read_text()
    declared = set(re.findall(r"\[([\w-]+)\]=[\w-]+", setup))
    looked_up = set()
    for path in (ROOT / "tests").rglob("*.py"):
        looked_up |= set(re.findall(r'shutil\.which\("([\w-]+)"', path.read_text()))
    from tests.services.console.browser import CHROMEDRIVER, CHROMIUM
    looked_up |= {CHROMIUM.name, CHROMEDRIVER.name}
    assert looked_up - {"curvvae", "systemctl"} <= declared, sorted(looked_up - declared)


def test_ci_runs_exactly_the_readme_test_command():
    _, tests = _readme_commands()
    ci = (ROOT / ".ci/run").read_text()
    assert tests in ci.splitlines()


def test_the_learning_pipeline_runs_end_to_end_on_a_small_budget(tmp_path):
    out = tmp_path / "run"
    script = Path(sys.executable).with_name("curvvae")
    proc = subprocess.run([str(script), "pipeline", "--out", str(out), "--subjects", "3", "--batches", "40",
                           "--quiet", "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(summary["models"]) == {"curvvae", "betavae", "pca"}
    assert 0 < summary["precision"] <= 1 and 0 < summary["recall"] <= 1  # >= 0.95 on the full set: tests/data
    for family, m in summary["models"].items():
        assert m["test_rmse"] > 0
        assert (Path(m["artifact"]) / "model.safetensors").is_file()
    assert (out / "summary.png").stat().st_size > 10_000
    assert "attempts" in proc.stdout and "test RMSE" in proc.stdout


def _zenoh_tool_lines() -> list[tuple[str, str]]:
    """Every z_put / z_sub command in the README and the docs: (file, line)."""
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "services").glob("*/README.md"))]
    return [(f.name, line) for f in files for line in f.read_text().splitlines()
            if re.search(r"\bz_(put|sub)\s+-", line)]


def test_every_documented_zenoh_tool_command_reaches_the_service_it_talks_to():
    """The one-machine stack has no router and no scouting: a z_put / z_sub must connect (-e) to the
    service that owns its key, on that service's embedded port, or name a client config (-c)."""
    from services.runtime.config import EMBEDDED_PORTS

    lines = _zenoh_tool_lines()
    assert any("fork/latent" in line for _, line in lines)
    for name, line in lines:
        if re.search(r"\s-c\s", line):
            continue
        endpoint = re.search(r"-e\s+tcp/127\.0\.0\.1:(\d+)", line)
        assert endpoint, f"{name}: {line.strip()!r} names no endpoint: a default Zenoh client finds nothing"
        key = re.search(r"-k\s+'?([^\s'`]+)", line).group(1)
        service = "planner" if key in ("fork/latent", "fork/baseline") else key.removeprefix("curvvae/events/")
        assert int(endpoint.group(1)) == EMBEDDED_PORTS[service], f"{name}: {line.strip()!r}: {key} is {service}'s"
