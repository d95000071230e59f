"""The stacked LSTM encoder on both schedules ("layers", "wavefront") against a plain float64 layer-by-layer LSTM
with the same parameters, and the two schedules against each other."""

from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from world_model.dynamics import DynamicsSpec, init_dynamics
from world_model.lstm import LSTM_SCHEDULES

OBS, ACT, HIDDEN = 3, 2, 8
schedules = pytest.mark.parametrize("schedule", LSTM_SCHEDULES)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def reference_lstm(lstm: dict, x: np.ndarray):
    """The LSTM in float64 from the gate equations, one layer after the other over the positions of x [N, T, in]:
    (c, h) of every layer after the last position [L, N, H], and the top layer's outputs [N, T, H]."""
    p = {k: np.asarray(v, np.float64) for k, v in lstm.items()}
    layers, hidden = p["recurrent_kernel"].shape[:2]
    seq = np.asarray(x, np.float64)
    cs, hs = [], []
    for layer in range(layers):
        w_in = p["input_kernel"] if layer == 0 else p["hidden_kernel"][layer - 1]
        c = h = np.zeros((seq.shape[0], hidden))
        outs = []
        for t in range(seq.shape[1]):
            z = seq[:, t] @ w_in + h @ p["recurrent_kernel"][layer] + p["bias"][layer]
            i, f, g, o = (z[:, k * hidden:(k + 1) * hidden] for k in range(4))
            c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
            h = sigmoid(o) * np.tanh(c)
            outs.append(h)
        seq = np.stack(outs, 1) if outs else seq[..., :hidden]
        cs.append(c), hs.append(h)
    return np.stack(cs), np.stack(hs), seq


def setup(history, layers, seed=0, schedule="layers"):
    spec = DynamicsSpec(OBS, ACT, history, layers, HIDDEN, 16, 0.0, lstm_schedule=schedule)
    model, params = init_dynamics(spec, jax.random.PRNGKey(seed))
    # Non-zero biases (they start at zero) so the bias path is checked too.
    lstm = params["params"]["lstm"]
    lstm["bias"] = _bias(seed, lstm["bias"].shape)
    return spec, model, params


# Jitted, as `windows`: one small program per shape instead of a compile for every eager operation; the same numbers.
@partial(jax.jit, static_argnums=(0, 1))
def _bias(seed, shape):
    return 0.5 * jax.random.normal(jax.random.PRNGKey(seed + 1), shape)


@partial(jax.jit, static_argnums=(0, 1, 2))
def windows(batch_shape, history, seed=0):
    ks, ka, kp = jax.random.split(jax.random.PRNGKey(100 + seed), 3)
    states = jax.random.normal(ks, (*batch_shape, history, OBS))
    actions = jax.random.uniform(ka, (*batch_shape, history, ACT), minval=-1, maxval=1)
    pad = (jax.random.uniform(kp, (*batch_shape, history)) < 0.3).astype(jnp.float32)
    return states, actions, pad


def encodings(model, params, states, actions, pad, hidden=None):
    """Jitted (one compiled program, faster on CPU than many small eager ops): the prefix carries, the encoding
    of the whole window (one wavefront), `last` from the prefix carries, and with `hidden` the predictions of
    __call__ and of refine(last)."""

    def run(params, states, actions, pad, hidden):
        carries = model.apply(params, states, actions, pad, method=model.prefix)
        enc = model.apply(params, states, actions, pad, method=model.encode)
        last = model.apply(params, carries, states[..., -1, :], actions[..., -1, :], pad[..., -1], method=model.last)
        if hidden is None:
            return carries, enc, last
        return carries, enc, last, model.apply(params, states, actions, pad, hidden), model.apply(
            params, hidden, last, method=model.refine)

    return jax.jit(run)(params, states, actions, pad, hidden)


def inputs(states, actions, pad):
    return np.concatenate([states, actions, pad[..., None]], -1)


# Each case a distinct path through the schedules (the code does not depend on the sizes otherwise; every window
# has padded positions). The defaults, 10 x 10, add nothing but compile time: the program unrolls every cell.
#   (3, 2)  more positions than layers: on the wavefront, diagonals on which every layer is active
#   (4, 6)  more layers than positions: diagonals on which only a middle band of layers is active
#   (1, 3)  history 1: `prefix` runs an empty window (zero carries), `encode` a single position
#   (5, 1)  one layer: no hidden_kernel
@schedules
@pytest.mark.parametrize("history, layers", [(3, 2), (4, 6), (1, 3), (5, 1)])
def test_schedule_equals_the_layer_by_layer_reference(history, layers, schedule):
    _, model, params = setup(history, layers, schedule=schedule)
    states, actions, pad = windows((7,), history)
    x = inputs(states, actions, pad)
    lstm = params["params"]["lstm"]
    carries, enc, last = encodings(model, params, states, actions, pad)

    c_ref, h_ref, _ = reference_lstm(lstm, x[:, :-1])
    assert carries.c.shape == carries.h.shape == (layers, 7, HIDDEN)
    np.testing.assert_allclose(carries.c, c_ref, atol=1e-5)
    np.testing.assert_allclose(carries.h, h_ref, atol=1e-5)
    enc_ref = reference_lstm(lstm, x)[2][:, -1]
    np.testing.assert_allclose(enc, enc_ref, atol=1e-5)
    np.testing.assert_allclose(last, enc_ref, atol=1e-5)


