"""The LSTM encoder's two schedules, "layers" and "wavefront" (`world_model.lstm_schedule`), in one process.

    PYTHONPATH=. python bench/lstm_wavefront.py [--repeats 10] [--batch 256] [--horizon 5] [--candidates 1024]

Which schedule is faster depends on the device (world_model/lstm.py describes both). Default sizes with hopper's
shapes on random data, the same parameters for both schedules. Workloads:

    train step   jitted value_and_grad of world_model.train.dynamics_loss (batch, horizon; dropout on)
    vetting      jitted world_model.rollouts.candidate_statistics (prefix, last, 10 perturbations, 3 MC passes)

Printed per workload and schedule: compile time (mean of two, after a warm-up compile), median run time over
`--repeats` calls (schedules taking turns), and optimised-HLO instructions and dots (a proxy for kernel launches;
a loop body counts once); then the ratios wavefront / layers and how far apart the outputs are.
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from offrl.cli import HelpFormatter
from world_model.dynamics import DeltaStats, DynamicsSpec, init_dynamics, zero_hidden
from world_model.lstm import LSTM_SCHEDULES
from world_model.model import WorldModel, WorldModelSpec
from world_model.rollouts import VettingSwitches, candidate_statistics
from world_model.sequences import gather_windows, make_trajectories
from world_model.train import dynamics_loss

OBS_DIM, ACTION_DIM = 11, 3
BASE, OTHER = LSTM_SCHEDULES  # "layers", "wavefront": the ratios are OTHER / BASE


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


def time_runs(compiled_by_name: dict, args: tuple, repeats: int) -> tuple[dict, dict]:
    """Median seconds per call, the schedules taking turns; and the warm-up calls' outputs."""
    times = {name: [] for name in compiled_by_name}
    outs = {name: jax.block_until_ready(compiled(*args)) for name, compiled in compiled_by_name.items()}
    for _ in range(repeats):
        for name, compiled in compiled_by_name.items():
            tic = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times[name].append(time.perf_counter() - tic)
    return {name: float(np.median(t)) for name, t in times.items()}, outs


def max_abs_diff(a, b) -> float:
    return max(float(jnp.abs(x - y).max()) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per schedule and workload")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--candidates", type=int, default=1024)
    args = parser.parse_args()

    specs = {s: WorldModelSpec(DynamicsSpec(OBS_DIM, ACTION_DIM, lstm_schedule=s)) for s in LSTM_SCHEDULES}
    dyn = specs[BASE].dynamics  # default sizes
    traj = random_trajectories()
    stats = DeltaStats(jnp.zeros(OBS_DIM), jnp.ones(OBS_DIM), jnp.zeros(()), jnp.ones(()))
    _, params = init_dynamics(dyn, jax.random.PRNGKey(0))  # the same for every schedule
    params = jax.tree.map(lambda v: v + 0.01, params)  # move the zero-initialised head and biases
    t = jax.random.randint(jax.random.PRNGKey(1), (args.batch,), 0, traj.rewards.shape[0])
    k_drop = jax.random.PRNGKey(2)

    def train_step(name):
        spec = specs[name]
        return lambda p, t, k, traj, stats: jax.value_and_grad(dynamics_loss, argnums=1)(spec, p, traj, stats, t,
                                                                                          args.horizon, k)

    vae_net = specs[BASE].vae_net
    vae = vae_net.init(jax.random.PRNGKey(3), jnp.zeros((1, vae_net.input_dim)))
    z = jnp.zeros(OBS_DIM)
    rows = jax.random.randint(jax.random.PRNGKey(4), (args.candidates,), 0, traj.rewards.shape[0])
    windows = gather_windows(traj, rows, dyn.history)

    def vetting(name):
        spec = specs[name]

        def run(p, k, vae, windows):
            wm = WorldModel(p, vae, z, z + 1, stats)
            c = candidate_statistics(spec, wm, *windows, zero_hidden(dyn, (args.candidates,)), k, VettingSwitches())
            return c["pred"].delta, c["sensitivity"], c["mc_std"]

        return run

    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), {jax.device_count()} device(s), {os.cpu_count()} CPU "
          f"cores; jax {jax.__version__}; {args.repeats} timed calls per schedule and workload")
    compile_timed(lambda x: jnp.tanh(x @ x), jnp.ones((8, 8)))  # the process's first compile pays start-up costs
    rows_out = []
    # arguments, as in training: closed over, jit would embed them as constants and fold the VAE's score
    workloads = {f"train step (B={args.batch}, H={args.horizon})": (train_step, (params, t, k_drop, traj, stats)),
                 f"vetting ({args.candidates} candidates)": (vetting, (params, k_drop, vae, windows))}
    for label, (make, fn_args) in workloads.items():
        compiled, compile_s = {}, {BASE: [], OTHER: []}
        for name in (BASE, OTHER, OTHER, BASE):  # each twice, in both orders; a fresh function each time
            compiled[name], seconds = compile_timed(make(name), *fn_args)
            compile_s[name].append(seconds)
        compiled = {name: compiled[name] for name in (BASE, OTHER)}
        run_s, outs = time_runs(compiled, fn_args, args.repeats)
        if label.startswith("train"):
            (loss_a, grad_a), (loss_b, grad_b) = outs[BASE], outs[OTHER]
            grad_max = max(float(jnp.abs(g).max()) for g in jax.tree.leaves(grad_a))
            check = (f"loss {BASE} {float(loss_a):.6f} {OTHER} {float(loss_b):.6f}; max |grad diff| "
                     f"{max_abs_diff(grad_a, grad_b):.2e} (max |grad| {grad_max:.2e})")
        else:
            check = "max |diff| (delta, sensitivity, mc_std): " + ", ".join(
                f"{max_abs_diff(a, b):.2e}" for a, b in zip(outs[BASE], outs[OTHER]))
        for name in (BASE, OTHER):
            ops, dots = hlo_counts(compiled[name])
            rows_out.append((label, name, float(np.mean(compile_s[name])), run_s[name], ops, dots))
        print(f"{label}: {check}", flush=True)

    print()
    print(f"| workload | schedule | compile, mean of 2 (s) | run, median of {args.repeats} (ms) | HLO instructions "
          f"| of them dots |")
    print("|---|---|---|---|---|---|")
    for label, name, compile_s, run_s, ops, dots in rows_out:
        print(f"| {label} | {name} | {compile_s:.2f} | {1e3 * run_s:.1f} | {ops} | {dots} |")
    print()
    by = {(label, name): (c, r, o, d) for label, name, c, r, o, d in rows_out}
    print(f"| workload | compile {OTHER}/{BASE} | run {OTHER}/{BASE} | HLO instructions {OTHER}/{BASE} "
          f"| dots {OTHER}/{BASE} |")
    print("|---|---|---|---|---|")
    for label in workloads:
        a, b = by[(label, BASE)], by[(label, OTHER)]
        print(f"| {label} | {b[0] / a[0]:.2f} | {b[1] / a[1]:.2f} | {b[2] / a[2]:.2f} | {b[3] / a[3]:.2f} |")


if __name__ == "__main__":
    main()
