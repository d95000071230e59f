"""Every per-dataset setting the reference configs fix equals what the scripts of algorithms/ resolve for that dataset.

The tables below hold, per algorithm and per Gym dataset, the values of the reference config file named in the
row, written as the file writes them (its keys, its values). `FIELDS` maps each key to the resolved field of
the project's config (`load_config(<AlgoConfig>, <sections>, ["--config", "configs/<env>_<dataset>.yaml"])`, as the
script reads it). `COMMON` holds the keys that all 18 files of an algorithm set to the same value; they are
checked on every dataset like the per-row ones.

Sources (read from the repositories, not from papers):
- ReBRAC, IQL, TD3+BC: corl-team/CORL (its configs are identical in tinkoff-ai/CORL), configs/offline/<algo>/
  <env>/<dataset>_v2.yaml, and for the few values the script fixes in code, algorithms/offline/<algo>.py.
- SAC-RND: the authors' runs in tinkoff-ai/CORL, branch howuhh/sac-rnd, configs/sac_rnd/<env>/<dataset>_v2.yaml.
MoReBRAC runs ReBRAC's actor-critic on its section and MORE TD3+BC's on its section, so they are checked against
those tables, normalize_states included (MoReBRAC raw states as ReBRAC, MORE normalised states as TD3+BC).

Keys of the reference files that are not compared, and why, are in `NOT_COMPARED`.
"""

import math

import pytest

from algorithms import iql, more, morebrac, rebrac, sac_rnd, td3_bc
from offrl.run_dir import load_config

ENVS = ("halfcheetah", "hopper", "walker2d")
KINDS = ("random", "medium", "medium_replay", "medium_expert", "expert", "full_replay")
DATASETS = tuple(f"{env}_{kind}" for env in ENVS for kind in KINDS)


def total_updates(c):
    return c.num_epochs * c.updates_per_epoch


