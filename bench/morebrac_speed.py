"""MoReBRAC's cost: wall-clock against ReBRAC for the same updates, and vetted candidates per second.

    python bench/morebrac_speed.py --config configs/hopper_medium.yaml --dataset_path data/hopper_medium.hdf5 \
        [--epochs 5] [--rollouts 10000 50000] [any morebrac.py override, e.g. --num_seeds 3]
    python bench/morebrac_speed.py --cost --env hopper [overrides]    # XLA's FLOP counts, no data, no timing
    python bench/morebrac_speed.py --memory 0 5 2 --env hopper        # a synthesis round's memory per seed
    python bench/morebrac_speed.py --breakdown --env hopper           # a round step's parts against an update
    python bench/morebrac_speed.py --precision --config ... --dataset_path ...   # vetting at default vs highest

The world model is the config's `world_model` (trained first if not cached). Both algorithms run `--epochs` timed
jitted epochs after a compiling warm-up with the same seeds, updates and batch size, evaluation excluded;
MoReBRAC's hybrid epochs (synthesis included) run once per rollout start in `--starts`. Synthesis alone is then
timed per `--rollouts` count and sensitivity scope in `--scopes`; candidates are the live (s, a) pairs vetted.

`--cost` trains nothing and needs no data: it prints XLA's `cost_analysis()` FLOPs per vetted candidate per scope
(freshly initialised weights), per ReBRAC update, a hybrid epoch's synthesis as a multiple of its updates, and one
synthesis round with reset against window starts. `--memory` prints XLA's temporary buffer size of one seed's
synthesis round per perturbation batch: what each seed adds to a hybrid epoch, so how many seeds fit on a card.
`--breakdown` times, for one seed with fresh weights and no data, each vetting check of a round step beside the bare
prediction, the whole step, its buffer writes and a ReBRAC update: where a hybrid epoch's time goes.
"""

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from rebrac_speed import cost_per_seed_update, random_dataset
from timing import compiled_cost, time_epochs

from algorithms import morebrac, rebrac
from offrl.cli import HelpFormatter
from offrl.datasets import load_arrays
from offrl.envs import env_spec
from offrl.replay import RingBuffer
from offrl.run_dir import load_config
from offrl.seeds import seed_keys
from offrl.training import load_training_data
from world_model.dynamics import zero_hidden
from world_model.model import WorldModelSpec, initial_world_model
from world_model.rollouts import (
    PolicyView,
    Rollouts,
    Simulator,
    calibration_statistics,
    candidate_statistics,
    synthesize,
)
from world_model.sequences import make_trajectories, trajectory_arrays
from world_model.train import dynamics_spec, world_model_for
from world_model.vetting import Thresholds, calibrate

COST_CANDIDATES = 1024  # candidates per compiled vetting step: the count per candidate does not depend on it


def fresh_world_model(config: morebrac.MoReBRACConfig):
    """(env, spec, world model) of the config's sizes with freshly initialised weights: costs and times do not
    depend on the weights."""
    env, cfg = env_spec(config.env), config.world_model
    spec = WorldModelSpec(dynamics_spec(cfg, env.obs_dim, env.action_dim), cfg.vae_hidden)
    return env, spec, initial_world_model(spec)


def made_up_windows(env, spec: WorldModelSpec, count: int) -> tuple:
    """`count` candidates' (states, actions, pad, hidden, key) as `candidate_statistics` reads them, made up."""
    rng, n = np.random.default_rng(0), spec.dynamics.history
    return (jnp.asarray(rng.standard_normal((count, n, env.obs_dim)), jnp.float32),
            jnp.asarray(rng.uniform(-1, 1, (count, n, env.action_dim)), jnp.float32), jnp.zeros((count, n)),
            zero_hidden(spec.dynamics, (count,)), jax.random.PRNGKey(0))


