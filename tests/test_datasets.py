import json

import h5py
import numpy as np
import pytest

from offrl.datasets import (
    DatasetError,
    StateNormalizer,
    d4rl_file_name,
    episode_returns,
    load_dataset,
    qlearning_transitions,
)
from tests.reference import hopper_arrays, write_d4rl


def test_timeouts_dropped_terminals_kept_and_array_end_is_a_boundary(tmp_path):
    arrays = hopper_arrays(8)
    arrays["terminals"][2] = True  # episode 0 ends by termination at step 2
    arrays["timeouts"][5] = True  # episode 1 ends by time limit at step 5
    data = load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper").transitions
    kept = [0, 1, 2, 3, 4, 6]  # 5 is a time-out step, 7 the last row
    np.testing.assert_array_equal(data.observations, arrays["observations"][kept])
    np.testing.assert_array_equal(data.next_observations, arrays["observations"][[k + 1 for k in kept]])
    np.testing.assert_array_equal(data.next_actions, arrays["actions"][[k + 1 for k in kept]])
    np.testing.assert_array_equal(data.actions, arrays["actions"][kept])
    np.testing.assert_array_equal(data.rewards, arrays["rewards"][kept])
    np.testing.assert_array_equal(data.dones, [0, 0, 1, 0, 0, 0])


def test_float64_files_become_float32(tmp_path):
    arrays = hopper_arrays(5, dtype=np.float64)
    data = load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper").transitions
    assert all(x.dtype == np.float32 for x in data)
    np.testing.assert_allclose(data.observations, arrays["observations"][:4].astype(np.float32))


def test_episode_returns_split_at_terminals_timeouts_and_end():
    arrays = hopper_arrays(6)
    arrays["rewards"] = np.arange(6, dtype=np.float32)
    arrays["terminals"][1] = True
    arrays["timeouts"][3] = True
    np.testing.assert_allclose(episode_returns(arrays), [0 + 1, 2 + 3, 4 + 5])


def test_d4rl_name_resolves_to_the_d4rl_cache_file(tmp_path, monkeypatch):
    assert d4rl_file_name("walker2d-medium-replay-v2") == "walker2d_medium_replay-v2.hdf5"
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    write_d4rl(tmp_path / "hopper_medium-v2.hdf5", **hopper_arrays(4))
    dataset = load_dataset("hopper-medium-v2")
    assert dataset.spec.name == "hopper" and dataset.transitions.size == 3


def test_missing_file_names_the_path_and_where_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    with pytest.raises(DatasetError, match="hopper_expert-v2.hdf5") as error:
        load_dataset("hopper-expert-v2")
    assert str(tmp_path) in str(error.value) and "offrl.collect" in str(error.value)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(dataset_path=str(tmp_path / "nope.hdf5"), env="hopper")


def test_unknown_dataset_name():
    with pytest.raises(ValueError, match="unknown dataset name 'hopper-mediocre-v2'"):
        load_dataset("hopper-mediocre-v2")
    with pytest.raises(ValueError, match="unknown dataset name"):
        load_dataset("ant-medium-v2")


def test_missing_keys(tmp_path):
    arrays = hopper_arrays(4)
    del arrays["timeouts"]
    with pytest.raises(DatasetError, match=r"missing keys \['timeouts'\]"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper")


def test_shapes_that_do_not_fit_the_environment(tmp_path):
    path = write_d4rl(tmp_path / "f.hdf5", **hopper_arrays(4))
    with pytest.raises(DatasetError, match=r"'observations' has shape \(4, 11\), but Walker2d-v4 needs \(4, 17\)"):
        load_dataset(dataset_path=path, env="walker2d")
    arrays = hopper_arrays(4)
    arrays["rewards"] = arrays["rewards"][:3]
    with pytest.raises(DatasetError, match="'rewards' has 3 rows"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "g.hdf5", **arrays), env="hopper")


