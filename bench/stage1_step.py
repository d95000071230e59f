"""Seconds per stage-1 training step for each LSTM schedule and batch size, timed in one process.

    PYTHONPATH=. python bench/stage1_step.py [--schedules layers wavefront] [--batch 256 2048] [--steps 20]
        [--repeats 5] [--compile_workers 4]

The step is world_model.train's jitted epoch, `--steps` steps per call at the default sizes with hopper's shapes
on random data: what one needs to choose `world_model.batch_size`, `steps_per_epoch`, `max_epochs` and
`lstm_schedule` for a time budget. Printed per variant: trace + compile seconds, ms per step (median of `--repeats`
calls), windows per second and seconds per 500 steps. `--compile_workers N` > 1 compiles the variants side by side
in N processes through a temporary cache; the compile column is then an upper bound on a lone compile.
"""

import argparse
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import jax
import jax.numpy as jnp
import numpy as np
from lstm_wavefront import ACTION_DIM, OBS_DIM, compile_timed, random_trajectories, time_runs

from offrl.cli import HelpFormatter
from world_model.dynamics import DeltaStats, init_dynamics
from world_model.lstm import LSTM_SCHEDULES
from world_model.model import WorldModelSpec
from world_model.train import WorldModelConfig, dynamics_optimizer, dynamics_spec, make_dynamics_epoch


def use_compilation_cache(folder: str) -> None:
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def config(schedule: str, batch: int, steps: int) -> WorldModelConfig:
    return WorldModelConfig(batch_size=batch, steps_per_epoch=steps, lstm_schedule=schedule)


def epoch_inputs(steps: int) -> tuple:
    """(params, opt_state, key, traj, stats, rows), the same for every variant."""
    cfg = config(LSTM_SCHEDULES[0], 1, steps)
    _, params = init_dynamics(dynamics_spec(cfg, OBS_DIM, ACTION_DIM), jax.random.PRNGKey(0))
    traj = random_trajectories()
    stats = DeltaStats(jnp.zeros(OBS_DIM), jnp.ones(OBS_DIM), jnp.zeros(()), jnp.ones(()))
    rows = jnp.arange(traj.rewards.shape[0] - 1, dtype=jnp.int32)
    return params, dynamics_optimizer(cfg).init(params), jax.random.PRNGKey(1), traj, stats, rows


def variant_epoch(schedule: str, batch: int, steps: int):
    """world_model.train's jitted epoch for this schedule and batch size."""
    cfg = config(schedule, batch, steps)
    spec = WorldModelSpec(dynamics_spec(cfg, OBS_DIM, ACTION_DIM))
    return make_dynamics_epoch(cfg, spec, dynamics_optimizer(cfg))


def compile_in_worker(schedule: str, batch: int, steps: int, cache: str) -> float:
    use_compilation_cache(cache)
    return compile_timed(variant_epoch(schedule, batch, steps), *epoch_inputs(steps))[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--schedules", nargs="+", default=list(LSTM_SCHEDULES), choices=LSTM_SCHEDULES)
    parser.add_argument("--batch", type=int, nargs="+", default=[256, 2048])
    parser.add_argument("--steps", type=int, default=20, help="training steps per timed call")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per variant")
    parser.add_argument("--compile_workers", type=int, default=1, help="> 1: compile the variants side by side")
    args = parser.parse_args()
    variants = [(s, b) for s in args.schedules for b in args.batch]
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({device.platform}), {os.cpu_count()} CPU cores; jax {jax.__version__}; "
          f"{args.steps} steps per call, median of {args.repeats} calls", flush=True)

    inputs = epoch_inputs(args.steps)
    compiled, compile_s = {}, {}
    if args.compile_workers > 1:
        cache = tempfile.mkdtemp(prefix="stage1_step_cache_")
        with ProcessPoolExecutor(args.compile_workers, mp_context=get_context("spawn")) as pool:
            futures = {v: pool.submit(compile_in_worker, *v, args.steps, cache) for v in variants}
            compile_s = {v: f.result() for v, f in futures.items()}
        use_compilation_cache(cache)
    for v in variants:
        compiled[v], seconds = compile_timed(variant_epoch(*v, args.steps), *inputs)
        if args.compile_workers > 1:
            print(f"{v[0]}, batch {v[1]}: compiled in a worker in {compile_s[v]:.1f} s, loaded from its cache in "
                  f"{seconds:.1f} s", flush=True)
        else:
            compile_s[v] = seconds
            print(f"{v[0]}, batch {v[1]}: compiled in {seconds:.1f} s", flush=True)

    run_s, outs = time_runs(compiled, inputs, args.repeats)
    for v, out in outs.items():
        if not np.isfinite(float(out[2])):
            raise FloatingPointError(f"{v}: the loss is {float(out[2])}")

    print()
    print("| schedule | batch | trace + compile (s) | ms per step | windows per s | s per 500 steps |")
    print("|---|--:|--:|--:|--:|--:|")
    for schedule, batch in variants:
        step = run_s[(schedule, batch)] / args.steps
        print(f"| {schedule} | {batch} | {compile_s[(schedule, batch)]:.1f} | {1e3 * step:.1f} | {batch / step:,.0f} "
              f"| {500 * step:.1f} |")


if __name__ == "__main__":
    main()
