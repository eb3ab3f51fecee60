"""The `curvvae` command end to end, in-process; user errors exit 2 with one line and write nothing.

Scenario: synthesise a small raw set, clean it, train PCA and a tiny CurvVAE, evaluate
both, each step with --json; then every kind of bad input, each leaving the folder as it was.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from services.system.cli import main
from curvvae.data.demos import FORK_POSE_KINDS

TINY = ["--hidden", "32", "--batches", "50", "--batch-size", "32", "--quiet"]


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _last_json(out):
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def clean_npz(small_demos, workdir):
    path = workdir / "clean.npz"
    small_demos.save(path)
    return path


def test_synth_clean_train_evaluate_end_to_end(tmp_path, capsys):
    code, out, _ = _run(capsys, "data", "synth", tmp_path / "raw", "--subjects", "4", "--seed", "7", "--json")
    assert code == 0 and _last_json(out)["recordings"] > 0
    npz = tmp_path / "clean.npz"
    code, out, _ = _run(capsys, "data", "clean", tmp_path / "raw", "-o", npz, "--json")
    assert code == 0 and _last_json(out)["output"] == str(npz)
    for family in ("pca", "curvvae"):
        art = tmp_path / family
        code, out, err = _run(capsys, "train", "--data", npz, "--model", family, "-o", art, "--json", *TINY)
        assert code == 0, err
        summary = _last_json(out)
        assert summary["artifact"] == str(art) and summary["family"] == family and summary["setting"] == "trajectory"
        assert summary["train_rmse"] > 0 and (art / "model.json").is_file()
        assert err == ""  # --quiet: no progress bar
        code, out, err = _run(capsys, "evaluate", art, "--data", npz, "--json")
        assert code == 0, err
        ev = _last_json(out)
        assert ev["same_data"] and ev["train_rmse"] == pytest.approx(summary["train_rmse"], rel=1e-6)
        split = json.loads((art / "model.json").read_text())["split"]
        assert (ev["n_train"], ev["n_test"]) == (len(split["train"]), len(split["test"]))


def test_pose_setting_and_progress_bar(clean_npz, tmp_path, capsys):
    code, out, err = _run(capsys, "train", "--data", clean_npz, "--model", "betavae", "--setting", "pose",
                          "--hidden", "32", "--batches", "20", "--batch-size", "16", "-o", tmp_path / "b")
    assert code == 0 and "train RMSE" in out and "20/20" in err


def test_evaluate_on_other_data_treats_all_of_it_as_test(clean_npz, make_demos, tmp_path, capsys):
    assert _run(capsys, "train", "--data", clean_npz, "--model", "pca", "-o", tmp_path / "p")[0] == 0
    other = tmp_path / "other.npz"
    make_demos(FORK_POSE_KINDS, n=5, T=64).save(other)
    code, out, _ = _run(capsys, "evaluate", tmp_path / "p", "--data", other, "--json")
    assert code == 0 and "not the data the model was trained on" in out
    assert _last_json(out)["same_data"] is False and _last_json(out)["n_test"] == 5


def _assert_user_error(code, out, err, *words):
    assert code == 2
    assert err.startswith("error: ") and "Traceback" not in err, err
    for w in words:
        assert w in err, err


def _listing(folder: Path):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def test_missing_data_file(tmp_path, capsys):
    _assert_user_error(*_run(capsys, "train", "--data", tmp_path / "none.npz", "--model", "pca",
                             "-o", tmp_path / "a"), "no such file")
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("command", [["evaluate", "ARTIFACT"], ["train", "--model", "pca", "-o", "OUT"],
                                     ["analyse", "latents", "ARTIFACT"], ["sweep", "--out", "OUT"]])
def test_a_folder_given_as_data_is_named_a_folder_with_what_is_expected(tmp_path, capsys, command):
    raw = tmp_path / "raw"
    raw.mkdir()
    fill = {"ARTIFACT": DEFAULT_MODELS / "pca", "OUT": tmp_path / "a"}
    _assert_user_error(*_run(capsys, *[fill.get(a, a) for a in command], "--data", raw),
                       f"{raw}: is a folder; expected a cleaned demonstration set (.npz)",
                       f"`curvvae data clean {raw} -o clean.npz`")
    assert _listing(tmp_path) == ["raw"]


def test_cleaning_into_a_folder_that_does_not_exist_is_refused_before_any_work(tmp_path, capsys):
    _assert_user_error(*_run(capsys, "data", "clean", tmp_path, "-o", tmp_path / "missing" / "clean.npz"),
                       "the output folder", "does not exist; create it first")
    assert _listing(tmp_path) == []


def test_data_file_that_is_not_an_npz(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_text("hello")
    _assert_user_error(*_run(capsys, "train", "--data", bad, "--model", "pca", "-o", tmp_path / "a"),
                       str(bad), "not an .npz demonstration set")
    assert _listing(tmp_path) == ["bad.npz"]


@pytest.mark.parametrize("args,words", [
    (["--model", "betavae", "--gamma", "0.1"], ["gamma must be 0"]),
    (["--model", "curvvae", "--latent-dim", "0"], ["latent_dim must be >= 1"]),
    (["--model", "curvvae", "--batches", "0"], ["batches must be >= 1"]),
    (["--model", "pca", "--setting", "pose", "--train-points", "0"], ["train_points"]),
])
def test_bad_model_settings_exit_2_and_write_nothing(clean_npz, tmp_path, capsys, args, words):
    _assert_user_error(*_run(capsys, "train", "--data", clean_npz, "-o", tmp_path / "a", *TINY, *args), *words)
    assert _listing(tmp_path) == []


def test_evaluate_on_a_corrupted_artifact(clean_npz, tmp_path, capsys):
    assert _run(capsys, "train", "--data", clean_npz, "--model", "pca", "-o", tmp_path / "a")[0] == 0
    w = tmp_path / "a" / "model.safetensors"
    w.write_bytes(w.read_bytes()[:-8])
    before = _listing(tmp_path)
    _assert_user_error(*_run(capsys, "evaluate", tmp_path / "a", "--data", clean_npz, "--json"), "checksum")
    assert _listing(tmp_path) == before


def test_training_into_a_folder_that_is_not_an_artifact_is_refused(clean_npz, tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    _assert_user_error(*_run(capsys, "train", "--data", clean_npz, "--model", "pca", "-o", tmp_path),
                       "not an artifact folder")
    assert _listing(tmp_path) == ["keep.txt"]


@pytest.mark.parametrize("hidden", ["abc", "0", "32,-1"])
def test_bad_hidden_widths_are_a_usage_error(clean_npz, tmp_path, capsys, hidden):
    with pytest.raises(SystemExit) as info:
        main(["train", "--data", str(clean_npz), "--model", "curvvae", "--hidden", hidden, "-o", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "error: " in err and "hidden widths" in err and "Traceback" not in err
    assert _listing(tmp_path) == []


def test_installed_console_script_prints_help():
    exe = Path(sys.executable).with_name("curvvae")
    if not exe.exists():
        exe = shutil.which("curvvae")
    assert exe, "the curvvae console script is not installed in this environment"
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "train" in r.stdout and "evaluate" in r.stdout and r.stderr == ""


# --- plot latents, analyse latents, latent-search (on the shipped artifacts)

DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "curvvae" / "default_models"


def test_plot_latents_writes_a_png_with_one_panel_per_latent(tmp_path, capsys):
    png = tmp_path / "fig5.png"
    code, out, err = _run(capsys, "plot", "latents", DEFAULT_MODELS / "curvvae", "--out", png, "--range", "2",
                          "--json")
    assert code == 0, err
    summary = _last_json(out)
    assert summary["figure"] == str(png) and len(summary["rotations"]) == 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


@pytest.mark.parametrize("args, words", [
    (["--range", "0"], ["latent range: expected a positive number"]),
    (["--steps", "1"], ["steps: expected 2..15"]),
    (["--delta", "-1"], ["delta"]),
])
def test_plot_latents_refuses_bad_settings_and_writes_nothing(tmp_path, capsys, args, words):
    _assert_user_error(*_run(capsys, "plot", "latents", DEFAULT_MODELS / "pca", "--out", tmp_path / "f.png", *args),
                       *words)
    assert _listing(tmp_path) == []


def test_plot_tilts_writes_the_coverage_figure_and_each_tilts_distance(tmp_path, capsys):
    png = tmp_path / "tilts.png"
    code, out, err = _run(capsys, "plot", "tilts", DEFAULT_MODELS / "pca", "--out", png, "--tilts", "30", "45",
                          "--bound", "3", "--json")
    assert code == 0, err
    found = _last_json(out)["tilts"]["pca"]
    assert [r["target_tilt_deg"] for r in found] == [30.0, 45.0] and all(r["reached"] for r in found)
    assert found[0]["mahalanobis"] < found[1]["mahalanobis"]
    assert f"{found[1]['mahalanobis']:.2f}" in out and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_tilts_refuses_a_bad_box_and_writes_nothing(tmp_path, capsys):
    _assert_user_error(*_run(capsys, "plot", "tilts", DEFAULT_MODELS / "pca", "--out", tmp_path / "t.png",
                             "--bound", "0"), "bound")
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("figure", [["latents", DEFAULT_MODELS / "pca"], ["tilts", DEFAULT_MODELS / "pca"]])
def test_a_figure_for_a_folder_that_does_not_exist_is_refused_before_any_work(tmp_path, capsys, figure):
    missing = tmp_path / "missing" / "dir"
    _assert_user_error(*_run(capsys, "plot", *figure, "--out", missing / "f.png"),
                       f"{missing / 'f.png'}: the output folder {missing} does not exist; create it first "
                       f"(mkdir -p {missing})")
    _assert_user_error(*_run(capsys, "plot", *figure, "--out", tmp_path),
                       f"{tmp_path}: is a folder; give the file to write in it")
    assert _listing(tmp_path) == []


def test_analyse_motions_compares_models_against_the_first(capsys):
    code, out, err = _run(capsys, "analyse", "motions", DEFAULT_MODELS / "banana-authors", DEFAULT_MODELS / "pca",
                          "--samples", "50", "--json")
    assert code == 0, err
    stats = _last_json(out)["stats"]
    a, b = (stats[str(DEFAULT_MODELS / n)] for n in ("banana-authors", "pca"))
    assert set(a) >= {"span_x_mm", "start_tilt_deg", "rotation_deg"} and a["span_z_mm"]["p5"] <= a["span_z_mm"]["p50"]
    ratio = f"{b['span_y_mm']['p50'] / a['span_y_mm']['p50']:.2f}"
    assert any(line.split()[0] == "span_y_mm" and ratio in line for line in out.splitlines())
    _assert_user_error(*_run(capsys, "analyse", "motions", DEFAULT_MODELS / "pca", "--samples", "0"), "samples")


def test_analyse_fork_reports_the_centre_line_the_tines_and_the_authors_angle(capsys):
    code, out, err = _run(capsys, "analyse", "fork", DEFAULT_MODELS / "banana-authors", "--json")
    assert code == 0, err
    ev = _last_json(out)
    # the tines are bent off the centre line, so they sit further from vertical
    assert ev["centre_line_deg"][1] < ev["tine_tilt_deg"][1] and "the authors' start angle" in out


def test_analyse_latents_prints_rotations_and_the_correlation_table_side_by_side(clean_npz, capsys):
    arts = [DEFAULT_MODELS / m for m in ("curvvae", "betavae", "pca")]
    code, out, err = _run(capsys, "analyse", "latents", *arts, "--data", clean_npz, "--json")
    assert code == 0, err
    assert "correlation (Pearson r)" in out and "R²" in out and "z (vertical)" in out
    summary = _last_json(out)
    assert [m["family"] for m in summary["models"]] == ["curvvae", "betavae", "pca"]
    for m in summary["models"]:
        assert len(m["rotations"]) == 3 and all(0 < r["angle_deg"] < 180 for r in m["rotations"])
        corr = m["correlation"]
        assert corr["which"] == "all" and corr["factors"] == ["s0", "s1", "s2"]  # not the data they trained on
        assert len(corr["corr"]) == 3 and all(abs(v) <= 1 for row in corr["corr"] for v in row)


def test_analyse_latents_reads_styles_from_a_truth_file(small_raw, clean_npz, capsys):
    code, out, err = _run(capsys, "analyse", "latents", DEFAULT_MODELS / "pca", "--data", clean_npz,
                          "--truth", small_raw / "truth.json", "--json")
    assert code == 0, err
    by_meta = _run(capsys, "analyse", "latents", DEFAULT_MODELS / "pca", "--data", clean_npz, "--json")[1]
    assert _last_json(out)["models"][0]["correlation"] == _last_json(by_meta)["models"][0]["correlation"]


def test_analyse_latents_user_errors(clean_npz, tmp_path, capsys):
    _assert_user_error(*_run(capsys, "analyse", "latents", tmp_path / "none"), "no such artifact folder")
    _assert_user_error(*_run(capsys, "analyse", "latents", DEFAULT_MODELS / "pca", "--truth", tmp_path / "t.json"),
                       "--truth needs --data")
    (tmp_path / "t.json").write_text("{not json")
    _assert_user_error(*_run(capsys, "analyse", "latents", DEFAULT_MODELS / "pca", "--data", clean_npz,
                             "--truth", tmp_path / "t.json"), "not valid JSON")
    (tmp_path / "t.json").write_text('{"recordings": {}}')
    _assert_user_error(*_run(capsys, "analyse", "latents", DEFAULT_MODELS / "pca", "--data", clean_npz,
                             "--truth", tmp_path / "t.json"), "no style for demonstration")


def test_latent_search_prints_the_achieved_angles_and_latents(capsys):
    code, out, err = _run(capsys, "latent-search", DEFAULT_MODELS / "curvvae", "--tilt", "30", "45", "60", "--json")
    assert code == 0 and err == ""
    summary = _last_json(out)
    assert summary["all_reached"] and not summary["stored"]
    for r, want in zip(summary["results"], (30, 45, 60)):
        assert r["target_tilt_deg"] == want and abs(r["tilt_error_deg"]) <= 1.0 and len(r["latent"]) == 3
        assert f"{want}°" in out


def test_latent_search_exits_1_naming_an_unreachable_tilt_and_still_reports_the_others(tmp_path, capsys):
    art = shutil.copytree(DEFAULT_MODELS / "pca", tmp_path / "pca")
    before = (art / "model.json").read_bytes()
    code, out, err = _run(capsys, "latent-search", art, "--tilt", "30", "170", "--store", "--json")
    assert code == 1
    assert "error: tilt 170 deg is not reachable with |z_i| <= 3" in err and "(nothing stored)" in err
    summary = _last_json(out)
    assert [r["reached"] for r in summary["results"]] == [True, False] and not summary["stored"]
    assert (art / "model.json").read_bytes() == before


def test_latent_search_store_writes_tilt_latents_into_the_artifact(tmp_path, capsys):
    from curvvae import artifact

    art = shutil.copytree(DEFAULT_MODELS / "betavae", tmp_path / "b")
    code, out, err = _run(capsys, "latent-search", art, "--tilt", "35", "40", "--store", "--json")
    assert code == 0, err
    assert _last_json(out)["stored"] and "stored tilt_latents ['35', '40']" in out
    meta = artifact.load(art).meta
    assert sorted(meta["tilt_latents"]) == ["35", "40"]
    assert meta["tilt_latents"]["35"] == _last_json(out)["results"][0]["latent"]


def test_latent_search_warns_of_a_tilt_reached_beyond_the_planners_limit_and_will_not_store_it(tmp_path, capsys):
    from services.model_server.core import ServiceConfig

    limit = ServiceConfig().ood_mahalanobis
    art = shutil.copytree(DEFAULT_MODELS / "curvvae", tmp_path / "c")
    before = (art / "model.json").read_bytes()
    code, out, err = _run(capsys, "latent-search", art, "--tilt", "30", "85", "--json")
    summary = _last_json(out)
    far = summary["results"][1]
    assert code == 0 and far["reached"] and not far["executable"] and far["mahalanobis"] > limit
    assert summary["all_reached"] and not summary["all_executable"] and summary["results"][0]["executable"]
    assert far["warning"] == (f"tilt 85 deg: reached, but {far['mahalanobis']:.2f} Mahalanobis units from the "
                              f"training latents: the planner refuses latents more than {limit:g} out (the model "
                              f"server's default ood_mahalanobis)")
    assert err == f"warning: {far['warning']}\n" and "BEYOND THE PLANNER'S LIMIT" in out
    code, out, err = _run(capsys, "latent-search", art, "--tilt", "30", "85", "--store", "--json")
    assert code == 1 and err == f"error: {far['warning']} (nothing stored)\n" and not _last_json(out)["stored"]
    assert (art / "model.json").read_bytes() == before


@pytest.mark.parametrize("args, words", [
    (["--tilt", "200"], ["tilt: expected angles in [0, 180] degrees off vertical, got 200.0"]),
    (["--tilt", "30", "--tilt-tol", "0"], ["tilt_tol_deg: expected a number in (0, 10], got 0.0"]),
    (["--tilt", "30", "--reference", "0", "1"], ["reference_latent: expected 3 numbers for this model, got 2"]),
    (["--tilt", "30", "--prong-axis", "0", "0", "1"], ["prong axis", "perpendicular to the tines"]),
])
def test_latent_search_bad_input_exits_2(capsys, args, words):
    _assert_user_error(*_run(capsys, "latent-search", DEFAULT_MODELS / "curvvae", *args), *words)


def test_import_authors_writes_an_artifact_and_says_whether_it_is_the_published_file(tmp_path, capsys):
    from tests.test_importers import authors_state_dict, save_checkpoint

    from curvvae import artifact

    ckpt = save_checkpoint(tmp_path / "src", authors_state_dict())
    code, out, err = _run(capsys, "import", "authors", ckpt, "-o", tmp_path / "banana", "--json")
    assert code == 0 and "NOT the published checkpoint's" in out
    assert err.startswith("warning: ") and "differs from the published" in err  # imported all the same
    summary = _last_json(out)
    assert summary["matches_published"] is False and summary["artifact"] == str(tmp_path / "banana")
    assert artifact.load(tmp_path / "banana").meta["latent_stats"]["source"] == "prior"


def test_import_authors_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    from tests.test_importers import authors_state_dict, save_checkpoint

    state = authors_state_dict()
    del state["fclogvar.weight"]
    ckpt = save_checkpoint(tmp_path / "src", state)
    _assert_user_error(*_run(capsys, "import", "authors", ckpt, "-o", tmp_path / "out"),
                       "missing tensor fclogvar.weight (expected float32 (3, 1000))")
    _assert_user_error(*_run(capsys, "import", "authors", tmp_path / "none.pt", "-o", tmp_path / "out",
                             "--license", tmp_path / "src" / "LICENSE.txt"), "cannot read")
    assert not (tmp_path / "out").exists()


def test_train_and_pipeline_take_deterministic_and_the_artifact_records_it(clean_npz, tmp_path, capsys):
    from curvvae import artifact

    code, out, err = _run(capsys, "train", "--data", clean_npz, "--model", "curvvae", "-o", tmp_path / "d",
                          "--deterministic", *TINY)
    assert code == 0, err
    training = artifact.load(tmp_path / "d").meta["training"]
    assert training["deterministic"] is True and training["kernel_variant"] and training["threads"] >= 1
    for command in ("train", "pipeline"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "--deterministic" in capsys.readouterr().out
