# The README's demo: a small random-policy hopper dataset made by `python -m offrl.collect` (see the Makefile),
# a small world model trained on it, and a short MoReBRAC run (ReBRAC reads the same file), all in a few
# minutes on 2 CPU cores. Not a benchmark setting: networks and schedules are shrunk to fit.
dataset_path: data/hopper_random_demo.hdf5
env: hopper
run_name: demo
num_epochs: 16
updates_per_epoch: 500
eval_every: 4
eval_episodes: 5
wandb_mode: offline

rebrac:
  batch_size: 256
  hidden_dim: 128  # half the default width: a single seed trains beside a copy of itself (offrl/seeds.py)
  actor_bc_coef: 0.001  # CORL's hopper-random betas (configs/offline/rebrac/hopper/random_v2.yaml)
  critic_bc_coef: 0.01

world_model:  # no datasets listed: trained on the run's own dataset
  lstm_layers: 2
  lstm_hidden: 64
  gru_hidden: 128
  horizon: 3
  batch_size: 128
  max_epochs: 4
  steps_per_epoch: 100
  vae_hidden: 128
  vae_steps: 1000
  cache_dir: data/world_models

morebrac:
  warmup_updates: 2000
  synth_every: 250
  rollouts: 256
  synthetic_capacity: 50000
  salient_capacity: 5000
  calibration_windows: 2000

more:  # MORE (algorithms/more.py) on the same demo: its synthesis cadence fits the 500-update epochs too
  synth_every: 250
  rollouts: 256
  synthetic_capacity: 50000
  calibration_windows: 2000