# ReBRAC: corl-team/CORL configs/offline/rebrac/<env>/<dataset>_v2.yaml.
REBRAC_FIELDS = {
    "actor_bc_coef": "rebrac.actor_bc_coef", "critic_bc_coef": "rebrac.critic_bc_coef",
    "actor_learning_rate": "rebrac.actor_lr", "critic_learning_rate": "rebrac.critic_lr",
    "hidden_dim": "rebrac.hidden_dim", "actor_n_hiddens": "rebrac.num_layers", "critic_n_hiddens": "rebrac.num_layers",
    "actor_ln": "rebrac.actor_layer_norm", "critic_ln": "rebrac.critic_layer_norm",
    "batch_size": "rebrac.batch_size", "gamma": "rebrac.gamma", "tau": "rebrac.tau",
    "policy_noise": "rebrac.policy_noise", "noise_clip": "rebrac.noise_clip", "policy_freq": "rebrac.policy_freq",
    "normalize_q": "rebrac.normalize_q", "num_epochs": "num_epochs", "num_updates_on_epoch": "updates_per_epoch",
    "eval_every": "eval_every", "eval_episodes": "eval_episodes", "normalize_states": "normalize_states",
    # ReBRAC never scales rewards here: no such field (a field added later would be compared)
    "normalize_reward": lambda c: getattr(c.rebrac, "normalize_reward", False),
    "num_critics": "rebrac.num_critics",  # algorithms/offline/rebrac.py: EnsembleCritic(..., num_critics=2)
}
REBRAC_COMMON = {
    "actor_learning_rate": 0.001, "critic_learning_rate": 0.001, "hidden_dim": 256, "actor_n_hiddens": 3,
    "critic_n_hiddens": 3, "actor_ln": False, "critic_ln": True, "batch_size": 1024, "gamma": 0.99, "tau": 0.005,
    "policy_noise": 0.2, "noise_clip": 0.5, "policy_freq": 2, "normalize_q": True, "num_epochs": 1000,
    "num_updates_on_epoch": 1000, "eval_every": 5, "eval_episodes": 10, "normalize_reward": False,
    "normalize_states": False,
    "num_critics": 2,  # not in the configs: algorithms/offline/rebrac.py
}
REBRAC = {
    "halfcheetah_random": ("configs/offline/rebrac/halfcheetah/random_v2.yaml",
                           {"actor_bc_coef": 0.001, "critic_bc_coef": 0.1}),
    "halfcheetah_medium": ("configs/offline/rebrac/halfcheetah/medium_v2.yaml",
                           {"actor_bc_coef": 0.001, "critic_bc_coef": 0.01}),
    "halfcheetah_medium_replay": ("configs/offline/rebrac/halfcheetah/medium_replay_v2.yaml",
                                  {"actor_bc_coef": 0.01, "critic_bc_coef": 0.001}),
    "halfcheetah_medium_expert": ("configs/offline/rebrac/halfcheetah/medium_expert_v2.yaml",
                                  {"actor_bc_coef": 0.01, "critic_bc_coef": 0.1}),
    "halfcheetah_expert": ("configs/offline/rebrac/halfcheetah/expert_v2.yaml",
                           {"actor_bc_coef": 0.01, "critic_bc_coef": 0.01}),
    "halfcheetah_full_replay": ("configs/offline/rebrac/halfcheetah/full_replay_v2.yaml",
                                {"actor_bc_coef": 0.001, "critic_bc_coef": 0.1}),
    "hopper_random": ("configs/offline/rebrac/hopper/random_v2.yaml", {"actor_bc_coef": 0.001, "critic_bc_coef": 0.01}),
    "hopper_medium": ("configs/offline/rebrac/hopper/medium_v2.yaml", {"actor_bc_coef": 0.01, "critic_bc_coef": 0.01}),
    "hopper_medium_replay": ("configs/offline/rebrac/hopper/medium_replay_v2.yaml",
                             {"actor_bc_coef": 0.05, "critic_bc_coef": 0.5}),
    "hopper_medium_expert": ("configs/offline/rebrac/hopper/medium_expert_v2.yaml",
                             {"actor_bc_coef": 0.1, "critic_bc_coef": 0.01}),
    "hopper_expert": ("configs/offline/rebrac/hopper/expert_v2.yaml", {"actor_bc_coef": 0.1, "critic_bc_coef": 0.1}),
    "hopper_full_replay": ("configs/offline/rebrac/hopper/full_replay_v2.yaml",
                           {"actor_bc_coef": 0.01, "critic_bc_coef": 0.01}),
    "walker2d_random": ("configs/offline/rebrac/walker2d/random_v2.yaml",
                        {"actor_bc_coef": 0.01, "critic_bc_coef": 0.0}),
    "walker2d_medium": ("configs/offline/rebrac/walker2d/medium_v2.yaml",
                        {"actor_bc_coef": 0.05, "critic_bc_coef": 0.1}),
    "walker2d_medium_replay": ("configs/offline/rebrac/walker2d/medium_replay_v2.yaml",
                               {"actor_bc_coef": 0.05, "critic_bc_coef": 0.01}),
    "walker2d_medium_expert": ("configs/offline/rebrac/walker2d/medium_expert_v2.yaml",
                               {"actor_bc_coef": 0.01, "critic_bc_coef": 0.01}),
    "walker2d_expert": ("configs/offline/rebrac/walker2d/expert_v2.yaml",
                        {"actor_bc_coef": 0.01, "critic_bc_coef": 0.5}),
    "walker2d_full_replay": ("configs/offline/rebrac/walker2d/full_replay_v2.yaml",
                             {"actor_bc_coef": 0.01, "critic_bc_coef": 0.01}),
}

