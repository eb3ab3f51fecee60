"""Fig. 4 of the paper: does curvature regularisation beat beta-VAE and PCA? The pose-model sweep.

  SweepConfig    the grids and the budget; SweepConfig() is the default budget (84 VAEs + 4 PCA:
                 17 min measured on the project's 2-core CPU while other work shared it, see
                 docs/reproduction.md), SweepConfig.paper() the authors' full one
  plan           one row per model the config asks for
  run_sweep      trains every planned row the folder's CSV does not hold yet, appending each
                 row as it finishes (an interrupted sweep resumes where it stopped)
  summarise      best CurvVAE, best beta-VAE and PCA 3-D test RMSE, each with its spread over seeds

One module per concern, each importing only those above it:

  grid       the paper's grids and budget, SweepConfig, plan
  results    the folder's CSV and summary, the paper's Fig. 4 values
  figure     Fig. 4 drawn from the rows and the summary
  training   the pose data and its units, device, trainer choice, worker processes, the rows' training
  runner     run_sweep: one resumable sweep into one folder
"""

from curvvae.sweep.figure import fig4_sweep
from curvvae.sweep.grid import (FAMILIES, PAPER_BATCHES, PAPER_BETAS, PAPER_GAMMAS, PAPER_LRS, PAPER_SEEDS, SweepConfig,
                                plan)
from curvvae.sweep.results import (CSV_NAME, FIELDS, FIGURE_NAME, KEY_FIELDS, PAPER_RESULTS, SETTINGS_NAME,
                                   SUMMARY_NAME, RowWriter, grid_points, read_rows, row_key, summarise)
from curvvae.sweep.runner import SweepRun, run_sweep
from curvvae.sweep.training import PoseData, WorkerPool, calibrate, pose_data, resolve_device

__all__ = ["CSV_NAME", "FAMILIES", "FIELDS", "FIGURE_NAME", "KEY_FIELDS", "PAPER_BATCHES", "PAPER_BETAS",
           "PAPER_GAMMAS", "PAPER_LRS", "PAPER_RESULTS", "PAPER_SEEDS", "SETTINGS_NAME", "SUMMARY_NAME",
           "PoseData", "RowWriter", "SweepConfig", "SweepRun", "WorkerPool", "calibrate", "fig4_sweep",
           "grid_points", "plan", "pose_data", "read_rows", "resolve_device", "row_key", "run_sweep", "summarise"]
