# D4RL hopper-full-replay-v2. Shared fields first, then one section per algorithm.
dataset: hopper-full-replay-v2

# ReBRAC (algorithms/rebrac.py): beta1 / beta2 as published for this dataset (ReBRAC paper, CORL configs).
rebrac:
  actor_bc_coef: 0.01
  critic_bc_coef: 0.01
