# A CPU-sized MoReBRAC ablation on a 100k-step hopper dataset made by the collector (see README.md here):
# the demo's shrunk world model and schedule, hopper-medium's ReBRAC betas. Not a benchmark setting.
dataset_path: data/hopper_medium_100k.hdf5
env: hopper
num_epochs: 16
updates_per_epoch: 500
eval_every: 4
eval_episodes: 5
wandb_mode: disabled

rebrac:
  batch_size: 256
  actor_bc_coef: 0.01  # hopper-medium's published betas
  critic_bc_coef: 0.001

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
  rollout_length: 5
  synthetic_capacity: 50000
  salient_capacity: 5000
  calibration_windows: 2000
  E_t: q0.95
  E_max: q0.99
  S_t: q0.95
  D_t: q0.95
  l_p: q0.5
  K_pen: 1.0
