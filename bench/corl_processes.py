"""CORL's own JAX ReBRAC run as N separate processes on one GPU, the way CORL users sweep seeds: total seed-updates/s.

    python bench/corl_processes.py --corl_script .corl/rebrac.py [--processes 1 10 30] [--epochs 8] \
        [--updates 1000] [--size 1000000] [--ours] [--out DIR]

CORL's code is never part of this repository; get its file and keep `.corl/` out of commits:

    git clone https://github.com/corl-team/CORL && cp CORL/algorithms/offline/rebrac.py .corl/rebrac.py

For each N, N copies of the unmodified script start at once (`--train_seed 0..N-1`, CORL's own pyrallis flags).
Each child gets stub modules first on its PYTHONPATH (see _STUBS): `gym.make` gives random D4RL-format data with
hopper's shapes (`--size` rows) and one-step episodes, so the script trains its real networks and losses on it;
`wandb.log` appends `time.perf_counter()` and the epoch to a JSON-lines file per process; `d4rl` has only
`qlearning_dataset`. A launcher restores `jax.tree_map`, which JAX 0.6 removed; nothing else is patched.

A process's updates/s comes from consecutive per-epoch log timestamps, leaving out epoch 0 (compiling) and any
interval with an evaluation: the timed epochs are 2 .. E-1. "Total" sums the processes' rates; the last two
columns count only updates done while every process was in its timed epochs, the figure to trust when the totals
differ. Children run with XLA_PYTHON_CLIENT_PREALLOCATE=false so N fit on one GPU. `--ours` times, after each N's
children exit, this project's vmapped ReBRAC (bench/rebrac_speed.py's timing) for N seeds at the same sizes.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

from offrl.cli import HelpFormatter

_STUBS = {
    "gym.py": '''"""Stub gym for bench/corl_processes.py: random data with hopper's shapes, 1-step episodes."""
import os

import numpy as np

SHAPES = {"hopper": (11, 3), "halfcheetah": (17, 6), "walker2d": (17, 6)}


class Env:
    pass


class _Space:
    def seed(self, seed=None):
        return [seed]


class _Env(Env):
    _max_episode_steps = 1000

    def __init__(self, name):
        self.obs_dim, self.action_dim = SHAPES[name.split("-")[0]]
        self.observation_space, self.action_space = _Space(), _Space()

    def seed(self, seed=None):
        return [seed]

    def get_dataset(self, **kwargs):
        size = int(os.environ["CORL_BENCH_SIZE"])
        rng = np.random.default_rng(0)
        return {"observations": rng.standard_normal((size, self.obs_dim), np.float32),
                "actions": rng.uniform(-1, 1, (size, self.action_dim)).astype(np.float32),
                "rewards": rng.standard_normal(size, np.float32),
                "terminals": rng.random(size) < 0.01,
                "timeouts": np.zeros(size, bool)}

    def reset(self):
        return np.zeros(self.obs_dim, np.float32)

    def step(self, action):
        return np.zeros(self.obs_dim, np.float32), 0.0, True, {}

    def get_normalized_score(self, returns):
        return returns


class _Wrapper(Env):
    def __init__(self, env, f):
        self.env, self.f = env, f

    def __getattr__(self, name):
        return getattr(self.env, name)


class _TransformObservation(_Wrapper):
    def reset(self, **kwargs):
        return self.f(self.env.reset(**kwargs))

    def step(self, action):
        obs, reward, done, info = self.env.step(action)
        return self.f(obs), reward, done, info


class _TransformReward(_Wrapper):
    def reset(self, **kwargs):
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, done, info = self.env.step(action)
        return obs, self.f(reward), done, info


class wrappers:  # noqa: N801
    TransformObservation = _TransformObservation
    TransformReward = _TransformReward


def make(name, **kwargs):
    return _Env(name)
''',
    "d4rl.py": '''"""Stub d4rl for bench/corl_processes.py."""
import numpy as np


def qlearning_dataset(env, dataset=None, **kwargs):
    d = env.get_dataset() if dataset is None else dataset
    return {"observations": d["observations"][:-1], "actions": d["actions"][:-1],
            "next_observations": d["observations"][1:], "rewards": d["rewards"][:-1],
            "terminals": np.asarray(d["terminals"][:-1], bool)}
''',
    "wandb.py": '''"""Stub wandb for bench/corl_processes.py: log() appends perf_counter and scalars to JSON lines."""
import json
import os
import time

import numpy as np


def init(*args, **kwargs):
    return None


def mark_preempting(*args, **kwargs):
    return None


def finish(*args, **kwargs):
    return None


