"""End to end on CPU: a tiny ReBRAC run writes its outputs, resumes exactly, and stops on NaN."""

import json

import jax
import numpy as np
import pytest

import offrl.training
from algorithms import rebrac
from offrl.policies import load_policy
from offrl.run_dir import read_checkpoint
from tests.reference import interrupt_at_evaluation, nan_after_actor_steps

TINY = ["--num_epochs", "4", "--updates_per_epoch", "4", "--eval_every", "2", "--eval_episodes", "2",
        "--num_seeds", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16", "--rebrac.num_layers", "1",
        "--rebrac.batch_size", "32"]  # one hidden layer: smaller programs, compiled faster; no test here needs depth


def run(tmp_path, data_file, name, *extra):
    return rebrac.main(["--dataset_path", data_file, "--output_dir", str(tmp_path), "--run_name", name,
                        *TINY, *extra])


@pytest.fixture(scope="module")
def full(tmp_path_factory, hopper_random_file):
    """An uninterrupted TINY run (seeds 0 and 1, the defaults), shared by the tests that compare other runs with it
    and only read its folder: its summary and its folder."""
    out = tmp_path_factory.mktemp("full")
    return run(out, hopper_random_file, "full"), out / "full"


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


def test_resume_ends_where_an_uninterrupted_run_ends(tmp_path, hopper_random_file, monkeypatch, full):
    full, full_folder = full
    restore_evaluator = interrupt_at_evaluation(monkeypatch, 2)  # stopped during epoch 4, after the epoch-2 checkpoint
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, hopper_random_file, "cut")
    restore_evaluator()
    assert not (tmp_path / "cut" / "final_scores.json").exists()
    resumed = rebrac.main(["--resume", str(tmp_path / "cut")])
    assert resumed["normalized_score"]["per_seed"] == pytest.approx(full["normalized_score"]["per_seed"], rel=1e-6)
    epochs = [json.loads(line)["epoch"] for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert epochs == [json.loads(line)["epoch"] for line in (full_folder / "metrics.jsonl").read_text().splitlines()]
    a = np.load(full_folder / "actor_seed0.npz")
    b = np.load(tmp_path / "cut" / "actor_seed0.npz")
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-7)


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, hopper_random_file, monkeypatch):
    monkeypatch.setattr(rebrac, "make_algorithm", nan_after_actor_steps(rebrac.make_algorithm, 4))  # epoch 3
    with pytest.raises(offrl.training.TrainingDiverged, match=r"critic_loss became NaN or inf in epoch 3 .*epoch 2"):
        run(tmp_path, hopper_random_file, "nan")
    checkpoint = read_checkpoint(tmp_path / "nan" / "checkpoint.msgpack")
    assert checkpoint["epoch"] == 2


def test_bad_schedule_is_rejected(tmp_path, hopper_random_file):
    with pytest.raises(ValueError, match="num_seeds must be at least 1"):
        run(tmp_path, hopper_random_file, "bad", "--num_seeds", "0")
    with pytest.raises(ValueError, match="time_limit_minutes must be 0"):
        run(tmp_path, hopper_random_file, "bad", "--time_limit_minutes", "-1")


class MinuteClock:
    """A fake `offrl.training.clock` on which a minute passes between reads: `train` reads it once when it starts
    and once at the end of every epoch, so epoch e of a process ends e minutes after that process's start."""

    def __init__(self):
        self.now = -60.0

    def __call__(self) -> float:
        self.now += 60.0
        return self.now


