"""One hidden layer of ReBRAC's critic ensemble (Dense, ReLU, LayerNorm), XLA's kernels against one Pallas kernel.

    python bench/fused_layer.py [--members 2 20 200] [--batch 1024] [--width 256] [--layers 200]
    python bench/fused_layer.py --check        # the Pallas kernel against the XLA layer (interpret mode off a GPU)

Fusing each layer into one Pallas kernel (offrl.fused) cuts an update's ~100 small kernels to ~30; is it faster?
Each row runs `--layers` chained layers in a `lax.scan` for `--members` critics (2 critics x seeds), in µs per
layer: the forward pass, then forward and backward as training runs them. Off a GPU, Pallas's interpret mode only
checks correctness. `bench/rebrac_speed.py --fused` times whole updates with the kernel.
"""

import argparse
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from offrl.cli import HelpFormatter
from offrl.fused import fused_hidden_layer, interpret_here, pallas_layer, xla_layer


def layer_params(key, members: int, width: int):
    """PyTorch-style uniform kernels, bias 0.1 and a LayerNorm moved off 1 and 0."""
    k1, k2, k3 = jax.random.split(key, 3)
    bound = 1.0 / np.sqrt(width)
    kernel = jax.random.uniform(k1, (members, width, width), minval=-bound, maxval=bound)
    return (kernel, jnp.full((members, width), 0.1), 1.0 + 0.1 * jax.random.normal(k2, (members, width)),
            0.1 * jax.random.normal(k3, (members, width)))


def layer_inputs(members: int, batch: int, width: int):
    """A layer's input [members, batch, width] and its parameters (layer_params), the same for every table."""
    x = jax.random.normal(jax.random.PRNGKey(1), (members, batch, width))
    return x, layer_params(jax.random.PRNGKey(0), members, width)


def chained(layer, layers: int, gradient: bool = False):
    """`layers` chained applications of `layer` as one jitted scan; with `gradient`, the output sum's gradient."""

    def run(x, params):
        return jax.lax.scan(lambda h, _: (layer(h, *params), None), x, None, length=layers)[0]

    if gradient:
        return jax.jit(jax.grad(lambda x, params: run(x, params).sum(), argnums=(0, 1)))
    return jax.jit(run)


def time_layer(layer, x, params, layers: int, repeats: int = 5, gradient: bool = False) -> float:
    """µs per layer: the best of `repeats` timed runs of the chain, after one that compiles."""
    run = chained(layer, layers, gradient)
    jax.block_until_ready(run(x, params))
    best = np.inf
    for _ in range(repeats):
        tic = time.perf_counter()
        jax.block_until_ready(run(x, params))
        best = min(best, time.perf_counter() - tic)
    return best / layers * 1e6


def check(interpret: bool) -> float:
    """Largest difference between the Pallas layer and the XLA layer on 2 members x 64 rows x 64 wide."""
    x, params = layer_inputs(2, 64, 64)
    fused = pallas_layer(x, *params, block_rows=16, chunk=32, interpret=interpret)
    return float(jnp.abs(fused - xla_layer(x, *params)).max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--members", type=int, nargs="+", default=[2, 20, 200], help="critics x seeds")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--layers", type=int, default=200)
    parser.add_argument("--block_rows", type=int, nargs="+", default=[32, 64])
    parser.add_argument("--check", action="store_true", help="compare with the XLA layer and stop")
    args = parser.parse_args()
    device = jax.devices()[0]
    interpret = interpret_here()
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}; Pallas "
          f"{'interpret mode' if interpret else 'Triton'}")
    print(f"max |Pallas - XLA| on a 2 x 64 x 64 layer: {check(interpret):.2e}")
    if args.check:
        return
    print(f"\nbatch {args.batch}, width {args.width}, {args.layers} chained layers per timed run, best of 5\n")
    print("| members | XLA µs/layer | " + " | ".join(f"Pallas, {b}-row blocks, µs/layer" for b in args.block_rows)
          + " | best Pallas / XLA |")
    print("|---|--:|" + "--:|" * len(args.block_rows) + "--:|")
    for members in args.members:
        x, params = layer_inputs(members, args.batch, args.width)
        xla = time_layer(xla_layer, x, params, args.layers)
        fused = []
        for b in args.block_rows:
            try:
                fused.append(time_layer(partial(pallas_layer, block_rows=b, interpret=interpret), x, params,
                                        args.layers))
            except Exception as error:  # noqa: BLE001 -- Pallas and Triton lowering errors: say so, go on
                print(f"<!-- {members} members, {b}-row blocks: {type(error).__name__}: "
                      f"{str(error).splitlines()[0][:300]} -->")
                fused.append(np.nan)
        best = np.nanmin(fused) / xla if not np.isnan(fused).all() else np.nan
        print(f"| {members} | {xla:.1f} | " + " | ".join(f"{t:.1f}" for t in fused) + f" | {best:.2f}x |", flush=True)
    print("\nForward and backward (the gradient of the chain's output sum), as training runs a layer: the fused "
          "layer is\noffrl.fused.fused_hidden_layer (32-row blocks, the pre-activation saved, the backward pass in "
          "XLA)\n")
    print("| members | XLA µs/layer | fused µs/layer | fused / XLA |\n|---|--:|--:|--:|")
    for members in args.members:
        x, params = layer_inputs(members, args.batch, args.width)
        xla = time_layer(xla_layer, x, params, args.layers, gradient=True)
        both = time_layer(fused_hidden_layer, x, params, args.layers, gradient=True)
        print(f"| {members} | {xla:.1f} | {both:.1f} | {both / xla:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
