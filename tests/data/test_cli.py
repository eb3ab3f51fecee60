import argparse
import json

from curvvae.data.cli import add_data_commands


def _run(argv):
    parser = argparse.ArgumentParser()
    add_data_commands(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def test_synth_then_clean_prints_funnel_and_json_summary(tmp_path, capsys):
    assert _run(["data", "synth", str(tmp_path / "raw"), "--subjects", "4", "--seed", "3"]) == 0
    out = tmp_path / "clean.npz"
    assert _run(["data", "clean", str(tmp_path / "raw"), "-o", str(out), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert any("recordings \u2192" in ln and ln.endswith("attempts") for ln in lines)
    assert any(ln.startswith("against truth.json: precision") for ln in lines)
    summary = json.loads(lines[-1])
    assert summary["output"] == str(out) and out.is_file()
    assert summary["counts"]["recordings"] > 0 and summary["precision"] >= 0.9


def test_data_errors_exit_2_with_a_one_line_message(tmp_path, capsys):
    assert _run(["data", "clean", str(tmp_path), "-o", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert not (tmp_path / "x.npz").exists()
