"""Reader and writer for the raw fork-demonstration CSV format, and the frame conversion.

Format (the dataset's publication; docs/dataset.md): folders `subjectK_<food>/` holding
one `N.csv` per trial; header
`Time(s),F_x(N),F_y(N),F_z(N),T_x(Nm),T_y(Nm),T_z(Nm),P_x(m),P_y(m),P_z(m),O_x(rad),O_y(rad),O_z(rad)`;
P is the motion-capture marker origin in a Y-up world, O are ZYX Euler angles.
Rows may carry only a wrench or only a pose (blank cells): every column is
interpolated onto the union of all row times.

`marker_to_tip_pose` is step 1 of the cleaning: the fork-tip pose in the
robot-style frame (X forward, Y left, Z up); `tip_pose_to_marker` is its exact
inverse, used by the synthetic generator.

Never guesses at bad input: every problem is a `RawDataError` whose message
names the file and the 1-based CSV line. Never writes anything except through
`write_recording`, which writes atomically.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .demos import DataError
from .geometry import (
    canonical_hemisphere,
    euler_zyx_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_to_euler_zyx,
    rotate,
)

COLUMNS = (
    "Time(s)", "F_x(N)", "F_y(N)", "F_z(N)", "T_x(Nm)", "T_y(Nm)", "T_z(Nm)",
    "P_x(m)", "P_y(m)", "P_z(m)", "O_x(rad)", "O_y(rad)", "O_z(rad)",
)
HEADER = ",".join(COLUMNS)
_WRENCH = slice(1, 7)
_POS = slice(7, 10)
_EULER = slice(10, 13)

# Step 1 constants (docs/dataset.md).
TIP_OFFSET_M = 0.274  # fork tip along the fork frame's +z
MARKER_TO_FORK_QUAT = np.array([0.5, 0.5, -0.5, 0.5])  # right-multiplied: the fork frame (below)
# The fork frame: +z is the fork's centre line, from the marker at the handle's end to the tip; +x points
# across the fork, along the line the tines spread on (the authors' cleaning notebook: "X horizontally to
# the fork's left"); the tines are bent PRONG_BEND_RAD off the centre line toward +y (their angle notebook:
# "the fork tips are (negative) 0.4 radians off of the fork centerline"). docs/reproduction.md has the evidence.
PRONG_BEND_RAD = 0.4
PRONGS_FORK = np.array([0.0, math.sin(PRONG_BEND_RAD), math.cos(PRONG_BEND_RAD)])  # where the tines point
PRONG_LINE_FORK = np.array([1.0, 0.0, 0.0])  # the line the tines spread along
Y_UP_TO_Z_UP_QUAT = np.array([math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0])  # +90 deg about X: +Y -> +Z
# Hemisphere for the fork quaternion: the real clean data's mean orientation (robot-style frame).
REFERENCE_FORK_QUAT = np.array([-0.049, 0.373, -0.894, -0.019])

_SUBJECT_DIR = re.compile(r"^subject(\d+)_(.+)$")
_TRIAL_FILE = re.compile(r"^(\d+)\.csv$")


class RawDataError(DataError):
    """A raw recording that cannot be read; the message names the file and the CSV line."""


@dataclass(frozen=True)
class Recording:
    """One trial: all channels on one time base, in the raw (Y-up, marker, sensor) frames."""

    subject: int
    trial: int
    path: Path
    time_s: np.ndarray  # (n,)
    wrench: np.ndarray  # (n, 6) F_x, F_y, F_z [N], T_x, T_y, T_z [Nm], sensor frame
    marker_pos_m: np.ndarray  # (n, 3) Y-up world
    euler_zyx_rad: np.ndarray  # (n, 3) O_x, O_y, O_z
    food: str = "banana"
    wrench_measured: np.ndarray | None = None  # (n,) bool: row carried a wrench (not interpolated); None = all

    def __post_init__(self) -> None:
        if self.wrench_measured is None:
            object.__setattr__(self, "wrench_measured", np.ones(self.time_s.shape[0], dtype=bool))

    @property
    def key(self) -> str:
        """Stable id, the same as the truth file's keys: "subject3_banana/5.csv"."""
        return f"subject{self.subject}_{self.food}/{self.trial}.csv"

    @property
    def force_z_n(self) -> np.ndarray:
        return self.wrench[:, 2]

    def tip_pose(self) -> np.ndarray:
        """(n, 7) fork-tip pose (x, y, z [m], qw, qx, qy, qz) in the robot-style frame."""
        pos, quat = marker_to_tip_pose(self.marker_pos_m, self.euler_zyx_rad)
        return np.concatenate([pos, quat], axis=1)


