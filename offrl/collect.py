"""Make a D4RL-format dataset by rolling a behaviour policy in Gymnasium, or in MuJoCo MJX (`--backend mjx`).

    python -m offrl.collect --env hopper --policy random --steps 100000 --out hopper_random.hdf5
    python -m offrl.collect --env hopper --policy sac_hopper.npz --steps 1000000 --noise 0.1 --workers 8 --out f.hdf5

Each worker runs its own environment with its own seed and collects its share of steps (with mjx, the workers'
environments step side by side in one jitted program); their arrays are concatenated. Episodes end on
termination (`terminals`) or the 1000-step time limit (`timeouts`); the last, unfinished episode of each worker is
marked as a time-out, which is what D4RL's loaders expect.
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing
import os
import signal
from pathlib import Path

import h5py
import numpy as np

from offrl import stopping
from offrl.cli import HelpFormatter, run_main
from offrl.config import ConfigError
from offrl.datasets import episode_returns
from offrl.envs import env_spec, make_env
from offrl.policies import load_policy


def rollout(env_name: str, policy_name: str, steps: int, noise: float, seed: int) -> dict[str, np.ndarray]:
    """`steps` environment steps of the policy, with N(0, noise^2) action noise clipped to [-1, 1]."""
    spec = env_spec(env_name)
    env = make_env(spec)
    policy = load_policy(policy_name, spec.obs_dim, spec.action_dim)
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "qpos", "qvel")
    out: dict[str, list] = {k: [] for k in keys}
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        data = env.unwrapped.data
        out["qpos"].append(data.qpos.copy())
        out["qvel"].append(data.qvel.copy())
        action = policy(obs, rng)
        if noise > 0:
            action = np.clip(action + noise * rng.standard_normal(action.shape), -1.0, 1.0).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        truncated = truncated or (t == steps - 1 and not terminated)
        for key, value in zip(keys, (obs, action, reward, terminated, truncated, next_obs)):
            out[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    dtypes = {"terminals": bool, "timeouts": bool}
    return {k: np.asarray(v, dtypes.get(k, np.float32)) for k, v in out.items()}


def rollout_mjx(env_name: str, policy_name: str, shares: list[int], noise: float, seed: int,
                episode_steps: int | None = None) -> list[dict[str, np.ndarray]]:
    """`rollout`'s arrays for each of len(shares) environments stepped side by side in MJX, in one jitted scan.
    Each resets (Gymnasium's reset noise, drawn from JAX keys) on termination or at the time limit."""
    import jax
    import jax.numpy as jnp

    spec = env_spec(env_name)
    program, weights = _mjx_collector(spec.name, policy_name, max(shares))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(len(shares)) + seed * 1000)
    limit = episode_steps or spec.max_episode_steps
    rows = jax.device_get(program(keys, weights, jnp.float32(noise), jnp.int32(limit)))
    names = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "qpos", "qvel")
    parts = []
    for w, n in enumerate(shares):
        part = {k: np.array(v[w, :n], bool if k in ("terminals", "timeouts") else np.float32)
                for k, v in zip(names, rows)}
        part["timeouts"][-1] |= ~part["terminals"][-1]  # the unfinished last episode, as D4RL marks it
        parts.append(part)
    return parts


@functools.cache
def _mjx_collector(env_name: str, policy_name: str, length: int):
    """(program(keys [W], weights, noise, time limit) -> rows [W, length, ...], weights), compiled once per task,
    policy and length: the noise and the limit are arguments, so collections that differ in them share a program."""
    import jax
    import jax.numpy as jnp

    from offrl.mjx_envs import initial_data, make_mjx_env, observe, step
    from offrl.policies import jax_policy

    spec = env_spec(env_name)
    env = make_mjx_env(spec)
    task = env.task
    act, weights = jax_policy(load_policy(policy_name, spec.obs_dim, spec.action_dim))

    def reset(key):
        k_pos, k_vel = jax.random.split(key)
        nq, nv, scale = env.mj_model.nq, env.mj_model.nv, task.reset_noise
        qpos = env.mj_model.qpos0 + jax.random.uniform(k_pos, (nq,), minval=-scale, maxval=scale)
        qvel = (scale * jax.random.normal(k_vel, (nv,)) if task.normal_velocity_noise else
                jax.random.uniform(k_vel, (nv,), minval=-scale, maxval=scale))
        return initial_data(env, qpos, qvel)

    def env_rollout(key, weights, noise, limit):
        def one_step(carry, key):
            data, t = carry
            k_act, k_noise, k_reset = jax.random.split(key, 3)
            obs = observe(env, data)
            action = act(weights, obs, k_act)
            action = jnp.clip(action + noise * jax.random.normal(k_noise, action.shape), -1.0, 1.0)
            stepped, next_obs, reward, ended = step(env, data, action)
            truncated = ~ended & (t + 1 >= limit)
            after = jax.tree.map(lambda a, b: jnp.where(ended | truncated, a, b), reset(k_reset), stepped)
            row = (obs, action, reward, ended, truncated, next_obs, data.qpos, data.qvel)
            return (after, jnp.where(ended | truncated, 0, t + 1)), row

        k_start, k_steps = jax.random.split(key)
        return jax.lax.scan(one_step, (reset(k_start), jnp.int32(0)), jax.random.split(k_steps, length))[1]

    return jax.jit(jax.vmap(env_rollout, in_axes=(0, None, None, None))), weights


