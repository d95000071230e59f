"""The critic ensemble's hidden layers (Dense, ReLU, LayerNorm) as one Pallas kernel each, with a custom gradient.

`CriticEnsemble(fused=True)` runs its hidden-to-hidden layers through `fused_hidden_layer`; `xla_layer` stays the
reference and the default. The kernel does a block of rows of one member per program, its GEMM in chunks of the
input width (a 256 x 256 float32 weight block does not fit a GPU's shared memory, hence Triton, not Mosaic), and
saves the pre-activation so that the backward pass, in XLA, needs no second GEMM. Off a GPU it runs interpreted.
"""

from functools import partial

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pallas_triton

EPS = 1e-6  # flax.linen.LayerNorm's default, as offrl.networks.MLP uses it
CHUNK = 32  # input columns per step of the kernel's GEMM loop
BLOCK_ROWS = 32  # batch rows per kernel program


def relu_layer_norm(z, scale, offset):
    """ReLU, then LayerNorm over the last axis: shared by the XLA layer, the kernel and its gradient."""
    h = jnp.maximum(z, 0.0)
    mean = jnp.mean(h, axis=-1, keepdims=True)
    var = jnp.mean((h - mean) ** 2, axis=-1, keepdims=True)
    return (h - mean) * jax.lax.rsqrt(var + EPS) * scale + offset


def xla_layer(x, kernel, bias, scale, offset):
    """[M, B, K] -> [M, B, N]: per member relu(x W + b), then LayerNorm, as offrl.networks.MLP's hidden layer."""
    return relu_layer_norm(jnp.einsum("mbk,mkn->mbn", x, kernel) + bias[:, None], scale[:, None], offset[:, None])


def fusable(batch: int, width_in: int, block_rows: int = BLOCK_ROWS, chunk: int = CHUNK) -> bool:
    """Whether a layer of these sizes fits the kernel's blocks (rows in blocks, input columns in chunks)."""
    return batch % block_rows == 0 and width_in % chunk == 0


def interpret_here() -> bool:
    """Pallas's interpret mode everywhere but on a GPU (tests lowering for a GPU on a CPU replace this)."""
    return jax.default_backend() != "gpu"


def _kernel(x_ref, w_ref, b_ref, s_ref, o_ref, y_ref, *z_out, chunk: int):
    def gemm_chunk(i, acc):
        cols = pl.ds(i * chunk, chunk)
        return acc + jnp.dot(x_ref[0, :, cols], w_ref[0, cols, :], preferred_element_type=jnp.float32)

    acc = jnp.zeros(y_ref.shape[1:], jnp.float32)
    z = jax.lax.fori_loop(0, x_ref.shape[-1] // chunk, gemm_chunk, acc) + b_ref[0]
    y_ref[0] = relu_layer_norm(z, s_ref[0], o_ref[0])
    if z_out:  # the pre-activation, for the backward pass
        z_out[0][0] = z


@partial(jax.jit, static_argnames=("with_preactivation", "block_rows", "chunk", "num_warps", "interpret"))
def pallas_layer(x, kernel, bias, scale, offset, *, interpret: bool, with_preactivation: bool = False,
                 block_rows: int = BLOCK_ROWS, chunk: int = CHUNK, num_warps: int = 4):
    """xla_layer as one Pallas kernel, grid (member, block of `block_rows` rows); with `with_preactivation` it
    returns (y, z). `interpret` is passed, not looked up here, because it is a static argument of this jit: callers
    decide it with interpret_here() each time they trace."""
    members, batch, width_in = x.shape
    width = kernel.shape[-1]
    if not fusable(batch, width_in, block_rows, chunk):
        raise ValueError(f"batch ({batch}) must be a multiple of block_rows ({block_rows}) and the input width "
                         f"({width_in}) of chunk ({chunk})")
    row_vector = pl.BlockSpec((1, 1, width), lambda m, i: (m, 0, 0))
    rows = pl.BlockSpec((1, block_rows, width), lambda m, i: (m, i, 0))
    out = jax.ShapeDtypeStruct((members, batch, width), x.dtype)
    return pl.pallas_call(
        partial(_kernel, chunk=chunk),
        out_shape=(out, out) if with_preactivation else out,
        grid=(members, batch // block_rows),
        in_specs=[pl.BlockSpec((1, block_rows, width_in), lambda m, i: (m, i, 0)),
                  pl.BlockSpec((1, width_in, width), lambda m, i: (m, 0, 0)),
                  row_vector, row_vector, row_vector],
        out_specs=(rows, rows) if with_preactivation else rows,
        compiler_params=pallas_triton.CompilerParams(num_warps=num_warps, num_stages=2),
        interpret=interpret,
    )(x, kernel, bias[:, None], scale[:, None], offset[:, None])


@jax.custom_vjp
def fused_hidden_layer(x, kernel, bias, scale, offset):
    """xla_layer's values and gradients, its forward pass one Pallas kernel."""
    return pallas_layer(x, kernel, bias, scale, offset, interpret=interpret_here())


def _forward(x, kernel, bias, scale, offset):
    y, z = pallas_layer(x, kernel, bias, scale, offset, with_preactivation=True, interpret=interpret_here())
    return y, (x, kernel, z, scale, offset)


def _backward(residuals, dy):
    x, kernel, z, scale, offset = residuals
    _, after_affine = jax.vjp(relu_layer_norm, z, scale[:, None], offset[:, None])
    dz, dscale, doffset = after_affine(dy)
    return (jnp.einsum("mbn,mkn->mbk", dz, kernel), jnp.einsum("mbk,mbn->mkn", x, dz), dz.sum(1),
            dscale[:, 0], doffset[:, 0])


fused_hidden_layer.defvjp(_forward, _backward)
