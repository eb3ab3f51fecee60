"""Recordings of a run: one row per published state (t, q, dq, tau, tip pose), written as a plain .npz."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from curvvae.robot.gen3 import JOINT_NAMES, N_JOINTS

from .arm import ArmState

__all__ = ["Recorder", "load_recording"]


class Recorder:
    """Keeps one row per published state and writes them to an .npz for plots.

    Rows go into preallocated blocks, so recording a long run never copies what it already has.
    """

    _BLOCK = 4096
    _COLUMNS = (("t_s", ()), ("q_rad", (N_JOINTS,)), ("dq_rad_s", (N_JOINTS,)), ("tau_nm", (N_JOINTS,)),
                ("tip_position_m", (3,)), ("tip_quat_wxyz", (4,)))

    def __init__(self, max_rows: int) -> None:
        self.max_rows = max_rows
        self.rows = 0
        self.full = False
        self._blocks: list[dict[str, np.ndarray]] = []

    def append(self, t_s: float, state: ArmState) -> None:
        if self.rows >= self.max_rows:
            self.full = True
            return
        i = self.rows % self._BLOCK
        if i == 0:
            self._blocks.append({name: np.empty((self._BLOCK, *shape)) for name, shape in self._COLUMNS})
        b = self._blocks[-1]
        b["t_s"][i] = t_s
        b["q_rad"][i] = state.q_rad
        b["dq_rad_s"][i] = state.dq_rad_s
        b["tau_nm"][i] = state.tau_nm
        b["tip_position_m"][i] = state.tip_position_m
        b["tip_quat_wxyz"][i] = state.tip_quat_wxyz
        self.rows += 1

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name, shape in self._COLUMNS:
            parts = [b[name] for b in self._blocks]
            out[name] = np.concatenate(parts)[: self.rows] if parts else np.empty((0, *shape))
        return out

    def save(self, path: str | Path, **meta: str | float | int) -> Path:
        """Write `path` (.npz, plain arrays only: `np.load(path)` needs no pickle). `meta` become 0-d arrays."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = self.arrays()
        arrays["joint_names"] = np.array(JOINT_NAMES)
        for k, v in meta.items():
            arrays[k] = np.array(v)
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:  # an open file: np.savez would add ".npz" to a name without it
            np.savez(f, **arrays)
        tmp.replace(path)
        return path


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """Read a recording written by `Recorder.save` (never unpickles)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
