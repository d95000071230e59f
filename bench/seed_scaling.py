"""Seed sweeps over the devices of a host: ReBRAC seed-updates per second on 1, 2, 4 and 8 devices.

    python bench/seed_scaling.py [--seeds_per_device 4] [--devices 1 2 4 8] [--epochs 3]

Each row trains seeds_per_device x D seeds sharded over D devices (offrl.seeds.seed_placement), data replicated;
perfect scaling keeps seconds per epoch constant. Rows for more devices than the host has are skipped. On CPU,
XLA_FLAGS=--xla_force_host_platform_device_count=4 checks the program, not the speed.
"""

import argparse

import jax
from rebrac_speed import ACTION_DIM, OBS_DIM, random_dataset
from timing import first_keys, time_epochs

from algorithms.rebrac import ActorCritic, ReBRACParams, make_epoch
from offrl.cli import HelpFormatter
from offrl.seeds import seed_placement


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--seeds_per_device", type=int, default=4)
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--size", type=int, default=1_000_000)
    args = parser.parse_args()
    available = jax.devices()
    print(f"devices: {len(available)} x {available[0].platform} {available[0].device_kind}; jax {jax.__version__}; "
          f"{args.seeds_per_device} seeds per device; {args.updates} updates per epoch")
    ac = ActorCritic.create(ReBRACParams(), ACTION_DIM)
    epoch = make_epoch(ac, args.updates)
    data = random_dataset(args.size)
    print("| devices | seeds | seconds per epoch | seed-updates/s | speed-up vs 1 device |\n|---|---|---|---|---|")
    base = None
    for d in args.devices:
        if d > len(available):
            print(f"| {d} | - | skipped: {len(available)} device(s) here | - | - |")
            continue
        seeds = args.seeds_per_device * d
        placement = seed_placement(seeds, d)
        keys = placement.seeds(placement.pad(first_keys(seeds)))
        seconds = time_epochs(lambda k: ac.init(k, OBS_DIM, ACTION_DIM), epoch, keys, placement.replicated(data),
                              args.epochs)
        rate = seeds * args.updates / seconds
        base = base or rate
        print(f"| {d} | {seeds} | {seconds:.3f} | {rate:,.0f} | {rate / base:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
