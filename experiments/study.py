"""A paired study on one collected dataset: every arm beside ReBRAC on the same seeds and the same file.

    python -m experiments.study --data DATA --env hopper --dataset random --out OUT --num_seeds 4   # the axis scan
    python -m experiments.study --data DATA --env hopper --dataset random --out OUT --groups kpen lp --detach
    python -m experiments.study --status OUT     # progress and the paired table so far, from any shell
    python -m experiments.study --report OUT     # rewrite OUT/report.md and report.json from the runs on disk

DATA holds `<env>_random.hdf5`, `<env>_medium.hdf5` and `<env>_expert.hdf5` (made with `offrl.collect`): the arms
train on `<env>_<dataset>.hdf5` and MoReBRAC's world model on all three, the paper's mix. The jobs run through the
job layer (experiments/jobs.py: local processes, or SLURM jobs with `--executor slurm`), one after another unless
`--jobs` says more (the world model first, then ReBRAC, then the groups in the order given, which is GROUPS' order
unless `--groups` names others; a model-based group waits for the world model): a group is one training
program, and a group with `sweep` entries trains its settings as sweep members of that one program
(docs/sweeps.md). Running the same command again skips finished groups and
resumes started ones from their last checkpoint; `--detach` starts it in its own session at nice 10 (its log in
OUT/logs/study.log), so it survives the shell that started it. SIGTERM stops the running jobs (each
checkpoints at the end of its epoch); run again to go on.
Words after `--` go to every training command (the study's own options, `--detach` among them, come before it).
On a CPU the seed loop (`--seed_loop auto`) keeps every arm's warm-up bit-equal to ReBRAC's, and vmapped members
were no faster there (bench/study_speed.py, docs/results/cpu_study_hopper_random).

The report pairs seed k of every arm with seed k of ReBRAC (same key, same file, same evaluation episodes): at
every evaluation both have reached, the difference arm - ReBRAC per seed, then its mean +/- s.e. over seeds.
OUT/jobs.jsonl records each job's wall time, which is what a cell (a setting x its seeds) costs.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import NamedTuple

import numpy as np

from experiments import jobs
from offrl.cli import HelpFormatter

ROOT = Path(__file__).resolve().parent.parent
WORLD_MODEL_KINDS = ("random", "medium", "expert")
CONFIG_OF = {"random": "random", "medium": "medium", "expert": "expert"}  # the config of the nearest D4RL dataset


class Group(NamedTuple):
    """One training program: its script, overrides on the preset, and `sweep` entries whose settings are its arms."""

    algorithm: str  # "rebrac" or "morebrac"
    overrides: tuple[str, ...] = ()
    sweep: tuple[str, ...] = ()
    teaches: str = ""


BASELINE = "rebrac"
STOP_WAIT_S = 300
# The axis scan around the defaults, one axis at a time, in the order of what each can teach: the defaults
# first (every axis is read against them), the penalty (the paper and the authors' code disagree on K and l_p), then
# truncation and the falls, which the defaults keep out of the buffer (docs/results/cpu_rollout_endings), then the
# rollouts' actions, the schedule and the batch. The default of each axis is the `default` group, not a member.
GROUPS = {
    "rebrac": Group("rebrac", teaches="the baseline every arm is paired with"),
    "default": Group("morebrac", teaches="MoReBRAC at the preset's defaults: the reference of every axis"),
    "kpen": Group("morebrac", sweep=("morebrac.K_pen=0.1,0.01",),
                  teaches="the penalty's strength K (default 1; the authors' code 0.01)"),
    "lp": Group("morebrac", sweep=("morebrac.l_p=q0.05",), teaches="the penalty's onset l_p (the authors': q0.05)"),
    "emax": Group("morebrac", sweep=("morebrac.E_max=q0.999,1e9",),
                  teaches="truncation at E_max: later, or never (1e9)"),
    "falls": Group("morebrac", ("--morebrac.keep_falls", "true"), sweep=("morebrac.E_max=q0.99,1e9",),
                   teaches="predicted falls in the buffer (exempt from E_t and E_max), with E_max at q0.99 or off"),
    "done_trunc": Group("morebrac", ("--morebrac.done_at_truncation", "true"),
                        teaches="the last kept transition before a truncation marked done, as the authors' code"),
    "noise": Group("morebrac", sweep=("morebrac.exploration_noise=0,0.3",),
                   teaches="noise on the rollouts' actions (default 0.1)"),
    "warmup": Group("morebrac", ("--morebrac.warmup_updates", "3000"),
                    teaches="a third of the warm-up (3k of the small preset's 10k updates)"),
    "shares": Group("morebrac", ("--morebrac.offline_fraction", "0.4", "--morebrac.synthetic_fraction", "0.5"),
                    teaches="batch shares 40/50/10 against the default 60/30/10"),
    "rollouts_half": Group("morebrac", ("--morebrac.rollouts", "1000"), teaches="half the rollouts per round"),
    "rollouts_double": Group("morebrac", ("--morebrac.rollouts", "4000"), teaches="double the rollouts per round"),
}
SCAN = tuple(GROUPS)
# The six ablation switches against the full method (`default`), as the paper's ablation table: not in the scan.
ABLATIONS = {
    "no_vae": Group("morebrac", ("--morebrac.use_vae", "false"), teaches="without the VAE (no E_t, E_max, penalty)"),
    "no_mc_dropout": Group("morebrac", ("--morebrac.use_mc_dropout", "false"), teaches="without the D_t check"),
    "no_sensitivity": Group("morebrac", ("--morebrac.use_sensitivity", "false"), teaches="without the S_t check"),
    "no_reward_penalty": Group("morebrac", ("--morebrac.use_reward_penalty", "false"),
                               teaches="without the reward penalty"),
    "no_prb": Group("morebrac", ("--morebrac.use_prb", "false"), teaches="without the salient buffer"),
    "no_hybrid_sampling": Group("morebrac", ("--morebrac.hybrid_sampling", "false"),
                                teaches="without hybrid batches"),
}
GROUPS.update(ABLATIONS)


def preset_args(name: str) -> dict:
    """The training and stage-1 overrides of dataset_comparison's preset `name` (one definition of the sizes)."""
    from experiments.dataset_comparison import PRESETS

    preset = PRESETS[name]
    return {"wm": preset["wm"], "train": preset["train"], "eval_every": preset["eval_every"]}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--status", metavar="OUT", type=Path, help="print OUT's progress and paired table, and exit")
    parser.add_argument("--report", metavar="OUT", type=Path, help="rewrite OUT/report.md from its runs, and exit")
    parser.add_argument("--data", type=Path, help="the folder of the collected <env>_<kind>.hdf5 files")
    parser.add_argument("--env", default="hopper", choices=["hopper", "halfcheetah", "walker2d"])
    parser.add_argument("--dataset", default="random", choices=list(CONFIG_OF), help="the file the arms train on")
    parser.add_argument("--out", type=Path, help="the study's folder: world_models/, runs/, logs/, report.md")
    parser.add_argument("--preset", default="small", choices=["small", "toy", "short", "full"],
                        help="sizes and updates (experiments/dataset_comparison.py's PRESETS)")
    parser.add_argument("--groups", nargs="+", default=list(SCAN), choices=list(GROUPS),
                        help="the groups to train, in this order (rebrac is always trained first)")
    parser.add_argument("--num_seeds", type=int, default=4, help="seeds of every arm (seeds seed .. seed + n - 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval_seed", type=int,
                        help="episode j of every evaluation resets with eval_seed + j, the same for every arm "
                             "(default: ReBRAC's in this study once it has run, else 42)")
    parser.add_argument("--synthesis_draw", type=int, default=0,
                        help="train the MoReBRAC groups on another draw of the rollouts' randomness "
                             "(morebrac.synthesis_draw), as runs <group>_draw<N> beside the draw-0 ones, paired with "
                             "the same ReBRAC: how far an arm moves by its draw alone")
    parser.add_argument("--seed_loop", default="auto", choices=["auto", "on", "off"],
                        help="off: vmap a program's members (faster on a CPU, not bit-identical across counts)")
    parser.add_argument("--wm_time_limit_minutes", type=float, default=4.0,
                        help="guard on stage 1's dynamics (4: as dataset_comparison)")
    parser.add_argument("--detach", action="store_true", help="run in the background (own session, nice 10)")
    parser.add_argument("--jobs", type=int, help="jobs at once (default: 1 locally, the SLURM array parallelism)")
    jobs.add_executor_arguments(parser, "OUT/logs/<job>.log and <job>.submitit/")
    parser.add_argument("extra", nargs="*", help="after --: overrides for every training command")
    args = parser.parse_args(argv)
    if not (args.status or args.report):
        if args.out is None or args.data is None:
            parser.error("--out and --data are required")
        needed = [args.dataset] + (list(WORLD_MODEL_KINDS) if any(GROUPS[g].algorithm != "rebrac"
                                                                  for g in args.groups) else [])
        missing = [str(data_file(args, k)) for k in dict.fromkeys(needed) if not data_file(args, k).is_file()]
        if missing:
            parser.error(f"no dataset file {', '.join(missing)}: collect it with python -m offrl.collect")
        if args.num_seeds < 2:
            parser.error("--num_seeds must be at least 2: a paired standard error needs two seeds")
        if args.synthesis_draw < 0:
            parser.error(f"--synthesis_draw must be 0 or more, got {args.synthesis_draw}")
    return args


