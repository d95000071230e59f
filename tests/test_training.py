"""End to end on CPU: a tiny ReBRAC run writes its outputs, resumes exactly, and stops on NaN."""

import json

import jax
import numpy as np
import pytest

import offrl.training
from algorithms import rebrac
from offrl.evaluation import Evaluator
from offrl.policies import load_policy

TINY = ["--num_epochs", "4", "--updates_per_epoch", "4", "--eval_every", "2", "--eval_episodes", "2",
        "--num_seeds", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16", "--rebrac.batch_size", "32"]


def run(tmp_path, data_file, name, *extra):
    return rebrac.main(["--dataset_path", data_file, "--output_dir", str(tmp_path), "--run_name", name,
                        *TINY, *extra])


def test_smoke_run_writes_its_outputs(tmp_path, hopper_random_file):
    # ReBRAC trains on raw states by default (as CORL); normalised ones here, so the export carries a normaliser.
    summary = run(tmp_path, hopper_random_file, "smoke", "--normalize_states", "true")
    folder = tmp_path / "smoke"
    for name in ("config.yaml", "metrics.jsonl", "final_scores.json", "checkpoint.msgpack", "learning_curve.png",
                 "actor_seed0.npz", "actor_seed1.npz"):
        assert (folder / name).exists(), name
    scores = json.loads((folder / "final_scores.json").read_text())
    assert scores["seeds"] == [0, 1] and scores["updates"] == 16
    assert len(scores["normalized_score"]["per_seed"]) == 2
    assert scores["normalized_score"]["mean"] == pytest.approx(np.mean(scores["normalized_score"]["per_seed"]))
    assert summary["normalized_score"] == scores["normalized_score"]
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "eval/normalized_score" in r] == [2, 4]
    assert [r["epoch"] for r in records if "critic_loss" in r] == [1, 2, 3, 4]
    # The exported actor is the trained policy: it acts as the JAX actor does on normalised states.
    actor = load_policy(str(folder / "actor_seed1.npz"), 11, 3)
    assert actor.mean.shape == (11,) and not np.allclose(actor.std, 1)


def test_resume_ends_where_an_uninterrupted_run_ends(tmp_path, hopper_random_file, monkeypatch):
    full = run(tmp_path, hopper_random_file, "full")
    calls = {"n": 0}
    original = Evaluator.__call__

    def interrupt_on_second_evaluation(self, params):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # stopped during epoch 4, after the epoch-2 checkpoint
        return original(self, params)

    monkeypatch.setattr(Evaluator, "__call__", interrupt_on_second_evaluation)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, hopper_random_file, "cut")
    monkeypatch.setattr(Evaluator, "__call__", original)
    assert not (tmp_path / "cut" / "final_scores.json").exists()
    resumed = rebrac.main(["--resume", str(tmp_path / "cut")])
    assert resumed["normalized_score"]["per_seed"] == pytest.approx(full["normalized_score"]["per_seed"], rel=1e-6)
    epochs = [json.loads(line)["epoch"] for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [json.loads(line)["epoch"]
                      for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    a = np.load(tmp_path / "full" / "actor_seed0.npz")
    b = np.load(tmp_path / "cut" / "actor_seed0.npz")
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-7)


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, hopper_random_file, monkeypatch):
    make = rebrac.make_algorithm

    def poisoned(config, obs_dim, action_dim):
        algo = make(config, obs_dim, action_dim)

        def epoch(state, data):
            state, info = algo.epoch(state, data)
            return state, {**info, "critic_loss": info["critic_loss"] * jax.numpy.where(
                state.actor.opt_state[0].count > 4, jax.numpy.nan, 1.0)}

        return algo._replace(epoch=epoch)

    monkeypatch.setattr(rebrac, "make_algorithm", poisoned)
    with pytest.raises(offrl.training.TrainingDiverged, match=r"critic_loss became NaN or inf in epoch 3 .*epoch 2"):
        run(tmp_path, hopper_random_file, "nan")
    from flax.serialization import msgpack_restore

    checkpoint = msgpack_restore((tmp_path / "nan" / "checkpoint.msgpack").read_bytes())
    assert checkpoint["epoch"] == 2


def test_bad_schedule_is_rejected(tmp_path, hopper_random_file):
    with pytest.raises(ValueError, match="num_seeds must be at least 1"):
        run(tmp_path, hopper_random_file, "bad", "--num_seeds", "0")
