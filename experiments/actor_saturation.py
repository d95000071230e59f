"""How often ReBRAC's actor saturates on a dataset: this project's ReBRAC beside CORL's own rebrac.py, same settings.

    python experiments/actor_saturation.py --dataset_path hopper_random.hdf5 --config configs/hopper_random.yaml \
        --corl_script .corl/rebrac.py --seeds 8 --epochs 10 --hidden_dim 64 --batch_size 256 --out /tmp/saturation

Both train `--seeds` seeds for `--epochs` x 1000 updates with the config's actor and critic BC coefficients; then
every final actor is applied to probe states of the file (all episode starts, and 10,000 states drawn at random)
and run for `--episodes` Gymnasium episodes with this project's start-state rule (episode j resets with seed j).
A seed counts as saturated when every action dimension is beyond +-0.99 on 99 % of the probe states, and as stuck
when it is saturated and its action does not change with the state (std across probe states below 0.01 in every
dimension): tanh's derivative there is below 2e-2, so neither the Q term nor the BC term moves it back.

CORL's code is never part of this repository (see bench/corl_processes.py for how to get rebrac.py). It runs
unmodified, imported as a module with bench/corl_processes.py's stub gym, d4rl and wandb; the stub's
`get_dataset()` returns the file given here, and the script's `evaluate` is replaced by one that saves the actor's
parameters (the study evaluates every actor itself, so both get the same evaluation).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import yaml
from corl_processes import write_stubs

from offrl.cli import HelpFormatter
from offrl.datasets import read_d4rl_file
from offrl.envs import env_spec, make_env, normalized_score
from offrl.evaluation import episode_returns
from offrl.policies import ProjectActor

SATURATED, STUCK_STD = 0.99, 0.01

# Imports CORL's script as a module, swaps its `evaluate` for one that saves the actor's Dense layers in the
# project's actor format, and calls its pyrallis-wrapped `train()` with the remaining argv.
_CORL_STUDY_LAUNCH = '''
import importlib.util
import os
import sys

import jax
import jax.tree_util
import numpy as np

if not hasattr(jax, "tree_map"):  # removed in JAX 0.6; it was jax.tree_util.tree_map
    jax.tree_map = jax.tree_util.tree_map

spec = importlib.util.spec_from_file_location("corl_rebrac", sys.argv[1])
corl = importlib.util.module_from_spec(spec)
spec.loader.exec_module(corl)


def dense_layers(tree):
    found = []
    for name, value in tree.items():
        if isinstance(value, dict) and "kernel" in value:
            found.append((int(name.rsplit("_", 1)[-1]), value))
        elif isinstance(value, dict):
            found += [(i, v) for i, v in dense_layers(value)]
    return found


def save_actor(env, params, action_fn, num_episodes, seed):
    layers = [v for _, v in sorted(dense_layers(jax.device_get(params)), key=lambda t: t[0])]
    arrays = {"obs_mean": np.zeros(layers[0]["kernel"].shape[0], np.float32),
              "obs_std": np.ones(layers[0]["kernel"].shape[0], np.float32)}
    for i, layer in enumerate(layers):
        arrays[f"layer_{i}_kernel"], arrays[f"layer_{i}_bias"] = np.asarray(layer["kernel"]), np.asarray(layer["bias"])
    np.savez(os.environ["CORL_ACTOR_OUT"], **arrays)
    return np.zeros(num_episodes)


corl.evaluate = save_actor
sys.argv = [sys.argv[1]] + sys.argv[2:]
corl.train()
'''

_GET_FILE = '''

def _file_dataset(self, **kwargs):
    import h5py
    with h5py.File(os.environ["CORL_DATASET_FILE"], "r") as f:
        return {k: np.asarray(f[k][()]) for k in ("observations", "actions", "rewards", "terminals", "timeouts")}


_Env.get_dataset = _file_dataset
_Env.get_normalized_score = lambda self, returns: np.asarray(returns)
'''


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--dataset_path", required=True, help="a D4RL-format hdf5 file")
    parser.add_argument("--config", required=True, help="the dataset's config (its rebrac section's BC coefficients)")
    parser.add_argument("--env", default="hopper", choices=["hopper", "halfcheetah", "walker2d"])
    parser.add_argument("--corl_script", default="", help="CORL's algorithms/offline/rebrac.py; empty: ours only")
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=10, help="epochs of 1000 updates")
    parser.add_argument("--hidden_dim", type=int, default=256)
    parser.add_argument("--batch_size", type=int, default=1024)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--parallel", type=int, default=2, help="CORL processes at a time")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    for path in (args.dataset_path, args.config) + ((args.corl_script,) if args.corl_script else ()):
        if not Path(path).is_file():
            parser.error(f"{path} is not a file")
    return args


def betas(config_path: str) -> tuple[float, float]:
    section = (yaml.safe_load(Path(config_path).read_text()) or {}).get("rebrac", {})
    return float(section.get("actor_bc_coef", 1.0)), float(section.get("critic_bc_coef", 1.0))


def train_ours(args, out: Path) -> list[Path]:
    command = [sys.executable, str(ROOT / "algorithms/rebrac.py"), "--config", args.config, "--dataset", "",
               "--dataset_path", args.dataset_path, "--env", args.env, "--num_seeds", str(args.seeds),
               "--num_epochs", str(args.epochs), "--updates_per_epoch", "1000", "--eval_every", str(args.epochs),
               "--eval_episodes", "1", "--rebrac.hidden_dim", str(args.hidden_dim), "--rebrac.batch_size",
               str(args.batch_size), "--output_dir", str(out), "--run_name", "ours", "--wandb_mode", "disabled"]
    with open(out / "ours.log", "w") as log:
        subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT)
    return [out / "ours" / f"actor_seed{k}.npz" for k in range(args.seeds)]


def train_corl(args, out: Path) -> list[Path]:
    actor_bc, critic_bc = betas(args.config)
    stubs = Path(tempfile.mkdtemp(prefix="corl-stubs-", dir=out))
    write_stubs(str(stubs))
    with open(stubs / "gym.py", "a") as f:
        f.write(_GET_FILE)
    (stubs / "_corl_study_launch.py").write_text(_CORL_STUDY_LAUNCH)
    actors, running = [], []
    for k in range(args.seeds):
        actors.append(out / f"corl_actor_seed{k}.npz")
        env = dict(os.environ, PYTHONPATH=f"{stubs}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
                   CORL_DATASET_FILE=str(Path(args.dataset_path).resolve()), CORL_ACTOR_OUT=str(actors[-1]),
                   CORL_BENCH_LOG=str(out / f"corl_seed{k}.jsonl"), XLA_PYTHON_CLIENT_PREALLOCATE="false")
        command = [sys.executable, str(stubs / "_corl_study_launch.py"), args.corl_script,
                   "--dataset_name", f"{args.env}-random-v2", "--train_seed", str(k), "--num_epochs", str(args.epochs),
                   "--num_updates_on_epoch", "1000", "--eval_every", str(args.epochs + 1), "--eval_episodes", "1",
                   "--hidden_dim", str(args.hidden_dim), "--batch_size", str(args.batch_size),
                   "--actor_bc_coef", str(actor_bc), "--critic_bc_coef", str(critic_bc)]
        with open(out / f"corl_seed{k}.log", "w") as log:  # the child keeps its own copy of the descriptor
            running.append(subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT))
        while sum(p.poll() is None for p in running) >= args.parallel:
            running[[p.poll() is None for p in running].index(True)].wait()
    for k, p in enumerate(running):
        if p.wait() != 0:
            raise SystemExit(f"CORL seed {k} failed: see {out / f'corl_seed{k}.log'}")
    return actors


def episode_score(actor: ProjectActor, args) -> float:
    spec = env_spec(args.env)
    returns = episode_returns(lambda obs: actor(obs, None), make_env(spec), 0, args.episodes)
    return float(np.mean(normalized_score(spec, returns)))


def describe(path: Path, probes: np.ndarray, args) -> dict:
    with np.load(path) as data:
        actor = ProjectActor(dict(data))
    z = actor.pre_tanh(probes)
    actions = np.tanh(z)
    saturated = float(np.mean(np.all(np.abs(actions) > SATURATED, axis=1)))
    spread = float(np.max(actions.std(axis=0)))
    return {"saturated_share": saturated, "max_action_std": spread, "median_abs_pre_tanh": float(np.median(np.abs(z))),
            "stuck": bool(saturated > 0.99 and spread < STUCK_STD), "score": episode_score(actor, args),
            "mean_action": [round(float(a), 3) for a in actions.mean(axis=0)]}


def main(argv=None):
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    arrays, _ = read_d4rl_file(Path(args.dataset_path))
    obs = arrays["observations"].astype(np.float32)
    ends = np.flatnonzero(np.logical_or(arrays["terminals"], arrays["timeouts"]))
    starts = np.concatenate([[0], ends[:-1] + 1])
    probes = np.concatenate([obs[starts], obs[np.random.default_rng(0).integers(0, len(obs), 10_000)]])
    rows = {"ours": [describe(p, probes, args) for p in train_ours(args, out)]}
    if args.corl_script:
        rows["corl"] = [describe(p, probes, args) for p in train_corl(args, out)]
    summary = {"args": vars(args), "betas": betas(args.config), **rows}
    (out / "saturation.json").write_text(json.dumps(summary, indent=1))
    print(f"{args.env} {Path(args.dataset_path).name}: {args.seeds} seeds, {args.epochs}k updates, hidden "
          f"{args.hidden_dim}, batch {args.batch_size}, (actor, critic) BC {betas(args.config)}")
    print("| code | seed | saturated share | max action std | median abs pre-tanh | stuck | score | mean action |")
    print("|---|--:|--:|--:|--:|---|--:|---|")
    for code, described in rows.items():
        for k, r in enumerate(described):
            print(f"| {code} | {k} | {r['saturated_share']:.1%} | {r['max_action_std']:.3f} | "
                  f"{r['median_abs_pre_tanh']:.1f} | {'yes' if r['stuck'] else 'no'} | {r['score']:.1f} | "
                  f"{r['mean_action']} |")
    for code, described in rows.items():
        print(f"{code}: {sum(r['stuck'] for r in described)} of {len(described)} seeds stuck")


if __name__ == "__main__":
    main()
