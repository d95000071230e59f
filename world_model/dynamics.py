"""The simulator: an LSTM history encoder followed by a GRU refinement module (MoReBRAC's stage 1).

One step maps a window of n normalised states and actions (the last action a_t) to a normalised next-state delta
and reward. The GRU state starts at zero at every training window and rollout and is carried across steps; dropout
sits after the encoder, so MC-dropout passes reuse one LSTM pass. `refinement=False` (MORE's simulator) drops the GRU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from world_model.lstm import LSTMCarry, StackedLSTM, check_schedule


@dataclass(frozen=True)
class DynamicsSpec:
    obs_dim: int
    action_dim: int
    history: int = 10  # n: window of previous states
    lstm_layers: int = 10
    lstm_hidden: int = 128
    gru_hidden: int = 512
    dropout: float = 0.1
    refinement: bool = True  # False: MORE's LSTM-only simulator (the head reads the encoding, no GRU)
    lstm_schedule: str = "layers"  # the order of the encoder's cells, "layers" or "wavefront" (world_model/lstm.py)

    def __post_init__(self):
        check_schedule(self.lstm_schedule, "DynamicsSpec.lstm_schedule")


class Prediction(NamedTuple):
    delta: jax.Array  # [B, obs_dim], normalised state delta (see DeltaStats)
    reward: jax.Array  # [B], normalised reward
    hidden: jax.Array  # [B, gru_hidden], the GRU state to carry to the next step


class Dynamics(nn.Module):
    spec: DynamicsSpec

    def setup(self):
        s = self.spec
        self.lstm = StackedLSTM(s.lstm_hidden, s.lstm_layers, s.obs_dim + s.action_dim + 1, s.lstm_schedule)
        self.coarse = nn.Dense(s.obs_dim + 1)
        self.gru = nn.GRUCell(s.gru_hidden)
        self.head_in = nn.Dense(s.gru_hidden)
        self.head_out = nn.Dense(s.obs_dim + 1, kernel_init=nn.initializers.zeros)
        self.drop = nn.Dropout(s.dropout)

    def prefix(self, states, actions, pad) -> LSTMCarry:
        """LSTM carries of every layer after the first n - 1 positions of the windows [*batch, n, ...]."""
        x = jnp.concatenate([states, actions, pad[..., None]], -1)
        return self.lstm.window(x[..., :-1, :])

    def last(self, carries: LSTMCarry, state, action, pad):
        """The encoding after the final window position (the current state and action)."""
        _, out = self.lstm.step(carries, jnp.concatenate([state, action, pad[..., None]], -1))
        return out

    def encode(self, states, actions, pad):
        """The encoding of whole windows [*batch, n, ...] in one `window` (one sweep on the wavefront)."""
        return self.lstm.window(jnp.concatenate([states, actions, pad[..., None]], -1)).h[-1]

    def refine(self, hidden, enc, deterministic: bool = True) -> Prediction:
        coarse = self.coarse(enc)
        features = jnp.concatenate([self.drop(enc, deterministic=deterministic), coarse], -1)
        if self.spec.refinement:
            hidden, _ = self.gru(hidden, features)
            features = hidden
        h = self.drop(nn.relu(self.head_in(features)), deterministic=deterministic)
        out = coarse + self.head_out(h)
        return Prediction(out[..., :-1], out[..., -1], hidden)

    def __call__(self, states, actions, pad, hidden, deterministic: bool = True) -> Prediction:
        return self.refine(hidden, self.encode(states, actions, pad), deterministic)


class DeltaStats(NamedTuple):
    """Normalisation of the targets: state deltas (in normalised-state units) and rewards."""

    delta_mean: jax.Array
    delta_std: jax.Array
    reward_mean: jax.Array
    reward_std: jax.Array


def zero_hidden(spec: DynamicsSpec, batch_shape) -> jax.Array:
    return jnp.zeros((*batch_shape, spec.gru_hidden))


def decode(stats: DeltaStats, state, pred: Prediction):
    """Normalised next state and raw-scale reward from a prediction."""
    next_state = state + pred.delta * stats.delta_std + stats.delta_mean
    return next_state, pred.reward * stats.reward_std + stats.reward_mean


def shift_window(states, actions, pad, next_state, next_action):
    """Slide a window one step: drop the oldest position, append (next_state, next_action) as real."""
    states = jnp.concatenate([states[..., 1:, :], next_state[..., None, :]], -2)
    actions = jnp.concatenate([actions[..., 1:, :], next_action[..., None, :]], -2)
    pad = jnp.concatenate([pad[..., 1:], jnp.zeros_like(pad[..., :1])], -1)
    return states, actions, pad


def init_dynamics(spec: DynamicsSpec, key: jax.Array):
    model = Dynamics(spec)
    n = spec.history
    # Jitted: one compiled program instead of many small eager ones; the same parameters.
    params = jax.jit(model.init)({"params": key}, jnp.zeros((1, n, spec.obs_dim)), jnp.zeros((1, n, spec.action_dim)),
                                 jnp.zeros((1, n)), zero_hidden(spec, (1,)))
    return model, params