# IQL: corl-team/CORL configs/offline/iql/<env>/<dataset>_v2.yaml.
IQL_FIELDS = {
    "beta": "iql.beta", "iql_tau": "iql.iql_tau", "iql_deterministic": "iql.iql_deterministic", "tau": "iql.tau",
    "normalize_reward": "iql.normalize_reward", "normalize": "normalize_states", "actor_lr": "iql.actor_lr",
    "qf_lr": "iql.critic_lr", "vf_lr": "iql.value_lr", "batch_size": "iql.batch_size", "discount": "iql.gamma",
    "max_timesteps": total_updates, "eval_freq": lambda c: c.eval_every * c.updates_per_epoch,
    "n_episodes": "eval_episodes",
    # not in the configs: algorithms/offline/iql.py (MLP hidden_dim 256, n_hidden 2; EXP_ADV_MAX = 100.0)
    "hidden_dim": "iql.hidden_dim", "n_hidden": "iql.num_layers", "EXP_ADV_MAX": "iql.max_weight",
}
IQL_COMMON = {
    "actor_lr": 3e-4, "qf_lr": 3e-4, "vf_lr": 3e-4, "batch_size": 256, "discount": 0.99, "normalize": True,
    "max_timesteps": 1000000, "eval_freq": 5000, "n_episodes": 10,
    "hidden_dim": 256, "n_hidden": 2, "EXP_ADV_MAX": 100.0,  # not in the configs: algorithms/offline/iql.py
}
_IQL = {"beta": 3.0, "iql_deterministic": False, "iql_tau": 0.7, "normalize_reward": False, "tau": 0.005}
IQL = {
    "halfcheetah_random": ("configs/offline/iql/halfcheetah/random_v2.yaml", {**_IQL}),
    "halfcheetah_medium": ("configs/offline/iql/halfcheetah/medium_v2.yaml", {**_IQL}),
    "halfcheetah_medium_replay": ("configs/offline/iql/halfcheetah/medium_replay_v2.yaml", {**_IQL}),
    "halfcheetah_medium_expert": ("configs/offline/iql/halfcheetah/medium_expert_v2.yaml", {**_IQL}),
    "halfcheetah_expert": ("configs/offline/iql/halfcheetah/expert_v2.yaml", {**_IQL}),
    "halfcheetah_full_replay": ("configs/offline/iql/halfcheetah/full_replay_v2.yaml", {**_IQL}),
    "hopper_random": ("configs/offline/iql/hopper/random_v2.yaml", {**_IQL}),
    "hopper_medium": ("configs/offline/iql/hopper/medium_v2.yaml",
                      {**_IQL, "iql_deterministic": True, "normalize_reward": True, "tau": 0.001}),
    "hopper_medium_replay": ("configs/offline/iql/hopper/medium_replay_v2.yaml",
                             {**_IQL, "iql_deterministic": True, "normalize_reward": True, "tau": 0.001}),
    "hopper_medium_expert": ("configs/offline/iql/hopper/medium_expert_v2.yaml", {**_IQL, "beta": 6.0, "iql_tau": 0.5}),
    "hopper_expert": ("configs/offline/iql/hopper/expert_v2.yaml", {**_IQL}),
    "hopper_full_replay": ("configs/offline/iql/hopper/full_replay_v2.yaml", {**_IQL}),
    "walker2d_random": ("configs/offline/iql/walker2d/random_v2.yaml", {**_IQL}),
    "walker2d_medium": ("configs/offline/iql/walker2d/medium_v2.yaml", {**_IQL}),
    "walker2d_medium_replay": ("configs/offline/iql/walker2d/medium_replay_v2.yaml", {**_IQL}),
    "walker2d_medium_expert": ("configs/offline/iql/walker2d/medium_expert_v2.yaml", {**_IQL}),
    "walker2d_expert": ("configs/offline/iql/walker2d/expert_v2.yaml", {**_IQL}),
    "walker2d_full_replay": ("configs/offline/iql/walker2d/full_replay_v2.yaml", {**_IQL}),
}

# TD3+BC: corl-team/CORL configs/offline/td3_bc/<env>/<dataset>_v2.yaml; all 18 set the same values.
TD3_BC_FIELDS = {
    "alpha": "td3_bc.alpha", "batch_size": "td3_bc.batch_size", "discount": "td3_bc.gamma", "tau": "td3_bc.tau",
    "policy_noise": "td3_bc.policy_noise", "noise_clip": "td3_bc.noise_clip", "policy_freq": "td3_bc.policy_freq",
    "normalize": "normalize_states", "max_timesteps": total_updates,
    "eval_freq": lambda c: c.eval_every * c.updates_per_epoch, "n_episodes": "eval_episodes",
    # TD3+BC never scales rewards here: no such field (a field added later would be compared)
    "normalize_reward": lambda c: getattr(c.td3_bc, "normalize_reward", False),
    # not in the configs: algorithms/offline/td3_bc.py (Adam lr=3e-4 for actor and both critics; 2 x 256 layers)
    "actor_lr": "td3_bc.actor_lr", "critic_lr": "td3_bc.critic_lr", "hidden_dim": "td3_bc.hidden_dim",
    "n_hidden": "td3_bc.num_layers",
}
TD3_BC_COMMON = {
    "alpha": 2.5, "batch_size": 256, "discount": 0.99, "tau": 0.005, "policy_noise": 0.2, "noise_clip": 0.5,
    "policy_freq": 2, "normalize": True, "normalize_reward": False, "max_timesteps": 1000000, "eval_freq": 5000,
    "n_episodes": 10,
    "actor_lr": 3e-4, "critic_lr": 3e-4, "hidden_dim": 256, "n_hidden": 2,  # algorithms/offline/td3_bc.py
}
TD3_BC = {name: (f"configs/offline/td3_bc/{name.split('_', 1)[0]}/{name.split('_', 1)[1]}_v2.yaml", {})
          for name in DATASETS}

