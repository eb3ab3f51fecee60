"""The Fig. 4 sweep: its grid, its units, its rows (trained, resumed, PCA, diverged) and its summary.

Models here are tiny (32 hidden units, a few dozen batches): the tests check what is written and
how it is computed, not how good the models get.
"""

import csv

import numpy as np
import pytest

from curvvae.data.demos import Normaliser
from curvvae.evaluate import rmse
from curvvae.model import LatentModel
from curvvae.models.pca import PCA, PCAConfig
from curvvae.sweep import (CSV_NAME, FIELDS, FIGURE_NAME, PAPER_BETAS, PAPER_GAMMAS, SETTINGS_NAME, SUMMARY_NAME,
                           SweepConfig, plan, pose_data, read_rows, run_sweep, summarise)

TINY = dict(batches=24, seeds=1, betas=(1e-3,), gammas=(1e-3,), lrs=(3e-3,), hidden=32, batch_size=32,
            curv_samples=32, trainer="sequential", workers=1, log_every=8)


def test_the_paper_budget_is_the_authors_grid():
    cfg = SweepConfig.paper()
    rows = plan(cfg)
    fam = [r["family"] for r in rows]
    assert (cfg.batches, cfg.seeds, cfg.lrs) == (24000, 10, (1e-5, 5e-5, 1e-4))
    # 12 distinct betas (the authors' 13th entry repeats 1e-5) and 16 gammas, x 3 lrs x 10 seeds
    assert len(PAPER_BETAS) == 12 and len(set(PAPER_BETAS)) == 12 and len(PAPER_GAMMAS) == 16
    assert fam.count("betavae") == 360 and fam.count("curvvae") == 480 and fam.count("pca") == 4
    assert all(r["beta"] == 1e-5 and r["gamma"] > 0 for r in rows if r["family"] == "curvvae")
    assert all(r["gamma"] == 0 for r in rows if r["family"] == "betavae")
    keys = [tuple(r.values()) for r in rows]
    assert len(set(keys)) == len(keys)


def test_default_budget_and_overrides_are_validated():
    d = SweepConfig()
    assert d.betas == PAPER_BETAS and d.gammas == PAPER_GAMMAS and set(d.lrs) <= {1e-5, 5e-5, 1e-4}
    with pytest.raises(ValueError, match="gammas must be finite and > 0"):
        SweepConfig(gammas=(0.0,))
    with pytest.raises(ValueError, match="seeds must be >= 1"):
        SweepConfig(seeds=0)
    with pytest.raises(ValueError, match="nothing to sweep"):
        SweepConfig(betas=(), gammas=(), pca_dims=())


def test_paper_units_scale_by_the_largest_variance_of_all_seven_dimensions(small_demos):
    paper = pose_data(small_demos, SweepConfig(units="paper"))
    project = pose_data(small_demos, SweepConfig(units="project"))
    everything = lambda d: np.concatenate([d.train, d.test])  # noqa: E731
    var_p, var_q = everything(paper).var(0), everything(project).var(0)
    # the authors' rule: s = 1/sqrt(max raw variance), quaternions x 0.16 s; the largest raw variance
    # is a quaternion component here (as on the real data), so it ends at 0.16^2 = 0.0256
    assert var_p.max() == pytest.approx(0.0256, rel=1e-9) and var_p[:3].max() < 0.0256
    assert var_q[:3].max() == pytest.approx(1.0, rel=1e-9)  # the project's rule: positions set s
    assert project.scale_s / paper.scale_s == pytest.approx(np.sqrt(var_q[3:].max() / 0.0256), rel=1e-9)
    assert len(paper.train) == 200 and len(paper.train) + len(paper.test) == small_demos.poses.shape[0] * 64


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_sweep_writes_rows_figure_and_summary_then_resumes_with_only_the_new_rows(small_demos, tmp_path):
    first = run_sweep(small_demos, SweepConfig(**TINY), tmp_path)
    assert first.trained == 2 + 4 and first.skipped == 0
    rows = _rows(tmp_path / CSV_NAME)
    assert tuple(rows[0].keys()) == FIELDS and len(rows) == 6
    assert {r["family"] for r in rows} == {"betavae", "curvvae", "pca"}
    assert all(r["status"] == "ok" and float(r["test_rmse"]) > 0 for r in rows)
    assert (tmp_path / FIGURE_NAME).stat().st_size > 10_000
    assert (tmp_path / SUMMARY_NAME).is_file() and (tmp_path / SETTINGS_NAME).is_file()

    second = run_sweep(small_demos, SweepConfig(**{**TINY, "seeds": 2, "gammas": (1e-3, 1e-2)}), tmp_path)
    # gamma 1e-2 for seed 0 and all three VAEs of seed 1 are new; everything else came from the CSV
    assert second.trained == 4 and second.skipped == 6
    again = _rows(tmp_path / CSV_NAME)
    assert again[:6] == rows  # old rows untouched, new ones appended
    assert len(second.rows) == 10 and second.summary["curvvae"]["models"] == 4
    third = run_sweep(small_demos, SweepConfig(**{**TINY, "seeds": 2, "gammas": (1e-3, 1e-2)}), tmp_path)
    assert third.trained == 0 and _rows(tmp_path / CSV_NAME) == again