def data_file(args, kind: str) -> Path:
    return args.data / f"{args.env}_{kind}.hdf5"


class Job(NamedTuple):
    name: str
    command: list[str]
    run_dir: Path | None  # training jobs: skipped when finished, resumed from their checkpoint when started
    needs: tuple[str, ...] = ()  # jobs that must have ended well first
    group: str = ""  # the GROUPS entry a training job trains (its name without a --synthesis_draw suffix)


def study_eval_seed(args, out: Path) -> int:
    """The evaluation episodes' seed of every arm: the baseline's, once it has run, so that arms started later (with
    another default, or another --eval_seed) still face ReBRAC's episodes; before that --eval_seed."""
    config = out / "runs" / BASELINE / "config.yaml"
    if config.exists():
        import yaml

        held = yaml.safe_load(config.read_text()).get("eval_seed")
        if held is not None:
            if args.eval_seed is not None and args.eval_seed != held:
                raise SystemExit(f"error: --eval_seed {args.eval_seed}, but this study's ReBRAC was evaluated with "
                                 f"eval_seed {held} ({config}); every arm is evaluated on ReBRAC's episodes: drop "
                                 f"--eval_seed, or start another --out")
            return int(held)
    return 42 if args.eval_seed is None else args.eval_seed


def plan(args) -> list[Job]:
    """The world model's job (when a model-based group runs), ReBRAC's, then each group's, in order."""
    py, out = sys.executable, args.out.resolve()
    preset = preset_args(args.preset)
    common = ["--config", str(ROOT / "configs" / f"{args.env}_{CONFIG_OF[args.dataset]}.yaml"), "--dataset", "",
              "--dataset_path", str(data_file(args, args.dataset).resolve()), "--env", args.env,
              "--eval_seed", str(study_eval_seed(args, out))]
    files = ",".join(str(data_file(args, k).resolve()) for k in WORLD_MODEL_KINDS)
    wm = ["--world_model.datasets", "[]", "--world_model.dataset_paths", f"[{files}]",
          "--world_model.cache_dir", str(out / "world_models"),
          "--world_model.time_limit_minutes", str(args.wm_time_limit_minutes), *preset["wm"]]
    names = [BASELINE] + [g for g in args.groups if g != BASELINE]
    jobs = []
    if any(GROUPS[g].algorithm != "rebrac" for g in names):
        jobs.append(Job("stage1", [py, "-m", "world_model.train", *common, *wm], None))
    for group_name in names:
        group = GROUPS[group_name]
        model_based = group.algorithm != "rebrac"
        draw = ["--morebrac.synthesis_draw", str(args.synthesis_draw)] if model_based and args.synthesis_draw else []
        name = f"{group_name}_draw{args.synthesis_draw}" if draw else group_name
        command = [py, str(ROOT / "algorithms" / f"{group.algorithm}.py"), *common, "--num_seeds", str(args.num_seeds),
                   "--seed", str(args.seed), "--seed_loop", args.seed_loop, "--eval_every", str(preset["eval_every"]),
                   "--output_dir", str(out / "runs"), "--run_name", name, "--wandb_mode", "disabled",
                   *preset["train"].get("all", []), *preset["train"].get(group.algorithm, []), *group.overrides,
                   *draw, *[word for entry in group.sweep for word in ("--sweep", entry)], *args.extra]
        if model_based:
            command += wm
        jobs.append(Job(name, command, out / "runs" / name, ("stage1",) if model_based else (), group_name))
    return jobs