def print_costs(config: morebrac.MoReBRACConfig, scopes: list[str]) -> None:
    """XLA's FLOPs per vetted candidate for each sensitivity scope, per ReBRAC update, and their ratio per epoch."""
    (env, spec, wm), p, b = fresh_world_model(config), config.morebrac, COST_CANDIDATES
    window = made_up_windows(env, spec, b)
    ac = rebrac.ActorCritic.create(config.rebrac, env.action_dim)
    data = random_dataset(10 * config.rebrac.batch_size, env.obs_dim, env.action_dim)
    update = cost_per_seed_update(ac, 1, data)["flops"]
    print(f"one ReBRAC update: {update / 1e9:.3f} GFLOP (batch {config.rebrac.batch_size}); synthesis: "
          f"{p.rollouts} rollouts x {p.rollout_length} steps every {p.synth_every} updates")
    print("| sensitivity scope | MFLOP per candidate | synthesis per hybrid epoch, in updates' FLOPs |\n|---|---|---|")
    for scope in scopes:
        switches = dataclasses.replace(morebrac.vetting_switches(p), sensitivity_scope=scope)
        step = jax.jit(lambda wm, *w, switches=switches: candidate_statistics(spec, wm, *w, switches))
        per_candidate = compiled_cost(step.lower(wm, *window))["flops"] / b
        ratio = p.rollouts * p.rollout_length * per_candidate / (p.synth_every * update)
        print(f"| {scope} | {per_candidate / 1e6:.1f} | {ratio:.2f}x |", flush=True)
    print_round_costs(config, spec, wm)


def round_inputs(config: morebrac.MoReBRACConfig, rows: int):
    """Made-up trajectories (episodes of 100 rows), a fresh actor, its view and numeric thresholds: what a
    synthesis round's cost needs, no data or training."""
    env = env_spec(config.env)
    rng = np.random.default_rng(0)
    arrays = {"observations": rng.standard_normal((rows, env.obs_dim)),
              "actions": rng.uniform(-1, 1, (rows, env.action_dim)), "rewards": rng.standard_normal(rows),
              "terminals": np.zeros(rows), "timeouts": np.arange(rows) % 100 == 99}
    traj = make_trajectories(trajectory_arrays(arrays), np.zeros(env.obs_dim), np.ones(env.obs_dim))
    ac = rebrac.ActorCritic.create(config.rebrac, env.action_dim)
    params = ac.init(jax.random.PRNGKey(0), env.obs_dim, env.action_dim).actor.params
    policy = PolicyView(ac.actor.apply, jnp.zeros(env.obs_dim), jnp.ones(env.obs_dim))
    thresholds = Thresholds(*(jnp.float32(x) for x in (1.0, 2.0, 1.0, 1.0, 0.5)))
    return traj, policy, params, thresholds


def round_program(policy: PolicyView, settings):
    """One synthesis round, jitted with everything it reads as arguments (as training passes them)."""
    return jax.jit(lambda sim, traj, params, key, live: synthesize(sim, traj, policy, params, key, settings, live))


def print_round_costs(config: morebrac.MoReBRACConfig, spec: WorldModelSpec, wm) -> None:
    """XLA's FLOPs and bytes of one synthesis round's scan step, reset against window starts."""
    env, p = env_spec(config.env), config.morebrac
    traj, policy, params, thresholds = round_inputs(config, 10 * COST_CANDIDATES)
    costs = {}
    for start in ("reset", "window"):
        q = dataclasses.replace(p, rollouts=COST_CANDIDATES, rollout_start=start)
        settings = morebrac.rollout_settings(q, thresholds, env)
        live = Rollouts.fresh(spec.dynamics, settings.live_rollouts)
        costs[start] = compiled_cost(round_program(policy, settings).lower(
            Simulator(spec, env, wm), traj, params, jax.random.PRNGKey(0), live))
    print("| rollout start | GFLOP per round step | MB accessed per round step |\n|---|---|---|")
    for start, cost in costs.items():
        print(f"| {start} | {cost['flops'] / 1e9:.3f} | {cost['bytes accessed'] / 1e6:.1f} |")
    print(f"reset against window starts: {costs['reset']['flops'] / costs['window']['flops']:.4f}x the FLOPs, "
          f"{costs['reset']['bytes accessed'] / costs['window']['bytes accessed']:.4f}x the bytes")


