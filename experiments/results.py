"""Finished run folders grouped into the cells of a results table, with the checks that keep a cell honest.

A cell is one (algorithm, variant, dataset), all read from the run folders (run.json, config.yaml,
final_scores.json, metrics.jsonl); run names are never parsed. Several runs may fill one cell: their seeds are
pooled when they agree on every config field outside `POOL_IGNORES` and no seed appears twice. Otherwise the cell
is refused with an error that names the runs and what they differ in: the dataset, the update count or another
setting, checked in that order. A run the time limit stopped counts with the updates it reached, so it never
shares a cell with a full-length run.
"""

from __future__ import annotations

import functools
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from experiments import registry
from offrl.datasets import dataset_name
from offrl.envs import DATASET_TYPES, ENV_SPECS, parse_dataset_name
from offrl.plotting import eval_curve

# Fields pooled runs may differ in: seeds, bookkeeping, and kernel choices that agree up to rounding (with
# rebrac.fused_critic, retired, which older run folders still hold).
POOL_IGNORES = {"seed", "num_seeds", "output_dir", "run_name", "wandb_mode", "wandb_project", "wandb_group",
                "wandb_name", "resume",
                "scan_unroll", "num_devices", "time_limit_minutes", "world_model.cache_dir",
                "world_model.lstm_schedule", "rebrac.fused_critic"}
# The remedy a refused cell names: the tables never choose between runs that disagree, the user does.
_KEEP_ONE = "give only the folders of one of them, or move the others out of the folders given"
_D4RL_FILE = re.compile(r"^(?P<env>[a-z0-9]+)_(?P<type>[a-z_]+)-(?P<version>v\d+)$")  # hopper_medium_replay-v2


class TableError(ValueError):
    """Runs that cannot go into a table as asked; the message names the run folders."""