def test_pca_rows_are_pca_fitted_on_the_200_training_poses(small_demos, tmp_path):
    cfg = SweepConfig(**{**TINY, "betas": (), "gammas": ()})
    run = run_sweep(small_demos, cfg, tmp_path)
    data = pose_data(small_demos, cfg)
    got = {r["latent_dim"]: r for r in run.rows}
    assert sorted(got) == [0, 1, 2, 3]
    for d, r in got.items():
        model = LatentModel("pca", PCA.fit(PCAConfig(data_dim=7, latent_dim=d, time_input=False), data.train),
                            data.normaliser, small_demos.names, small_demos.kinds)
        assert r["train_rmse"] == pytest.approx(rmse(model, data.train), rel=1e-12)
        assert r["test_rmse"] == pytest.approx(rmse(model, data.test), rel=1e-12)
    train = [got[d]["train_rmse"] for d in range(4)]
    assert train == sorted(train, reverse=True)  # each component can only lower the training error
    assert run.summary["pca"]["3"]["test_rmse"] == got[3]["test_rmse"]


def test_other_settings_in_the_same_folder_are_refused(small_demos, tmp_path):
    run_sweep(small_demos, SweepConfig(**{**TINY, "betas": (), "gammas": ()}), tmp_path)
    before = (tmp_path / CSV_NAME).read_text()
    with pytest.raises(ValueError, match="units: 'paper' there, 'project' now"):
        run_sweep(small_demos, SweepConfig(**{**TINY, "units": "project"}), tmp_path)
    assert (tmp_path / CSV_NAME).read_text() == before


def test_a_diverging_model_is_a_row_and_stays_out_of_the_statistics(small_demos, tmp_path):
    run = run_sweep(small_demos, SweepConfig(**{**TINY, "lrs": (3e-3, 1e9), "gammas": ()}), tmp_path)
    by_lr = {r["lr"]: r for r in run.rows if r["family"] == "betavae"}
    assert by_lr[3e-3]["status"] == "ok"
    assert by_lr[1e9]["status"] == "diverged" and "diverged" in by_lr[1e9]["note"]
    assert by_lr[1e9]["test_rmse"] is None
    assert run.summary["betavae"]["diverged"] == 1 and run.summary["betavae"]["best"]["lr"] == 3e-3


@pytest.mark.parametrize("trainer, workers", [("ensemble", 1), ("sequential", 2)])
def test_the_ensemble_and_the_worker_processes_fill_the_same_rows(small_demos, tmp_path, trainer, workers):
    cfg = SweepConfig(**{**TINY, "seeds": 2, "trainer": trainer, "workers": workers, "pca_dims": ()})
    run = run_sweep(small_demos, cfg, tmp_path)
    assert run.trainer == trainer and run.trained == 4
    names = {r["trainer"] for r in read_rows(tmp_path / CSV_NAME)}
    assert names == ({"ensemble-cpu"} if trainer == "ensemble" else {"fused"})
    reference = run_sweep(small_demos, SweepConfig(**{**cfg.to_dict(), "trainer": "sequential", "workers": 1}),
                          tmp_path / "in-process")
    for r, q in zip(run.rows, reference.rows):
        assert (r["family"], r["seed"]) == (q["family"], q["seed"]) and r["status"] == q["status"] == "ok"
        if trainer == "sequential":  # the same trainer and seed in another process: equal up to threading
            assert r["test_rmse"] == pytest.approx(q["test_rmse"], rel=0.02)


def test_the_summary_takes_the_best_seed_mean_and_its_spread():
    def row(family, beta, gamma, lr, seed, test, train=0.05, status="ok"):
        return dict(family=family, latent_dim=3, beta=beta, gamma=gamma, lr=lr, seed=seed, batches=10, status=status,
                    train_rmse=train, test_rmse=test, units="paper")

    rows = [row("curvvae", 1e-5, 1e-3, 1e-4, 0, 0.070), row("curvvae", 1e-5, 1e-3, 1e-4, 1, 0.064),
            row("curvvae", 1e-5, 1e-2, 1e-4, 0, 0.060), row("curvvae", 1e-5, 1e-2, 1e-4, 1, 0.080),
            row("betavae", 1e-3, 0.0, 1e-4, 0, 0.075), row("betavae", 1e-3, 0.0, 1e-4, 1, None, None, "diverged"),
            dict(row("pca", None, None, None, None, 0.0726), latent_dim=3, seed=None, batches=None)]
    s = summarise(rows, scale_s=5.0, project_scale_s=100.0)
    best = s["curvvae"]["best"]
    assert (best["gamma"], best["test"]["n"]) == (1e-3, 2)  # mean 0.067 beats 0.070, though 0.060 is one seed
    assert best["test"]["mean"] == pytest.approx(0.067) and best["test"]["std"] == pytest.approx(np.std([0.07, 0.064],
                                                                                                       ddof=1))
    assert s["curvvae"]["best_single_model"]["test_rmse"] == 0.060
    assert s["betavae"]["diverged"] == 1 and s["betavae"]["best"]["test"]["n"] == 1
    assert s["curvvae"]["vs_pca3_percent"] == pytest.approx(100 * (0.067 / 0.0726 - 1))
    assert s["curvvae_beats_betavae"] is True and s["rmse_to_project_units"] == 20.0


def test_normaliser_reference_all_is_the_authors_rule():
    x = np.random.default_rng(0).normal(size=(500, 7)) * np.array([0.01, 0.02, 0.01, 0.1, 0.2, 0.1, 0.1])
    kinds = ("position",) * 3 + ("quaternion",) * 4
    n = Normaliser.fit(x, kinds, reference="all")
    s = 1 / np.sqrt(x.var(0).max())
    assert np.allclose(n.scale, [s] * 3 + [0.16 * s] * 4)
    with pytest.raises(ValueError, match="reference"):
        Normaliser.fit(x, kinds, reference="quaternion")
