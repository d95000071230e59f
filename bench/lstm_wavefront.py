"""The LSTM encoder's wavefront schedule against the per-cell implementation it replaced, in one process.

    PYTHONPATH=. python bench/lstm_wavefront.py [--old-ref main] [--batch 256] [--horizon 5] [--repeats 20] \
        [--candidates 1024]

The old `world_model/dynamics.py` is read from git (`git show REF:world_model/dynamics.py`) and loaded as a
separate module; both run at the default sizes (10-step window, 10 LSTM layers of 128, GRU 512) with hopper's
shapes on random data (speed does not depend on the values). For each implementation and each workload:

    train step   jitted value_and_grad of world_model.train.dynamics_loss (batch, horizon; dropout on)
    vetting      jitted world_model.rollouts.candidate_statistics (prefix, last, 10 perturbations, 3 MC passes)

it prints the time to lower and compile (the mean of two compiles, in the order old, new, new, old), the median
run time over `--repeats` calls (old and new interleaved), and the number of instructions in the optimised HLO
(lines of `compile().as_text()` with ' = ', all computations: a proxy for kernel launches, counted once per loop
body, so the horizon's scan body is counted once), and of them the dots. The old model's parameters are converted
(`stack_cell_params`) so both compute the same function; the script prints their difference. Runs on JAX's
default backend; the first line says which device it used.
"""

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from world_model.dynamics import DeltaStats, DynamicsSpec, init_dynamics, stack_cell_params, zero_hidden
from world_model.model import WorldModel, WorldModelSpec
from world_model.rollouts import VettingSwitches, candidate_statistics
from world_model.sequences import gather_windows
from world_model.train import dynamics_loss, make_trajectories

OBS_DIM, ACTION_DIM = 11, 3
ROOT = Path(__file__).resolve().parent.parent


