"""MoReBRAC's cost: wall-clock against ReBRAC for the same updates, and vetted candidates per second.

    python bench/morebrac_speed.py --config configs/hopper_medium.yaml --dataset_path data/hopper_medium.hdf5 \
        [--epochs 5] [--rollouts 10000 50000] [any morebrac.py override, e.g. --num_seeds 3]

The world model comes from the config's `world_model` section (trained first if it is not cached). Both
algorithms run `--epochs` timed jitted epochs after one warm-up epoch that compiles, with the same seeds,
updates per epoch and batch size, evaluation excluded; MoReBRAC's epochs are hybrid ones (synthesis included).
Synthesis alone is then timed for each `--rollouts` count and each sensitivity scope in `--scopes` (the whole
window perturbed, the default, or only the current (s, a)): candidates are the live (s, a) pairs that were vetted,
so rollouts cut short by termination or truncation count only their live steps.
"""

import argparse
import dataclasses
import time

import jax
import numpy as np
from timing import time_epochs

from algorithms import morebrac, rebrac
from offrl.config import load_config
from offrl.datasets import load_arrays
from offrl.seeds import seed_keys
from offrl.training import load_training_data
from world_model.rollouts import PolicyView, Simulator, synthesize
from world_model.sequences import make_trajectories, trajectory_arrays
from world_model.train import world_model_for


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--rollouts", type=int, nargs="+", default=[10_000, 50_000])
    parser.add_argument("--scopes", nargs="+", default=["window", "last"], choices=["window", "last"])
    args, rest = parser.parse_known_args()
    config = load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), rest, starts_run=False)
    loaded = load_arrays(config.dataset, config.dataset_path, config.env)
    wm, wm_spec, _report, _ = world_model_for(config, config.world_model, loaded=loaded)
    dataset, normalizer, offline = load_training_data(config, loaded)
    traj = make_trajectories(trajectory_arrays(loaded[0]), np.asarray(wm.state_mean), np.asarray(wm.state_std))
    thresholds, _ = morebrac.calibrate_thresholds(config.morebrac, wm_spec, wm, traj, config.seed)
    spec = dataset.spec
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; {config.num_seeds} seeds; {config.updates_per_epoch} "
          f"updates per epoch, batch {config.rebrac.batch_size}; synthesis every {config.morebrac.synth_every} "
          f"updates with {config.morebrac.rollouts} rollouts x {config.morebrac.rollout_length} steps")

    base = rebrac.make_algorithm(rebrac.ReBRACConfig(**{k: getattr(config, k) for k in (
        "seed", "num_seeds", "updates_per_epoch", "scan_unroll")}, rebrac=config.rebrac), spec.obs_dim,
        spec.action_dim)
    mb = morebrac.make_morebrac(config, spec, thresholds, normalizer)
    sim = Simulator(wm_spec, spec, wm)
    t_rebrac = time_epochs(base.init, base.epoch, seed_keys(config), offline, args.epochs)
    t_morebrac = time_epochs(mb.init, mb.epoch, seed_keys(config), morebrac.MoReBRACData(offline, traj, sim),
                            args.epochs)
    print("| algorithm | seconds per epoch | updates/s (each seed) | vs ReBRAC |\n|---|---|---|---|")
    for name, t in (("ReBRAC", t_rebrac), ("MoReBRAC", t_morebrac)):
        print(f"| {name} | {t:.3f} | {config.updates_per_epoch / t:,.0f} | {t / t_rebrac:.2f}x |")

    p = config.morebrac
    ac = rebrac.ActorCritic.create(config.rebrac, spec.action_dim)
    params = ac.init(jax.random.PRNGKey(0), spec.obs_dim, spec.action_dim).actor.params
    policy = PolicyView(ac.actor.apply, normalizer.mean, normalizer.std)
    print("\n| sensitivity scope | rollouts x steps | seconds per round | vetted candidates | candidates/s | accepted |"
          "\n|---|---|---|---|---|---|")
    for scope in args.scopes:
        switches = dataclasses.replace(morebrac.vetting_switches(p), sensitivity_scope=scope)
        for b in args.rollouts:
            settings = dataclasses.replace(morebrac.rollout_settings(p, thresholds), num_rollouts=b, switches=switches)
            # the world model, data and actor as arguments, as in training (closed over, they would be constants)
            rollout = jax.jit(lambda sim, traj, params, key, settings=settings: synthesize(
                sim, traj, policy, params, key, settings).stats)
            jax.block_until_ready(rollout(sim, traj, params, jax.random.PRNGKey(0)))
            tic = time.perf_counter()
            rounds = 5
            for k in range(rounds):
                stats = rollout(sim, traj, params, jax.random.PRNGKey(k + 1))
            jax.block_until_ready(stats)
            seconds = (time.perf_counter() - tic) / rounds
            vetted = int(stats["candidates"])
            print(f"| {scope} | {b} x {p.rollout_length} | {seconds:.4f} | {vetted} | {vetted / seconds:,.0f} | "
                  f"{int(stats['accepted']) / max(vetted, 1):.1%} |")


if __name__ == "__main__":
    main()
