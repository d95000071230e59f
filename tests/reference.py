"""Helpers shared by the test files: numpy forward passes of offrl.networks from parameter dicts (the references that
the loss tests compare against), a tree comparison, small made-up data sets, a jitted window gather, the
poisoned epochs and interruptions of the divergence and resume tests, and bench/ scripts imported as modules."""

import importlib.util
from functools import partial
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from world_model.sequences import gather_windows

# The world model of the tests that train one on conftest's hopper_random_file (tests/test_world_model.py's cache
# test, tests/test_morebrac.py's `world`): one setting, so that the second to train compiles nothing (the programs
# are the same, and the persistent compilation cache of tests/conftest.py holds them).
TINY_WORLD_MODEL = {"history": 3, "lstm_layers": 2, "lstm_hidden": 16, "gru_hidden": 16, "horizon": 2,
                    "batch_size": 64, "max_epochs": 1, "steps_per_epoch": 20, "vae_hidden": 32, "vae_steps": 50,
                    "val_windows": 256}


def bench_module(name: str):
    """A script of bench/ (not a package) imported as a module, for tests of its arithmetic and kernels."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@partial(jax.jit, static_argnums=2)
def windows_at(traj, rows, history: int):
    """`world_model.sequences.gather_windows`, jitted: one compile per shape instead of one per eager operation."""
    return gather_windows(traj, rows, history)


def np_mlp(mlp, x, layer_norm=False):
    """numpy (float64) forward pass of offrl.networks.MLP from its parameter dict: Dense-ReLU(-LayerNorm) layers and a
    linear output."""
    n = len([k for k in mlp if k.startswith("Dense")])
    for i in range(n):
        x = x @ np.asarray(mlp[f"Dense_{i}"]["kernel"], np.float64) + np.asarray(mlp[f"Dense_{i}"]["bias"], np.float64)
        if i < n - 1:
            x = np.maximum(x, 0)
            if layer_norm:
                mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
                ln = mlp[f"LayerNorm_{i}"]
                x = (x - mean) / np.sqrt(var + 1e-6) * np.asarray(ln["scale"], np.float64) + np.asarray(ln["bias"],
                                                                                                         np.float64)
    return x


def np_critics(params, obs, act, layer_norm):
    """[num_critics, B] from offrl.networks.CriticEnsemble (an MLP of concat(obs, act) per critic, stacked)."""
    mlp = params["params"]["VmapCritic_0"]["MLP_0"]
    x = np.concatenate([obs, act], -1)
    return np.stack([np_mlp(jax.tree.map(lambda a, i=i: a[i], mlp), x, layer_norm)[:, 0]
                     for i in range(mlp["Dense_0"]["kernel"].shape[0])])


def np_actor(params, obs):
    """numpy forward pass of offrl.networks.DeterministicActor (no LayerNorm): tanh of its MLP."""
    return np.tanh(np_mlp(params["params"]["MLP_0"], obs, False))


def with_moved_targets(state):
    """A TD3-family state whose actor and critic targets differ from the online networks (every parameter + 0.05),
    so that a loss reading the wrong copy shows."""
    perturb = lambda t: jax.tree.map(lambda x: x + 0.05, t)
    return state._replace(actor=state.actor._replace(target_params=perturb(state.actor.params)),
                          critic=state.critic._replace(target_params=perturb(state.critic.params)))


def tree_equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b)))


def write_d4rl(path, **arrays):
    """An hdf5 file with the given top-level arrays (and nothing else)."""
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return str(path)


def hopper_arrays(n: int, dtype=np.float32, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((n, 11)).astype(dtype),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(dtype),
        "rewards": rng.standard_normal(n).astype(dtype),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }


def random_transitions(n: int, obs_dim: int, act_dim: int, seed: int = 0):
    """A fixed batch of random transitions (about 30 % terminal) for loss tests against hand computations."""
    from offrl.datasets import Transitions

    rng = np.random.default_rng(seed)
    return Transitions(rng.standard_normal((n, obs_dim)).astype(np.float32),
                       rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                       rng.standard_normal(n).astype(np.float32),
                       rng.standard_normal((n, obs_dim)).astype(np.float32),
                       rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                       (rng.random(n) < 0.3).astype(np.float32))


def nan_after_actor_steps(make_algorithm, steps: int):
    """`make_algorithm` (ReBRAC's) with an epoch whose critic_loss turns NaN once the actor has taken more than
    `steps` steps: a run that diverges at a known epoch (with 4 updates per epoch and policy_freq 2, the actor takes
    2 steps per epoch, so steps=4 diverges in epoch 3). Shared by the tests of what a diverged run says and keeps,
    so that they compile one poisoned program."""

    def poisoned(config, obs_dim, action_dim):
        algo = make_algorithm(config, obs_dim, action_dim)

        def epoch(state, data):
            state, info = algo.epoch(state, data)
            return state, {**info, "critic_loss": info["critic_loss"] * jnp.where(
                state.actor.opt_state[0].count > steps, jnp.nan, 1.0)}

        return algo._replace(epoch=epoch)

    return poisoned


def interrupt_at_evaluation(monkeypatch, n: int):
    """Make the n-th evaluation from now raise KeyboardInterrupt, as a run stopped by hand after the checkpoint of
    the evaluation before it; returns the function that gives the evaluator back."""
    from offrl.evaluation import Evaluator

    original, calls = Evaluator.__call__, [0]

    def evaluate(self, params):
        calls[0] += 1
        if calls[0] == n:
            raise KeyboardInterrupt
        return original(self, params)

    monkeypatch.setattr(Evaluator, "__call__", evaluate)
    return lambda: monkeypatch.setattr(Evaluator, "__call__", original)
