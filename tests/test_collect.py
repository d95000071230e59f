import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from offrl.collect import collect, main, rollout_mjx
from offrl.networks import DeterministicActor, export_actor
from offrl.policies import SAC_KEYS, TanhGaussianPolicy, load_policy


def sac_npz(path, obs_dim=11, act_dim=3, seed=0):
    rng = np.random.default_rng(seed)
    shapes = {"latent_pi_0_weight": (256, obs_dim), "latent_pi_0_bias": (256,), "latent_pi_2_weight": (256, 256),
              "latent_pi_2_bias": (256,), "mu_weight": (act_dim, 256), "mu_bias": (act_dim,),
              "log_std_weight": (act_dim, 256), "log_std_bias": (act_dim,)}
    weights = {k: (0.1 * rng.standard_normal(s)).astype(np.float32) for k, s in shapes.items()}
    np.savez(path, **weights)
    return str(path), weights


def test_collector_writes_a_d4rl_file(tmp_path, capsys):
    out = tmp_path / "d.hdf5"
    main(["--env", "hopper", "--policy", "random", "--steps", "500", "--out", str(out), "--workers", "2"])
    assert "500 steps" in capsys.readouterr().out
    with h5py.File(out) as f:
        for key, shape in [("observations", (500, 11)), ("actions", (500, 3)), ("rewards", (500,)),
                           ("terminals", (500,)), ("timeouts", (500,)), ("next_observations", (500, 11)),
                           ("infos/qpos", (500, 6)), ("infos/qvel", (500, 6))]:
            assert f[key].shape == shape, key
        assert f["metadata/env"][()].decode() == "Hopper-v4"
        actions, ends = f["actions"][()], f["terminals"][()] | f["timeouts"][()]
        obs, next_obs = f["observations"][()], f["next_observations"][()]
    assert np.abs(actions).max() <= 1 and actions.std() > 0.5  # uniform in [-1, 1]
    # Each worker's share (250 steps) ends its last episode with a time-out.
    assert ends[249]
    assert ends[-1]
    # Within an episode, the next observation is the following row's observation.
    inside = np.flatnonzero(~ends[:-1])
    np.testing.assert_allclose(next_obs[inside], obs[inside + 1])


def test_collection_is_reproducible(tmp_path):
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    collect("walker2d", "random", 300, str(a), seed=3)
    collect("walker2d", "random", 300, str(b), seed=3)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        np.testing.assert_array_equal(fa["observations"][()], fb["observations"][()])


def test_collecting_again_with_the_same_command_and_seed_gives_the_same_file(tmp_path):
    """Two collections into two paths, of a random-policy hopper file and of an exported actor's with action noise,
    are byte-identical files (hdf5 holds no creation times: the collector writes with track_times=False), so also
    their arrays; another seed is other data. A collected dataset can be made again instead of copied."""
    actor = DeterministicActor(3, (16, 16))
    export_actor(actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 11))), np.zeros(11, np.float32),
                 np.ones(11, np.float32), tmp_path / "actor.npz")
    for policy, noise in (("random", 0.0), (str(tmp_path / "actor.npz"), 0.1)):
        a, b, c = (tmp_path / name / "hopper.hdf5" for name in ("a", "b", "c"))
        collect("hopper", policy, 2000, str(a), noise=noise, seed=5)
        collect("hopper", policy, 2000, str(b), noise=noise, seed=5)
        collect("hopper", policy, 2000, str(c), noise=noise, seed=6)
        assert a.read_bytes() == b.read_bytes(), policy
        with h5py.File(a) as fa, h5py.File(b) as fb, h5py.File(c) as fc:
            keys = ["observations", "actions", "rewards", "terminals", "timeouts", "next_observations",
                    "infos/qpos", "infos/qvel", *(f"metadata/{k}" for k in ("env", "policy", "noise", "seed",
                                                                             "workers"))]
            for key in keys:
                np.testing.assert_array_equal(fa[key][()], fb[key][()], err_msg=key)
            assert not np.array_equal(fa["observations"][()], fc["observations"][()])


def test_sac_npz_policy_follows_the_documented_format(tmp_path):
    path, w = sac_npz(tmp_path / "p.npz")
    policy = load_policy(path, 11, 3)
    obs = np.random.default_rng(1).standard_normal(11)
    h = np.maximum(w["latent_pi_0_weight"] @ obs + w["latent_pi_0_bias"], 0)
    h = np.maximum(w["latent_pi_2_weight"] @ h + w["latent_pi_2_bias"], 0)
    det = TanhGaussianPolicy(w, deterministic=True)
    np.testing.assert_allclose(det(obs, None), np.tanh(w["mu_weight"] @ h + w["mu_bias"]), rtol=1e-5)
    rng = np.random.default_rng(0)
    samples = np.stack([policy(obs, rng) for _ in range(200)])
    assert samples.std(0).min() > 0  # stochastic by default: behaviour data has action spread
    with pytest.raises(ValueError, match="the environment has 17 and 6"):
        load_policy(path, 17, 6)