def finished(run_dir: Path) -> bool:
    """A plain run's final scores, or every setting's of a sweep."""
    sweep = run_dir / "sweep.json"
    if sweep.exists():
        folders = [s["folder"] for s in json.loads(sweep.read_text())["settings"]]
        return all((run_dir / f / "final_scores.json").exists() for f in folders)
    return (run_dir / "final_scores.json").exists()


def command_now(job: Job) -> list[str] | None:
    """What to run for `job` now: None when it is done, `--resume` when it has a checkpoint."""
    if job.run_dir is None:
        return job.command  # stage 1 reuses its cache entry when it exists, in seconds
    if finished(job.run_dir):
        return None
    if (job.run_dir / "checkpoint.msgpack").exists():
        return [job.command[0], job.command[1], "--resume", str(job.run_dir)]
    if job.run_dir.exists():  # started, never checkpointed: nothing to keep
        shutil.rmtree(job.run_dir)
    return job.command


class Study:
    """The study's jobs through the job layer (experiments/jobs.py: local processes or SLURM jobs), one at a time
    unless `--jobs` says more, each job's end a row of OUT/jobs.jsonl and a fresh report."""

    def __init__(self, args):
        self.args, self.out = args, args.out.resolve()
        for sub in ("logs", "runs"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        self.jobs = plan(args)
        self.recorded: set[str] = set()
        self.states: dict[str, jobs.JobState] = {}  # the job layer's, as of its last tick

    def note(self, text: str) -> None:
        with open(self.out / "logs" / "study.log", "a") as f:
            f.write(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M:%S} {text}\n")

    def layer_jobs(self, gpu_shared: bool) -> list[jobs.Job]:
        env = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"} if gpu_shared else {}  # several programs on one GPU
        return [jobs.Job(job.name, functools.partial(command_now, job), self.out / "logs" / f"{job.name}.log",
                         needs=job.needs, env=env, log_command=True) for job in self.jobs]

    def record(self, state: jobs.JobState, now: float) -> None:
        """A row of jobs.jsonl for a job that ran (a stopped job's part too: the cost sums its rows)."""
        job = next(j for j in self.jobs if j.name == state.job.name)
        code = state.returncode if state.returncode is not None else getattr(state.handle, "returncode", None)
        row = {"job": job.name, "exit": code, "seconds": round((state.ended or now) - state.started, 1),
               "resumed": resumed(state.job.log), "members": members(job, self.args),
               "ended": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M:%S}"}
        with open(self.out / "jobs.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        self.recorded.add(job.name)

    def on_tick(self, states: dict[str, jobs.JobState]) -> None:
        self.states = states
        ended = [s for s in states.values() if s.state in ("done", "failed") and s.started and s.handle is not None
                 and s.job.name not in self.recorded]
        for state in ended:
            self.record(state, time.monotonic())
        if ended:
            write_report(self.out)

    def run(self) -> int:
        a = self.args
        # stopped, a job gets the minutes that a CPU epoch of a small-preset arm can take to end with its checkpoint
        executor = jobs.SlurmExecutor(jobs.slurm_settings(a)) if a.executor == "slurm" else \
            jobs.LocalExecutor(stop_wait_s=STOP_WAIT_S)
        parallel = a.jobs or (executor.settings.array_parallelism if a.executor == "slurm" else 1)
        layer = self.layer_jobs(gpu_shared=a.executor == "local" and parallel > 1)
        try:
            with jobs.sigterm_as_exit():
                states = jobs.run_jobs(layer, executor, parallel, say=self.note, summary_every_s=1800,
                                       on_tick=self.on_tick)
        except (KeyboardInterrupt, SystemExit):  # the running jobs were stopped; their checkpoints stand
            now = time.monotonic()
            for state in self.states.values():
                if state.state == "running":
                    self.record(state, now)
            self.note("stopped; run the same command again to resume")
            write_report(self.out)
            return 1
        self.on_tick(states)
        write_report(self.out)
        failed = [name for name, s in states.items() if s.state == "failed"]
        self.note("finished" + (f"; failed: {', '.join(failed)}" if failed else ""))
        return 1 if failed else 0


def resumed(log: Path) -> bool:
    """Whether the last start of a job (its last `$ command` line in the log) resumed a run."""
    lines = [line for line in log.read_text(errors="replace").splitlines() if "$ " in line] if log.exists() else []
    return bool(lines) and "--resume" in lines[-1]


def members(job: Job, args) -> int:
    """Settings x seeds of a training job (0 for stage 1)."""
    if job.run_dir is None:
        return 0
    grid = 1
    for entry in GROUPS[job.group].sweep:
        grid *= len(entry.partition("=")[2].split(","))
    return grid * args.num_seeds


# the report
def arms(out: Path) -> dict[str, Path]:
    """{arm label: plain run folder} of every run under out/runs, a sweep's settings as arms of their own."""
    found = {}
    group_of = lambda name: name.rsplit("_draw", 1)[0]  # a --synthesis_draw run sorts beside its group's draw 0
    order = lambda d: (list(GROUPS).index(group_of(d.name)) if group_of(d.name) in GROUPS else len(GROUPS), d.name)
    for run_dir in sorted((out / "runs").iterdir(), key=order) if (out / "runs").exists() else []:
        sweep = run_dir / "sweep.json"
        if sweep.exists():
            for s in json.loads(sweep.read_text())["settings"]:
                values = ", ".join(f"{k.rpartition('.')[2]}={v:g}" if isinstance(v, float) else
                                   f"{k.rpartition('.')[2]}={v}" for k, v in s["values"].items())
                found[f"{run_dir.name}: {values}"] = run_dir / s["folder"]
        elif (run_dir / "metrics.jsonl").exists() or (run_dir / "config.yaml").exists():
            found[run_dir.name] = run_dir
    return found


def evaluations(run_dir: Path) -> dict[int, np.ndarray]:
    """{updates: per-seed normalised scores} of every evaluation logged so far."""
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if '"eval/normalized_score"' in line:
            record = json.loads(line)
            out[record["updates"]] = np.asarray(record["eval/normalized_score"], np.float64)
    return out


def paired(arm: dict[int, np.ndarray], base: dict[int, np.ndarray]) -> dict[int, tuple[float, float, int]]:
    """{updates: (mean, s.e., seeds)} of arm - base per seed at every evaluation both have."""
    out = {}
    for updates in sorted(set(arm) & set(base)):
        n = min(len(arm[updates]), len(base[updates]))
        d = arm[updates][:n] - base[updates][:n]
        out[updates] = (float(d.mean()), float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"), n)
    return out


def configured_updates(run_dir: Path) -> int | None:
    import yaml

    path = run_dir / "config.yaml"
    if not path.exists():
        return None
    config = yaml.safe_load(path.read_text())
    return int(config["num_epochs"]) * int(config["updates_per_epoch"])


def study_table(out: Path) -> dict:
    """Every arm's paired differences to ReBRAC, its final scores and whether it has finished."""
    found = arms(out)
    if BASELINE not in found:
        return {"arms": {}}
    base = evaluations(found[BASELINE])
    table = {}
    for label, run_dir in found.items():
        scores = evaluations(run_dir)
        total = configured_updates(run_dir)
        last = max(scores) if scores else 0
        table[label] = {"folder": str(run_dir.relative_to(out)), "finished": (run_dir / "final_scores.json").exists(),
                        "updates": last, "of": total,
                        "scores": scores[last].tolist() if scores else [],
                        "paired": {str(u): v for u, v in paired(scores, base).items()} if label != BASELINE else {}}
    return {"arms": table}


def fmt(value: tuple[float, float, int] | list | None) -> str:
    return f"{value[0]:+.1f} +/- {value[1]:.1f}" if value else ""


def write_report(out: Path) -> str:
    """report.json and report.md: arm x paired difference at the end and at every evaluation; returns the text."""
    table = study_table(out)
    (out / "report.json").write_text(json.dumps(table, indent=2) + "\n")
    rows = table["arms"]
    launches = json.loads((out / "study.json").read_text()) if (out / "study.json").exists() else []
    lines = [f"# Paired study in {out.name}", "", *[f"- {x['started']}: `{x['command']}` at {x['commit']} "
                                                    f"({x['machine']})" for x in launches], "",
             "Arm minus ReBRAC per seed (same seeds and file), mean +/- s.e. over seeds, in D4RL normalised points.",
             "", "| arm | state | updates | seeds | score mean +/- std | paired difference at the last evaluation |",
             "|---|---|--:|--:|--:|--:|"]
    for label, r in rows.items():
        state = "finished" if r["finished"] else "running or waiting"
        s = np.asarray(r["scores"])
        score = f"{s.mean():.1f} +/- {s.std():.1f}" if len(s) else ""
        last = r["paired"].get(str(r["updates"]))
        reached = f"{r['updates']:,} of {r['of']:,}" if r["of"] else f"{r['updates']:,}"
        lines.append(f"| {label} | {state} | {reached} | {len(s)} | {score} | {fmt(last)} |")
    every = sorted({int(u) for r in rows.values() for u in r["paired"]})
    if every:
        lines += ["", "## Paired difference at every evaluation", "",
                  "| arm | " + " | ".join(f"{u // 1000}k" if u % 1000 == 0 else str(u) for u in every) + " |",
                  "|---|" + "--:|" * len(every)]
        for label, r in rows.items():
            if label != BASELINE:
                lines.append(f"| {label} | " + " | ".join(fmt(r["paired"].get(str(u))) for u in every) + " |")
    jobs = out / "jobs.jsonl"
    if jobs.exists():
        lines += ["", "## Jobs (wall time of each process; a resumed job's time is the sum of its rows)", "",
                  "| job | exit | seconds | members | resumed | ended (UTC) |", "|---|--:|--:|--:|---|---|"]
        for j in map(json.loads, jobs.read_text().splitlines()):
            lines.append(f"| {j['job']} | {j['exit']} | {j['seconds']:.0f} | {j['members']} | {j['resumed']} | "
                         f"{j['ended']} |")
    text = "\n".join(lines) + "\n"
    (out / "report.md").write_text(text)
    if every:
        plot_paired(rows, out / "paired.png", out.name)
    return text


def plot_paired(rows: dict, path: Path, title: str) -> None:
    """Each arm's paired difference to ReBRAC over training, mean with a +/- 1 s.e. band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for label, r in rows.items():
        if not r["paired"]:
            continue
        updates = sorted(int(u) for u in r["paired"])
        mean, se = (np.array([r["paired"][str(u)][i] for u in updates]) for i in (0, 1))
        ax.plot(updates, mean, marker="o", label=label)
        ax.fill_between(updates, mean - se, mean + se, alpha=0.15)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("gradient updates")
    ax.set_ylabel("arm - ReBRAC, D4RL normalised points")
    ax.set_title(f"{title}: paired difference (mean +/- s.e. over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def code_commit() -> str:
    """The commit of the code that runs: git's, or the COMMIT file of an exported copy (git archive)."""
    try:
        found = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                               timeout=10, check=False).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        found = ""
    if not found and (ROOT / "COMMIT").exists():
        found = (ROOT / "COMMIT").read_text().strip()
    return found or "unknown"


def detach(argv: list[str], out: Path) -> int:
    """Start this command again without --detach, in its own session at nice 10, its output in the study's log."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    command = ["nice", "-n", "10", sys.executable, "-m", "experiments.study", *[a for a in argv if a != "--detach"]]
    with open(out / "logs" / "study.out", "ab") as log:
        child = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT,
                                 start_new_session=True)
    (out / "study.pid").write_text(f"{child.pid}\n")
    print(f"study running in the background, pid {child.pid} (kill -TERM {child.pid} stops it); "
          f"progress: python -m experiments.study --status {out}")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.status or args.report:
        folder = args.status or args.report
        if not (folder / "runs").exists():
            print(f"error: {folder} holds no study (no runs/ folder); give the --out of a study", file=sys.stderr)
            return 1
        text = write_report(folder)
        if args.status:
            log = folder / "logs" / "study.log"
            print(text + ("\n## Log\n\n" + "\n".join(log.read_text().splitlines()[-10:]) if log.exists() else ""))
        return 0
    if args.detach:
        return detach(argv, args.out)
    (args.out / "logs").mkdir(parents=True, exist_ok=True)
    study = Study(args)
    launches = json.loads((args.out / "study.json").read_text()) if (args.out / "study.json").exists() else []
    launches.append({"command": f"python -m experiments.study {' '.join(argv)}", "commit": code_commit(),
                     "machine": f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}",
                     "started": f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC"})
    (args.out / "study.json").write_text(json.dumps(launches, indent=2) + "\n")
    study.note(f"started: python -m experiments.study {' '.join(argv)}")
    return study.run()


if __name__ == "__main__":
    sys.exit(main())