@pytest.mark.parametrize("key,bad", [("observations", np.nan), ("rewards", np.inf), ("actions", -np.inf)])
def test_nan_and_inf_values(tmp_path, key, bad):
    arrays = hopper_arrays(6)
    arrays[key][3] = bad
    with pytest.raises(DatasetError, match=rf"f.hdf5: '{key}' holds \d+ NaN or inf values \(first at row 3\)"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper")


@pytest.mark.parametrize("key,dtype,bad", [("terminals", np.float32, np.nan), ("terminals", np.float32, 0.5),
                                           ("timeouts", np.float64, np.nan), ("timeouts", np.int64, 2)])
def test_terminals_and_timeouts_must_be_zero_or_one(tmp_path, key, dtype, bad):
    arrays = hopper_arrays(6)
    arrays[key] = arrays[key].astype(dtype)
    arrays[key][4] = bad
    with pytest.raises(DatasetError, match=rf"f.hdf5: '{key}' must hold only 0/1 .* 1 values are not "
                                           rf"\(first at row 4"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper")
    arrays[key][4] = 1  # 0/1 in any numeric type is fine
    assert load_dataset(dataset_path=write_d4rl(tmp_path / "g.hdf5", **arrays), env="hopper").transitions.size


def test_empty_file_and_not_hdf5(tmp_path):
    arrays = {k: v[:0] for k, v in hopper_arrays(3).items()}
    with pytest.raises(DatasetError, match="empty"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper")
    (tmp_path / "text.hdf5").write_text("hello")
    with pytest.raises(DatasetError, match="not a readable hdf5 file"):
        load_dataset(dataset_path=str(tmp_path / "text.hdf5"), env="hopper")


def test_only_timeouts_leaves_nothing(tmp_path):
    arrays = hopper_arrays(3)
    arrays["timeouts"][:] = True
    with pytest.raises(DatasetError, match="no transitions left"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **arrays), env="hopper")


def test_environment_comes_from_metadata_or_must_be_given(tmp_path, hopper_random_file):
    assert load_dataset(dataset_path=hopper_random_file).spec.name == "hopper"
    with pytest.raises(DatasetError, match="cannot tell the environment"):
        load_dataset(dataset_path=write_d4rl(tmp_path / "f.hdf5", **hopper_arrays(4)))


def test_a_dataset_name_or_file_of_another_environment_is_refused(tmp_path):
    path = write_d4rl(tmp_path / "f.hdf5", **hopper_arrays(4))
    with pytest.raises(DatasetError, match="'halfcheetah-medium-v2' is a halfcheetah dataset but env is 'hopper'"):
        load_dataset(dataset="halfcheetah-medium-v2", dataset_path=path, env="hopper")
    with h5py.File(path, "a") as f:
        f["metadata/env"] = "Walker2d-v4"
    with pytest.raises(DatasetError, match="made in Walker2d-v4, but this run is for hopper"):
        load_dataset(dataset_path=path, env="hopper")
    with h5py.File(path, "a") as f:
        del f["metadata/env"]
        f["metadata/env"] = "Hopper-v4"
    assert load_dataset(dataset="hopper-medium-v2", dataset_path=path, env="hopper").spec.name == "hopper"
    assert load_dataset(dataset="my own label", dataset_path=path, env="hopper").spec.name == "hopper"


def write_minari(folder, episodes, env_id="Hopper-v5"):
    """A Minari dataset folder in Minari 0.5's layout."""
    (folder / "data").mkdir(parents=True)
    with h5py.File(folder / "data" / "main_data.hdf5", "w") as f:
        for i, ep in enumerate(episodes):
            group = f.create_group(f"episode_{i}")
            for key, value in ep.items():
                group.create_dataset(key, data=value)
    spec = json.dumps({"id": env_id, "max_episode_steps": 1000})
    (folder / "data" / "metadata.json").write_text(json.dumps({"env_spec": spec, "total_episodes": len(episodes)}))


def test_minari_folder_gives_the_same_transitions_as_d4rl_layout(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((8, 11)).astype(np.float32)  # episode A: 3 steps, terminated; B: 3 steps, truncated
    act = rng.uniform(-1, 1, (6, 3)).astype(np.float32)
    rew = rng.standard_normal(6).astype(np.float32)
    episodes = [
        {"observations": obs[:4], "actions": act[:3], "rewards": rew[:3],
         "terminations": [False, False, True], "truncations": [False, False, False]},
        {"observations": obs[4:], "actions": act[3:], "rewards": rew[3:],
         "terminations": [False, False, False], "truncations": [False, False, True]},
    ]
    write_minari(tmp_path / "mujoco" / "hopper" / "tiny-v0", episodes)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = load_dataset("minari:mujoco/hopper/tiny-v0")
    data = dataset.transitions
    assert dataset.spec.name == "hopper"
    # Episode A keeps all 3 steps (the last is terminal, with its true final observation); B drops its
    # truncated last step, whose next action is unknown, as D4RL drops time-out steps.
    np.testing.assert_array_equal(data.observations, obs[[0, 1, 2, 4, 5]])
    np.testing.assert_array_equal(data.next_observations, obs[[1, 2, 3, 5, 6]])
    np.testing.assert_array_equal(data.actions, act[[0, 1, 2, 3, 4]])
    np.testing.assert_array_equal(data.next_actions[[0, 1, 3, 4]], act[[1, 2, 4, 5]])
    np.testing.assert_array_equal(data.dones, [0, 0, 1, 0, 0])
    np.testing.assert_allclose(dataset.episode_returns, [rew[:3].sum(), rew[3:].sum()], rtol=1e-6)
    assert load_dataset(dataset_path=str(tmp_path / "mujoco" / "hopper" / "tiny-v0")).transitions.size == 5


def test_missing_minari_dataset_is_not_downloaded(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(DatasetError, match="nothing is downloaded"):
        load_dataset("minari:mujoco/hopper/medium-v0")


def test_state_normalizer_round_trip():
    obs = np.random.default_rng(0).normal(3.0, 2.0, (1000, 4)).astype(np.float32)
    norm = StateNormalizer.fit(obs)
    z = norm(obs)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), obs.std(0) / (obs.std(0) + 1e-3), rtol=1e-5)


def test_qlearning_on_collector_output(hopper_random_file):
    with h5py.File(hopper_random_file) as f:
        raw = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts",
                                      "next_observations")}
        assert f["infos/qpos"].shape == (3000, 6) and f["infos/qvel"].shape == (3000, 6)
    data = qlearning_transitions(raw)
    assert raw["terminals"].sum() > 10  # random hopper falls often
    assert raw["timeouts"][-1] or raw["terminals"][-1]  # the cut last episode is marked
    # Non-terminal transitions: obs[i+1] is the true next state the environment returned.
    keep = np.flatnonzero(~raw["timeouts"][:-1])
    alive = ~raw["terminals"][keep]
    np.testing.assert_allclose(data.next_observations[alive], raw["next_observations"][keep][alive])
