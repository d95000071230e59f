"""Where a ReBRAC update's time goes on the GPU: kernels per update, kernel time against wall-clock, top kernels.

    python bench/profile_rebrac.py [--seeds 1 10] [--updates 200] [--trace_dir /tmp/rebrac_trace]

For each seed count it traces one epoch of `bench/rebrac_speed.py`'s seed-vmapped epoch after a warm-up, with
`jax.profiler`: kernels and kernel time per update, against wall-clock (the gap is launch latency and idle time).
The same with Adam over one flat vector per network (`optax.flatten`: fewer, larger kernels). Without a GPU only
the wall-clock columns are printed.
"""

import argparse
import glob
import os
import shutil
import time
from collections import defaultdict

import jax
import optax
from jax.profiler import ProfileData
from rebrac_speed import ACTION_DIM, OBS_DIM, random_dataset
from timing import first_keys, warm_epoch

from algorithms.rebrac import ActorCritic, ReBRACParams, make_epoch
from offrl.cli import HelpFormatter


def device_kernels(trace_dir: str) -> list[tuple[str, float]]:
    """(name, duration in µs) of every kernel on the first GPU's streams in the trace."""
    paths = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    kernels = []
    for plane in ProfileData.from_file(paths[0]).planes:
        if not plane.name.startswith("/device:GPU:0"):
            continue
        lines = list(plane.lines)
        for line in lines:
            if line.name.startswith("Stream"):
                kernels += [(event.name, event.duration_ns / 1e3) for event in line.events]
        if not kernels:  # an unexpected trace layout: say what is there
            found = ", ".join(f"{line.name} ({len(list(line.events))})" for line in lines)
            print(f"no 'Stream' lines in {plane.name}: {found}")
    return kernels


def profile(name: str, ac: ActorCritic, seeds: int, updates: int, data, trace_dir: str, top: int) -> None:
    keys = first_keys(seeds)
    fn, state = warm_epoch(lambda k: ac.init(k, OBS_DIM, ACTION_DIM), make_epoch(ac, updates), keys, data)
    tic = time.perf_counter()
    state, info = fn(state, data)
    jax.block_until_ready(info)
    wall = (time.perf_counter() - tic) / updates * 1e6
    shutil.rmtree(trace_dir, ignore_errors=True)
    with jax.profiler.trace(trace_dir):
        state, info = fn(state, data)
        jax.block_until_ready(info)
    kernels = device_kernels(trace_dir)
    busy = sum(d for _, d in kernels) / updates
    print(f"| {name} | {seeds} | {wall:.0f} | {len(kernels) / updates:.1f} | {busy:.0f} | "
          f"{100 * busy / wall:.0f}% |", flush=True)
    totals, counts = defaultdict(float), defaultdict(int)
    for kernel, duration in kernels:
        totals[kernel] += duration
        counts[kernel] += 1
    for kernel in sorted(totals, key=totals.get, reverse=True)[:top]:
        print(f"|   {kernel[:70]} | | {totals[kernel] / updates:.1f} µs | {counts[kernel] / updates:.2f} | "
              f"{totals[kernel] / counts[kernel]:.1f} µs each | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 10])
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--top", type=int, default=12)
    parser.add_argument("--trace_dir", default="/tmp/rebrac_trace")
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}; {args.updates} updates traced; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    data = random_dataset(args.size)
    p = ReBRACParams()
    ac = ActorCritic.create(p, ACTION_DIM)
    flat = ac._replace(actor_opt=optax.flatten(optax.adam(p.actor_lr)),
                       critic_opt=optax.flatten(optax.adam(p.critic_lr)))
    print("| variant | seeds | wall µs/update | kernels/update | kernel µs/update | busy |")
    print("|---|--:|--:|--:|--:|--:|")
    for name, variant in (("scan, per-leaf Adam", ac), ("scan, flat Adam", flat)):
        for seeds in args.seeds:
            profile(name, variant, seeds, args.updates, data, args.trace_dir, args.top)


if __name__ == "__main__":
    main()