@schedules
def test_call_equals_prefix_then_last_then_refine(schedule):
    # Several layers and positions (more positions than layers); the reference test covers the other shapes.
    spec, model, params = setup(4, 3, schedule=schedule)
    params = jax.tree.map(lambda v: v + 0.05, params)  # move the zero-initialised head
    states, actions, pad = windows((6,), 4)
    hidden = jax.random.normal(jax.random.PRNGKey(3), (6, spec.gru_hidden))
    *_, full, split = encodings(model, params, states, actions, pad, hidden)
    for a, b in zip(full, split):
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert full.delta.shape == (6, OBS) and full.reward.shape == (6,) and full.hidden.shape == (6, spec.gru_hidden)


@schedules
def test_leading_batch_dims(schedule):
    """No batch, one batch axis, extra leading axes, and the sensitivity check's use: the prefix carries of [B]
    windows closed over by a vmap of `last` over K perturbations of the last position (world_model.rollouts)."""
    _, model, params = setup(4, 3, schedule=schedule)
    lstm = params["params"]["lstm"]
    states, actions, pad = windows((2, 5), 4)
    x = inputs(states, actions, pad)
    enc_ref = reference_lstm(lstm, x.reshape(10, 4, -1))[2][:, -1].reshape(2, 5, HIDDEN)
    for index in (np.s_[0, 0], np.s_[0], np.s_[:]):  # [n, d], [B, n, d], [2, B, n, d]
        carries, enc, last = encodings(model, params, states[index], actions[index], pad[index])
        assert carries.h.shape == (3, *states[index].shape[:-2], HIDDEN)
        np.testing.assert_allclose(enc, enc_ref[index], atol=1e-5)
        np.testing.assert_allclose(last, enc_ref[index], atol=1e-5)

    s, a, p = states[0], actions[0], pad[0]
    k = 4
    s_pert = s[None, :, -1] + 0.1 * jax.random.normal(jax.random.PRNGKey(7), (k, 5, OBS))
    a_pert = a[None, :, -1] + 0.1 * jax.random.normal(jax.random.PRNGKey(8), (k, 5, ACT))

    @jax.jit
    def sensitivity(s_pert, a_pert):
        carries = model.apply(params, s, a, p, method=model.prefix)
        last = lambda s_, a_: model.apply(params, carries, s_, a_, p[..., -1], method=model.last)
        return jax.vmap(last)(s_pert, a_pert)

    enc_pert = sensitivity(s_pert, a_pert)
    for j in range(k):
        x_j = inputs(s.at[:, -1].set(s_pert[j]), a.at[:, -1].set(a_pert[j]), p)
        np.testing.assert_allclose(enc_pert[j], reference_lstm(lstm, x_j)[2][:, -1], atol=1e-5)


@pytest.mark.parametrize("history, layers", [(3, 2), (1, 3)])
def test_the_schedules_agree(history, layers):
    """Same parameters (init does not depend on the schedule), the same prefix carries, encodings, `last`,
    predictions of __call__ and gradients of __call__, up to float32 rounding of a different order. (Small, to keep
    the compiles of the gradients short: (3, 2) has more positions than layers and several layers, (1, 3) an empty
    prefix and more layers than positions; the reference test checks each schedule on more shapes.)"""
    spec, layers_model, params = setup(history, layers)
    wave_spec, wave_model, wave_params = setup(history, layers, schedule="wavefront")
    assert wave_spec.lstm_schedule == "wavefront" and wave_model.spec.lstm_schedule == "wavefront"
    jax.tree.map(np.testing.assert_array_equal, params, wave_params)
    params = jax.tree.map(lambda v: v + 0.05, params)  # move the zero-initialised head
    states, actions, pad = windows((2, 3), history)
    hidden = jax.random.normal(jax.random.PRNGKey(3), (2, 3, spec.gru_hidden))
    by_layers = encodings(layers_model, params, states, actions, pad, hidden)
    on_wavefront = encodings(wave_model, params, states, actions, pad, hidden)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), by_layers, on_wavefront)

    def grads(model):
        loss = lambda p: sum(jnp.sum(jnp.sin(v)) for v in model.apply(p, states, actions, pad, hidden))
        return jax.jit(jax.grad(loss))(params)

    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4), grads(layers_model), grads(wave_model))


