"""Actor and critic networks of the TD3 family (deterministic actor, critic ensemble) and their learner state.

Initialisation follows CORL's JAX code: hidden kernels uniform in +-1/sqrt(fan_in) (PyTorch's default), hidden
biases 0.1, output layers uniform in +-1e-3 (actor) or +-3e-3 (critic). `torch_init=True` gives PyTorch's
`nn.Linear` default instead (kernel and bias uniform in +-1/sqrt(fan_in), every layer), as CORL's PyTorch code.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax


def pytorch_uniform(key, shape, dtype=jnp.float32):
    bound = 1.0 / np.sqrt(shape[0])
    return jax.random.uniform(key, shape, dtype, -bound, bound)


def uniform(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def layer_init(torch_init: bool, fan_in: int, out_init_bound: float | None) -> dict:
    """A Dense layer's kernel and bias initialisers; `out_init_bound` None for a hidden layer."""
    if torch_init:
        bound = uniform(1.0 / np.sqrt(fan_in))
        return {"kernel_init": bound, "bias_init": bound}
    if out_init_bound is None:
        return {"kernel_init": pytorch_uniform, "bias_init": nn.initializers.constant(0.1)}
    return {"kernel_init": uniform(out_init_bound), "bias_init": uniform(out_init_bound)}


class MLP(nn.Module):
    """Dense-ReLU(-LayerNorm) layers, then a linear output layer."""

    hidden_dims: Sequence[int]
    out_dim: int
    layer_norm: bool = False
    out_init_bound: float = 1e-3  # unused with torch_init
    torch_init: bool = False

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_dims:
            x = nn.Dense(width, **layer_init(self.torch_init, x.shape[-1], None))(x)
            x = nn.relu(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
        return nn.Dense(self.out_dim, **layer_init(self.torch_init, x.shape[-1], self.out_init_bound))(x)


class DeterministicActor(nn.Module):
    action_dim: int
    hidden_dims: Sequence[int] = (256, 256, 256)
    layer_norm: bool = False
    torch_init: bool = False

    @nn.compact
    def __call__(self, obs):
        return jnp.tanh(MLP(self.hidden_dims, self.action_dim, self.layer_norm, 1e-3, self.torch_init)(obs))


class Critic(nn.Module):
    hidden_dims: Sequence[int] = (256, 256, 256)
    layer_norm: bool = True
    torch_init: bool = False

    @nn.compact
    def __call__(self, obs, action):
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden_dims, 1, self.layer_norm, 3e-3, self.torch_init)(x).squeeze(-1)


class CriticEnsemble(nn.Module):
    """`num_critics` independent critics evaluated in one batched call; output [num_critics, batch]."""

    num_critics: int = 2
    hidden_dims: Sequence[int] = (256, 256, 256)
    layer_norm: bool = True
    torch_init: bool = False

    @nn.compact
    def __call__(self, obs, action):
        ensemble = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num_critics)
        return ensemble(self.hidden_dims, self.layer_norm, self.torch_init)(obs, action)


class Learner(NamedTuple):
    """A network's parameters, its optimiser state and its Polyak-averaged target copy, or None where the
    algorithm keeps no target (`create(..., target=False)`)."""

    params: Any
    target_params: Any
    opt_state: Any

    @classmethod
    def create(cls, params, optimizer: optax.GradientTransformation, target: bool = True) -> Learner:
        """Starts with the target (if any) equal to the parameters."""
        return cls(params, params if target else None, optimizer.init(params))

    def apply_gradients(self, grads, optimizer: optax.GradientTransformation) -> Learner:
        updates, opt_state = optimizer.update(grads, self.opt_state, self.params)
        return self._replace(params=optax.apply_updates(self.params, updates), opt_state=opt_state)

    def update_target(self, tau: float) -> Learner:
        if self.target_params is None:
            raise ValueError("this Learner keeps no target copy: create it with target=True")
        return self._replace(target_params=optax.incremental_update(self.params, self.target_params, tau))


def actor_layers(params) -> list[tuple]:
    """A DeterministicActor's (kernel, bias) pairs in order; it must have no LayerNorm."""
    mlp = params["params"]["MLP_0"]
    if any(k.startswith("LayerNorm") for k in mlp):
        raise ValueError("only actors without LayerNorm can be exported")
    return [(mlp[name]["kernel"], mlp[name]["bias"]) for name in sorted(mlp, key=lambda k: int(k.split("_")[1]))]


def export_actor(params, obs_mean: np.ndarray, obs_std: np.ndarray, path: Path) -> None:
    """Write a DeterministicActor (no LayerNorm) as plain numpy for `offrl.collect --policy`."""
    arrays = {"obs_mean": np.asarray(obs_mean), "obs_std": np.asarray(obs_std)}
    for i, (kernel, bias) in enumerate(actor_layers(params)):
        arrays[f"layer_{i}_kernel"] = np.asarray(kernel)
        arrays[f"layer_{i}_bias"] = np.asarray(bias)
    np.savez(path, **arrays)
