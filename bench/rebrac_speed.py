"""ReBRAC training speed: updates per second on a 1M-transition dataset for 1, 10, 30 and 100 vmapped seeds.

    python bench/rebrac_speed.py [--seeds 1 10 30 100] [--epochs 3] [--size 1000000] [--unroll 1 4] [--baseline] \
        [--sweep]
    python bench/rebrac_speed.py --cost [--seeds 1 10 100]     # XLA's FLOP and byte counts per seed-update

Runs on JAX's default backend (JAX_PLATFORMS=cpu forces the CPU) on random data with hopper's shapes. Each row
times whole jitted epochs of `--updates` updates after a warm-up epoch, evaluation excluded. Extra rows, in the same
process: `--baseline` CORL's loop structure (a fori_loop with a per-update lax.cond) over the same networks and
losses; `--sweep` N members of a BC-coefficient sweep (offrl/sweep.py) in place of N seeds, the coefficients
traced as a sweep run trains them.

`--cost` prints instead XLA's `cost_analysis()` FLOPs and bytes accessed (an estimate) per seed-update, from one
policy_freq group (XLA counts a loop body once) on one batch of rows (XLA's CPU count charges a gather with the
whole array it gathers from; docs/benchmarks.md).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from timing import compiled_cost, first_keys, time_epochs

from algorithms.rebrac import ActorCritic, ReBRACConfig, ReBRACParams, make_algorithm, make_epoch
from offrl.cli import HelpFormatter
from offrl.datasets import Transitions
from offrl.replay import sample_uniform
from offrl.seeds import padded_rows
from offrl.sweep import float_sweep, member_arrays

OBS_DIM, ACTION_DIM = 11, 3


def random_dataset(size: int, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM) -> Transitions:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((size, obs_dim), np.float32)
    act = rng.uniform(-1, 1, (size, action_dim)).astype(np.float32)
    return jax.device_put(Transitions(obs, act, rng.standard_normal(size, np.float32), obs[::-1].copy(),
                                      act[::-1].copy(), (rng.random(size) < 0.01).astype(np.float32)))


def corl_style_epoch(ac: ActorCritic, updates: int):
    """CORL's structure: fori_loop over updates, lax.cond(i % policy_freq == 0, full, critic-only)."""

    def epoch(state, data):
        def full(state, batch, key):
            state, c = ac.update_critic(state, batch, key)
            state, _ = ac.update_actor(state, batch)
            return state, c["critic_loss"]

        def critic_only(state, batch, key):
            state, c = ac.update_critic(state, batch, key)
            return state, c["critic_loss"]

        def body(i, carry):
            state, total = carry
            key, sample_key, noise_key = jax.random.split(state.key, 3)
            batch = sample_uniform(sample_key, data, (ac.p.batch_size,))
            state, loss = jax.lax.cond(i % ac.p.policy_freq == 0, full, critic_only,
                                       state._replace(key=key), batch, noise_key)
            return state, total + loss

        state, total = jax.lax.fori_loop(0, updates, body, (state, 0.0))
        return state, {"critic_loss": total / updates}

    return epoch


class SweepMembers:
    """ReBRAC's members as a sweep run trains them (offrl/sweep.py): traced BC coefficients, a 3 x 2 grid."""

    AXES = ("rebrac.actor_bc_coef=0.001,0.01,0.1", "rebrac.critic_bc_coef=0.01,0.1")

    def __init__(self, batch_size: int, updates: int, unroll: int = 1):
        self.config = ReBRACConfig(rebrac=ReBRACParams(batch_size=batch_size), updates_per_epoch=updates,
                                   scan_unroll=unroll, sweep=list(self.AXES))
        self.sweep = float_sweep(self.config, lambda c: make_algorithm(c, OBS_DIM, ACTION_DIM))

    def keys(self, members: int):
        """Per member: its PRNG key and its row of the per-member arrays, the grid cycled to `members` settings."""
        settings = self.sweep.settings
        values = member_arrays(self.config, [settings[m % len(settings)] for m in range(members)])
        return first_keys(members), jax.tree.map(jnp.asarray, values)

    def init(self, member):
        key, values = member
        return self.sweep.build(values).init(key), values

    def epoch(self, member_state, data):
        state, values = member_state
        state, info = self.sweep.build(values).epoch(state, data)
        return (state, values), info


def cost_per_seed_update(ac: ActorCritic, seeds: int, data: Transitions) -> dict[str, float]:
    """XLA's FLOP and byte counts per update and per seed-axis row (a single seed runs beside its copy: two rows)."""
    keys = first_keys(seeds)[padded_rows(seeds)]
    obs_dim, action_dim = data.observations.shape[-1], data.actions.shape[-1]
    state = jax.jit(jax.vmap(lambda k: ac.init(k, obs_dim, action_dim)))(keys)
    group = make_epoch(ac, ac.p.policy_freq)
    cost = compiled_cost(jax.jit(jax.vmap(group, in_axes=(0, None))).lower(state, data))
    return {name: cost[name] / (len(keys) * ac.p.policy_freq) for name in ("flops", "bytes accessed")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 10, 30, 100])
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--batch_size", type=int, default=1024)
    parser.add_argument("--unroll", type=int, nargs="+", default=[1])
    parser.add_argument("--baseline", action="store_true")
    parser.add_argument("--sweep", action="store_true", help="also time sweep members (traced BC coefficients)")
    parser.add_argument("--cost", action="store_true", help="print XLA's FLOPs and bytes per seed-update, no timing")
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}; dataset {args.size} "
          f"transitions; batch {args.batch_size}; {args.updates} updates per epoch; {args.epochs} timed epochs")
    ac = ActorCritic.create(ReBRACParams(batch_size=args.batch_size), ACTION_DIM)
    if args.cost:
        print(f"(--cost counts on a dataset of one batch, {args.batch_size} rows: see this script's docstring)")
        print("| seeds | GFLOP per seed-update | MB accessed per seed-update |")
        print("|---|---|---|")
        one_batch = random_dataset(args.batch_size)
        for seeds in args.seeds:
            cost = cost_per_seed_update(ac, seeds, one_batch)
            print(f"| {seeds} | {cost['flops'] / 1e9:.3f} | {cost['bytes accessed'] / 1e6:.1f} |", flush=True)
        return
    data = random_dataset(args.size)
    plain = lambda net, epoch: (lambda k: net.init(k, OBS_DIM, ACTION_DIM), epoch, first_keys)
    variants = [(f"scan, unroll {u}", plain(ac, make_epoch(ac, args.updates, u))) for u in args.unroll]
    if args.sweep:
        for u in args.unroll:
            members = SweepMembers(args.batch_size, args.updates, u)
            variants.append((f"scan, unroll {u}, sweep members", (members.init, members.epoch, members.keys)))
    if args.baseline:
        variants.append(("CORL-style fori_loop + lax.cond", plain(ac, corl_style_epoch(ac, args.updates))))
    print("| loop | seeds | updates/s (each seed) | seed-updates/s | wall-clock vs 1 seed |")
    print("|---|---|---|---|---|")
    for name, (init, epoch, keys_of) in variants:
        one = None
        for seeds in args.seeds:
            seconds = time_epochs(init, epoch, keys_of(seeds), data, args.epochs)
            one = one or (seconds if seeds == args.seeds[0] else None)
            rate = args.updates / seconds
            print(f"| {name} | {seeds} | {rate:,.0f} | {rate * seeds:,.0f} | {seconds / one:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