def print_round_memory(config: morebrac.MoReBRACConfig, batches: list[int]) -> None:
    """XLA's temporary memory of one seed's synthesis round for each perturbation batch."""
    (env, spec, wm), p = fresh_world_model(config), config.morebrac
    sim = Simulator(spec, env, wm)
    traj, policy, params, thresholds = round_inputs(config, 2 * p.rollouts)
    print(f"| perturbation_batch | GiB per seed ({p.rollouts} {p.rollout_start} rollouts, {p.perturbations} "
          f"perturbations, scope {p.sensitivity_scope}) |\n|---|---|")
    for batch in batches:
        settings = morebrac.rollout_settings(dataclasses.replace(p, perturbation_batch=batch), thresholds, env)
        live = Rollouts.fresh(spec.dynamics, settings.live_rollouts)
        lowered = round_program(policy, settings).lower(sim, traj, params, jax.random.PRNGKey(0), live)
        print(f"| {batch} | {lowered.compile().memory_analysis().temp_size_in_bytes / 2**30:.2f} |", flush=True)


def median_seconds(fn, *args, repeats: int, carry: bool = False) -> float:
    """The median wall-clock of `repeats` calls of a jitted `fn` after one that compiles; with `carry` each call's
    output is the next one's first argument (a donated state updated in place, as in training)."""
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        if carry:
            args = (out, *args[1:])
        tic = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - tic)
    return float(np.median(times))


