# The README's demo: a small random-policy hopper dataset made by `python -m offrl.collect` (see the Makefile)
# and a short ReBRAC run that fits in a few minutes on 2 CPU cores. Not a benchmark setting.
dataset_path: data/hopper_random_demo.hdf5
env: hopper
run_name: demo
num_epochs: 20
updates_per_epoch: 500
eval_every: 4
eval_episodes: 5
wandb_mode: offline

rebrac:
  batch_size: 256
  actor_bc_coef: 0.001  # hopper-random's published betas
  critic_bc_coef: 0.01
