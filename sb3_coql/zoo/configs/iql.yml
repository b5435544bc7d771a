# IQL (Kostrikov et al. 2022) with a Gaussian policy: the non-diffusion reference. Per-domain values from IQL's code
# (github.com/ikostrikov/implicit_q_learning, configs/*.py, which its README runs per domain): expectile tau, inverse
# temperature beta and actor dropout; lr 3e-4, batch 256, 1M gradient steps, the cosine decay of the actor's learning
# rate and raw observations (the class defaults) everywhere.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Same budget, learning rate and observation normalisation as CoQL's entry.
  learning_rate: 0.001
  normalize_observations: true

# Version 1 of the env (a goal disc with half a step of slack; the navigation/*-v2 datasets): the same settings.
sb3_coql/Navigation-v1:
  <<: *navigation
  dataset: navigation/noisy-v2

sb3_coql/Bandit-v0:
  # Same budget and learning rate as CoQL's bandit entry.
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  normalize_observations: true

# Locomotion (configs/mujoco_config.py): tau 0.7, beta 3, no dropout; rewards scaled by 1000 / (max - min episode
# return) (train_offline.py:35-52, 72-74).
Hopper-v5: &locomotion
  n_timesteps: 1000000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 1000000
  policy: MlpPolicy
  dataset: mujoco/hopper/medium-expert-v0
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 3.0
  normalize_returns: true

HalfCheetah-v5:
  <<: *locomotion
  dataset: mujoco/halfcheetah/medium-expert-v0

Walker2d-v5:
  <<: *locomotion
  dataset: mujoco/walker2d/medium-expert-v0

# Adroit and Kitchen (configs/kitchen_config.py, which the README runs for both): tau 0.7, beta 0.5, dropout 0.1 in
# the actor (IQLPolicy's dropout_rate); rewards unscaled.
AdroitHandPen-v1: &manipulation
  n_timesteps: 1000000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 1000000
  policy: MlpPolicy
  dataset: D4RL/pen/human-v2
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 0.5
  policy_kwargs:
    dropout_rate: 0.1

FrankaKitchen-v1:
  <<: *manipulation
  dataset: D4RL/kitchen/mixed-v2
