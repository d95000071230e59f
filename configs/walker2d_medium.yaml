# D4RL walker2d-medium-v2. Shared fields first, then one section per algorithm.
dataset: walker2d-medium-v2

# ReBRAC (algorithms/rebrac.py): beta1 / beta2 of CORL's configs/offline/rebrac/walker2d/medium_v2.yaml.
# Its other training settings are ReBRACConfig's defaults, equal to the file's (tests/test_corl_settings.py).
rebrac:
  actor_bc_coef: 0.05
  critic_bc_coef: 0.1

# World model (world_model/train.py): trained once per environment on these datasets and cached; every
# walker2d config lists the same ones, so they share it. Sizes and training settings: WorldModelConfig.
world_model:
  datasets: [walker2d-random-v2, walker2d-medium-v2, walker2d-expert-v2]

# MoReBRAC (algorithms/morebrac.py): ReBRAC's betas above; synthesis and vetting are MoReBRACParams' defaults
# (its thresholds are quantiles of each statistic on this dataset, such as "q0.95"), so there is no section.

# TD3+BC (algorithms/td3_bc.py), and MORE's actor-critic (algorithms/more.py): TD3BCParams' defaults, which
# are what CORL's configs/offline/td3_bc/walker2d/medium_v2.yaml sets (all 18 files agree). MORE's own part is
# MOREParams' defaults.
# IQL (algorithms/iql.py): CORL's configs/offline/iql/walker2d/medium_v2.yaml; IQLParams' defaults are the
# values CORL sets on most datasets, and this section holds only where the file differs from them.
iql: {}

# SAC-RND (algorithms/sac_rnd.py): beta of configs/sac_rnd/walker2d/medium_v2.yaml on tinkoff-ai/CORL's branch
# howuhh/sac-rnd (the authors' runs); its other training settings are SACRNDConfig's defaults, equal to the file's.
sac_rnd:
  actor_beta: 8.0
  critic_beta: 8.0
