# D4RL hopper-random-v2. Shared fields first, then one section per algorithm.
dataset: hopper-random-v2

# ReBRAC (algorithms/rebrac.py): beta1 / beta2 as published for this dataset (ReBRAC paper, CORL configs).
rebrac:
  actor_bc_coef: 0.001
  critic_bc_coef: 0.01
