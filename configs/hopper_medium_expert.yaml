# D4RL hopper-medium-expert-v2. Shared fields first, then one section per algorithm.
dataset: hopper-medium-expert-v2

# ReBRAC (algorithms/rebrac.py): beta1 / beta2 as published for this dataset (ReBRAC paper, CORL configs).
rebrac:
  actor_bc_coef: 0.1
  critic_bc_coef: 0.01