def print_breakdown(config: morebrac.MoReBRACConfig, repeats: int) -> None:
    """Where one seed's hybrid epoch goes: the wall-clock of a round step's vetting parts, each alone beside the
    prediction, of the whole round step and its buffer writes, and of a ReBRAC update (`updates_per_epoch` of them
    timed together), all with fresh weights (the time does not depend on them), then a round and the updates until
    the next summed from these parts."""
    (env, spec, wm), p = fresh_world_model(config), config.morebrac
    b = p.rollouts
    window = made_up_windows(env, spec, b)
    every = morebrac.vetting_switches(p)
    alone = dataclasses.replace(every, vae=False, sensitivity=False, mc_dropout=False, reward_penalty=False)
    variants = {"prediction (encoder, refinement, decoding)": alone,
                "+ VAE score": dataclasses.replace(alone, vae=True),
                f"+ MC dropout ({p.mc_passes} passes)": dataclasses.replace(alone, mc_dropout=True),
                f"+ sensitivity, scope last ({p.perturbations} perturbations)":
                    dataclasses.replace(alone, sensitivity=True, sensitivity_scope="last"),
                f"+ sensitivity, scope window ({p.perturbations} perturbations)":
                    dataclasses.replace(alone, sensitivity=True, sensitivity_scope="window"),
                f"every check of the config (scope {p.sensitivity_scope})": every}
    seconds, costs = {}, {}
    for name, switches in variants.items():
        vet = jax.jit(lambda wm, *w, switches=switches: candidate_statistics(spec, wm, *w, switches))
        seconds[name] = median_seconds(vet, wm, *window, repeats=repeats)
        # counted with every perturbation at once: XLA counts a loop's body once, and batching them is a loop
        whole = dataclasses.replace(switches, perturbation_batch=0)
        costs[name] = compiled_cost(jax.jit(lambda wm, *w, s=whole: candidate_statistics(spec, wm, *w, s)).lower(
            wm, *window))

    traj, policy, params, thresholds = round_inputs(config, 2 * b)
    settings = dataclasses.replace(morebrac.rollout_settings(p, thresholds, env), horizon=1)
    live = Rollouts.fresh(spec.dynamics, settings.live_rollouts)
    one_step = round_program(policy, settings)
    sim = Simulator(spec, env, wm)
    step = median_seconds(one_step, sim, traj, params, jax.random.PRNGKey(0), live, repeats=repeats)
    whole = dataclasses.replace(settings, switches=dataclasses.replace(settings.switches, perturbation_batch=0))
    costs["step"] = compiled_cost(round_program(policy, whole).lower(sim, traj, params, jax.random.PRNGKey(0), live))
    # A round writes its B x H rows to both buffers at once, in place (the buffers live in the epoch's carry).
    batch = one_step(sim, traj, params, jax.random.PRNGKey(0), live)[0]
    rows = jax.tree.map(lambda x: jnp.concatenate([x] * p.rollout_length), (batch.transitions, batch.valid))
    write = jax.jit(lambda buffers, rows: tuple(buffer.add(*rows) for buffer in buffers), donate_argnums=0)
    buffers = tuple(RingBuffer.empty(c, env.obs_dim, env.action_dim)
                    for c in (p.synthetic_capacity, p.salient_capacity))
    writes = median_seconds(write, buffers, rows, repeats=repeats, carry=True)

    ac = rebrac.ActorCritic.create(config.rebrac, env.action_dim)
    agent = ac.init(jax.random.PRNGKey(0), env.obs_dim, env.action_dim)
    updates = rebrac.make_epoch(ac, config.updates_per_epoch, config.scan_unroll)
    data = random_dataset(10 * config.rebrac.batch_size, env.obs_dim, env.action_dim)
    update = median_seconds(jax.jit(updates), agent, data, repeats=max(1, repeats // 3)) / config.updates_per_epoch
    costs["update"] = cost_per_seed_update(ac, 1, data)

    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; one seed; {b} candidates per round step; ReBRAC batch "
          f"{config.rebrac.batch_size}\n")
    base = seconds["prediction (encoder, refinement, decoding)"]
    rate = lambda cost, t: f"{cost['flops'] / t / 1e9:,.0f} | {cost['bytes accessed'] / t / 1e9:,.1f}"
    print("| part of a round step | ms | beyond the prediction, ms | GFLOP/s | GB/s (XLA's bytes accessed) |\n"
          "|---|--:|--:|--:|--:|")
    for name, t in seconds.items():
        print(f"| {name} | {1e3 * t:.1f} | {'' if t is base else f'{1e3 * (t - base):.1f}'} | "
              f"{rate(costs[name], t)} |")
    print(f"| the whole round step ({p.rollout_start} starts: restart, acting, vetting, statistics) | "
          f"{1e3 * step:.1f} | | {rate(costs['step'], step)} |")
    print(f"| writing a round's {b} x {p.rollout_length} rows to the synthetic and salient buffers | "
          f"{1e3 * writes:.1f} | | | |")
    print(f"| one ReBRAC update | {1e3 * update:.2f} | | {rate(costs['update'], update)} |")
    print("\nFLOPs and bytes are XLA's counts of each part compiled with every perturbation at once; set them against "
          "the card's dense float32 (or TF32) matmul rate and memory bandwidth: far below both, a part is bound by "
          "latency (kernel launches, small matmuls)")
    synthesis, updating = p.rollout_length * step + writes, p.synth_every * update
    print(f"\nsummed per round at the config's cadence: {p.rollout_length} steps of {b} rollouts take "
          f"{synthesis:.2f} s, the {p.synth_every} updates until the next round {updating:.2f} s, so a hybrid epoch "
          f"takes about {1 + synthesis / updating:.2f}x a ReBRAC epoch (the hybrid batches' sampling not counted)")


PRECISIONS = ("default", "highest")  # jax.default_matmul_precision's names; "default" lets the platform choose


def at_precision(precision: str, fn, *args):
    """`fn(*args)` jitted and run at the matmul precision given ("default": the platform's own)."""
    jitted = jax.jit(fn)  # a fresh jit per precision: the context is read when tracing
    if precision == "default":
        return jax.device_get(jitted(*args))
    with jax.default_matmul_precision(precision):
        return jax.device_get(jitted(*args))


def print_precision(config: morebrac.MoReBRACConfig, repeats: int) -> None:
    """The vetting statistics of the same real windows at the default matmul precision and at `highest`: how far
    they move, the thresholds each calibrates, how many windows change verdict, and what `highest` costs."""
    loaded = load_arrays(config.dataset, config.dataset_path, config.env)
    wm, spec, _report, _ = world_model_for(config, config.world_model, loaded=loaded)
    traj = make_trajectories(trajectory_arrays(loaded[0]), np.asarray(wm.state_mean), np.asarray(wm.state_std))
    p = config.morebrac
    switches = morebrac.vetting_switches(p, every_check=True)
    count = p.calibration_windows
    stats = {precision: at_precision(precision, lambda wm, traj, k: calibration_statistics(
        spec, wm, traj, k, switches, count), wm, traj, jax.random.PRNGKey(config.seed)) for precision in PRECISIONS}
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; {count} real windows of {config.dataset_path}; "
          f"{p.perturbations} perturbations of sigma {p.perturbation_sigma}, scope {p.sensitivity_scope}\n")
    print("| statistic | threshold | at default | at highest | median relative change | largest | verdicts that "
          "flip (at highest's threshold) | verdicts that flip (each at its own) |\n|---|---|--:|--:|--:|--:|--:|--:|")
    for stat, names in (("p", ("E_t", "E_max", "l_p")), ("sensitivity", ("S_t",)), ("mc_std", ("D_t",))):
        default, highest = (np.asarray(stats[k][stat], np.float64) for k in PRECISIONS)
        change = np.abs(default - highest) / np.maximum(np.abs(highest), np.finfo(np.float32).tiny)
        for name in names:
            spec_value = getattr(p, name)
            t_default, t_highest = (float(calibrate(spec_value, stats[k][stat])) for k in PRECISIONS)
            fixed = np.mean((default <= t_highest) != (highest <= t_highest))
            own = np.mean((default <= t_default) != (highest <= t_highest))
            print(f"| {stat} | {name} = {spec_value} | {t_default:.5g} | {t_highest:.5g} | {np.median(change):.2e} | "
                  f"{change.max():.2e} | {fixed:.3%} | {own:.3%} |")

    env = env_spec(config.env)
    window = made_up_windows(env, spec, p.rollouts)
    vet = lambda wm, *w: candidate_statistics(spec, wm, *w, switches)
    seconds = {}
    for precision in PRECISIONS:
        jitted = jax.jit(vet)
        if precision == "default":
            seconds[precision] = median_seconds(jitted, wm, *window, repeats=repeats)
        else:
            with jax.default_matmul_precision(precision):
                seconds[precision] = median_seconds(jitted, wm, *window, repeats=repeats)
    print(f"\none round step's checks of {p.rollouts} candidates: {1e3 * seconds['default']:.1f} ms at default, "
          f"{1e3 * seconds['highest']:.1f} ms at highest ({seconds['highest'] / seconds['default']:.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--rollouts", type=int, nargs="+", default=[10_000, 50_000])
    parser.add_argument("--scopes", nargs="+", default=["window", "last"], choices=["window", "last"])
    parser.add_argument("--starts", nargs="+", default=["reset", "window"], choices=["reset", "window"],
                        help="the rollout starts whose hybrid epochs are timed")
    parser.add_argument("--cost", action="store_true", help="print XLA's FLOP counts instead of timing")
    parser.add_argument("--breakdown", action="store_true",
                        help="time a round step's parts and a ReBRAC update, one seed, fresh weights, no data")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per part in --breakdown")
    parser.add_argument("--precision", action="store_true",
                        help="the vetting statistics of real windows at the default matmul precision and at highest")
    parser.add_argument("--memory", type=int, nargs="+", metavar="BATCH",
                        help="print a synthesis round's temporary memory per seed at these perturbation batches "
                             "instead of timing (0: all perturbations at once)")
    args, rest = parser.parse_known_args()
    config = load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), rest, starts_run=False)
    if args.cost:
        return print_costs(config, args.scopes)
    if args.memory:
        return print_round_memory(config, args.memory)
    if args.breakdown:
        return print_breakdown(config, args.repeats)
    if args.precision:
        return print_precision(config, args.repeats)
    loaded = load_arrays(config.dataset, config.dataset_path, config.env)
    wm, wm_spec, _report, _ = world_model_for(config, config.world_model, loaded=loaded)
    dataset, normalizer, offline = load_training_data(config, loaded)
    traj = make_trajectories(trajectory_arrays(loaded[0]), np.asarray(wm.state_mean), np.asarray(wm.state_std))
    thresholds, _ = morebrac.calibrate_thresholds(config.morebrac, wm_spec, wm, traj, config.seed)
    spec = dataset.spec
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; {config.num_seeds} seeds; {config.updates_per_epoch} "
          f"updates per epoch, batch {config.rebrac.batch_size}; synthesis every {config.morebrac.synth_every} "
          f"updates with {config.morebrac.rollouts} rollouts x {config.morebrac.rollout_length} steps")

    base = rebrac.make_algorithm(rebrac.ReBRACConfig(**{k: getattr(config, k) for k in (
        "seed", "num_seeds", "updates_per_epoch", "scan_unroll")}, rebrac=config.rebrac), spec.obs_dim,
        spec.action_dim)
    sim = Simulator(wm_spec, spec, wm)
    data = morebrac.MoReBRACData(offline, traj, sim)
    times = {"ReBRAC": time_epochs(base.init, base.epoch, seed_keys(config), offline, args.epochs)}
    for start in args.starts:  # the same B x H candidates per round, from episode starts or from real windows
        p = dataclasses.replace(config.morebrac, rollout_start=start)
        mb = morebrac.make_morebrac(config, spec, thresholds, normalizer, hparams=p, dynamics=wm_spec.dynamics)
        times[f"MoReBRAC ({start} starts)"] = time_epochs(mb.init, mb.epoch, seed_keys(config), data, args.epochs)
    print("| algorithm | seconds per epoch | updates/s (each seed) | vs ReBRAC |\n|---|---|---|---|")
    for name, t in times.items():
        print(f"| {name} | {t:.3f} | {config.updates_per_epoch / t:,.0f} | {t / times['ReBRAC']:.2f}x |")
    if len(args.starts) == 2:
        print(f"reset starts against window starts, per hybrid epoch: "
              f"{times['MoReBRAC (reset starts)'] / times['MoReBRAC (window starts)']:.3f}x")

    p = config.morebrac
    ac = rebrac.ActorCritic.create(config.rebrac, spec.action_dim)
    params = ac.init(jax.random.PRNGKey(0), spec.obs_dim, spec.action_dim).actor.params
    policy = PolicyView(ac.actor.apply, normalizer.mean, normalizer.std)
    print("\n| sensitivity scope | rollouts x steps | seconds per round | vetted candidates | candidates/s | accepted |"
          "\n|---|---|---|---|---|---|")
    for scope in args.scopes:
        switches = dataclasses.replace(morebrac.vetting_switches(p), sensitivity_scope=scope)
        for b in args.rollouts:
            settings = dataclasses.replace(morebrac.rollout_settings(p, thresholds, spec), num_rollouts=b,
                                           switches=switches, start="window")
            # arguments, as in training: closed over, they would be compiled in as constants
            rollout = jax.jit(lambda sim, traj, params, key, settings=settings: synthesize(
                sim, traj, policy, params, key, settings)[0].stats)
            jax.block_until_ready(rollout(sim, traj, params, jax.random.PRNGKey(0)))
            tic = time.perf_counter()
            rounds = 5
            for k in range(rounds):
                stats = rollout(sim, traj, params, jax.random.PRNGKey(k + 1))
            jax.block_until_ready(stats)
            seconds = (time.perf_counter() - tic) / rounds
            vetted = int(stats["candidates"])
            print(f"| {scope} | {b} x {p.rollout_length} | {seconds:.4f} | {vetted} | {vetted / seconds:,.0f} | "
                  f"{int(stats['accepted']) / max(vetted, 1):.1%} |")


if __name__ == "__main__":
    main()
