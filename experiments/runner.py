"""The plan of runs that fills the tables, and the job runner that trains them (`python -m experiments.tables plan`).

A planned run is one algorithm (or ablation variant) on one config, all seeds vmapped in one process. The plan
prints its command, or says it is done or in conflict (its folder holds other settings); a started or time-limited
run continues with `--resume`. `--run` runs the commands, `--jobs N` at a time.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from experiments import registry
from experiments.results import TableError, dataset_row, flatten_config, recorded_algorithm, row_order

REPO = Path(__file__).resolve().parents[1]


@dataclass
class PlannedRun:
    name: str
    algorithm: str
    config: str
    settings: dict  # the schedule fields set on the command line: num_seeds, seed, num_epochs, updates_per_epoch
    flags_off: list[str]  # the algorithm's ablation flags (dotted fields) switched off
    output_dir: str
    extra: list[str]

    @property
    def folder(self) -> Path:
        return Path(self.output_dir) / self.name

    def argv(self, python: str = "python", root: str = "") -> list[str]:
        """The command that trains (or continues) this run; the script's path is under `root` when given."""
        script = registry.get(self.algorithm).script
        script = os.path.join(root, script) if root else script
        if (self.folder / "config.yaml").exists():  # started before: continue it with its own config
            return [python, script, "--resume", str(self.folder)]
        settings = [x for key, value in self.settings.items() for x in (f"--{key}", str(value))]
        by_field = {a.field: a for a in registry.ablations(self.algorithm)}
        flags = [x for field in self.flags_off for x in by_field[field].argv()]
        return [python, script, "--config", self.config, *settings, "--output_dir", self.output_dir,
                "--run_name", self.name, *flags, *self.extra]

    def conflict(self) -> str:
        """Why an existing folder of this name is not this run ('' when it is, or when there is none)."""
        path = self.folder / "config.yaml"
        if not path.exists():
            return ""
        saved = yaml.safe_load(path.read_text()) or {}
        wrong = [f"{key}={saved.get(key)} (planned {value})" for key, value in self.settings.items()
                 if saved.get(key) != value]
        flat = flatten_config(saved)
        wrong += [f"{key}={flat[key]!r} (planned {text})" for key, text in _overrides(self.extra)
                  if key in flat and not _same_value(flat[key], text)]
        held = recorded_algorithm(self.folder)
        if held != self.algorithm:
            wrong.append(f"a {held or 'unrecognised'} run (planned {self.algorithm})")
        else:
            off = [a.field for a in registry.ablations(self.algorithm) if a.is_off(flat)]
            if off != self.flags_off:
                wrong.append(f"flags off {off} (planned {self.flags_off})")
        return ", ".join(wrong)


def stopped_at_time_limit(folder: Path) -> bool:
    """Whether the run in `folder` has final scores from a time-limited stop: not done, `--resume` continues it."""
    path = folder / "final_scores.json"
    return path.exists() and bool(json.loads(path.read_text()).get("stopped_at_time_limit", False))


def _overrides(args: Sequence[str]) -> list[tuple[str, str]]:
    """(field, value as written) of `--field value` / `--field=value` pairs in extra command-line arguments."""
    pairs, i = [], 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("--") and "=" in arg:
            pairs.append(tuple(arg[2:].split("=", 1)))
        elif arg.startswith("--") and i + 1 < len(args) and not args[i + 1].startswith("--"):
            pairs.append((arg[2:], args[i + 1]))
            i += 1
        i += 1
    return pairs


def _same_value(saved, text: str) -> bool:
    """Whether a saved config value is what `text` sets on the command line (YAML or numeric equality)."""
    try:
        if yaml.safe_load(text) == saved:
            return True
    except yaml.YAMLError:
        pass
    if isinstance(saved, (int, float)) and not isinstance(saved, bool):
        try:
            return float(text) == float(saved)
        except ValueError:
            return False
    return str(saved) == text


def config_files(datasets: Sequence[str]) -> list[str]:
    """Config paths for names (`hopper_medium`) or paths; none given: every configs/*.yaml of a D4RL dataset."""
    if not datasets:
        found = []
        root = Path("configs") if Path("configs").is_dir() else REPO / "configs"
        for path in sorted(root.glob("*.yaml")):
            row = dataset_row(yaml.safe_load(path.read_text()) or {})
            if row[1] != "other":
                found.append((row_order(row), str(path)))
        return [path for _, path in sorted(found)]
    paths = []
    for name in datasets:
        path = name if name.endswith((".yaml", ".yml")) else f"configs/{name}.yaml"
        if not Path(path).exists():
            raise TableError(f"config {path} not found")
        paths.append(path)
    return paths