def log(data, step=None, **kwargs):
    t = time.perf_counter()
    record = {"t": t, "step": step, "keys": sorted(data)}
    for key, value in data.items():
        value = np.asarray(value)
        if value.size == 1 and value.dtype.kind in "biuf":
            record[key] = value.reshape(-1)[0].item()
    with open(os.environ["CORL_BENCH_LOG"], "a") as f:
        f.write(json.dumps(record) + "\\n")
''',
    "_corl_launch.py": '''"""Runs CORL's script unmodified as __main__, after restoring aliases newer JAX removed."""
import runpy
import sys

import jax
import jax.tree_util

if not hasattr(jax, "tree_map"):  # removed in JAX 0.6; it was jax.tree_util.tree_map
    jax.tree_map = jax.tree_util.tree_map

script = sys.argv[1]
sys.argv = [script] + sys.argv[2:]
runpy.run_path(script, run_name="__main__")
''',
}


def write_stubs(folder: str) -> None:
    for name, text in _STUBS.items():
        with open(os.path.join(folder, name), "w") as f:
            f.write(text)


def read_log(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def timed_intervals(records: list[dict], updates: int) -> list[tuple[float, float, int]]:
    """(start, end, updates) of each timed epoch, skipping epoch 0 (compile) and intervals holding an evaluation."""
    intervals, previous, evaluated = [], None, False
    for r in records:
        if any(k.startswith("eval/") for k in r["keys"]):
            evaluated = True
            continue
        if previous is not None and not evaluated and previous["epoch"] >= 1 and r["epoch"] == previous["epoch"] + 1:
            intervals.append((previous["t"], r["t"], updates))
        previous, evaluated = r, False
    return intervals


def rate(intervals: list[tuple[float, float, int]]) -> float:
    return sum(u for _, _, u in intervals) / sum(t1 - t0 for t0, t1, _ in intervals)


def common_window(per_process: list[list[tuple[float, float, int]]]) -> tuple[float, float]:
    """Seconds during which every process was in its timed epochs, and the updates done then (pro rata per epoch)."""
    start = max(iv[0][0] for iv in per_process)
    end = min(iv[-1][1] for iv in per_process)
    if end <= start:
        return 0.0, 0.0
    done = 0.0
    for intervals in per_process:
        for t0, t1, u in intervals:
            done += u * max(0.0, min(t1, end) - max(t0, start)) / (t1 - t0)
    return end - start, done


def child_env(args, stubs: str) -> dict:
    env = dict(os.environ, CORL_BENCH_SIZE=str(args.size), PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([stubs] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    return env


def run_processes(args, n: int, stubs: str, out: str) -> list[list[tuple[float, float, int]]]:
    env = child_env(args, stubs)
    flags = ["--dataset_name", args.dataset_name, "--num_epochs", str(args.epochs),
             "--num_updates_on_epoch", str(args.updates), "--batch_size", str(args.batch_size),
             "--eval_every", str(10 * args.epochs + 1000), "--eval_episodes", "1"]
    procs = []
    for i in range(n):
        log, stdout = (os.path.join(out, f"n{n}_proc{i}.{ext}") for ext in ("jsonl", "log"))
        for path in (log, stdout):
            if os.path.exists(path):
                os.remove(path)
        with open(stdout, "w") as f:
            procs.append((subprocess.Popen(
                [sys.executable, os.path.join(stubs, "_corl_launch.py"), args.corl_script, *flags,
                 "--train_seed", str(i)], env=dict(env, CORL_BENCH_LOG=log), stdout=f, stderr=subprocess.STDOUT),
                log, stdout))
    failed = [(p.wait(), stdout) for p, _, stdout in procs]
    failed = [(rc, stdout) for rc, stdout in failed if rc != 0]
    if failed:
        rc, stdout = failed[0]
        with open(stdout) as f:
            tail = f.read()[-3000:]
        sys.exit(f"{len(failed)} of {n} CORL processes failed; the first (exit {rc}, {stdout}) ended with:\n{tail}")
    per_process = [timed_intervals(read_log(log), args.updates) for _, log, _ in procs]
    if not all(per_process):
        sys.exit("no timed epoch: --epochs must be at least 3 (epoch 0 compiles, evaluation follows it)")
    return per_process


def ours(args, seeds: int, data) -> float:
    """Seed-updates/s of this project's ReBRAC for `seeds` vmapped seeds on `data`, timed as bench/rebrac_speed.py."""
    from rebrac_speed import ACTION_DIM, OBS_DIM
    from timing import first_keys, time_epochs

    from algorithms.rebrac import ActorCritic, ReBRACParams, make_epoch

    ac = ActorCritic.create(ReBRACParams(batch_size=args.batch_size), ACTION_DIM)
    keys = first_keys(seeds)
    seconds = time_epochs(lambda k: ac.init(k, OBS_DIM, ACTION_DIM), make_epoch(ac, args.updates), keys, data,
                          max(1, args.epochs - 2))
    return seeds * args.updates / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--corl_script", required=True, help="a copy of CORL's algorithms/offline/rebrac.py")
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 10, 30])
    parser.add_argument("--epochs", type=int, default=8, help="CORL's --num_epochs; epochs 2 .. E-1 are timed")
    parser.add_argument("--updates", type=int, default=1000, help="CORL's --num_updates_on_epoch")
    parser.add_argument("--size", type=int, default=1_000_000, help="transitions in the stub dataset")
    parser.add_argument("--batch_size", type=int, default=1024)
    parser.add_argument("--dataset_name", default="hopper-medium-v2")
    parser.add_argument("--ours", action="store_true", help="also time this project's vmapped ReBRAC, N seeds")
    parser.add_argument("--out", help="keep the children's logs here (default: a temporary folder)")
    args = parser.parse_args()
    # this process times ours between the CORL runs, so it must not take most of the GPU's memory from them
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if args.epochs < 3:
        parser.error("--epochs must be at least 3: epoch 0 compiles and is followed by an evaluation")
    if args.ours:  # found out now, not after the CORL processes ran
        from algorithms.rebrac import ReBRACParams

        policy_freq = ReBRACParams().policy_freq
        if args.updates % policy_freq:
            parser.error(f"--updates {args.updates} must be a multiple of ReBRAC's policy_freq ({policy_freq}) "
                         f"for --ours, whose epochs hold whole groups of updates")
    if not os.path.isfile(args.corl_script):
        parser.error(f"--corl_script {args.corl_script}: no such file (see this script's docstring)")
    args.corl_script = os.path.abspath(args.corl_script)
    with tempfile.TemporaryDirectory(prefix="corl-bench-") as tmp:
        stubs, out = os.path.join(tmp, "stubs"), args.out or os.path.join(tmp, "logs")
        os.makedirs(stubs)
        os.makedirs(out, exist_ok=True)
        write_stubs(stubs)
        probe = subprocess.run([sys.executable, "-c", (
            "import chex, d4rl, flax, gym, jax, optax, pyrallis, tqdm, wandb; d = jax.devices()[0]; "
            "print(f'{d.platform} {d.device_kind}; jax {jax.__version__}')")], env=child_env(args, stubs),
            capture_output=True, text=True, check=False)
        if probe.returncode != 0:
            sys.exit(f"CORL's script could not import what it needs here:\n{probe.stderr[-2000:]}")
        print(f"device: {probe.stdout.strip()}; CORL's {os.path.basename(args.corl_script)} as N processes; "
              f"dataset {args.size} transitions; batch {args.batch_size}; {args.updates} updates per epoch; "
              f"{args.epochs} epochs, {args.epochs - 2} timed")
        ours_columns = " ours, N vmapped seeds: seed-updates/s | ours / CORL |" if args.ours else ""
        print("| processes | updates/s per process (min-max) | seed-updates/s total | all running (s) "
              f"| seed-updates/s, all running |{ours_columns}\n|---|---|---|---|---|{'---|---|' if args.ours else ''}",
              flush=True)
        if args.ours:  # one dataset for every N of ours
            from rebrac_speed import random_dataset

            ours_data = random_dataset(args.size)
        for n in args.processes:
            tic = time.perf_counter()
            per_process = run_processes(args, n, stubs, out)
            rates = [rate(iv) for iv in per_process]
            total = sum(rates)
            seconds, done = common_window(per_process)
            window = f"{seconds:.1f} | {done / seconds:,.0f}" if seconds > 0 else "0 | -"
            mine = ""
            if args.ours:
                seed_updates = ours(args, n, ours_data)
                mine = f" {seed_updates:,.0f} | {seed_updates / total:.2f}x |"
            print(f"| {n} | {total / n:,.0f} ({min(rates):,.0f}-{max(rates):,.0f}) | {total:,.0f} | "
                  f"{window} |{mine}", flush=True)
            rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
            print(f"<!-- {n} processes: {time.perf_counter() - tic:.0f} s wall-clock, start to last exit"
                  f"{', then ours' if args.ours else ''}; largest child so far {rss:.1f} GiB resident -->",
                  flush=True)


if __name__ == "__main__":
    main()
