"""How a trained actor's trajectories end, in the real environment and in the world model's reset-start rollouts.

The model's rollouts run under a MoReBRAC config's vetting, once for each E_max in `--e_max`.

    python experiments/rollout_endings.py --config <run>/config.yaml --actor <run>/actor_seed0.npz \
        [--episodes 20] [--rounds 200] [--e_max config q0.999 none]

Real episodes: the actor's deterministic action in Gymnasium, episode j reset with seed j. Model rollouts: the
config's reset-start synthesis (its rollouts x rollout_length steps per round, carried across `--rounds` rounds)
with every filter as configured, but the actor's actions without exploration noise, so that both follow the same
policy. A model rollout ends at a predicted fall (Gymnasium's termination rule on the predicted state), at a
truncation (p > E_max, or a non-finite prediction) or at the time limit; "falls accepted" is the share of its
predicted falls whose transition passed every filter into the synthetic buffer. `config` is the config's own E_max, a
quantile such as `q0.999` is calibrated on the training data as the run calibrates it, `none` never truncates.
Only trajectories that end within the rounds are counted, so the rounds' steps should be several times the
longest trajectory (the default 200 rounds of 5 steps reach the 1000-step limit).
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from algorithms import morebrac
from offrl.cli import HelpFormatter
from offrl.datasets import load_arrays
from offrl.envs import env_spec, make_env
from offrl.policies import ProjectActor, jax_policy, load_policy
from offrl.run_dir import load_config
from world_model.rollouts import PolicyView, Rollouts, Simulator, synthesize
from world_model.sequences import make_trajectories, trajectory_arrays
from world_model.train import world_model_for

COUNTS = ("finished", "finished_terminal", "finished_terminal_accepted", "finished_length", "truncated", "candidates",
          "accepted")


def real_endings(env, actor: ProjectActor, episodes: int) -> dict:
    lengths, falls = [], 0
    for j in range(episodes):
        gym_env = make_env(env)
        obs, _ = gym_env.reset(seed=j)
        for t in range(1, env.max_episode_steps + 1):
            obs, _, terminated, truncated, _ = gym_env.step(actor(obs, None))
            if terminated or truncated:
                break
        falls += bool(terminated)
        lengths.append(t)
        gym_env.close()
    return {"finished": episodes, "finished_terminal": falls, "truncated": 0, "finished_length": sum(lengths)}


def model_endings(config, sim: Simulator, traj, act, weights, thresholds, rounds: int) -> dict:
    settings = dataclasses.replace(morebrac.rollout_settings(config.morebrac, thresholds, sim.env), noise=0.0)
    policy = PolicyView(lambda w, obs: act(w, obs, None), jnp.zeros(sim.env.obs_dim), jnp.ones(sim.env.obs_dim))
    round_ = jax.jit(lambda sim, traj, weights, key, live: synthesize(sim, traj, policy, weights, key, settings,
                                                                      live))
    live, totals = Rollouts.fresh(sim.spec.dynamics, settings.live_rollouts), dict.fromkeys(COUNTS, 0)
    for k in range(rounds):
        batch, live = round_(sim, traj, weights, jax.random.PRNGKey(config.seed + k), live)
        for name in COUNTS:
            totals[name] += int(batch.stats[name])
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--actor", required=True, help="an actor exported by a training run (actor_seed<k>.npz)")
    parser.add_argument("--episodes", type=int, default=20, help="real episodes")
    parser.add_argument("--rounds", type=int, default=200, help="synthesis rounds in the world model")
    parser.add_argument("--e_max", nargs="+", default=["config", "none"],
                        help="E_max settings: config, none, or a threshold such as q0.999")
    args, rest = parser.parse_known_args()
    config = load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), rest, starts_run=False)
    env = env_spec(config.env)
    actor = load_policy(args.actor, env.obs_dim, env.action_dim)
    if not isinstance(actor, ProjectActor):
        raise SystemExit(f"--actor {args.actor}: expected an actor exported by a training run (actor_seed<k>.npz)")
    loaded = load_arrays(config.dataset, config.dataset_path, config.env)
    wm, wm_spec, _report, _ = world_model_for(config, config.world_model, loaded=loaded)
    traj = make_trajectories(trajectory_arrays(loaded[0]), np.asarray(wm.state_mean), np.asarray(wm.state_std))
    sim = Simulator(wm_spec, env, wm)
    act, weights = jax_policy(actor)
    p = config.morebrac
    rows = {"real environment": ("", real_endings(env, actor, args.episodes))}
    for setting in args.e_max:
        q = p if setting in ("config", "none") else dataclasses.replace(p, E_max=setting)
        thresholds, _ = morebrac.calibrate_thresholds(q, wm_spec, wm, traj, config.seed)
        if setting == "none":
            thresholds = thresholds._replace(E_max=float("inf"))
        label = f"{q.E_max} = {thresholds.E_max:.4g}" if setting != "none" else "none"
        rows[f"world model, E_max {setting}"] = (label, model_endings(config, sim, traj, act, weights, thresholds,
                                                                      args.rounds))
    print(f"\n{config.env}, actor {args.actor}; model rollouts: {p.rollouts} reset-start rollouts x "
          f"{p.rollout_length} steps per round, {args.rounds} rounds, no action noise\n")
    print("| trajectories | E_max | ended | by a fall | by truncation | by the time limit | mean length | "
          "candidates accepted | falls accepted |\n|---|---|--:|--:|--:|--:|--:|--:|--:|")
    for name, (label, c) in rows.items():
        ended = max(c["finished"], 1)
        limit = c["finished"] - c["finished_terminal"] - c["truncated"]
        model = "candidates" in c
        accepted = f"{c['accepted'] / c['candidates']:.1%}" if model else ""
        falls = f"{c['finished_terminal_accepted'] / max(c['finished_terminal'], 1):.1%}" if model else ""
        print(f"| {name} | {label} | {c['finished']} | {c['finished_terminal'] / ended:.1%} | "
              f"{c['truncated'] / ended:.1%} | {limit / ended:.1%} | {c['finished_length'] / ended:.1f} | "
              f"{accepted} | {falls} |")


if __name__ == "__main__":
    main()
