"""The world model's history encoder: L stacked LSTM layers with stacked parameters (`StackedLSTM`).

The cells compute Flax's `OptimizedLSTMCell`, in one of two orders (LSTM_SCHEDULES): "layers", position by position,
or "wavefront", every cell with the same layer + position at once (T + L - 1 sequential steps instead of T * L).
Both give the same function of the same parameters up to float32 rounding, so the schedule is no part of a trained
model and the cache key leaves it out; "auto" picks "layers" on a CPU, "wavefront" elsewhere (docs/benchmarks.md).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

LSTM_SCHEDULES = ("layers", "wavefront")


def check_schedule(value, field: str, allow_auto: bool = False) -> None:
    allowed = ("auto", *LSTM_SCHEDULES) if allow_auto else LSTM_SCHEDULES
    if value not in allowed:
        raise ValueError(f"{field} must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def resolve_schedule(value: str) -> str:
    """"auto" made concrete: "layers" on a CPU, "wavefront" on an accelerator; other values are returned as is."""
    if value != "auto":
        return value
    return "layers" if jax.default_backend() == "cpu" else "wavefront"


class LSTMCarry(NamedTuple):
    """The carries of all layers, stacked: [L, *batch, H] each."""

    c: jax.Array
    h: jax.Array


def _per_gate_orthogonal(key, shape, dtype=jnp.float32):
    """[L, H, 4H]: an independent orthogonal [H, H] block per layer and gate, as `OptimizedLSTMCell` initialises."""
    layers, hidden, gates = shape
    blocks = jax.vmap(lambda k: nn.initializers.orthogonal()(k, (hidden, hidden), dtype))(
        jax.random.split(key, layers * 4))
    return blocks.reshape(layers, 4, hidden, hidden).transpose(0, 2, 1, 3).reshape(layers, hidden, gates)


def _cell(pre, c):
    i, f, g, o = jnp.split(pre, 4, -1)
    c = nn.sigmoid(f) * c + nn.sigmoid(i) * jnp.tanh(g)
    return c, nn.sigmoid(o) * jnp.tanh(c)


class StackedLSTM(nn.Module):
    """input_kernel [in, 4H] (layer 0), hidden_kernel [L - 1, H, 4H] (layers 1..L-1; absent for L = 1),
    recurrent_kernel [L, H, 4H], bias [L, 4H]; gates i, f, g, o side by side in the last axis."""

    features: int  # H
    layers: int  # L
    in_features: int
    schedule: str = "layers"

    def setup(self):
        check_schedule(self.schedule, "StackedLSTM.schedule")
        H, L = self.features, self.layers
        self.input_kernel = self.param("input_kernel", nn.initializers.lecun_normal(), (self.in_features, 4 * H))
        self.hidden_kernel = self.param("hidden_kernel", nn.initializers.lecun_normal(batch_axis=(0,)),
                                        (L - 1, H, 4 * H)) if L > 1 else None
        self.recurrent_kernel = self.param("recurrent_kernel", _per_gate_orthogonal, (L, H, 4 * H))
        self.bias = self.param("bias", nn.initializers.zeros_init(), (L, 4 * H))

    def window(self, xs) -> LSTMCarry:
        """The carries of every layer after xs [*batch, T, in], from zero carries."""
        batch, T = xs.shape[:-2], xs.shape[-2]
        L, H = self.layers, self.features
        c = h = jnp.zeros((L, math.prod(batch), H), xs.dtype)
        xs = xs.reshape(math.prod(batch), T, xs.shape[-1])
        if self.schedule == "wavefront":
            if T:
                c, h = self._wavefront(xs, c, h)
        else:
            c, h, kernels = list(c), list(h), self._per_layer()
            for t in range(T):
                c, h = self._position(kernels, xs[:, t], c, h)
            c, h = jnp.stack(c), jnp.stack(h)
        return LSTMCarry(c.reshape(L, *batch, H), h.reshape(L, *batch, H))

    def _per_layer(self):
        """The stacked parameters as per-layer lists, split once per call: indexing a layer in every cell would give
        every cell's gradient its own full-size padded add."""
        unstack = lambda a: [x[0] for x in jnp.split(a, a.shape[0])]
        hidden = unstack(self.hidden_kernel) if self.layers > 1 else []
        return [self.input_kernel, *hidden], unstack(self.recurrent_kernel), unstack(self.bias)

    def _position(self, kernels, x, c: list, h: list) -> tuple[list, list]:
        """Schedule "layers": one position x [N, in] through the layers in turn; c, h: per-layer lists of [N, H]."""
        (inputs, recurrent, bias), c, h, out = kernels, list(c), list(h), x
        for layer in range(self.layers):
            pre = jnp.matmul(out, inputs[layer]) + (jnp.matmul(h[layer], recurrent[layer]) + bias[layer])
            c[layer], h[layer] = _cell(pre, c[layer])
            out = h[layer]
        return c, h

    def _wavefront(self, xs, c, h):
        T, L = xs.shape[1], self.layers
        x_proj = jnp.matmul(xs, self.input_kernel)  # layer 0, all positions [N, T, 4H]
        for d in range(T + L - 1):
            lo, hi = max(0, d - T + 1), min(L - 1, d) + 1  # active layers lo..hi-1; layer l is at position d - l
            # h[l] holds (l, d - l - 1), its recurrent state, and h[l - 1] holds (l - 1, d - l), its input.
            pre = jnp.matmul(h[lo:hi], self.recurrent_kernel[lo:hi]) + self.bias[lo:hi, None]
            inputs = [x_proj[None, :, d]] if lo == 0 else []
            if hi > 1:
                above = max(lo, 1)
                inputs.append(jnp.matmul(h[above - 1:hi - 1], self.hidden_kernel[above - 1:hi - 1]))
            c_new, h_new = _cell(pre + jnp.concatenate(inputs, 0), c[lo:hi])
            c = jax.lax.dynamic_update_slice_in_dim(c, c_new, lo, 0)
            h = jax.lax.dynamic_update_slice_in_dim(h, h_new, lo, 0)
        return c, h

    def step(self, carry: LSTMCarry, x) -> tuple[LSTMCarry, jax.Array]:
        """One position x [*batch, in] through all layers from `carry`: (the new carries, the top layer's output)."""
        L, H = self.layers, self.features
        batch = x.shape[:-1]
        c_prev, h_prev = (a.reshape(L, -1, H) for a in carry)
        x = x.reshape(-1, x.shape[-1])
        if self.schedule == "wavefront":
            # The recurrent side does not depend on x, so all layers' share is one batched matmul.
            rec = jnp.matmul(h_prev, self.recurrent_kernel) + self.bias[:, None]
            out = jnp.matmul(x, self.input_kernel)
            cs, hs = [], []
            for layer in range(L):
                if layer:
                    out = jnp.matmul(out, self.hidden_kernel[layer - 1])
                c, out = _cell(rec[layer] + out, c_prev[layer])
                cs.append(c), hs.append(out)
        else:
            cs, hs = self._position(self._per_layer(), x, list(c_prev), list(h_prev))
        new = LSTMCarry(jnp.stack(cs).reshape(L, *batch, H), jnp.stack(hs).reshape(L, *batch, H))
        return new, hs[-1].reshape(*batch, H)
