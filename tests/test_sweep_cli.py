"""`curvvae sweep` end to end, in-process, on a tiny budget; bad flags exit 2 with one line and write nothing.

Scenario: a tiny sweep (one beta, one gamma, one seed, 12 batches of the paper's 1000-unit model)
writes its CSV, figure and summary and prints the table and the JSON summary; the same command
again trains nothing; a bigger grid adds only the new rows. Then every kind of bad input.
"""

import argparse
import json

import pytest

from services.system.cli import main
from curvvae.sweep import CSV_NAME, FIGURE_NAME, SUMMARY_NAME
from curvvae.sweep_cli import _config, add_sweep_command

TINY = ["--batches", "12", "--seeds", "1", "--betas", "1e-3", "--gammas", "1e-3", "--lrs", "1e-4",
        "--pca-dims", "0", "3", "--trainer", "sequential", "--workers", "1", "--quiet"]


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def clean_npz(small_demos, tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep_cli") / "clean.npz"
    small_demos.save(path)
    return path


def test_a_tiny_sweep_writes_csv_png_and_summary_and_resumes(clean_npz, tmp_path, capsys):
    out_dir = tmp_path / "sweep"
    code, out, err = _run(capsys, "sweep", "--data", clean_npz, "--out", out_dir, *TINY, "--json")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["trained"] == 4 and summary["skipped"] == 0 and summary["units"] == "paper"
    for family in ("curvvae", "betavae"):
        best = summary[family]["best"]
        assert best["test"]["n"] == 1 and best["test"]["mean"] > 0 and "vs_pca3_percent" in summary[family]
    assert set(summary["pca"]) == {"0", "3"}
    assert "best CurvVAE" in out and "best β-VAE" in out and "PCA 3-D" in out and "paper test" in out
    csv_text = (out_dir / CSV_NAME).read_text()
    assert len(csv_text.strip().splitlines()) == 1 + 4
    assert (out_dir / FIGURE_NAME).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out_dir / SUMMARY_NAME).read_text())["curvvae"] == summary["curvvae"]

    code, out, err = _run(capsys, "sweep", "--data", clean_npz, "--out", out_dir, *TINY, "--json")
    assert code == 0, err
    assert json.loads(out.strip().splitlines()[-1])["trained"] == 0 and "4 already in rows.csv" in out
    assert (out_dir / CSV_NAME).read_text() == csv_text

    code, out, err = _run(capsys, "sweep", "--data", clean_npz, "--out", out_dir, *TINY, "--gammas", "1e-3", "1e-2",
                          "--json")
    assert code == 0, err
    again = json.loads(out.strip().splitlines()[-1])
    assert again["trained"] == 1 and again["skipped"] == 4 and again["curvvae"]["models"] == 2
    assert (out_dir / CSV_NAME).read_text().startswith(csv_text)


def test_the_calibration_picks_a_trainer_and_says_which(clean_npz, tmp_path, capsys):
    argv = [a for a in TINY if a not in ("sequential", "--trainer", "--quiet")]
    code, out, err = _run(capsys, "sweep", "--data", clean_npz, "--out", tmp_path / "s", *argv, "--json")
    assert code == 0, err
    cal = json.loads(out.strip().splitlines()[-1])["calibration"]
    assert cal["chosen"] in ("ensemble", "sequential")
    assert cal["sequential_ms_per_model_batch"] > 0 and cal["ensemble_ms_per_model_batch"] > 0
    assert f"trainer {cal['chosen']} (calibration" in out


def _parse(*argv):
    p = argparse.ArgumentParser()
    add_sweep_command(p.add_subparsers(dest="command"))
    return p.parse_args(["sweep", "--data", "x.npz", *argv])


def test_paper_sets_the_full_budget_and_flags_override_it():
    cfg = _config(_parse("--paper"))
    assert (cfg.batches, cfg.seeds, cfg.lrs, len(cfg.betas), len(cfg.gammas)) == (24000, 10, (1e-5, 5e-5, 1e-4), 12, 16)
    cfg = _config(_parse("--paper", "--seeds", "3", "--betas"))
    assert (cfg.batches, cfg.seeds, cfg.betas) == (24000, 3, ())
    default = _config(_parse())
    assert default.batches < 24000 and default.device == "auto"