# SAC-RND: tinkoff-ai/CORL branch howuhh/sac-rnd, configs/sac_rnd/<env>/<dataset>_v2.yaml (the authors' runs).
SAC_RND_FIELDS = {
    "actor_beta": "sac_rnd.actor_beta", "critic_beta": "sac_rnd.critic_beta",
    "actor_learning_rate": "sac_rnd.actor_lr", "critic_learning_rate": "sac_rnd.critic_lr",
    "alpha_learning_rate": "sac_rnd.alpha_lr", "rnd_learning_rate": "sac_rnd.rnd_lr",
    "hidden_dim": "sac_rnd.hidden_dim", "num_critics": "sac_rnd.num_critics",
    "critic_layernorm": "sac_rnd.critic_layer_norm", "batch_size": "sac_rnd.batch_size", "gamma": "sac_rnd.gamma",
    "tau": "sac_rnd.tau", "rnd_embedding_dim": "sac_rnd.rnd_embedding_dim", "rnd_hidden_dim": "sac_rnd.rnd_hidden_dim",
    "rnd_num_epochs": "sac_rnd.rnd_pretrain_epochs",
    "num_epochs": lambda c: c.num_epochs - c.sac_rnd.rnd_pretrain_epochs,  # ours counts the RND epochs too
    "num_updates_on_epoch": "updates_per_epoch", "eval_episodes": "eval_episodes",
    # SAC-RND never scales rewards here: no such field (a field added later would be compared)
    "normalize_reward": lambda c: getattr(c.sac_rnd, "normalize_reward", False),
    # no key in the files: sac_rnd_jax.py feeds raw states to actor and critics (only RND normalises)
    "normalize_states": "normalize_states",
}
SAC_RND_COMMON = {
    "actor_learning_rate": 0.001, "critic_learning_rate": 0.001, "alpha_learning_rate": 0.001,
    "rnd_learning_rate": 0.0003, "hidden_dim": 256, "num_critics": 2, "critic_layernorm": True, "batch_size": 1024,
    "gamma": 0.99, "tau": 0.005, "rnd_embedding_dim": 32, "rnd_hidden_dim": 256, "rnd_num_epochs": 1,
    "num_epochs": 3000, "num_updates_on_epoch": 1000, "eval_episodes": 10, "normalize_reward": False,
    "normalize_states": False,  # not a key: algorithms/sac_rnd_jax.py
}
SAC_RND = {
    "halfcheetah_random": ("configs/sac_rnd/halfcheetah/random_v2.yaml", {"actor_beta": 0.1, "critic_beta": 0.1}),
    "halfcheetah_medium": ("configs/sac_rnd/halfcheetah/medium_v2.yaml", {"actor_beta": 0.3, "critic_beta": 0.3}),
    "halfcheetah_medium_replay": ("configs/sac_rnd/halfcheetah/medium_replay_v2.yaml",
                                  {"actor_beta": 0.1, "critic_beta": 0.1}),
    "halfcheetah_medium_expert": ("configs/sac_rnd/halfcheetah/medium_expert_v2.yaml",
                                  {"actor_beta": 0.1, "critic_beta": 0.1}),
    "halfcheetah_expert": ("configs/sac_rnd/halfcheetah/expert_v2.yaml", {"actor_beta": 6.0, "critic_beta": 6.0}),
    "halfcheetah_full_replay": ("configs/sac_rnd/halfcheetah/full_replay_v2.yaml",
                                {"actor_beta": 3.0, "critic_beta": 3.0}),
    "hopper_random": ("configs/sac_rnd/hopper/random_v2.yaml", {"actor_beta": 5.0, "critic_beta": 5.0}),
    "hopper_medium": ("configs/sac_rnd/hopper/medium_v2.yaml", {"actor_beta": 25.0, "critic_beta": 25.0}),
    "hopper_medium_replay": ("configs/sac_rnd/hopper/medium_replay_v2.yaml", {"actor_beta": 8.0, "critic_beta": 8.0}),
    "hopper_medium_expert": ("configs/sac_rnd/hopper/medium_expert_v2.yaml", {"actor_beta": 15.0, "critic_beta": 15.0}),
    "hopper_expert": ("configs/sac_rnd/hopper/expert_v2.yaml", {"actor_beta": 20.0, "critic_beta": 20.0}),
    "hopper_full_replay": ("configs/sac_rnd/hopper/full_replay_v2.yaml", {"actor_beta": 3.0, "critic_beta": 3.0}),
    "walker2d_random": ("configs/sac_rnd/walker2d/random_v2.yaml", {"actor_beta": 1.0, "critic_beta": 1.0}),
    "walker2d_medium": ("configs/sac_rnd/walker2d/medium_v2.yaml", {"actor_beta": 8.0, "critic_beta": 8.0}),
    "walker2d_medium_replay": ("configs/sac_rnd/walker2d/medium_replay_v2.yaml",
                               {"actor_beta": 8.0, "critic_beta": 8.0}),
    "walker2d_medium_expert": ("configs/sac_rnd/walker2d/medium_expert_v2.yaml",
                               {"actor_beta": 25.0, "critic_beta": 25.0}),
    "walker2d_expert": ("configs/sac_rnd/walker2d/expert_v2.yaml", {"actor_beta": 4.0, "critic_beta": 4.0}),
    "walker2d_full_replay": ("configs/sac_rnd/walker2d/full_replay_v2.yaml", {"actor_beta": 3.0, "critic_beta": 3.0}),
}

