"""MORE: MoReBRAC's loop with an LSTM-only simulator, no MC dropout, no PRB, no warm-up, 1:1 batches, TD3+BC."""

import json

from algorithms import more
from algorithms.morebrac import batch_counts, vetting_switches

WM = ["--world_model.history", "3", "--world_model.lstm_layers", "2", "--world_model.lstm_hidden", "16",
      "--world_model.gru_hidden", "16", "--world_model.horizon", "2", "--world_model.batch_size", "64",
      "--world_model.max_epochs", "1", "--world_model.steps_per_epoch", "20", "--world_model.vae_hidden", "32",
      "--world_model.vae_steps", "50", "--world_model.val_windows", "256"]
RUN = ["--num_epochs", "2", "--updates_per_epoch", "8", "--eval_every", "1", "--eval_episodes", "1",
       "--num_seeds", "2", "--wandb_mode", "disabled", "--td3_bc.hidden_dim", "16", "--td3_bc.batch_size", "32",
       "--td3_bc.num_layers", "1",  # one hidden layer: a smaller program to compile; the run needs no depth
       "--more.synth_every", "4", "--more.rollouts", "16", "--more.synthetic_capacity", "256",
       "--more.calibration_windows", "256"]


def test_more_defaults_are_mores_parts():
    p = more.MOREParams()
    assert batch_counts(p, 256) == (128, 128, 0)
    switches = vetting_switches(p)
    assert switches.vae and switches.sensitivity and switches.reward_penalty and not switches.mc_dropout
    config = more.load_config(more.MOREConfig, ("td3_bc", "more", "world_model"), [])
    assert not more.world_model_config(config).refinement and config.world_model.refinement


def test_more_end_to_end(hopper_random_file, tmp_path):
    summary = more.main(["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "m",
                         *RUN, *WM, "--world_model.cache_dir", str(tmp_path / "wm")])
    folder = tmp_path / "m"
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in records if "critic_loss" in r]
    assert len(epochs) == 2 and "synth/acceptance_rate" in epochs[0]  # synthetic data from the first epoch
    for r in epochs:
        assert r["synth/mc_dropout_pass_rate"] == [1.0, 1.0]  # the MC-dropout filter is off
        assert r["synth/salient_fill"] == [0.0, 0.0]  # no prioritised part
    extra = json.loads((folder / "extra.json").read_text())
    spec = json.loads((tmp_path / "wm" / extra["world_model"]["folder"].split("/")[-1] / "spec.json").read_text())
    assert spec["dynamics"]["refinement"] is False
    assert (folder / "config.yaml").read_text().count("td3_bc:") == 1
    assert len(summary["normalized_score"]["per_seed"]) == 2