def flatten_config(config: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(flatten_config(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def dataset_row(config: dict) -> tuple[str, str, str]:
    """(row name, dataset type, env) of a run's dataset. A `dataset_path` run is named after its file (its D4RL name
    only for D4RL's cache name), so a self-collected file never passes for the D4RL dataset its config names."""
    name = config.get("dataset") or ""
    path = config.get("dataset_path") or ""
    stem = os.path.basename(os.path.normpath(path)).removesuffix(".hdf5") if path else ""
    match = _D4RL_FILE.match(stem)
    if path:
        candidates = [f"{match['env']}-{match['type'].replace('_', '-')}-{match['version']}"] if match else []
    else:
        candidates = [name]
    for candidate in candidates:
        try:
            spec, kind, _ = parse_dataset_name(candidate)
        except ValueError:
            continue
        return candidate, kind, spec.name
    env = config.get("env") or ""
    if not env and name:
        try:
            env = parse_dataset_name(name)[0].name
        except ValueError:
            pass
    return dataset_name("" if path else name, path), "other", env  # a Minari id: probe/x-v0 -> probe_x-v0


def row_order(row: tuple[str, str, str]) -> tuple:
    name, kind, env = row
    types = (*DATASET_TYPES, "other")
    envs = sorted(ENV_SPECS)
    return types.index(kind), envs.index(env) if env in envs else len(envs), name


def recorded_algorithm(folder: Path) -> str:
    """The algorithm a folder's run.json records ('' if none); read here, as offrl.run_dir would import JAX."""
    meta = Path(folder) / "run.json"
    if not meta.is_file():
        return ""
    try:
        return str(json.loads(meta.read_text()).get("algorithm") or "")
    except (json.JSONDecodeError, AttributeError) as error:
        raise TableError(f"{meta}: not readable as a run's meta file ({error})") from None


def variant_labels(algorithm: str, variant: tuple[str, ...]) -> list[str]:
    """The registry's labels of the flags off in `variant` ("w/o VAE")."""
    labels = {a.field: a.label for a in registry.ablations(algorithm)}
    return [labels.get(field, f"{field} changed") for field in variant]


def variant_order(algorithm: str, variant: tuple[str, ...]) -> tuple:
    """Sort key of variants: the full algorithm first, then by the number of flags off, then the registry's order."""
    fields = [a.field for a in registry.ablations(algorithm)]
    return len(variant), [fields.index(f) if f in fields else len(fields) for f in variant]


@dataclass
class Run:
    """One finished run folder."""

    path: Path
    config: dict
    final: dict  # final_scores.json

    @classmethod
    def load(cls, path: Path) -> Run:
        path = Path(path)
        config = yaml.safe_load((path / "config.yaml").read_text()) or {}
        return cls(path, config, json.loads((path / "final_scores.json").read_text()))

    @functools.cached_property
    def algorithm(self) -> str:
        """run.json's algorithm."""
        name = recorded_algorithm(self.path)
        if not name:
            raise TableError(f"{self.path}: no run.json naming its algorithm; a folder made by an older version of "
                             f"this project: run it again")
        return name

    @property
    def variant(self) -> tuple[str, ...]:
        """The algorithm's ablation flags set to their variant's value, in the registry's order; () for full."""
        flat = flatten_config(self.config)
        return tuple(a.field for a in registry.ablations(self.algorithm) if a.is_off(flat))

    @property
    def row(self) -> tuple[str, str, str]:
        return dataset_row(self.config)

    @property
    def updates(self) -> tuple[int, int]:
        """(num_epochs x updates_per_epoch from config.yaml, updates of the final evaluation)."""
        return int(self.config["num_epochs"]) * int(self.config["updates_per_epoch"]), int(self.final["updates"])

    @property
    def stopped_at_time_limit(self) -> bool:
        """Whether the time limit stopped the run before its configured updates (absent in older files: no)."""
        return bool(self.final.get("stopped_at_time_limit", False))

    @property
    def seeds(self) -> list[int]:
        return list(self.final["seeds"])

    @property
    def scores(self) -> np.ndarray:
        return np.asarray(self.final["normalized_score"]["per_seed"], np.float64)

    def curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(updates [T], normalised scores [T, seeds]) of the run's evaluations; a repeated epoch keeps its last."""
        records = [json.loads(line) for line in (self.path / "metrics.jsonl").read_text().splitlines() if line]
        evals = {r["epoch"]: r for r in records if "eval/normalized_score" in r}
        per_epoch = int(self.config["updates_per_epoch"])
        records = [{**evals[e], "updates": e * per_epoch} for e in sorted(evals)]
        return eval_curve(records)


def find_runs(paths: list[str | Path], log=print) -> list[Run]:
    """The finished run folders at or below `paths` (a folder with config.yaml is a run). Unfinished runs and sweep
    folders are left out with a note: a sweep's settings are no seeds of one cell (`tables sweep` tabulates them)."""
    runs = []

    def visit(folder: Path):
        if (folder / "sweep.json").is_file():
            log(f"left out {folder}: a sweep of {len(read_sweep(folder)['settings'])} settings; tabulate it with "
                f"`python -m experiments.tables sweep {folder}`, or give one setting's folder")
            return
        if (folder / "config.yaml").is_file():
            if (folder / "final_scores.json").is_file():
                runs.append(Run.load(folder))
            else:
                log(f"skipped {folder}: unfinished (no final_scores.json)")
            return
        for child in sorted(p for p in folder.iterdir() if p.is_dir() and p.name != "wandb"):
            visit(child)

    for path in paths:
        path = Path(path)
        if not path.is_dir():
            raise TableError(f"{path}: not a folder")
        visit(path)
    return runs


@dataclass
class Cell:
    """The runs of one (algorithm, variant, dataset) and their pooled final scores."""

    algorithm: str
    variant: tuple[str, ...]
    row: tuple[str, str, str]
    runs: list[Run] = field(default_factory=list)

    @property
    def label(self) -> str:
        variant = "".join(f", {label}" for label in variant_labels(self.algorithm, self.variant))
        return f"{self.row[0]} / {registry.display(self.algorithm)}{variant}"

    @property
    def scores(self) -> np.ndarray:
        return np.concatenate([run.scores for run in self.runs])

    @property
    def seeds(self) -> list[int]:
        return [seed for run in self.runs for seed in run.seeds]

    @property
    def updates(self) -> int:
        return self.runs[0].updates[1]

    @property
    def stopped_at_time_limit(self) -> bool:
        """Whether any of its runs stopped at the time limit, before its configured updates."""
        return any(run.stopped_at_time_limit for run in self.runs)

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def std(self) -> float:
        """Population std over seeds (ddof 0), as in final_scores.json."""
        return float(self.scores.std())

    def curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(updates [T], scores [T, pooled seeds]) at the evaluations every run of the cell has."""
        curves = [run.curve() for run in self.runs]
        common = sorted(set.intersection(*(set(u.tolist()) for u, _ in curves)))
        scores = [s[np.searchsorted(u, common)] for u, s in curves]
        return np.array(common), np.concatenate(scores, axis=1) if scores else np.zeros((0, 0))

    def check(self) -> None:
        """Refuse runs that must not share this cell (see the module docstring)."""
        runs = self.runs
        names = lambda values: ", ".join(f"{run.path} ({value})" for run, value in zip(runs, values))
        datasets = [f"dataset={run.config.get('dataset')!r}, dataset_path={run.config.get('dataset_path')!r}"
                    for run in runs]
        if len(set(datasets)) > 1:
            raise TableError(f"{self.label}: runs of different datasets in one cell: {names(datasets)}; {_KEEP_ONE}")
        updates = [run.updates for run in runs]
        if len(set(updates)) > 1:
            shown = [f"{a} updates configured, final evaluation at {b}" for a, b in updates]
            finals = sorted({b for _, b in updates})
            choose = (f"choose one count with --updates N (`make table UPDATES=N`), N one of "
                      f"{', '.join(map(str, finals))}, or {_KEEP_ONE}" if len(finals) > 1 else
                      f"they end at one count but were configured for different lengths: {_KEEP_ONE}")
            raise TableError(f"{self.label}: runs of different update counts in one cell: {names(shown)}; {choose}")
        flats = [{k: v for k, v in flatten_config(run.config).items() if k not in POOL_IGNORES
                  and not (k == "sweep" and not v)} for run in runs]  # no sweep: as folders written before it
        differing = sorted(k for k in set().union(*flats) if len({repr(f.get(k)) for f in flats}) > 1)
        if differing:
            shown = [", ".join(f"{k}={f.get(k)!r}" for k in differing) for f in flats]
            raise TableError(f"{self.label}: runs with different settings in one cell: {names(shown)}; {_KEEP_ONE} "
                             f"(a --sweep run's settings are tabled by `tables sweep`, a row each)")
        seen = {}
        for run in runs:
            for seed in run.seeds:
                if seed in seen:
                    raise TableError(f"{self.label}: seed {seed} is in both {seen[seed]} and {run.path} (the same "
                                     f"run copied, or two runs of one seed); give only one of them")
                seen[seed] = run.path

    def describe(self) -> str:
        seeds = sorted(self.seeds)
        limited = (f" (stopped at the time limit; {self.runs[0].updates[0]} configured)"
                   if self.stopped_at_time_limit else "")
        return (f"{self.label}: {len(seeds)} seeds {seeds}, {self.updates} updates{limited} <- "
                + ", ".join(str(run.path) for run in self.runs))


def group_cells(runs: list[Run], updates: int | None = None, log=print) -> dict[tuple, Cell]:
    """Cells keyed by (algorithm, variant, row), each checked; `updates`: only runs evaluated last at that count."""
    cells: dict[tuple, Cell] = {}
    for run in runs:
        if updates is not None and run.updates[1] != updates:
            log(f"left out {run.path}: final evaluation after {run.updates[1]} updates, not {updates}")
            continue
        key = (run.algorithm, run.variant, run.row)
        cells.setdefault(key, Cell(*key)).runs.append(run)
    for cell in cells.values():
        cell.runs.sort(key=lambda run: (min(run.seeds, default=0), str(run.path)))
        cell.check()
    return cells


# sweeps (offrl/sweep.py): a row per setting of one sweep run
def read_sweep(folder: Path) -> dict:
    """A sweep folder's sweep.json: its fields and settings (values, subfolder) in member order."""
    path = Path(folder) / "sweep.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise TableError(f"{path}: not a sweep's record ({type(error).__name__}: {error})") from None
    if not isinstance(record, dict) or not {"settings", "fields"} <= set(record):
        raise TableError(f"{path}: not a sweep's record (no settings and fields in it)")
    return record


@dataclass
class SweepRow:
    """One setting of a sweep: its swept values and its finished run (None while unfinished)."""

    values: dict
    folder: Path
    run: Run | None


def sweep_rows(folder: str | Path) -> tuple[dict, list[SweepRow]]:
    """(sweep.json, a row per setting in member order) of the sweep run in `folder`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TableError(f"{folder}: not a folder")
    record = read_sweep(folder)
    rows = []
    for setting in record["settings"]:
        path = folder / setting["folder"]
        run = Run.load(path) if (path / "final_scores.json").is_file() else None
        rows.append(SweepRow(setting["values"], path, run))
    return record, rows
