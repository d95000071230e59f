"""Does the world model work on each of its datasets: validation R^2 per horizon step and filter pass rates.

    python bench/vetting_report.py --config configs/hopper_medium.yaml \
        --world_model.datasets '[]' --world_model.dataset_paths '[random.hdf5,medium.hdf5,mixed.hdf5]' \
        [--actor runs/.../actor_seed0.npz] [--rollouts 20000]

One row per file the world model was trained on: R^2 of next states and rewards per horizon step on that file's
share of the held-out validation episodes; the vetting thresholds calibrated on its windows; and the pass rate of
each filter and acceptance rate of `--rollouts` rollouts from its windows, with `--actor` (exported by a training
run) or else a freshly initialised actor.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from algorithms import morebrac, rebrac
from offrl.cli import HelpFormatter
from offrl.datasets import StateNormalizer
from offrl.networks import actor_layers
from offrl.policies import ProjectActor, load_policy, tanh_mlp
from offrl.run_dir import load_config
from world_model.rollouts import PolicyView, RolloutSettings, Simulator, synthesize
from world_model.sequences import load_trajectories, make_trajectories
from world_model.train import r2_per_step, sources, split_episodes, world_model_for


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--actor", default="")
    parser.add_argument("--rollouts", type=int, default=20_000)
    parser.add_argument("--max_val_rows", type=int, default=50_000)
    args, rest = parser.parse_known_args()
    config = load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), rest, starts_run=False)
    wm_cfg, p = config.world_model, config.morebrac
    pairs = sources(config, wm_cfg)
    parts = [load_trajectories([pair], config.env) for pair in pairs]  # per file (world_model_for reads them too)
    env, files = parts[0][1], [file for _, _, (file,) in parts]
    if args.actor:  # checked before the world model, which may have to be trained first
        actor = load_policy(args.actor, env.obs_dim, env.action_dim)
        if not isinstance(actor, ProjectActor):
            raise ValueError(f"--actor {args.actor}: expected an actor exported by a training run (actor_seed<k>.npz)")
    wm, wm_spec, _report, folder = world_model_for(config, wm_cfg)
    arrays = {k: np.concatenate([part[k] for part, _, _ in parts]) for k in parts[0][0]}  # as load_trajectories
    merged = make_trajectories(arrays, np.asarray(wm.state_mean), np.asarray(wm.state_std))
    start = np.asarray(merged.episode_start)
    is_val = split_episodes(start, wm_cfg.val_fraction, wm_cfg.seed) & (np.asarray(merged.has_next) > 0)
    lengths = [part["rewards"].shape[0] for part, _, _ in parts]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    rng = np.random.default_rng(0)
    switches = morebrac.vetting_switches(p)
    policy_name = args.actor or "untrained actor (fresh init)"
    print(f"world model {folder}; rollouts {args.rollouts} x {p.rollout_length} with {policy_name}, noise "
          f"{p.exploration_noise}; device {jax.devices()[0].device_kind}")
    rows = []
    for (one, _, _), file, lo, hi in zip(parts, files, offsets[:-1], offsets[1:]):
        val = np.flatnonzero(is_val[lo:hi]) + lo
        if len(val) > args.max_val_rows:
            val = np.sort(rng.choice(val, args.max_val_rows, replace=False))
        r2 = r2_per_step(wm_spec, wm.dynamics_params, merged, wm.stats, jnp.asarray(val, jnp.int32), wm_cfg.horizon)
        traj = make_trajectories(one, np.asarray(wm.state_mean), np.asarray(wm.state_std))
        thresholds, summary = morebrac.calibrate_thresholds(p, wm_spec, wm, traj, config.seed)
        if args.actor:
            layers, mean, std = actor.layers, actor.mean, actor.std
        else:
            norm = StateNormalizer.fit(one["observations"])
            ac = rebrac.ActorCritic.create(config.rebrac, env.action_dim)
            params = ac.init(jax.random.PRNGKey(config.seed), env.obs_dim, env.action_dim).actor.params
            layers, mean, std = actor_layers(params), norm.mean, norm.std
        layers = [(jnp.asarray(kernel), jnp.asarray(bias)) for kernel, bias in layers]
        policy = PolicyView(tanh_mlp, jnp.asarray(mean), jnp.asarray(std))
        settings = RolloutSettings(args.rollouts, p.rollout_length, p.exploration_noise, thresholds, switches,
                                   start="window")
        rollout = jax.jit(lambda sim, traj, layers, key, policy=policy, settings=settings: synthesize(
            sim, traj, policy, layers, key, settings)[0].stats)
        stats = rollout(Simulator(wm_spec, env, wm), traj, layers, jax.random.PRNGKey(config.seed))
        stats = {k: float(v) for k, v in jax.device_get(stats).items()}
        n = max(stats["candidates"], 1.0)
        rows.append((file, len(val), r2, summary, {k: stats[k] / n for k in (
            "pass_manifold", "pass_sensitivity", "pass_mc", "truncated", "accepted")}, stats["candidates"]))

    fmt = lambda xs: " ".join("n/a" if np.isnan(x) else f"{x:.3f}" for x in xs)  # n/a: no held-out windows
    print("\n| dataset | val rows | R^2 states per step | R^2 rewards per step | E_t | S_t | D_t |\n"
          "|---|---|---|---|---|---|---|")
    for file, n_val, r2, th, _, _ in rows:
        print(f"| {file} | {n_val} | {fmt(r2['r2_state'])} | {fmt(r2['r2_reward'])} | {th['E_t']:.3g} | "
              f"{th['S_t']:.3g} | {th['D_t']:.3g} |")
    print("\n| dataset | candidates | manifold | sensitivity | MC dropout | truncated | accepted |\n"
          "|---|---|---|---|---|---|---|")
    for file, _, _, _, rate, cands in rows:
        print(f"| {file} | {cands:.0f} | {rate['pass_manifold']:.1%} | {rate['pass_sensitivity']:.1%} | "
              f"{rate['pass_mc']:.1%} | {rate['truncated']:.1%} | {rate['accepted']:.1%} |")


if __name__ == "__main__":
    main()
