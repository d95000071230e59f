import glob
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms.rebrac import ActorCritic, ReBRACConfig, ReBRACParams
from offrl.config import ConfigError
from offrl.datasets import StateNormalizer
from offrl.envs import ENV_SPECS, env_spec, make_env, normalized_score
from offrl.evaluation import Evaluator
from offrl.run_dir import load_config


def test_normalized_score_uses_d4rl_reference_returns():
    hopper = env_spec("hopper")
    assert normalized_score(hopper, -20.272305) == pytest.approx(0.0)
    assert normalized_score(hopper, 3234.3) == pytest.approx(100.0)
    assert normalized_score(env_spec("walker2d"), (1.629008 + 4592.3) / 2) == pytest.approx(50.0)
    assert normalized_score(env_spec("HalfCheetah-v4"), 12135.0) == pytest.approx(100.0)
    assert normalized_score(env_spec("halfcheetah"), -280.178953) == pytest.approx(0.0)


@pytest.mark.parametrize("name", sorted(ENV_SPECS))
def test_specs_match_gymnasium(name):
    spec = ENV_SPECS[name]
    env = make_env(spec)
    assert env.observation_space.shape == (spec.obs_dim,) and env.action_space.shape == (spec.action_dim,)
    assert env.spec.max_episode_steps == 1000
    env.close()


def tiny_actor_params(seeds: int):
    ac = ActorCritic.create(ReBRACParams(hidden_dim=16, num_layers=2), 3)
    params = jax.vmap(lambda k: ac.init(k, 11, 3).actor.params)(jax.random.split(jax.random.PRNGKey(0), seeds))
    # Make the policies act: the default output layer is nearly zero.
    params = jax.tree.map(lambda x: x * 30.0, params)
    return ac, params


def test_only_the_known_model_warning_is_left_out(capfd):
    import mujoco

    make_env(env_spec("halfcheetah")).close()  # compiles half_cheetah.xml, whose settotalmass MuJoCo 4 deprecates
    assert "settotalmass" not in capfd.readouterr().err
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint type="slide"/><geom size=".1"/></body></worldbody></mujoco>')
    data = mujoco.MjData(model)
    data.qvel[:] = np.nan
    mujoco.mj_step(model, data)  # any other warning, such as this instability, is still printed
    assert "WARNING: Nan, Inf or huge value" in capfd.readouterr().err


def test_evaluation_is_deterministic_and_per_seed():
    ac, params = tiny_actor_params(3)
    norm = StateNormalizer.identity(11)
    evaluator = Evaluator(env_spec("hopper"), ac.actor.apply, norm, num_seeds=3, episodes=2, eval_seed=5)
    first, second = evaluator.returns(params), evaluator.returns(params)
    np.testing.assert_array_equal(first, second)
    assert first.shape == (3, 2) and len(np.unique(first)) > 1
    # Seed 1 evaluated alone gets what it got next to the others.
    alone = Evaluator(env_spec("hopper"), ac.actor.apply, norm, num_seeds=1, episodes=2, eval_seed=5)
    np.testing.assert_allclose(alone.returns(jax.tree.map(lambda x: x[1:2], params))[0], first[1], rtol=1e-6)
    scores = evaluator(params)
    np.testing.assert_allclose(scores["normalized_score"], normalized_score(env_spec("hopper"), first.mean(1)))


def test_evaluation_normalises_observations():
    """Shifting the normaliser changes what the policy sees, so the returns move."""
    ac, params = tiny_actor_params(1)
    spec = env_spec("hopper")
    plain = Evaluator(spec, ac.actor.apply, StateNormalizer.identity(11), 1, 1).returns(params)
    shifted = StateNormalizer(np.full(11, 0.5, np.float32), np.full(11, 0.1, np.float32))
    assert Evaluator(spec, ac.actor.apply, shifted, 1, 1).returns(params)[0, 0] != plain[0, 0]