# Keys of the reference files left out of the comparison.
NOT_COMPARED = {
    "train_seed / seed": "the project's `seed` (0, first of num_seeds) is a run choice, not a dataset setting",
    "eval_seed": "CORL seeds the evaluation env once with 42; ours resets episode j with eval_seed + j",
    "eval_every (SAC-RND: 50)": "the project evaluates and checkpoints every 5 epochs for every algorithm; the "
                                "final score is the last epoch's in both",
    "buffer_size": "10M, larger than every dataset: the whole dataset is the buffer here too",
    "expl_noise (TD3+BC)": "read by no line of CORL's offline TD3+BC",
    "project / group / name / device / checkpoints_path / load_model": "logging and I/O",
}

# algorithm -> (config class, sections, FIELDS, COMMON, per-dataset rows)
ALGORITHMS = {
    "rebrac": (rebrac.ReBRACConfig, "rebrac", REBRAC_FIELDS, REBRAC_COMMON, REBRAC),
    "morebrac": (morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), REBRAC_FIELDS, REBRAC_COMMON,
                 REBRAC),  # ReBRAC's actor-critic and section; raw states as ReBRAC
    "td3_bc": (td3_bc.TD3BCConfig, "td3_bc", TD3_BC_FIELDS, TD3_BC_COMMON, TD3_BC),
    "more": (more.MOREConfig, ("td3_bc", "more", "world_model"), TD3_BC_FIELDS, TD3_BC_COMMON,
             TD3_BC),  # TD3+BC's actor-critic and section; normalised states as TD3+BC
    "iql": (iql.IQLConfig, "iql", IQL_FIELDS, IQL_COMMON, IQL),
    "sac_rnd": (sac_rnd.SACRNDConfig, "sac_rnd", SAC_RND_FIELDS, SAC_RND_COMMON, SAC_RND),
}


def resolve(config, accessor):
    if callable(accessor):
        return accessor(config)
    value = config
    for name in accessor.split("."):
        value = getattr(value, name)
    return value


def same(ours, theirs) -> bool:
    if isinstance(ours, bool) or isinstance(theirs, bool):
        return type(ours) is type(theirs) and ours == theirs
    if isinstance(ours, (int, float)) and isinstance(theirs, (int, float)):
        return math.isclose(ours, theirs, rel_tol=1e-12, abs_tol=0.0)
    return ours == theirs


def test_the_tables_cover_every_dataset_and_key():
    for name, (_, _, fields, common, rows) in ALGORITHMS.items():
        assert set(rows) == set(DATASETS), name
        for dataset, (source, values) in rows.items():
            env, kind = dataset.split("_", 1)
            assert f"/{env}/{kind}_v2.yaml" in source, (name, dataset, source)
            assert set(common) | set(values) == set(fields), (name, dataset)


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
def test_resolved_configs_equal_the_reference_configs(algorithm):
    config_class, sections, fields, common, rows = ALGORITHMS[algorithm]
    mismatches = []
    for dataset, (source, values) in rows.items():
        config = load_config(config_class, sections, ["--config", f"configs/{dataset}.yaml"])
        for key, theirs in {**common, **values}.items():
            ours = resolve(config, fields[key])
            if not same(ours, theirs):
                where = fields[key] if isinstance(fields[key], str) else "derived"
                mismatches.append(f"{dataset}: {key} ({algorithm} {where}) is {ours!r} here, {theirs!r} in {source}")
    assert not mismatches, f"{len(mismatches)} settings differ from the reference configs:\n" + "\n".join(mismatches)


def test_normalised_states_stay_an_option():
    for config_class, sections in ((rebrac.ReBRACConfig, "rebrac"),
                                   (morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"))):
        argv = ["--config", "configs/hopper_medium.yaml"]
        assert not load_config(config_class, sections, argv).normalize_states
        assert load_config(config_class, sections, [*argv, "--normalize_states", "true"]).normalize_states