def test_time_limit_stops_the_run_and_resume_continues_it(tmp_path, hopper_random_file, monkeypatch, capsys):
    """A 2.5-minute limit stops a 6-epoch run at the end of epoch 3 (inside a 4-epoch warm-up, off the
    evaluation schedule): it evaluates, checkpoints and writes its outputs at 12 of 24 updates; the tables count it
    at 12 and refuse to pool it with the full-length run; `--resume` (its limit counted from the resume: epochs 4 to
    6 end 1 to 3 minutes after it, the last one allowed to finish) ends where the uninterrupted run ends."""
    from experiments.results import TableError, find_runs, group_cells
    from experiments.tables import main_table

    make = rebrac.make_algorithm

    def with_warmup(config, obs_dim, action_dim):  # a warm-up epoch, as SAC-RND's and MoReBRAC's, told apart
        algo = make(config, obs_dim, action_dim)

        def warmup_epoch(state, data):
            state, info = algo.epoch(state, data)
            return state, {**info, "warmup": jax.numpy.ones(())}

        return algo._replace(warmup_epoch=warmup_epoch, warmup_epochs=4)

    monkeypatch.setattr(rebrac, "make_algorithm", with_warmup)
    full = run(tmp_path, hopper_random_file, "full", "--num_epochs", "6")
    clock = MinuteClock()
    monkeypatch.setattr(offrl.training, "clock", clock)
    cut = run(tmp_path, hopper_random_file, "cut", "--num_epochs", "6", "--time_limit_minutes", "2.5")
    folder = tmp_path / "cut"
    assert "time limit of 2.5 min reached after epoch 3 of 6" in capsys.readouterr().out
    scores = json.loads((folder / "final_scores.json").read_text())
    assert {k: scores[k] for k in ("epoch", "updates", "configured_epochs", "configured_updates",
                                   "stopped_at_time_limit")} == {
        "epoch": 3, "updates": 12, "configured_epochs": 6, "configured_updates": 24, "stopped_at_time_limit": True}
    assert cut["updates"] == 12 and cut["stopped_at_time_limit"]
    full_scores = json.loads((tmp_path / "full" / "final_scores.json").read_text())
    assert full_scores["updates"] == 24 and full_scores["stopped_at_time_limit"] is False
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "critic_loss" in r] == [1, 2, 3]
    assert [r["epoch"] for r in records if "eval/normalized_score" in r] == [2, 3]  # epoch 3 evaluated once
    assert read_checkpoint(folder / "checkpoint.msgpack")["epoch"] == 3
    for name in ("actor_seed0.npz", "actor_seed1.npz", "learning_curve.png"):
        assert (folder / name).exists(), name

    # The tables: the reached count, named as a time-limited stop, and never in a cell with the full-length run.
    with pytest.raises(TableError, match="different update counts.*24 updates configured, final evaluation at 12"):
        group_cells(find_runs([tmp_path]))
    (cell,) = group_cells(find_runs([folder])).values()
    assert cell.updates == 12 and cell.stopped_at_time_limit
    assert "12 updates (stopped at the time limit; 24 configured)" in cell.describe()
    note = main_table({(cell.algorithm, cell.variant, cell.row): cell}).note
    assert "after 12 updates" in note and "Stopped at the time limit" in note

    resumed = rebrac.main(["--resume", str(folder)])
    assert resumed["updates"] == 24 and not resumed["stopped_at_time_limit"]
    assert resumed["normalized_score"]["per_seed"] == pytest.approx(full["normalized_score"]["per_seed"], rel=1e-6)
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "critic_loss" in r] == [1, 2, 3, 4, 5, 6]
    assert [r["epoch"] for r in records if "warmup" in r] == [1, 2, 3, 4]
    assert [r["epoch"] for r in records if "eval/normalized_score" in r] == [2, 3, 4, 6]
    a, b = np.load(tmp_path / "full" / "actor_seed0.npz"), np.load(folder / "actor_seed0.npz")
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-7)
    (cell,) = group_cells(find_runs([folder])).values()
    assert cell.updates == 24 and not cell.stopped_at_time_limit


def test_a_seed_trains_the_same_bits_alone_and_beside_others(tmp_path, hopper_random_file, full):
    """`--num_seeds 1 --seed 1` and seed 1 of `--num_seeds 5` are seed 1 of `--num_seeds 2 --seed 0`, bit for bit:
    actors and scores. (A lone seed used to run unbatched, and XLA rounds a batch of one differently; vmapped beside
    4 others, `--seed_loop off`, seed 1's actor differs in the last bits here.) The pair is the shared uninterrupted
    run: TINY's defaults are `--num_seeds 2 --seed 0`."""
    pair, pair_folder = full
    alone = run(tmp_path, hopper_random_file, "alone", "--num_seeds", "1", "--seed", "1")
    five = run(tmp_path, hopper_random_file, "five", "--num_seeds", "5")
    assert alone["seeds"] == [1]
    a = np.load(pair_folder / "actor_seed1.npz")
    for other in ("alone", "five"):
        b = np.load(tmp_path / other / "actor_seed1.npz")
        assert sorted(a) == sorted(b)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{other} {key}")
    assert alone["normalized_score"]["per_seed"] == pair["normalized_score"]["per_seed"][1:]
    assert five["normalized_score"]["per_seed"][:2] == pair["normalized_score"]["per_seed"]