def test_every_config_file_parses_and_sets_its_betas(tmp_path):
    files = sorted(glob.glob("configs/*_*.yaml"))
    assert len([f for f in files if "demo" not in f]) == 18
    from algorithms import iql, more, morebrac, sac_rnd, td3_bc

    readers = [(ReBRACConfig, "rebrac"), (morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model")),
               (td3_bc.TD3BCConfig, "td3_bc"), (iql.IQLConfig, "iql"), (sac_rnd.SACRNDConfig, "sac_rnd"),
               (more.MOREConfig, ("td3_bc", "more", "world_model"))]
    for path in files:
        for config_class, sections in readers:  # every algorithm reads its part of every file
            # output_dir: a runs/demo left by `make demo` must not decide this test
            config = load_config(config_class, sections, ["--config", path, "--output_dir", str(tmp_path)])
            assert config.dataset or config.dataset_path
    hopper_me = "configs/hopper_medium_expert.yaml"
    assert load_config(iql.IQLConfig, "iql", ["--config", hopper_me]).iql.beta == 6.0
    assert load_config(iql.IQLConfig, "iql", ["--config", "configs/hopper_medium.yaml"]).iql.iql_deterministic
    assert load_config(sac_rnd.SACRNDConfig, "sac_rnd", ["--config", hopper_me]).sac_rnd.critic_beta == 15.0
    walker = load_config(ReBRACConfig, "rebrac", ["--config", "configs/walker2d_medium.yaml"])
    assert (walker.dataset, walker.rebrac.actor_bc_coef, walker.rebrac.critic_bc_coef) == (
        "walker2d-medium-v2", 0.05, 0.1)


def test_an_empty_value_clears_a_field():
    config = load_config(ReBRACConfig, "rebrac", ["--config", "configs/hopper_medium.yaml", "--dataset", "",
                                                  "--dataset_path", "my.hdf5"])
    assert config.dataset == "" and config.dataset_path == "my.hdf5"


def test_command_line_overrides_every_level(tmp_path):
    config = load_config(ReBRACConfig, "rebrac", ["--config", "configs/hopper_medium.yaml", "--num_seeds", "7",
                                                  "--rebrac.actor_bc_coef=0.5", "--rebrac.critic_layer_norm",
                                                  "false"])
    assert (config.num_seeds, config.rebrac.actor_bc_coef, config.rebrac.critic_layer_norm) == (7, 0.5, False)
    assert config.rebrac.critic_bc_coef == 0.01  # from the file


def test_unknown_keys_are_errors(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("dataset: hopper-medium-v2\nnum_seed: 3\n")
    with pytest.raises(ConfigError, match=r"unknown config keys \['num_seed'\]"):
        load_config(ReBRACConfig, "rebrac", ["--config", str(path)])
    path.write_text("dataset: hopper-medium-v2\nrebrac:\n  actor_bc: 0.1\n")
    with pytest.raises(ConfigError, match="actor_bc"):
        load_config(ReBRACConfig, "rebrac", ["--config", str(path)])
    with pytest.raises(ConfigError, match="unrecognized arguments: --rebrac.nope 1"):
        load_config(ReBRACConfig, "rebrac", ["--config", "configs/hopper_medium.yaml", "--rebrac.nope", "1"])
    with pytest.raises(ConfigError, match="not found"):
        load_config(ReBRACConfig, "rebrac", ["--config", str(tmp_path / "missing.yaml")])


def test_other_algorithms_sections_are_skipped(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("dataset: hopper-medium-v2\nmorebrac:\n  anything: 1\nrebrac:\n  actor_bc_coef: 0.2\n")
    assert load_config(ReBRACConfig, "rebrac", ["--config", str(path)]).rebrac.actor_bc_coef == 0.2
    # Any mapping that is no field of the class is another program's section, whatever its name ...
    path.write_text("dataset: hopper-medium-v2\nsome_new_algorithm:\n  alpha: 1\nrebrac:\n  actor_bc_coef: 0.2\n")
    assert load_config(ReBRACConfig, "rebrac", ["--config", str(path)]).rebrac.actor_bc_coef == 0.2
    # ... except a misspelling of one of its own sections, which would silently lose its settings.
    for typo in ("rebrca", "rebac", "rebracs", "Rebrac"):
        path.write_text(f"dataset: hopper-medium-v2\n{typo}:\n  actor_bc_coef: 0.2\n")
        with pytest.raises(ConfigError, match=rf"unknown config section '{typo}' \(did you mean 'rebrac'\?\)"):
            load_config(ReBRACConfig, "rebrac", ["--config", str(path)])
    path.write_text("dataset: hopper-medium-v2\nsome_new_algorithm: 1\n")  # a scalar is no section
    with pytest.raises(ConfigError, match=r"unknown config keys \['some_new_algorithm'\]"):
        load_config(ReBRACConfig, "rebrac", ["--config", str(path)])


def test_wrong_types_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="num_seeds"):
        load_config(ReBRACConfig, "rebrac", ["--config", "configs/hopper_medium.yaml", "--num_seeds", "many"])


def test_actor_apply_is_jittable_on_batches():
    ac, params = tiny_actor_params(2)
    out = jax.jit(jax.vmap(ac.actor.apply))(params, jnp.zeros((2, 5, 11)))
    assert out.shape == (2, 5, 3) and float(jnp.abs(out).max()) <= 1.0


def test_a_finished_runs_saved_actors_score_again_what_training_recorded(tmp_path, hopper_random_file):
    """`python -m offrl.evaluation RUN` steps the exported actors (numpy) on the run's own episodes: the scores
    training recorded with its jitted policy, up to float rounding; another eval_seed gives other episodes."""
    from algorithms import rebrac
    from offrl import evaluation

    rebrac.main(["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "r",
                 "--num_epochs", "2", "--updates_per_epoch", "20", "--eval_every", "2", "--eval_episodes", "3",
                 "--num_seeds", "2", "--seed", "3", "--eval_seed", "5", "--wandb_mode", "disabled",
                 "--rebrac.hidden_dim", "16", "--rebrac.num_layers", "1", "--rebrac.batch_size", "32"])
    run = tmp_path / "r"
    recorded = json.loads((run / "final_scores.json").read_text())["normalized_score"]["per_seed"]
    again = evaluation.evaluate_saved(run)
    assert list(again) == [3, 4]
    np.testing.assert_allclose(list(again.values()), recorded, rtol=1e-4)
    other = evaluation.evaluate_saved(run, eval_seed=6, episodes=2)
    assert list(other) == [3, 4] and not np.allclose(list(other.values()), recorded, rtol=1e-4)
