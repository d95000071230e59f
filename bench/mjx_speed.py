"""Evaluation and collection time per backend, Gymnasium (MuJoCo C) against MJX, on this machine.

    python bench/mjx_speed.py --env halfcheetah --seeds 3 --episodes 10 --collect_steps 1000000 --workers 16 \
        [--mjx_workers 1000]

Evaluation: `--seeds` x `--episodes` episodes of a zero-weight actor (action 0 everywhere; on halfcheetah, which
never terminates, every episode runs the 1000-step limit), timed twice per backend: the first MJX call includes
compiling. Collection: `--collect_steps` random transitions with `--workers` processes (gymnasium) or
`--mjx_workers` environments in one program (mjx; default `--workers`), compiling included. A GPU steps
thousands of environments side by side as fast as a few, so it wants many; two CPU cores want few.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from offrl.cli import HelpFormatter
from offrl.collect import collect
from offrl.datasets import StateNormalizer
from offrl.envs import env_spec
from offrl.evaluation import Evaluator, MJXEvaluator


def timed(fn) -> tuple[float, object]:
    started = time.perf_counter()
    out = fn()
    return time.perf_counter() - started, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--collect_steps", type=int, default=1_000_000)
    parser.add_argument("--workers", type=int, default=16)
    parser.add_argument("--mjx_workers", type=int, help="environments of the mjx collector (default: --workers)")
    args = parser.parse_args()
    spec, device = env_spec(args.env), jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; {args.env}\n")
    act = lambda w, obs: jnp.tanh(obs @ w)
    weights = jnp.zeros((args.seeds, spec.obs_dim, spec.action_dim))
    print(f"| backend | evaluation, {args.seeds} seeds x {args.episodes} episodes: first call s | again s | "
          f"mean return |\n|---|--:|--:|--:|")
    for name, cls in (("gymnasium", Evaluator), ("mjx", MJXEvaluator)):
        evaluator = cls(spec, act, StateNormalizer.identity(spec.obs_dim), args.seeds, args.episodes)
        first, returns = timed(lambda evaluator=evaluator: evaluator.returns(weights))
        again, _ = timed(lambda evaluator=evaluator: evaluator.returns(weights))
        print(f"| {name} | {first:.1f} | {again:.1f} | {np.mean(returns):.1f} |", flush=True)
    workers = {"gymnasium": args.workers, "mjx": args.mjx_workers or args.workers}
    print(f"\n| backend | collecting {args.collect_steps:,} random steps: workers | s | steps/s |\n|---|--:|--:|--:|")
    with tempfile.TemporaryDirectory() as folder:
        for backend, count in workers.items():
            seconds, _ = timed(lambda backend=backend, count=count: collect(
                args.env, "random", args.collect_steps, f"{folder}/{backend}.hdf5", workers=count, backend=backend))
            print(f"| {backend} | {count} | {seconds:.1f} | {args.collect_steps / seconds:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
