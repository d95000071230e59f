"""bench/fused_layer.py's Pallas layer (Dense, ReLU, LayerNorm in one kernel) computes what the XLA layer and
offrl.networks.MLP's hidden layer compute; off a GPU it runs in Pallas's interpret mode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from offrl.networks import MLP
from tests.reference import bench_module

bench = bench_module("fused_layer")


def test_the_pallas_layer_matches_the_xla_layer():
    assert bench.check(interpret=True) < 1e-5


def test_the_xla_layer_is_the_networks_hidden_layer():
    """One member of xla_layer is MLP's first hidden layer (Dense, ReLU, LayerNorm) with the same parameters."""
    mlp = MLP((32,), 1, layer_norm=True)
    x = jax.random.normal(jax.random.PRNGKey(0), (8, 32))
    params = mlp.init(jax.random.PRNGKey(1), x)["params"]
    kernel, bias, scale, offset = bench.layer_params(jax.random.PRNGKey(2), 1, 32)
    params = {**params, "Dense_0": {"kernel": kernel[0], "bias": bias[0]},
              "LayerNorm_0": {"scale": scale[0], "bias": offset[0]}}
    hidden = mlp.apply({"params": params}, x, capture_intermediates=True,
                       mutable=["intermediates"])[1]["intermediates"]["LayerNorm_0"]["__call__"][0]
    np.testing.assert_allclose(bench.xla_layer(x[None], kernel, bias, scale, offset)[0], hidden, atol=1e-5)


def test_shapes_the_kernel_cannot_split_are_refused():
    params = bench.layer_params(jax.random.PRNGKey(0), 1, 32)
    with pytest.raises(ValueError, match="multiple of block_rows"):
        bench.fused_layer(jnp.zeros((1, 24, 32)), *params, block_rows=16, interpret=True)


def test_the_kernel_lowers_for_a_gpu_with_triton():
    """Lowered for CUDA on the CPU (Triton's own compile to GPU code runs only on a GPU): the bench's shapes (2
    critics x 1024 rows x 256 wide) pass Pallas's Triton lowering, so a failure there shows here, not on a GPU."""
    params = bench.layer_params(jax.random.PRNGKey(0), 2, 256)
    triton = "__gpu$xla.gpu.triton"
    lowered = jax.export.export(jax.jit(bench.fused_layer), platforms=["cuda"],
                                disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(triton)])(
        jnp.zeros((2, 1024, 256)), *params)
    assert triton in lowered.mlir_module()