def _rollout_job(args):
    return rollout(*args)


def collect(env: str, policy: str, steps: int, out: str, noise: float = 0.0, workers: int = 1,
            seed: int = 0, overwrite: bool = True, backend: str = "gymnasium") -> Path:
    """Collect `steps` transitions with `workers` processes (with `backend` mjx: environments in one program) and
    write them to `out` (D4RL's layout); an existing `out` is replaced only with `overwrite`."""
    if steps < 2:
        raise ConfigError(f"--steps must be at least 2, got {steps}")
    if workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {workers}")
    if not noise >= 0:
        raise ConfigError(f"--noise is the std of the action noise and must be 0 or more, got {noise}")
    if backend not in ("gymnasium", "mjx"):
        raise ConfigError(f"--backend must be gymnasium or mjx, got {backend!r}")
    if not overwrite and Path(out).exists():
        raise ConfigError(f"--out {out} exists: add --overwrite to replace it, or write to another file")
    try:
        spec = env_spec(env)
    except ValueError as error:
        raise ConfigError(f"--env: {error}") from None
    try:
        load_policy(policy, spec.obs_dim, spec.action_dim)  # fail here, not inside a worker
    except (OSError, ValueError) as error:
        raise ConfigError(f"--policy: {error}") from None
    shares = [steps // workers + (w < steps % workers) for w in range(workers)]
    jobs = [(spec.name, policy, n, noise, seed * 1000 + w) for w, n in enumerate(shares) if n > 0]
    with stopping.during(f"collecting {out}: nothing was written; run the command again"):
        if backend == "mjx":
            parts = rollout_mjx(spec.name, policy, [n for _, _, n, _, _ in jobs], noise, seed)
        elif len(jobs) == 1:
            parts = [_rollout_job(jobs[0])]
        else:  # the workers leave Ctrl-C to this process, which stops them (the pool's exit)
            with multiprocessing.get_context("spawn").Pool(len(jobs), initializer=signal.signal,
                                                           initargs=(signal.SIGINT, signal.SIG_IGN)) as pool:
                parts = pool.map(_rollout_job, jobs)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    # No creation times in the file (h5py's default, kept whatever the default becomes): the same command and seed
    # write the same bytes (tests/test_collect.py).
    datasets = {**{k: arrays[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts",
                                          "next_observations")},
                "infos/qpos": arrays["qpos"], "infos/qvel": arrays["qvel"], "metadata/env": spec.gym_id,
                "metadata/policy": str(policy), "metadata/noise": noise, "metadata/seed": seed,
                "metadata/workers": len(jobs), "metadata/backend": backend}
    tmp = path.with_name(path.name + ".tmp")  # then renamed: a stopped write never leaves a file that looks whole
    try:
        with stopping.during(f"writing {out}: nothing was written; run the command again"):
            with h5py.File(tmp, "w") as f:
                for key, value in datasets.items():
                    f.create_dataset(key, data=value, track_times=False)
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter, allow_abbrev=False)
    parser.add_argument("--env", required=True, help="hopper, halfcheetah or walker2d")
    parser.add_argument("--policy", default="random", help="'random', a SAC .npz or a project actor_seed<k>.npz")
    parser.add_argument("--steps", type=int, required=True, help="number of transitions to collect")
    parser.add_argument("--out", required=True, help="hdf5 file to write")
    parser.add_argument("--noise", type=float, default=0.0, help="std of Gaussian action noise")
    parser.add_argument("--workers", type=int, default=1, help="parallel collector processes (mjx: environments)")
    parser.add_argument("--backend", default="gymnasium", choices=["gymnasium", "mjx"],
                        help="gymnasium (MuJoCo C, one process per worker) or mjx (all workers in one JAX program)")
    parser.add_argument("--seed", type=int, default=0, help="worker w of the run draws from seed * 1000 + w")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    args = parser.parse_args(argv)
    path = collect(args.env, args.policy, args.steps, args.out, args.noise, args.workers, args.seed,
                   overwrite=args.overwrite, backend=args.backend)
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][()] for k in ("rewards", "terminals", "timeouts")}
    returns = episode_returns(arrays)
    print(f"wrote {path}: {len(arrays['rewards'])} steps, {len(returns)} episodes, "
          f"return {returns.mean():.1f} +/- {returns.std():.1f}")


if __name__ == "__main__":
    run_main(main)
