"""The trial plan of the Fig. 7 experiment: strategies x slices x plates, seeded, written before any trial.

The paper tries each strategy 25 times on a paper plate and again on a ceramic one; "for each banana slice,
we test multiple strategies ... in a randomized order, [to] control for variations in banana slices". In
the sim a slice is placed fresh for every trial, so a *slice* here is a block of trials on one plate in
which every strategy is tried once, in an order drawn from the plan's seed; all trials of a block place
their slice with the block's seed (the same seeded slice and placement for every strategy of the block,
as one real slice is for the strategies tried on it). N trials per strategy are N blocks per plate; the
plates run one after the other, as the paper ran the experiment twice.

A strategy is a stored tilt latent of a shipped model (`<model>-<tilt>`: the latent `curvvae
latent-search --store` wrote into the artifact's model.json, with the artifact's weights sha256) or a
hard-coded baseline (`baseline-75`, `baseline-45`). The plan resolves each name once, when it is made, and
keeps what it resolved: a resumed run executes exactly what the first trial did.

Pure: reads artifacts and writes the plan file, no network.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from curvvae_proto.messages import PLATE_PRESETS
from services.sim_robot.config import FoodSettings

FORMAT = "curvvae-trials-plan"
VERSION = 1

# the sim's plate presets, in the paper's order: the whole experiment on a paper plate, then on a ceramic one
PLATES = PLATE_PRESETS
TRIALS_PER_STRATEGY = 25
# The paper's seven strategies. The beta-VAE and PCA ran at "similar starting angles" to the CurvVAE's; the
# shipped beta-VAE and PCA store 30 and 45 degree latents (neither reaches 60): 45 is the one beside both the
# CurvVAE's middle strategy and the 45-degree baseline. `--strategies betavae-30 ...` picks others.
STRATEGIES = ("curvvae-30", "curvvae-45", "curvvae-60", "betavae-45", "pca-45", "baseline-75", "baseline-45")
BASELINE_PREFIX = "baseline-"
# where the slice goes: the marked spot plus a uniform offset of up to this much in x and y (a person's
# placement; the paper places slices "on a marked location"): the sim's own default for a place request
JITTER_M = FoodSettings.jitter_m

_LATENT_NAME = re.compile(r"(?P<model>[A-Za-z0-9_.\-]+?)-(?P<tilt>\d+(?:\.\d+)?)")


class PlanError(ValueError):
    """A plan that cannot be made or read; the message names the strategy, file or field."""


@dataclasses.dataclass(frozen=True)
class Strategy:
    """One strategy as resolved when the plan was made."""

    name: str  # "curvvae-45", "baseline-75"
    kind: str  # "latent" | "baseline"
    model: str = ""  # latent: the served model
    tilt_deg: float | None = None  # latent: the stored start tilt
    latent: tuple[float, ...] = ()  # latent: the stored latent
    weights_sha256: str = ""  # latent: the artifact's weights
    baseline: dict[str, Any] = dataclasses.field(default_factory=dict)  # baseline: its preset's parameters

    @property
    def learned(self) -> bool:
        return self.kind == "latent"

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["latent"] = list(self.latent)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Strategy:
        return cls(name=d["name"], kind=d["kind"], model=d.get("model", ""), tilt_deg=d.get("tilt_deg"),
                   latent=tuple(float(v) for v in d.get("latent", ())), weights_sha256=d.get("weights_sha256", ""),
                   baseline=dict(d.get("baseline", {})))


@dataclasses.dataclass(frozen=True)
class Trial:
    """One planned trial: which strategy on which plate, in which slice block, where in its order."""

    index: int  # position in the run, from 0
    id: str  # stable: "<plate>-<slice:03d>-<strategy>"
    plate: str
    slice: int  # block number on its plate, from 1
    order: int  # position within the block, from 0
    strategy: str
    seed: int  # the block's placement seed

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def trial_id(plate: str, slice_no: int, strategy: str) -> str:
    return f"{plate}-{slice_no:03d}-{strategy}"


@dataclasses.dataclass(frozen=True)
class Plan:
    seed: int
    trials_per_strategy: int
    plates: tuple[str, ...]
    jitter_m: float
    strategies: tuple[Strategy, ...]
    trials: tuple[Trial, ...]

    def strategy(self, name: str) -> Strategy:
        for s in self.strategies:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def strategy_names(self) -> list[str]:
        return [s.name for s in self.strategies]

    def body(self) -> dict:
        """Everything that defines the plan (what its digest covers)."""
        return {"format": FORMAT, "version": VERSION, "seed": self.seed,
                "trials_per_strategy": self.trials_per_strategy, "plates": list(self.plates),
                "jitter_m": self.jitter_m, "strategies": [s.to_dict() for s in self.strategies],
                "trials": [t.to_dict() for t in self.trials]}

    @property
    def sha256(self) -> str:
        return hashlib.sha256(json.dumps(self.body(), sort_keys=True).encode()).hexdigest()

    def to_json(self) -> str:
        return json.dumps({**self.body(), "sha256": self.sha256}, indent=1)

    @classmethod
    def from_dict(cls, d: dict, source: str = "plan") -> Plan:
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise PlanError(f"{source}: not a trial plan of version {VERSION} (format {d.get('format')!r}, "
                            f"version {d.get('version')!r})")
        try:
            plan = cls(seed=int(d["seed"]), trials_per_strategy=int(d["trials_per_strategy"]),
                       plates=tuple(d["plates"]), jitter_m=float(d["jitter_m"]),
                       strategies=tuple(Strategy.from_dict(s) for s in d["strategies"]),
                       trials=tuple(Trial(**t) for t in d["trials"]))
        except (KeyError, TypeError, ValueError) as e:
            raise PlanError(f"{source}: malformed plan: {e!r}") from None
        if "sha256" in d and d["sha256"] != plan.sha256:
            raise PlanError(f"{source}: its content does not match its sha256 (edited by hand?); make a new plan "
                            "with `curvvae trials plan`")
        names = set(plan.strategy_names)
        for t in plan.trials:
            if t.strategy not in names or t.plate not in plan.plates:
                raise PlanError(f"{source}: trial {t.id} names strategy {t.strategy!r} or plate {t.plate!r} "
                                "that the plan does not declare")
        if len({t.id for t in plan.trials}) != len(plan.trials):
            raise PlanError(f"{source}: duplicate trial ids")
        return plan

    def save(self, path: str | os.PathLike) -> Path:
        """Write atomically (a temporary file, fsync, rename): a plan on disk is always whole."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w") as f:
            f.write(self.to_json() + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return path


def load(path: str | os.PathLike) -> Plan:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise PlanError(f"{path}: cannot read the plan: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise PlanError(f"{path}: not JSON: {e}") from None
    return Plan.from_dict(d, str(path))


def resolve_strategy(name: str, models_dir: str | os.PathLike, baselines: dict[str, dict] | None = None) -> Strategy:
    """A strategy name as the plan keeps it: a model's stored tilt latent, or a baseline's parameters.

    `baselines` maps a baseline preset's name to its parameters (default: curvvae.baselines' presets)."""
    if name.startswith(BASELINE_PREFIX):
        presets = baseline_presets() if baselines is None else baselines
        if name not in presets:
            raise PlanError(f"strategy {name!r}: no such baseline (known: {', '.join(sorted(presets)) or 'none'})")
        return Strategy(name=name, kind="baseline", baseline=dict(presets[name]))
    m = _LATENT_NAME.fullmatch(name)
    if m is None:
        raise PlanError(f"strategy {name!r}: expected <model>-<tilt> (e.g. curvvae-45) or a baseline "
                        f"({BASELINE_PREFIX}75, {BASELINE_PREFIX}45)")
    from curvvae import artifact
    from curvvae.latent_search import stored_tilt_latents

    model_name, tilt = m["model"], float(m["tilt"])
    folder = Path(models_dir) / model_name
    try:
        model = artifact.load(folder)
    except Exception as e:
        raise PlanError(f"strategy {name!r}: cannot read model {model_name!r} in {models_dir}: {e}") from None
    table = stored_tilt_latents(model)
    if tilt not in table:
        stored = ", ".join(f"{t:g}" for t in sorted(table)) or "none"
        raise PlanError(f"strategy {name!r}: model {model_name!r} stores no latent for {tilt:g} degrees (it stores: "
                        f"{stored}); `curvvae latent-search {folder} --tilt {tilt:g} --store` finds one")
    return Strategy(name=name, kind="latent", model=model_name, tilt_deg=tilt,
                    latent=tuple(float(v) for v in table[tilt]), weights_sha256=str(model.meta["weights_sha256"]))


def baseline_presets() -> dict[str, dict]:
    """The hard-coded baselines' parameters by preset name (curvvae.baselines)."""
    from curvvae import baselines

    return {name: baselines.preset_parameters(name) for name in baselines.PRESETS}


def make_plan(strategies: Sequence[Strategy], plates: Sequence[str] = PLATES,
              trials_per_strategy: int = TRIALS_PER_STRATEGY, seed: int = 0, jitter_m: float = JITTER_M) -> Plan:
    """Every plate in turn; on each, `trials_per_strategy` slice blocks, each strategy once per block in an
    order drawn from `seed`; a placement seed per block. The same arguments give the same plan."""
    if trials_per_strategy < 1:
        raise PlanError(f"trials per strategy: expected >= 1, got {trials_per_strategy}")
    if not strategies:
        raise PlanError("no strategies")
    names = [s.name for s in strategies]
    if len(set(names)) != len(names):
        raise PlanError(f"strategies: each once, got {names}")
    if not plates or len(set(plates)) != len(plates):
        raise PlanError(f"plates: one or more, each once, got {list(plates)}")
    if not 0.0 <= jitter_m <= 0.05:
        raise PlanError(f"jitter: expected 0 to 50 mm, got {jitter_m * 1e3:g} mm")
    rng = np.random.default_rng(seed)
    trials: list[Trial] = []
    for plate in plates:
        for slice_no in range(1, trials_per_strategy + 1):
            order = rng.permutation(len(names))
            block_seed = int(rng.integers(0, 2**31 - 1))
            for pos, k in enumerate(order):
                trials.append(Trial(index=len(trials), id=trial_id(plate, slice_no, names[k]), plate=plate,
                                    slice=slice_no, order=pos, strategy=names[k], seed=block_seed))
    return Plan(seed=int(seed), trials_per_strategy=int(trials_per_strategy), plates=tuple(plates),
                jitter_m=float(jitter_m), strategies=tuple(strategies), trials=tuple(trials))
