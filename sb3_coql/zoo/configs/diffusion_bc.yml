# Diffusion behaviour cloning: the plain denoising loss (the paper's BC baseline). No critic, so only the budget
# and the learning rate are set: 1M gradient steps at 3e-4 with T 5 (Diffusion-QL's BC setting) on D4RL.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Same budget and learning rate as CoQL's entry.
  learning_rate: 0.001

# Version 1 of the env (a goal disc with half a step of slack; the navigation/*-v2 datasets): the same settings.
sb3_coql/Navigation-v1:
  <<: *navigation
  dataset: navigation/noisy-v2

sb3_coql/Bandit-v0:
  # Same budget, learning rate and T as CoQL's bandit entry.
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  n_diffusion_steps: 20

Hopper-v5: &bc
  n_timesteps: 1000000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 1000000
  policy: MlpPolicy
  dataset: mujoco/hopper/medium-expert-v0
  learning_rate: 0.0003

HalfCheetah-v5:
  <<: *bc
  dataset: mujoco/halfcheetah/medium-expert-v0

Walker2d-v5:
  <<: *bc
  dataset: mujoco/walker2d/medium-expert-v0

AdroitHandPen-v1:
  <<: *bc
  dataset: D4RL/pen/human-v2

FrankaKitchen-v1:
  <<: *bc
  dataset: D4RL/kitchen/mixed-v2
