"""The world model's history encoder: L stacked LSTM layers with stacked parameters (`StackedLSTM`).

The cells compute Flax's `OptimizedLSTMCell` (gates i, f, g, o; the bias on the recurrent side; lecun-normal input
and per-gate orthogonal recurrent kernels, zero biases), with every layer's parameters in stacked arrays.

Cell (layer l, position t) needs only (l - 1, t), its input, and (l, t - 1), its recurrent state, so the cells can
run in two orders, the schedules of LSTM_SCHEDULES (`DynamicsSpec.lstm_schedule`, configured as
`world_model.lstm_schedule`). Both compute the same function of the same parameters, up to float32 rounding: the
schedule changes the speed, never the model. It is therefore no part of a trained model: the cache key leaves it
out, a cached model stores none and runs on the schedule of the current config (world_model/cache.py).

    "layers"      position by position, all layers for each position in turn, each cell its own input and
                  recurrent matmuls: the order of a loop of `OptimizedLSTMCell`s. `window` over T positions runs
                  T * L dependent cells (100 for a whole window at the defaults), `step` L.
    "wavefront"   on diagonals: every cell with the same l + t runs at once, so `window` over T positions takes
                  T + L - 1 sequential steps (19 for a whole window) instead of T * L, each one batched matmul over
                  the layers active on that diagonal (a static slice of the stacked parameters) plus the input
                  matmul of the layers above the first; layer 0's input projection for all positions is one matmul
                  up front. `step` is a chain of L cells that cannot overlap; it computes the recurrent products of
                  all layers (which do not depend on the new input) in one batched matmul first, so only the input
                  matmuls are sequential.

The wavefront is meant for GPUs: there the per-cell encoder is latency-bound (100 tiny dependent matmul pairs, each
a kernel launch), and stage-1 training runs it `horizon` times per step plus its backward pass, so its time should
follow the number of sequential steps and kernels rather than the FLOPs, which are the same. A CPU is not
latency-bound in this way, and there the fewer, larger operations of the wavefront do not pay for themselves.
Hence configs default to "auto" (`resolve_schedule`): "layers" on a CPU, "wavefront" elsewhere.
`bench/stage1_step.py` and `bench/lstm_wavefront.py` compare the two on any device; docs/benchmarks.md has the
measurements.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

LSTM_SCHEDULES = ("layers", "wavefront")


def check_schedule(value, field: str, allow_auto: bool = False) -> None:
    """A ValueError naming `field` unless `value` is one of LSTM_SCHEDULES (or "auto" where `allow_auto`)."""
    allowed = ("auto", *LSTM_SCHEDULES) if allow_auto else LSTM_SCHEDULES
    if value not in allowed:
        raise ValueError(f"{field} must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def resolve_schedule(value: str) -> str:
    """A config's schedule made concrete: "auto" is "layers" on a CPU and "wavefront" on an accelerator, the
    faster of the two for a stage-1 training step on each (docs/benchmarks.md). Any other value is returned as
    is: the config has checked it, and DynamicsSpec checks it again."""
    if value != "auto":
        return value
    return "layers" if jax.default_backend() == "cpu" else "wavefront"


class LSTMCarry(NamedTuple):
    """The carries of all layers, stacked: [L, *batch, H] each."""

    c: jax.Array
    h: jax.Array


def _per_gate_orthogonal(key, shape, dtype=jnp.float32):
    """[L, H, 4H]: an independent orthogonal [H, H] block per layer and gate, as each of `OptimizedLSTMCell`'s
    h{i,f,g,o} Dense kernels gets from its own `orthogonal()` initialiser."""
    layers, hidden, gates = shape
    blocks = jax.vmap(lambda k: nn.initializers.orthogonal()(k, (hidden, hidden), dtype))(
        jax.random.split(key, layers * 4))
    return blocks.reshape(layers, 4, hidden, hidden).transpose(0, 2, 1, 3).reshape(layers, hidden, gates)


def _cell(pre, c):
    """`OptimizedLSTMCell`'s update from the pre-activations [..., 4H] (gates i, f, g, o) and the memory."""
    i, f, g, o = jnp.split(pre, 4, -1)
    c = nn.sigmoid(f) * c + nn.sigmoid(i) * jnp.tanh(g)
    return c, nn.sigmoid(o) * jnp.tanh(c)


class StackedLSTM(nn.Module):
    """L stacked LSTM layers with stacked parameters; the cells are Flax's `OptimizedLSTMCell`.

    input_kernel [in, 4H] (layer 0), hidden_kernel [L - 1, H, 4H] (the inputs of layers 1..L-1; absent for L = 1),
    recurrent_kernel [L, H, 4H], bias [L, 4H] (on the recurrent side); the four gates i, f, g, o side by side in the
    last axis. `schedule` ("layers" or "wavefront") is the order of the cells (module docstring)."""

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
        """The carries of every layer after running the positions of xs [*batch, T, in] from zero carries."""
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
        """The stacked parameters as per-layer lists (input kernels, recurrent kernels, biases), split once per
        call: the gradient of a split is one concatenation, where indexing a layer in every cell gives every
        cell's gradient its own full-size padded add (docs/benchmarks.md has the training-step times of both)."""
        unstack = lambda a: [x[0] for x in jnp.split(a, a.shape[0])]
        hidden = unstack(self.hidden_kernel) if self.layers > 1 else []
        return [self.input_kernel, *hidden], unstack(self.recurrent_kernel), unstack(self.bias)

    def _position(self, kernels, x, c: list, h: list) -> tuple[list, list]:
        """Schedule "layers": one position x [N, in] through the layers one after the other, each cell its own input and
        recurrent matmuls (the order of a loop of `OptimizedLSTMCell`s); kernels: `_per_layer()`; c, h: the layers'
        carries [N, H]."""
        (inputs, recurrent, bias), c, h, out = kernels, list(c), list(h), x
        for layer in range(self.layers):
            pre = jnp.matmul(out, inputs[layer]) + (jnp.matmul(h[layer], recurrent[layer]) + bias[layer])
            c[layer], h[layer] = _cell(pre, c[layer])
            out = h[layer]
        return c, h

    def _wavefront(self, xs, c, h):
        """Schedule "wavefront": xs [N, T, in] on diagonals l + t = d; c, h: the stacked carries [L, N, H]."""
        T, L = xs.shape[1], self.layers
        x_proj = jnp.matmul(xs, self.input_kernel)  # layer 0, all positions [N, T, 4H]
        for d in range(T + L - 1):
            lo, hi = max(0, d - T + 1), min(L - 1, d) + 1  # active layers lo..hi-1; layer l is at position d - l
            # h[l] holds (l, d - l - 1): its own previous position (zero before the first); h[l - 1] holds
            # (l - 1, d - l): this position's input. Both were written on diagonal d - 1 (or never).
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
            # The recurrent side does not depend on x: all layers in one batched matmul, only the inputs are a chain.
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