def flax_cells(layers, in_features, key):
    """Per-layer Flax OptimizedLSTMCell parameters (`lstm_0` .. `lstm_{L-1}`)."""
    params = {}
    for layer, k in enumerate(jax.random.split(key, layers)):
        cell = nn.OptimizedLSTMCell(HIDDEN)
        x = jnp.zeros((1, in_features if layer == 0 else HIDDEN))
        p = cell.init(k, cell.initialize_carry(k, x.shape), x)["params"]
        # Non-zero biases so the conversion of the bias is checked.
        params[f"lstm_{layer}"] = jax.tree.map(lambda v: v + 0.3 if v.ndim == 1 else v, p)
    return params


def stack_cell_params(params: dict, layers: int) -> dict:
    """Per-cell parameters (`flax_cells` beside the other modules) in StackedLSTM's layout: the same numbers."""
    inner = params["params"]
    cells = [inner[f"lstm_{i}"] for i in range(layers)]
    cat = lambda cell, side, leaf: jnp.concatenate([jnp.asarray(cell[f"{side}{g}"][leaf]) for g in "ifgo"], -1)
    stacked = {"input_kernel": cat(cells[0], "i", "kernel"),
               "recurrent_kernel": jnp.stack([cat(cell, "h", "kernel") for cell in cells]),
               "bias": jnp.stack([cat(cell, "h", "bias") for cell in cells])}
    if layers > 1:
        stacked["hidden_kernel"] = jnp.stack([cat(cell, "i", "kernel") for cell in cells[1:]])
    rest = {k: v for k, v in inner.items() if not k.startswith("lstm_")}
    return {**params, "params": {"lstm": stacked, **rest}}


@schedules
def test_same_function_as_flax_optimized_lstm_cells(schedule):
    """Flax OptimizedLSTMCells' parameters, stacked, give in StackedLSTM what the Flax cells compute."""
    _, model, params = setup(5, 3, schedule=schedule)
    cells = flax_cells(3, OBS + ACT + 1, jax.random.PRNGKey(5))
    old = {"params": {**{k: v for k, v in params["params"].items() if k != "lstm"}, **cells}}
    new = stack_cell_params(old, 3)
    assert jax.tree.structure(new) == jax.tree.structure(params)
    states, actions, pad = windows((4,), 5)
    x = jnp.asarray(inputs(states, actions, pad))

    @jax.jit
    def flax_lstm(cells, x):
        carry = [(jnp.zeros((4, HIDDEN)), jnp.zeros((4, HIDDEN))) for _ in range(3)]
        for t in range(5):
            out = x[:, t]
            for layer in range(3):
                carry[layer], out = nn.OptimizedLSTMCell(HIDDEN).apply({"params": cells[f"lstm_{layer}"]},
                                                                       carry[layer], out)
        return out

    _, enc, last = encodings(model, new, states, actions, pad)
    np.testing.assert_allclose(enc, flax_lstm(cells, x), atol=1e-5)
    np.testing.assert_allclose(last, flax_lstm(cells, x), atol=1e-5)


def test_initialisers_match_optimized_lstm_cell():
    """Gates i, f, g, o; lecun-normal input kernels (fan-in: the layer's input width), an orthogonal [H, H] block
    per layer and gate on the recurrent side, zero biases (no forget-gate offset), as in OptimizedLSTMCell."""
    hidden, layers = 64, 4
    spec = DynamicsSpec(OBS, ACT, 3, layers, hidden, 16, 0.0)
    lstm = init_dynamics(spec, jax.random.PRNGKey(0))[1]["params"]["lstm"]
    assert lstm["input_kernel"].shape == (OBS + ACT + 1, 4 * hidden)
    assert lstm["hidden_kernel"].shape == (layers - 1, hidden, 4 * hidden)
    assert lstm["recurrent_kernel"].shape == (layers, hidden, 4 * hidden) and lstm["bias"].shape == (layers, 4 * hidden)
    np.testing.assert_array_equal(lstm["bias"], 0.0)
    rec = np.asarray(lstm["recurrent_kernel"]).reshape(layers, hidden, 4, hidden)
    for layer in range(layers):
        for gate in range(4):
            block = rec[layer, :, gate]
            np.testing.assert_allclose(block.T @ block, np.eye(hidden), atol=1e-5)
    # lecun_normal: std sqrt(1 / fan_in) per layer (not over the stacked axis).
    for kernel in (lstm["input_kernel"], *lstm["hidden_kernel"]):
        assert float(np.std(kernel)) == pytest.approx(1 / np.sqrt(kernel.shape[0]), rel=0.1)
    flax_in = flax_cells(1, OBS + ACT + 1, jax.random.PRNGKey(1))["lstm_0"]
    assert float(np.std(flax_in["ii"]["kernel"])) == pytest.approx(1 / np.sqrt(OBS + ACT + 1), rel=0.3)