def test_policy_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="'random' or a path"):
        load_policy(str(tmp_path / "none.npz"), 11, 3)
    np.savez(tmp_path / "odd.npz", w=np.zeros(3))
    with pytest.raises(ValueError, match="neither a SAC policy"):
        load_policy(str(tmp_path / "odd.npz"), 11, 3)
    assert SAC_KEYS[0] == "latent_pi_0_weight"
    (tmp_path / "data.hdf5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(64))  # a dataset given as the policy
    np.save(tmp_path / "one.npy", np.zeros(3))
    for wrong in ("data.hdf5", "one.npy"):
        with pytest.raises(ValueError, match=f"{wrong}: not an .npz policy file; use 'random', a SAC .npz"):
            load_policy(str(tmp_path / wrong), 11, 3)


def test_project_actor_round_trip(tmp_path):
    actor = DeterministicActor(3, (16, 16))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 11)))
    params = jax.tree.map(lambda x: x * 20.0, params)
    mean, std = np.arange(11, dtype=np.float32) / 10, np.full(11, 2.0, np.float32)
    export_actor(params, mean, std, tmp_path / "actor.npz")
    policy = load_policy(str(tmp_path / "actor.npz"), 11, 3)
    obs = np.random.default_rng(2).standard_normal((11,)).astype(np.float32)
    expected = np.asarray(actor.apply(params, (obs - mean) / std))
    np.testing.assert_allclose(policy(obs, None), expected, rtol=1e-5, atol=1e-6)
    out = tmp_path / "d.hdf5"
    collect("hopper", str(tmp_path / "actor.npz"), 50, str(out), noise=0.1)
    with h5py.File(out) as f:
        assert f["metadata/noise"][()] == pytest.approx(0.1)


def test_the_command_refuses_to_overwrite_a_file_or_to_take_a_negative_noise(tmp_path):
    from offrl.config import ConfigError

    out = tmp_path / "kept.hdf5"
    out.write_bytes(b"someone's data")
    with pytest.raises(ConfigError, match="exists: add --overwrite"):
        main(["--env", "hopper", "--steps", "20", "--out", str(out)])
    assert out.read_bytes() == b"someone's data"
    main(["--env", "hopper", "--steps", "20", "--out", str(out), "--overwrite"])
    with h5py.File(out, "r") as f:
        assert f["rewards"].shape == (20,)
    with pytest.raises(ConfigError, match="--noise is the std"):
        main(["--env", "hopper", "--steps", "20", "--out", str(tmp_path / "other.hdf5"), "--noise", "-0.3"])


def test_mjx_collection_follows_d4rls_layout_and_repeats_byte_for_byte(tmp_path):
    """`--backend mjx`: the workers' environments in one program (halfcheetah: the quickest MJX task to compile).
    With a 12-step time limit episodes end inside each share: time-outs there and at each share's end, and the next
    observation is the following row's within an episode; a second collection of the same seed is the same file."""
    parts = rollout_mjx("halfcheetah", "random", [30, 29], 0.1, 0, episode_steps=12)
    for part, n in zip(parts, (30, 29)):
        assert part["observations"].shape == (n, 17) and part["qpos"].shape == (n, 9)
        np.testing.assert_array_equal(np.flatnonzero(part["timeouts"]), [11, 23, n - 1])
        inside = np.flatnonzero(~part["timeouts"][:-1])
        np.testing.assert_array_equal(part["next_observations"][inside], part["observations"][inside + 1])
        assert np.abs(part["actions"]).max() <= 1 and part["actions"].std() > 0.5
    a, b = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    for path in (a, b):  # shares of 30 and 29 again: the program compiled above (noise and limit are its arguments)
        collect("halfcheetah", "random", 59, str(path), noise=0.1, workers=2, seed=4, backend="mjx")
    assert a.read_bytes() == b.read_bytes()
    with h5py.File(a) as f:
        assert f["metadata/backend"][()].decode() == "mjx" and f["observations"].shape == (59, 17)
        assert f["timeouts"][29] and f["timeouts"][58] and not f["timeouts"][11] and not f["terminals"][()].any()
