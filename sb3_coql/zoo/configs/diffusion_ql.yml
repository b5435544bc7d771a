# Diffusion-QL (Wang et al. 2022). Class defaults: its locomotion settings (eta 1, T 5, VP schedule, EMA 0.995, the
# critic's Adam at a fixed 3e-4, raw observations). Per-dataset values: the `hyperparameters` table of its code
# (github.com/Zhendong-Wang/Diffusion-Policies-for-Offline-RL, main.py:17-38): lr (the actor's only: the critic keeps
# 3e-4, agents/ql_diffusion.py:87), eta, max_q_backup (False on every dataset here), reward_tune (reward_normalization),
# the gradient-norm clip `gn` (max_grad_norm) and num_epochs x 1000 gradient steps (main.py:80, 184).
# `top_k` and `eval_freq` (which evaluation it reports, every 50 epochs) are the evaluation protocol, not
# hyperparameters: benchmarks/d4rl_table.py records the final and the best evaluation.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Same budget, learning rate (for every network) and observation normalisation as CoQL's entry, so the comparison
  # differs only in the policy update.
  learning_rate: 0.001
  critic_learning_rate: 0.001
  normalize_observations: true

# Version 1 of the env (a goal disc with half a step of slack; the navigation/*-v2 datasets): the same settings.
sb3_coql/Navigation-v1:
  <<: *navigation
  dataset: navigation/noisy-v2

sb3_coql/Bandit-v0:
  # Same budget and learning rate as CoQL's bandit entry; T stays 5 (the update differentiates through the chain).
  n_timesteps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  critic_learning_rate: 0.001
  normalize_observations: true

# Locomotion (main.py:18-26): lr 3e-4, eta 1, reward_tune 'no', 2000 epochs; the entry is medium-expert's gn,
# per_dataset has the others.
Hopper-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/hopper/medium-expert-v0
  learning_rate: 0.0003
  eta: 1.0
  max_grad_norm: 5.0

HalfCheetah-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/halfcheetah/medium-expert-v0
  learning_rate: 0.0003
  eta: 1.0
  max_grad_norm: 7.0

Walker2d-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/walker2d/medium-expert-v0
  learning_rate: 0.0003
  eta: 1.0
  max_grad_norm: 5.0

# pen-human-v1 (main.py:33): actor lr 3e-5 (the critic stays at 3e-4), eta 0.15, reward_tune 'normalize' (rewards
# standardised, utils/data_sampler.py:25-26), gn 7, 1000 epochs.
AdroitHandPen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/pen/human-v2
  learning_rate: 0.00003
  eta: 0.15
  reward_normalization: standardize
  max_grad_norm: 7.0

# kitchen-mixed-v0 (main.py:37): lr 3e-4, eta 0.005, reward_tune 'no', gn 10, 1000 epochs.
FrankaKitchen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/kitchen/mixed-v2
  learning_rate: 0.0003
  eta: 0.005
  max_grad_norm: 10.0

# Where Diffusion-QL's table differs between datasets of one env (load_hyperparameters(..., dataset=...) and
# `python -m sb3_coql.zoo train --dataset ...` apply these over the env's entry). sb3coql/* are the D4RL-style
# datasets sb3-coql builds locally (python -m sb3_coql.datasets); their medium-expert takes the entry as it is.
per_dataset:
  sb3_coql/Navigation-v0:
    # eta from the eta sweep (benchmarks/navigation_tables.py --table eta-sweep, seed 0, 10k steps, final success
    # with the stochastic selection, return breaking ties; benchmarks/results/navigation/eta-sweep.md). On nav-opt,
    # one action per state, eta 1 crashes (0.00 / -106.0: the Q term drives the actor off the data, where Q is
    # extrapolation) and eta 0.05 reaches 0.98 / -27.7 (0.2: 0.98 / -29.7). nav-noisy, nav-slow and nav-slow-noisy
    # keep the class default 1, the best of 1, 0.2 and 0.05 there (1.00 / -30.0, 1.00 / -54.1, 0.48 / -106.8).
    navigation/opt-v1: {eta: 0.05}
  # The eta sweep's values, kept for the same datasets recorded in version 1 of the env.
  sb3_coql/Navigation-v1:
    navigation/opt-v2: {eta: 0.05}
  Hopper-v5:
    # hopper-medium-v2 gn 9, hopper-medium-replay-v2 gn 4 (main.py:19, 22).
    mujoco/hopper/medium-v0: &hopper_medium {max_grad_norm: 9.0}
    sb3coql/hopper/medium-v0: *hopper_medium
    sb3coql/hopper/medium-replay-v0: {max_grad_norm: 4.0}
  HalfCheetah-v5:
    # halfcheetah-medium-v2 gn 9, halfcheetah-medium-replay-v2 gn 2 (main.py:18, 21).
    mujoco/halfcheetah/medium-v0: &halfcheetah_medium {max_grad_norm: 9.0}
    sb3coql/halfcheetah/medium-v0: *halfcheetah_medium
    sb3coql/halfcheetah/medium-replay-v0: {max_grad_norm: 2.0}
  Walker2d-v5:
    # walker2d-medium-v2 gn 1, walker2d-medium-replay-v2 gn 4 (main.py:20, 23).
    mujoco/walker2d/medium-v0: &walker2d_medium {max_grad_norm: 1.0}
    sb3coql/walker2d/medium-v0: *walker2d_medium
    sb3coql/walker2d/medium-replay-v0: {max_grad_norm: 4.0}
  AdroitHandPen-v1:
    # pen-cloned-v1 (main.py:34): eta 0.1, gn 8; lr 3e-5 and the standardised rewards as pen-human.
    D4RL/pen/cloned-v2: {eta: 0.1, max_grad_norm: 8.0}
  FrankaKitchen-v1:
    # kitchen-complete-v0 (main.py:35): gn 9, 250 epochs; kitchen-partial-v0 (main.py:36) has mixed's values.
    D4RL/kitchen/complete-v2: {n_timesteps: 250000, max_grad_norm: 9.0}