def load_old(ref: str):
    source = subprocess.run(["git", "show", f"{ref}:world_model/dynamics.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "old_dynamics.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("old_dynamics", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["old_dynamics"] = module
    spec.loader.exec_module(module)
    return module


def make_old_spec(old):
    class OldSpec(WorldModelSpec):
        """The world-model spec with the old per-cell Dynamics as its network."""

        @property
        def dynamics_net(self):
            return old.Dynamics(self.dynamics)

    return OldSpec


def random_trajectories(rows=20_000, episode=1000):
    rng = np.random.default_rng(0)
    timeouts = np.zeros(rows, bool)
    timeouts[episode - 1::episode] = True
    arrays = {"observations": rng.standard_normal((rows, OBS_DIM), np.float32),
              "actions": rng.uniform(-1, 1, (rows, ACTION_DIM)).astype(np.float32),
              "next_observations": rng.standard_normal((rows, OBS_DIM), np.float32),
              "rewards": rng.standard_normal(rows).astype(np.float32), "terminals": np.zeros(rows, bool),
              "timeouts": timeouts, "has_next": np.ones(rows, np.float32)}
    return make_trajectories(arrays, np.zeros(OBS_DIM, np.float32), np.ones(OBS_DIM, np.float32))


def hlo_counts(compiled) -> tuple[int, int]:
    lines = [line for line in compiled.as_text().splitlines() if " = " in line]
    return len(lines), sum(" dot(" in line for line in lines)


def compile_timed(fn, *args):
    tic = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - tic


def time_runs(compiled_by_name: dict, args_by_name: dict, repeats: int) -> dict:
    """Median seconds per call; the implementations take turns, one call each per round."""
    times = {name: [] for name in compiled_by_name}
    for name, compiled in compiled_by_name.items():  # warm-up
        jax.block_until_ready(compiled(*args_by_name[name]))
    for _ in range(repeats):
        for name, compiled in compiled_by_name.items():
            tic = time.perf_counter()
            jax.block_until_ready(compiled(*args_by_name[name]))
            times[name].append(time.perf_counter() - tic)
    return {name: float(np.median(t)) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--old-ref", default="main")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--candidates", type=int, default=1024)
    args = parser.parse_args()

    old = load_old(args.old_ref)
    dyn = DynamicsSpec(OBS_DIM, ACTION_DIM)  # default sizes
    specs = {"old": make_old_spec(old)(dyn), "new": WorldModelSpec(dyn)}
    traj = random_trajectories()
    stats = DeltaStats(jnp.zeros(OBS_DIM), jnp.ones(OBS_DIM), jnp.zeros(()), jnp.ones(()))
    key = jax.random.PRNGKey(0)
    _, old_params = old.init_dynamics(dyn, key)
    old_params = jax.tree.map(lambda v: v + 0.01, old_params)  # move the zero-initialised head and biases
    params = {"old": old_params, "new": stack_cell_params(old_params, dyn.lstm_layers)}
    # Same parameters in the new layout: the new encoder must compute the same loss and gradients.
    _, new_template = init_dynamics(dyn, key)
    assert jax.tree.structure(params["new"]) == jax.tree.structure(new_template)

    t = jax.random.randint(jax.random.PRNGKey(1), (args.batch,), 0, traj.rewards.shape[0])
    k_drop = jax.random.PRNGKey(2)

    def train_step(name):
        spec = specs[name]
        return lambda p, t, k: jax.value_and_grad(dynamics_loss, argnums=1)(spec, p, traj, stats, t, args.horizon, k)

    vae_spec = specs["new"]
    vae = vae_spec.vae_net.init(jax.random.PRNGKey(3), jnp.zeros((1, vae_spec.vae_net.input_dim)))
    z = jnp.zeros(OBS_DIM)
    rows = jax.random.randint(jax.random.PRNGKey(4), (args.candidates,), 0, traj.rewards.shape[0])
    windows = gather_windows(traj, rows, dyn.history)

    def vetting(name):
        spec = specs[name]

        def run(p, k):
            wm = WorldModel(p, vae, z, z + 1, stats)
            c = candidate_statistics(spec, wm, *windows, zero_hidden(dyn, (args.candidates,)), k, VettingSwitches())
            return c["pred"].delta, c["sensitivity"], c["mc_std"]

        return run

    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}, {jax.device_count()} device(s), {os.cpu_count()} CPU "
          f"cores; jax {jax.__version__}; old: {args.old_ref}:world_model/dynamics.py, new: working tree")
    compile_timed(lambda x: jnp.tanh(x @ x), jnp.ones((8, 8)))  # the process's first compile pays start-up costs
    rows_out = []
    workloads = {f"train step (B={args.batch}, H={args.horizon})": (train_step, lambda n: (params[n], t, k_drop)),
                 f"vetting ({args.candidates} candidates)": (vetting, lambda n: (params[n], k_drop))}
    for label, (make, make_args) in workloads.items():
        compiled, compile_s, fn_args = {}, {"old": [], "new": []}, {}
        for name in ("old", "new", "new", "old"):  # each twice, in both orders; a fresh function each time
            fn_args[name] = make_args(name)
            compiled[name], seconds = compile_timed(make(name), *fn_args[name])
            compile_s[name].append(seconds)
        compile_s = {name: float(np.mean(s)) for name, s in compile_s.items()}
        run_s = time_runs(compiled, fn_args, args.repeats)
        outs = {name: compiled[name](*fn_args[name]) for name in compiled}
        if label.startswith("train"):
            (loss_old, g_old), (loss_new, g_new) = outs["old"], outs["new"]
            g_old = stack_cell_params(g_old, dyn.lstm_layers)
            grad_diff = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(g_old),
                                                                        jax.tree.leaves(g_new)))
            grad_max = max(float(jnp.abs(a).max()) for a in jax.tree.leaves(g_old))
            check = (f"loss old {float(loss_old):.6f} new {float(loss_new):.6f}; max |grad diff| {grad_diff:.2e} "
                     f"(max |grad| {grad_max:.2e})")
        else:
            check = "max |diff| (delta, sensitivity, mc_std): " + ", ".join(
                f"{float(jnp.abs(a - b).max()):.2e}" for a, b in zip(outs["old"], outs["new"]))
        for name in ("old", "new"):
            ops, dots = hlo_counts(compiled[name])
            rows_out.append((label, name, compile_s[name], run_s[name], ops, dots))
        print(f"{label}: {check}")

    print()
    print(f"| workload | impl | compile, mean of 2 (s) | run, median of {args.repeats} (ms) | HLO instructions "
          f"| of them dots |")
    print("|---|---|---|---|---|---|")
    for label, name, compile_s, run_s, ops, dots in rows_out:
        print(f"| {label} | {name} | {compile_s:.2f} | {1e3 * run_s:.1f} | {ops} | {dots} |")
    print()
    by = {(label, name): (c, r, o, d) for label, name, c, r, o, d in rows_out}
    print("| workload | compile new/old | run new/old | HLO instructions new/old | dots new/old |")
    print("|---|---|---|---|---|")
    for label in workloads:
        o, n = by[(label, "old")], by[(label, "new")]
        print(f"| {label} | {n[0] / o[0]:.2f} | {n[1] / o[1]:.2f} | {n[2] / o[2]:.2f} | {n[3] / o[3]:.2f} |")


if __name__ == "__main__":
    main()
