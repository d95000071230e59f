"""The world model's data: datasets' flat arrays as trajectories, and history windows over them.

Episodes end at terminals, time-outs and the end of every file. Window positions before an episode's first step
repeat its first state with a zero action and a padding flag of 1, so the model can tell padding from standing still.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from offrl.datasets import DatasetError, load_arrays, resolve_dataset
from offrl.envs import EnvSpec


class Trajectories(NamedTuple):
    """Flat per-step arrays of several datasets, on the device, plus each row's episode bounds."""

    states: jax.Array  # [N, obs_dim], normalised
    actions: jax.Array  # [N, action_dim]
    next_states: jax.Array  # [N, obs_dim], normalised true successor of row t
    rewards: jax.Array  # [N]
    terminals: jax.Array  # [N] float
    episode_start: jax.Array  # [N] int32, first row of the row's episode
    episode_end: jax.Array  # [N] int32, last row of the row's episode
    has_next: jax.Array  # [N] float: 1 where next_states[t] is known
    first_rows: jax.Array  # [episodes] int32: the first row of every episode (reset states of the data)


def episode_bounds(terminals: np.ndarray, timeouts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and last row of every row's episode."""
    ends = terminals.astype(bool) | timeouts.astype(bool)
    ends[-1] = True
    episode = np.concatenate([[0], np.cumsum(ends[:-1])])
    first = np.flatnonzero(np.concatenate([[True], ends[:-1]]))
    last = np.flatnonzero(ends)
    return first[episode].astype(np.int32), last[episode].astype(np.int32)


def next_states_of(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """The true successor of every row, and whether it is known (not for an episode's last row without
    `next_observations`)."""
    obs = arrays["observations"]
    if "next_observations" in arrays:
        return arrays["next_observations"], np.ones(len(obs), np.float32)
    _, last = episode_bounds(arrays["terminals"], arrays["timeouts"])
    shifted = np.concatenate([obs[1:], obs[-1:]])
    return shifted, (np.arange(len(obs)) < last).astype(np.float32)


def trajectory_arrays(arrays: dict) -> dict:
    """One file's flat arrays as `make_trajectories` reads them; `arrays` is left as it was."""
    next_obs, has_next = next_states_of(arrays)
    part = {k: arrays[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    part["timeouts"] = part["timeouts"].copy()
    part["timeouts"][-1] = True  # the end of a file is the end of an episode
    return {**part, "next_observations": next_obs, "has_next": has_next}


def load_trajectories(pairs, env: str, loaded: tuple | None = None) -> tuple[dict, EnvSpec, list[str]]:
    """The flat arrays of several datasets, concatenated; `loaded` (`load_arrays`' result) is reused for its file."""
    parts, spec, files = [], None, []
    for name, path in pairs:
        if loaded and os.path.realpath(resolve_dataset(name, path, env)[0]) == os.path.realpath(loaded[2]):
            arrays, this_spec, source, _ = loaded
        else:
            arrays, this_spec, source, _ = load_arrays(name, path, env)
        if spec is not None and this_spec != spec:
            raise DatasetError(f"world model datasets mix environments: {spec.name} and {this_spec.name} ({source})")
        spec = this_spec
        parts.append(trajectory_arrays(arrays))
        files.append(source)
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return merged, spec, files


def make_trajectories(arrays: dict, mean: np.ndarray, std: np.ndarray) -> Trajectories:
    start, end = episode_bounds(arrays["terminals"], arrays["timeouts"])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Trajectories(f32((arrays["observations"] - mean) / std), f32(arrays["actions"]),
                        f32((arrays["next_observations"] - mean) / std), f32(arrays["rewards"]),
                        f32(arrays["terminals"]), jnp.asarray(start), jnp.asarray(end), f32(arrays["has_next"]),
                        jnp.asarray(np.flatnonzero(start == np.arange(len(start))).astype(np.int32)))


def window_indices(t: jax.Array, episode_start: jax.Array, history: int) -> tuple[jax.Array, jax.Array]:
    """Row indices [.., history] of the windows ending at rows `t`, and their padding flags."""
    offsets = jnp.arange(history - 1, -1, -1)
    raw = t[..., None] - offsets
    start = episode_start[t][..., None]
    return jnp.maximum(raw, start), (raw < start).astype(jnp.float32)


def gather_windows(traj: Trajectories, t: jax.Array, history: int):
    """History windows ending at rows t: states [.., n, d], actions [.., n, a] (zero where padded), pad [.., n]."""
    idx, pad = window_indices(t, traj.episode_start, history)
    actions = traj.actions[idx] * (1.0 - pad[..., None])
    return traj.states[idx], actions, pad