# --- frame conversion (cleaning step 1) ------------------------------------------------------

def marker_to_tip_pose(
    marker_pos_m: np.ndarray,
    euler_zyx_rad: np.ndarray,
    tip_offset_m: float = TIP_OFFSET_M,
    marker_to_fork: np.ndarray = MARKER_TO_FORK_QUAT,
    world_turn: np.ndarray = Y_UP_TO_Z_UP_QUAT,
    hemisphere_ref: np.ndarray = REFERENCE_FORK_QUAT,
) -> tuple[np.ndarray, np.ndarray]:
    """Marker pose in the Y-up world -> (tip position (..., 3), fork quaternion (..., 4)), robot-style frame."""
    q_fork_yup = quat_multiply(euler_zyx_to_quat(euler_zyx_rad), marker_to_fork)
    tip_yup = np.asarray(marker_pos_m, dtype=np.float64) + rotate(q_fork_yup, np.array([0.0, 0.0, tip_offset_m]))
    tip = rotate(world_turn, tip_yup)
    quat = canonical_hemisphere(quat_multiply(world_turn, q_fork_yup), hemisphere_ref)
    return tip, quat


def tip_pose_to_marker(
    tip_pos_m: np.ndarray,
    fork_quat: np.ndarray,
    tip_offset_m: float = TIP_OFFSET_M,
    marker_to_fork: np.ndarray = MARKER_TO_FORK_QUAT,
    world_turn: np.ndarray = Y_UP_TO_Z_UP_QUAT,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact inverse of marker_to_tip_pose: -> (marker position (..., 3), ZYX Euler (..., 3))."""
    unturn = quat_conjugate(world_turn)
    q_fork_yup = quat_multiply(unturn, fork_quat)
    tip_yup = rotate(unturn, tip_pos_m)
    marker = tip_yup - rotate(q_fork_yup, np.array([0.0, 0.0, tip_offset_m]))
    q_marker = quat_multiply(q_fork_yup, quat_conjugate(marker_to_fork))
    return marker, quat_to_euler_zyx(q_marker)


# --- reading ---------------------------------------------------------------------------------

def _check_header(path: Path, header_line: str) -> None:
    names = [c.strip() for c in header_line.strip().lstrip("\ufeff").split(",")]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise RawDataError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header: {header_line.strip()!r})")
    if tuple(names[: len(COLUMNS)]) != COLUMNS:
        raise RawDataError(f"{path}: line 1: columns out of order; expected {HEADER!r}")


def _parse_slow(path: Path, lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Cell-by-cell parse: blank cells become NaN; returns (values (n, 13), 1-based line numbers)."""
    rows: list[list[float]] = []
    line_no: list[int] = []
    for i, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.rstrip("\r\n").split(",")
        if len(cells) < len(COLUMNS):
            raise RawDataError(f"{path}: line {i}: {len(cells)} cells, expected {len(COLUMNS)}")
        row = []
        for name, cell in zip(COLUMNS, cells):
            cell = cell.strip()
            if cell == "":
                row.append(math.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise RawDataError(f"{path}: line {i}: column {name}: not a number: {cell!r}") from None
            if math.isnan(v):
                raise RawDataError(f"{path}: line {i}: column {name}: NaN value")
            row.append(v)
        rows.append(row)
        line_no.append(i)
    if not rows:
        raise RawDataError(f"{path}: no data rows")
    return np.array(rows), np.array(line_no)


def _fill_partial_rows(path: Path, values: np.ndarray, line_no: np.ndarray) -> np.ndarray:
    """Blank cells -> linear interpolation in time of that column (Euler angles unwrapped first)."""
    time_s = values[:, 0]
    blank = np.isnan(values)
    if blank[:, 0].any():
        raise RawDataError(f"{path}: line {line_no[np.argmax(blank[:, 0])]}: Time(s) is blank")
    empty_rows = blank[:, 1:].all(axis=1)
    if empty_rows.any():
        raise RawDataError(f"{path}: line {line_no[np.argmax(empty_rows)]}: row has a time but no values")
    out = values.copy()
    for c in range(1, values.shape[1]):
        have = ~blank[:, c]
        if have.all():
            continue
        if not have.any():
            raise RawDataError(f"{path}: column {COLUMNS[c]} is blank in every row")
        known = values[have, c]
        if c >= _EULER.start:
            known = np.unwrap(known)
        out[:, c] = np.interp(time_s, time_s[have], known)
    return out


def read_recording(path: str | os.PathLike, subject: int = 0, trial: int = 0, food: str = "banana") -> Recording:
    """Read one trial CSV; see the module docstring for the rules."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise RawDataError(f"{path}: cannot read ({e})") from None
    lines = text.splitlines()
    if not lines:
        raise RawDataError(f"{path}: empty file (no header)")
    _check_header(path, lines[0])
    data_lines = [i for i, ln in enumerate(lines[1:], start=2) if ln.strip()]
    if not data_lines:
        raise RawDataError(f"{path}: no data rows")
    values = line_no = None
    measured = None
    if "nan" not in text.lower() and ",," not in text and ", ," not in text:
        # Fast path: a complete numeric file (the common case) parses in C.
        try:
            values = np.loadtxt(lines[1:], delimiter=",", usecols=range(len(COLUMNS)), ndmin=2)
            line_no = np.array(data_lines)
            if values.shape[0] != line_no.size:
                values = None
        except ValueError:
            values = None
    if values is None:
        values, line_no = _parse_slow(path, lines)
        measured = ~np.isnan(values[:, _WRENCH]).any(axis=1)
        values = _fill_partial_rows(path, values, line_no)
    if values.shape[0] == 0:
        raise RawDataError(f"{path}: no data rows")
    time_s = values[:, 0]
    back = np.nonzero(np.diff(time_s) < 0)[0]
    if back.size:
        j = back[0] + 1
        raise RawDataError(
            f"{path}: line {line_no[j]}: time goes backwards ({time_s[j]:.6f} s after {time_s[j - 1]:.6f} s)"
        )
    return Recording(
        subject=subject,
        trial=trial,
        path=path,
        time_s=time_s.copy(),
        wrench=values[:, _WRENCH].copy(),
        marker_pos_m=values[:, _POS].copy(),
        euler_zyx_rad=values[:, _EULER].copy(),
        food=food,
        wrench_measured=measured,
    )


def list_trials(root: str | os.PathLike, food: str = "banana") -> list[tuple[int, int, Path]]:
    """(subject, trial, path) of every `subjectK_<food>/N.csv`, sorted numerically."""
    root = Path(root)
    if not root.is_dir():
        raise RawDataError(f"{root}: not a directory")
    found = []
    for d in root.iterdir():
        m = _SUBJECT_DIR.match(d.name)
        if not (m and m.group(2) == food and d.is_dir()):
            continue
        for f in d.iterdir():
            t = _TRIAL_FILE.match(f.name)
            if t and f.is_file():
                found.append((int(m.group(1)), int(t.group(1)), f))
    if not found:
        raise RawDataError(f"{root}: no subjectK_{food}/N.csv recordings found")
    return sorted(found, key=lambda x: (x[0], x[1]))


def read_dataset(root: str | os.PathLike, food: str = "banana") -> list[Recording]:
    """Every recording of one food under root, sorted by subject then trial."""
    return [read_recording(p, s, t, food) for s, t, p in list_trials(root, food)]


# --- writing ---------------------------------------------------------------------------------

def write_recording(
    path: str | os.PathLike,
    time_s: np.ndarray,
    wrench: np.ndarray,
    marker_pos_m: np.ndarray,
    euler_zyx_rad: np.ndarray,
) -> None:
    """Write one trial CSV atomically. NaN cells are written blank (partial rows)."""
    path = Path(path)
    data = np.column_stack([time_s, wrench, marker_pos_m, euler_zyx_rad])
    fmt = ["%.6f"] + ["%.5f"] * 6 + ["%.7f"] * 3 + ["%.7f"] * 3
    lines = [HEADER]
    if np.isnan(data).any():
        for row in data:
            lines.append(",".join("" if math.isnan(v) else f % v for f, v in zip(fmt, row)))
    else:
        row_fmt = ",".join(fmt)
        lines.extend(row_fmt % tuple(row) for row in data.tolist())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