def plan_runs(algorithms: Sequence[str], datasets: Sequence[str], num_seeds: int, output_dir: str,
              seed: int | None = None, num_epochs: int | None = None, updates_per_epoch: int | None = None,
              ablation: bool = False, extra: Sequence[str] = ()) -> list[PlannedRun]:
    """One run per algorithm x config (all seeds vmapped in it), named <alg>-<dataset>; with `ablation`, also
    every registered algorithm that has ablation flags, in full and with each flag off, named
    <alg>-<slug>-<dataset>."""
    for name in algorithms:
        registry.get(name)  # an unknown name is an error here, before anything is planned
    settings = {"num_seeds": num_seeds, "seed": seed, "num_epochs": num_epochs, "updates_per_epoch": updates_per_epoch}
    settings = {k: v for k, v in settings.items() if v is not None}
    variants = [(alg, alg, []) for alg in algorithms]
    if ablation:
        for alg in (a for a in registry.ALGORITHMS if a.ablations):
            if alg.name not in algorithms:
                variants.append((alg.name, alg.name, []))
            variants += [(alg.name, f"{alg.name}-{a.slug}", [a.field]) for a in alg.ablations]
    planned = []
    for config in config_files(datasets):
        raw = yaml.safe_load(Path(config).read_text()) or {}
        label = raw.get("dataset") or Path(raw.get("dataset_path") or config).stem
        for alg, prefix, off in variants:
            planned.append(PlannedRun(f"{prefix}-{label}", alg, config, settings, off, output_dir, list(extra)))
    return planned


def plan_main(args, extra: list[str]) -> int:
    planned = plan_runs(args.algorithms, args.datasets, args.num_seeds, args.output_dir, args.seed,
                        args.num_epochs, args.updates_per_epoch, args.ablation, extra)
    todo, conflicts = [], []
    for run in planned:
        conflict = run.conflict()
        if conflict:
            conflicts.append(run)
            print(f"# conflict: {run.folder} exists with {conflict}; pick another --output_dir")
        elif (run.folder / "final_scores.json").exists() and not stopped_at_time_limit(run.folder):
            print(f"# done: {run.folder}")
        else:
            if stopped_at_time_limit(run.folder):
                print(f"# stopped at the time limit: {run.folder}; continued by")
            todo.append(run)
            print(" ".join(run.argv()))
    if not args.run:
        return 0
    if args.jobs < 1:
        raise TableError(f"--jobs must be at least 1, got {args.jobs}")
    missing = sorted({registry.get(run.algorithm).script for run in todo
                      if not (REPO / registry.get(run.algorithm).script).exists()})
    if conflicts or missing:
        raise TableError(f"not running: {len(conflicts)} conflicting folders"
                         + (f", no script {', '.join(missing)}" if missing else ""))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    with sigterm_as_exit():
        if args.jobs > 1:
            failed = run_commands(todo, args.jobs, env)
        else:  # subprocess.run kills its child on any exception, SystemExit included
            failed = []
            for i, run in enumerate(todo):
                print(f"[{i + 1}/{len(todo)}] {run.name}", flush=True)
                if subprocess.run(run.argv(sys.executable, str(REPO)), check=False,
                                  env=env).returncode:
                    failed.append(run.name)
    if failed:
        print(f"{len(failed)} of {len(todo)} runs failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


def run_commands(todo: list[PlannedRun], jobs: int, env: dict) -> list[str]:
    """Run `jobs` of the planned runs at a time, each logging to <output_dir>/<name>.log; the names that failed.

    Runs sharing one GPU each get 1 / jobs of 90% of its memory unless the caller set how JAX allocates; their
    compiles share the host's CPUs, so a few jobs, not one per run, is the setting to start from."""
    if not {"XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE"} & set(env):
        env = {**env, "XLA_PYTHON_CLIENT_MEM_FRACTION": f"{0.9 / jobs:.3f}"}
    waiting, running, failed = list(todo), [], []
    try:
        while waiting or running:
            while waiting and len(running) < jobs:
                run = waiting.pop(0)
                log = Path(run.output_dir) / f"{run.name}.log"
                log.parent.mkdir(parents=True, exist_ok=True)
                with open(log, "w") as out:
                    proc = subprocess.Popen(run.argv(sys.executable, str(REPO)), stdout=out,
                                            stderr=subprocess.STDOUT, env=env)
                running.append((run, proc))
                print(f"[{len(todo) - len(waiting)}/{len(todo)}] {run.name} started, log {log}", flush=True)
            time.sleep(0.2)
            for run, proc in [r for r in running if r[1].poll() is not None]:
                running.remove((run, proc))
                print(f"{run.name} {'failed' if proc.returncode else 'finished'} (exit {proc.returncode})",
                      flush=True)
                if proc.returncode:
                    failed.append(run.name)
    finally:  # stopped early (Ctrl-C, SIGTERM under sigterm_as_exit, an error): stop the runs still going
        for run, proc in running:
            if proc.poll() is None:
                proc.terminate()
                print(f"{run.name} stopped", file=sys.stderr, flush=True)
        for _, proc in running:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    return failed


@contextlib.contextmanager
def sigterm_as_exit():
    """SIGTERM raises SystemExit here, so the runs `plan --run` started are stopped rather than left as orphans
    holding the GPU; the next `plan --run` resumes them. (Signal handlers can only be set from the main thread.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
