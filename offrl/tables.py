"""The paper's tables and learning curves from run folders, and the plan of runs that fills them.

    python -m offrl.tables plan --num_seeds 5 [--ablation] [--run [--jobs N]]  # the training commands (or run them)
    python -m offrl.tables main runs/ --out docs/results              # main.md, main.csv
    python -m offrl.tables ablation runs/ --out docs/results          # ablation.md, ablation.csv
    python -m offrl.tables curves runs/ --out docs/results            # curves_<dataset type>.png

`plan` skips finished runs and continues started ones with `--resume`, runs the time limit stopped included.
`make table` runs the last three. Scores are the final D4RL normalised scores (x 100) of final_scores.json;
curves come from metrics.jsonl's evaluations. How runs become cells, which runs may be pooled over seeds and
which are refused: `offrl/results.py`. Every builder prints the run folders behind each cell.

Main table: rows are datasets grouped by type (random, medium, medium-replay, medium-expert, expert, full-replay),
each group followed by its average, then the average over all D4RL rows; datasets that are not D4RL names go last
(type "other") and into no average. An average is shown only for an algorithm that has every row it averages.
Cells are mean +/- std over seeds; per row the best is bold and the second underlined, compared at the printed
precision (ties share the mark). Only full MoReBRAC goes into the main table; its ablation variants (told apart
by config.yaml's morebrac flags) go into the ablation table, as mean over seeds and % change against full
MoReBRAC on the same dataset; its average row is the mean over datasets and the % change of that mean.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from offrl.envs import DATASET_TYPES
from offrl.results import (
    ABLATION_FLAGS,
    ALGORITHMS,
    Cell,
    TableError,
    dataset_row,
    find_runs,
    flatten_config,
    group_cells,
    row_order,
)

REPO = Path(__file__).resolve().parents[1]
DASH = "–"


# plan
@dataclass
class PlannedRun:
    name: str
    algorithm: str
    config: str
    settings: dict  # the schedule fields set on the command line: num_seeds, seed, num_epochs, updates_per_epoch
    flags_off: list[str]  # MoReBRAC ablation flags switched off
    output_dir: str
    extra: list[str]

    @property
    def folder(self) -> Path:
        return Path(self.output_dir) / self.name

    def argv(self, python: str = "python", scripts: str = "algorithms") -> list[str]:
        script = f"{scripts}/{self.algorithm}.py"
        if (self.folder / "config.yaml").exists():  # started before: continue it with its own config
            return [python, script, "--resume", str(self.folder)]
        settings = [x for key, value in self.settings.items() for x in (f"--{key}", str(value))]
        flags = [x for flag in self.flags_off for x in (f"--morebrac.{flag}", "false")]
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
        if not isinstance(saved.get(self.algorithm), dict):
            wrong.append(f"no {self.algorithm} section")
        elif self.algorithm == "morebrac":
            off = [flag for flag in ABLATION_FLAGS if not saved["morebrac"].get(flag, True)]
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
    full MoReBRAC and MoReBRAC with each flag off, named morebrac-<slug>-<dataset>."""
    settings = {"num_seeds": num_seeds, "seed": seed, "num_epochs": num_epochs, "updates_per_epoch": updates_per_epoch}
    settings = {k: v for k, v in settings.items() if v is not None}
    variants = [(alg, alg, []) for alg in algorithms]
    if ablation:
        if "morebrac" not in algorithms:
            variants.append(("morebrac", "morebrac", []))
        variants += [("morebrac", f"morebrac-{slug}", [flag]) for flag, (slug, _) in ABLATION_FLAGS.items()]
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
    missing = sorted({run.algorithm for run in todo if not (REPO / "algorithms" / f"{run.algorithm}.py").exists()})
    if conflicts or missing:
        raise TableError(f"not running: {len(conflicts)} conflicting folders"
                         + (f", no script for {missing} in algorithms/" if missing else ""))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    with sigterm_as_exit():
        if args.jobs > 1:
            failed = run_commands(todo, args.jobs, env)
        else:  # subprocess.run kills its child on any exception, SystemExit included
            failed = []
            for i, run in enumerate(todo):
                print(f"[{i + 1}/{len(todo)}] {run.name}", flush=True)
                if subprocess.run(run.argv(sys.executable, str(REPO / "algorithms")), check=False,
                                  env=env).returncode:
                    failed.append(run.name)
    if failed:
        print(f"{len(failed)} of {len(todo)} runs failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


def run_commands(todo: list[PlannedRun], jobs: int, env: dict) -> list[str]:
    """Run `jobs` of the planned runs at a time, each logging to <output_dir>/<name>.log; the names that failed.

    Several processes sharing one GPU must not each preallocate JAX's default 75% of its memory, so each gets
    1 / jobs of 90% (XLA_PYTHON_CLIENT_MEM_FRACTION) unless the caller set how JAX allocates. They also compile
    at the same time, on the host's CPUs, and a MoReBRAC run's hybrid-phase program is a long compile: many at
    once slow each other down (docs/benchmarks.md), so a few jobs, not one per run, is the setting to start from."""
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
                    proc = subprocess.Popen(run.argv(sys.executable, str(REPO / "algorithms")), stdout=out,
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
    """SIGTERM raises SystemExit here, as Ctrl-C raises KeyboardInterrupt, so that the runs `plan --run` started
    are stopped on the way out. A job scheduler or `kill` signals this process alone: without this its runs would
    go on as orphans, each holding its share of the GPU. A stopped run keeps its folder and last checkpoint, and
    the next `plan --run` resumes it. (Signal handlers can only be set from the main thread.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


# tables
def ordered_algorithms(cells: dict[tuple, Cell], chosen: Sequence[str] | None) -> list[str]:
    present = {alg for alg, _, _ in cells}
    if chosen:
        unknown = sorted(set(chosen) - present)
        if unknown:
            raise TableError(f"no runs of {unknown} (present: {sorted(present)})")
        return list(chosen)
    known = [alg for alg in ALGORITHMS if alg in present]
    return known + sorted(present - set(known))


def rank_marks(values: dict[str, float | None], decimals: int) -> dict[str, str]:
    """'best' / 'second' per column of one row, compared at the printed precision; ties share the mark."""
    levels = sorted({round(v, decimals) for v in values.values() if v is not None}, reverse=True)
    marks = dict(zip(levels, ("best", "second")))
    return {k: marks.get(round(v, decimals), "") for k, v in values.items() if v is not None}


def mark(text: str, how: str) -> str:
    return {"best": f"**{text}**", "second": f"<u>{text}</u>"}.get(how, text)


def _time_limited(cells: list[Cell]) -> str:
    """A sentence naming the cells whose runs stopped at the time limit ('' when none did)."""
    stopped = sorted(c.label for c in cells if c.stopped_at_time_limit)
    return (f" Stopped at the time limit before their configured updates, so shown at the updates they reached: "
            f"{'; '.join(stopped)}." if stopped else "")


def _average(cells: list[Cell | None]) -> float | None:
    return None if not cells or any(c is None for c in cells) else float(np.mean([c.mean for c in cells]))


def _spread(cells: list[Cell]) -> str:
    """'after N updates, k seeds' for the cells of a table, listing the cells that differ from the majority."""
    parts = []
    for what, value in (("updates", lambda c: c.updates), ("seeds", lambda c: len(c.seeds))):
        counts: dict[int, list[Cell]] = {}
        for cell in cells:
            counts.setdefault(value(cell), []).append(cell)
        common = max(counts, key=lambda v: len(counts[v]))
        others = "; ".join(f"{c.label}: {v:,}" for v, cs in sorted(counts.items()) if v != common
                           for c in sorted(cs, key=lambda c: c.label))
        parts.append(f"{common:,} {what}" + (f" (except {others})" if others else ""))
    return ", ".join(parts)


@dataclass
class Table:
    header: list[str]
    markdown: list[list[str]]
    csv_header: list[str]
    csv: list[list]
    note: str
    cells: list[Cell]  # the cells it shows

    def to_markdown(self) -> str:
        lines = ["| " + " | ".join(self.header) + " |", "|:--" + "|--:" * (len(self.header) - 1) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in self.markdown]
        return "\n".join(lines) + "\n\n" + self.note + "\n"

    def write(self, out: Path, stem: str) -> list[Path]:
        out.mkdir(parents=True, exist_ok=True)
        md, table = out / f"{stem}.md", out / f"{stem}.csv"
        md.write_text(self.to_markdown())
        with open(table, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(self.csv_header)
            writer.writerows(self.csv)
        return [md, table]


def _num(value: float | None, decimals: int = 4):
    return "" if value is None else round(value, decimals)


def main_table(cells: dict[tuple, Cell], algorithms: Sequence[str] | None = None, decimals: int = 1) -> Table:
    """The paper's main table from cells of full algorithms (variant ())."""
    cells = {k: c for k, c in cells.items() if not k[1]}
    if not cells:
        raise TableError("no runs for the main table")
    algs = ordered_algorithms(cells, algorithms)
    rows = sorted({row for _, _, row in cells}, key=row_order)
    get = lambda alg, row: cells.get((alg, (), row))
    fmt = f"{{:.{decimals}f}}"
    md, table = [], []

    def add(label: str, kind: str, name: str, by_alg: dict[str, Cell | None], means: dict[str, float | None]):
        marks = rank_marks(means, decimals)
        texts = []
        for alg in algs:
            cell, value = by_alg.get(alg), means[alg]
            text = DASH if value is None else fmt.format(value)
            if cell is not None:
                text += " ± " + fmt.format(cell.std)
            texts.append(mark(text, marks.get(alg, "")))
        md.append([label, *texts])
        row = [kind, name]
        for alg in algs:
            cell = by_alg.get(alg)
            row += [_num(means[alg]), _num(cell.std) if cell else "", len(cell.seeds) if cell else ""]
        table.append(row)

    for kind in (*DATASET_TYPES, "other"):
        group = [row for row in rows if row[1] == kind]
        for row in group:
            by_alg = {alg: get(alg, row) for alg in algs}
            add(row[0], kind, row[0], by_alg, {a: c.mean if c else None for a, c in by_alg.items()})
        if group and kind != "other":
            add(f"*{kind} average*", kind, "average", {},
                {alg: _average([get(alg, row) for row in group]) for alg in algs})
    d4rl = [row for row in rows if row[1] != "other"]
    if d4rl and len({row[1] for row in d4rl}) > 1:
        add("*total average*", "all", "average", {}, {alg: _average([get(alg, row) for row in d4rl]) for alg in algs})
    header = ["Dataset", *(ALGORITHMS.get(a, a) for a in algs)]
    csv_header = ["type", "dataset"] + [f"{ALGORITHMS.get(a, a)} {x}" for a in algs for x in ("mean", "std", "seeds")]
    note = (f"Final D4RL normalised score after {_spread(list(cells.values()))}: mean ± std over seeds. "
            f"Per row, **bold** is the best and <u>underlined</u> the second; {DASH}: no run (an average needs "
            f"every dataset it averages).{_time_limited(list(cells.values()))}")
    return Table(header, md, csv_header, table, note, [c for c in cells.values() if c.algorithm in algs])


def variant_name(variant: tuple[str, ...]) -> str:
    return ", ".join(ABLATION_FLAGS[f][1] for f in variant) if variant else "Full"


def ablation_table(cells: dict[tuple, Cell], decimals: int = 1) -> Table:
    """Full MoReBRAC and its variants: mean over seeds and % change against full on the same dataset."""
    ablated = {row for alg, variant, row in cells if alg == "morebrac" and variant}
    if not ablated:
        raise TableError("no MoReBRAC runs with an ablation flag off (config.yaml's morebrac section)")
    cells = {k: c for k, c in cells.items() if k[0] == "morebrac" and k[2] in ablated}
    order = list(ABLATION_FLAGS)
    variants = sorted({v for _, v, _ in cells} | {()}, key=lambda v: (len(v), [order.index(f) for f in v]))
    rows = sorted(ablated, key=row_order)
    fmt = f"{{:.{decimals}f}}"
    md, table = [], []

    def add(label: str, name: str, means: dict[tuple, float | None], seeds: dict[tuple, int | str]):
        full = means.get(())
        texts, row = [], [name]
        for v in variants:
            value = means[v]
            change = None if value is None or full is None or v == () or full == 0 else 100 * (value - full) / abs(full)
            text = DASH if value is None else fmt.format(value)
            texts.append(text + ("" if change is None else f" ({change:+.1f}%)"))
            row += [_num(value), _num(change, 2), seeds[v]]
        md.append([label, *texts])
        table.append(row)

    for row in rows:
        found = {v: cells.get(("morebrac", v, row)) for v in variants}
        add(row[0], row[0], {v: c.mean if c else None for v, c in found.items()},
            {v: len(c.seeds) if c else "" for v, c in found.items()})
    if len(rows) > 1:
        add("*average*", "average", {v: _average([cells.get(("morebrac", v, row)) for row in rows])
                                     for v in variants}, {v: "" for v in variants})
    header = ["Dataset", *(variant_name(v) for v in variants)]
    csv_header = ["dataset"] + [f"{variant_name(v)} {x}" for v in variants for x in ("mean", "change %", "seeds")]
    note = (f"MoReBRAC ablations: final D4RL normalised score after {_spread(list(cells.values()))}, mean over "
            f"seeds, and in brackets the change against full MoReBRAC on the same dataset, 100 (variant - full) / "
            f"|full|. The average row compares the means over datasets; {DASH}: no run."
            f"{_time_limited(list(cells.values()))}")
    return Table(header, md, csv_header, table, note, list(cells.values()))


# curves
def plot_curves(cells: dict[tuple, Cell], out: Path, algorithms: Sequence[str] | None = None,
                band: str = "std") -> tuple[list[Path], list[Cell]]:
    """One PNG per dataset type, a panel per dataset, a line per algorithm: the mean over seeds of the
    normalised score against updates, with a +/- std or min-max band over seeds. Returns the files and the
    cells drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    cells = {k: c for k, c in cells.items() if not k[1]}
    if not cells:
        raise TableError("no runs for the curves")
    algs = ordered_algorithms(cells, algorithms)
    palette = plt.get_cmap("tab10").colors
    colors = {alg: palette[i % len(palette)] for i, alg in
              enumerate([*ALGORITHMS, *(a for a in algs if a not in ALGORITHMS)]) if alg in algs}
    rows = sorted({row for alg, _, row in cells if alg in algs}, key=row_order)
    out.mkdir(parents=True, exist_ok=True)
    written, used = [], []
    for kind in (*DATASET_TYPES, "other"):
        group = [row for row in rows if row[1] == kind]
        if not group:
            continue
        fig, axes = plt.subplots(1, len(group), figsize=(4.6 * len(group), 4.2), squeeze=False, layout="constrained")
        for ax, row in zip(axes[0], group):
            for alg in algs:
                cell = cells.get((alg, (), row))
                if cell is None:
                    continue
                updates, scores = cell.curve()
                if not len(updates):
                    continue
                used.append(cell)
                mean = scores.mean(1)
                low, high = ((mean - scores.std(1), mean + scores.std(1)) if band == "std"
                             else (scores.min(1), scores.max(1)))
                ax.plot(updates, mean, color=colors[alg], label=ALGORITHMS.get(alg, alg),
                        marker="o" if len(updates) < 20 else None, markersize=3)
                ax.fill_between(updates, low, high, color=colors[alg], alpha=0.2, linewidth=0)
            ax.set_title(row[0])
            ax.set_xlabel("gradient updates")
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
            ax.grid(alpha=0.3)
        axes[0][0].set_ylabel("D4RL normalised score")
        handles = {}
        for ax in axes[0]:
            handles.update(zip(*reversed(ax.get_legend_handles_labels())))
        # at most 3 entries per panel's width in a row, so a one-panel figure's legend wraps instead of being cut
        fig.legend(handles.values(), handles.keys(), loc="outside lower center", ncol=min(len(handles), 3 * len(group)),
                   frameon=False)
        spread = "mean ± std" if band == "std" else "mean, min-max"
        fig.suptitle(f"{kind} datasets ({spread} over seeds)")
        path = out / f"curves_{kind}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written, used


# command line
def load_cells(args, log: Callable = print) -> dict[tuple, Cell]:
    runs = find_runs(args.runs, log)
    if not runs:
        raise TableError(f"no finished runs in {' '.join(map(str, args.runs))}")
    return group_cells(runs, args.updates, log)


def report(cells: list[Cell], what: str) -> None:
    print(f"{what}: {len(cells)} cells")
    algs = [*ALGORITHMS, *sorted({c.algorithm for c in cells} - set(ALGORITHMS))]
    order = list(ABLATION_FLAGS)
    key = lambda c: (row_order(c.row), algs.index(c.algorithm), len(c.variant), [order.index(f) for f in c.variant])
    for cell in sorted(cells, key=key):
        print("  " + cell.describe())


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(prog="python -m offrl.tables", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", help="print (or --run) the training commands; arguments after -- are passed on")
    plan.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=list(ALGORITHMS), metavar="ALG",
                      help=f"default: all of {' '.join(ALGORITHMS)}")
    plan.add_argument("--datasets", nargs="*", default=[],
                      help="config names (hopper_medium) or files; default: every D4RL config in configs/")
    plan.add_argument("--num_seeds", type=int, default=5, help="seeds vmapped in each run (default 5)")
    plan.add_argument("--seed", type=int)
    plan.add_argument("--num_epochs", type=int)
    plan.add_argument("--updates_per_epoch", type=int)
    plan.add_argument("--output_dir", default="runs")
    plan.add_argument("--ablation", action="store_true", help="add MoReBRAC with each ablation flag off")
    plan.add_argument("--run", action="store_true", help="run the commands one after another (finished: skipped)")
    plan.add_argument("--jobs", type=int, default=1,
                      help="with --run: this many runs at a time, each logging to <output_dir>/<name>.log")
    for name, help_ in (("main", "main table: main.md, main.csv"), ("ablation", "ablation.md, ablation.csv"),
                        ("curves", "curves_<type>.png")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("runs", nargs="+", help="run folders, or folders holding them (searched recursively)")
        p.add_argument("--out", type=Path, default=Path("docs/results"))
        p.add_argument("--updates", type=int, help="use only runs whose final evaluation was after N updates")
        if name != "ablation":
            p.add_argument("--algorithms", nargs="+", help="columns / lines and their order (default: all found)")
        if name == "curves":
            p.add_argument("--band", choices=("std", "minmax"), default="std")
        else:
            p.add_argument("--decimals", type=int, default=1)
    args = parser.parse_args(argv)
    if extra and args.command != "plan":
        parser.error("arguments after -- are for plan only")
    try:
        if args.command == "plan":
            return plan_main(args, extra)
        cells = load_cells(args)
        if args.command == "curves":
            written, used = plot_curves(cells, args.out, args.algorithms, args.band)
            report(used, "curves")
        else:
            table = (main_table(cells, args.algorithms, args.decimals) if args.command == "main"
                     else ablation_table(cells, args.decimals))
            report(table.cells, args.command)
            written = table.write(args.out, args.command)
            print("\n" + table.to_markdown())
    except TableError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(map(str, written)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