@pytest.mark.parametrize("flags, message", [
    (["--batches", "0"], "batches must be >= 1"),
    (["--seeds", "0"], "seeds must be >= 1"),
    (["--gammas", "0"], "gammas must be finite and > 0"),
    (["--betas=-1e-3"], "betas must be finite and >= 0"),
    (["--lrs", "-1"], "learning rates must be > 0"),
    (["--pca-dims", "9"], "PCA dims must be in 0..7"),
    (["--betas", "--gammas", "--pca-dims"], "nothing to sweep"),
    (["--train-points", "99999"], "train_points must be in"),
])
def test_bad_values_exit_2_with_the_reason_and_write_nothing(clean_npz, tmp_path, capsys, flags, message):
    out_dir = tmp_path / "never"
    code, out, err = _run(capsys, "sweep", "--data", clean_npz, "--out", out_dir, "--quiet", *flags)
    assert code == 2 and err.startswith("error: ") and message in err and "Traceback" not in err
    assert not out_dir.exists()


def test_missing_data_and_a_missing_gpu_exit_2(clean_npz, tmp_path, capsys):
    code, _, err = _run(capsys, "sweep", "--data", tmp_path / "nope.npz", "--out", tmp_path / "o")
    assert code == 2 and err.startswith("error: ")
    import torch

    if not torch.cuda.is_available():
        code, _, err = _run(capsys, "sweep", "--data", clean_npz, "--out", tmp_path / "o", "--device", "cuda")
        assert code == 2 and "torch sees no CUDA device" in err
    assert not (tmp_path / "o").exists()


def test_a_folder_with_other_settings_is_refused(clean_npz, tmp_path, capsys):
    assert _run(capsys, "sweep", "--data", clean_npz, "--out", tmp_path, *TINY, "--betas", "--gammas")[0] == 0
    code, _, err = _run(capsys, "sweep", "--data", clean_npz, "--out", tmp_path, *TINY, "--units", "project")
    assert code == 2 and "other settings" in err and "units" in err


@pytest.mark.parametrize("flags", [["--units", "metres"], ["--batches", "many"], ["--trainer", "gpu"]])
def test_malformed_flags_are_argparse_errors_with_exit_2(clean_npz, tmp_path, capsys, flags):
    with pytest.raises(SystemExit) as e:
        main(["sweep", "--data", str(clean_npz), "--out", str(tmp_path / "x"), *flags])
    assert e.value.code == 2 and "invalid" in capsys.readouterr().err


def test_ctrl_c_stops_the_workers_at_once_keeps_finished_rows_and_the_rerun_resumes(clean_npz, tmp_path):
    """Scenario: a sweep on two worker processes gets SIGINT while its first models train."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    out_dir = tmp_path / "sweep"
    argv = [str(Path(sys.executable).with_name("curvvae")), "sweep", "--data", str(clean_npz), "--out", str(out_dir),
            "--batches", "40000", "--seeds", "1", "--betas", "1e-3", "1e-2", "--gammas", "--lrs", "1e-4",
            "--pca-dims", "3", "--trainer", "sequential", "--workers", "2", "--quiet"]
    # SIGINT as a terminal's Ctrl-C finds it: a test run started in the background (`pytest &` in a script)
    # inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not (out_dir / CSV_NAME).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)  # the CSV comes after the pool is up: the workers are training (tens of seconds per model)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30)
        stopped_in = time.monotonic() - t0
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err, err
    assert stopped_in < 3.0  # it did not wait for the running models to finish
    rows = (out_dir / CSV_NAME).read_text().strip().splitlines()
    assert rows[0].startswith("family,") and all(r.count(",") == rows[0].count(",") for r in rows)
    done_before = len(rows) - 1
    assert done_before < 3
    rerun = subprocess.run([*argv[:argv.index("--batches") + 1], "20", *argv[argv.index("--batches") + 2:],
                            "--workers", "1", "--json"], capture_output=True, text=True, timeout=120)
    # --batches 20 makes other rows (the batch count is part of a row's key); the PCA row is reused
    assert rerun.returncode == 0, rerun.stderr
    assert json.loads(rerun.stdout.strip().splitlines()[-1])["skipped"] == 1
