# IDQL (Hansen-Estruch et al. 2023): IQL critic, behaviour-cloning diffusion policy, re-weighting of N candidates at
# inference. Class defaults: T 5, VP schedule, N 64, lr 3e-4 with the actor's cosine decay, raw observations.
# D4RL entries: IDQL's own run (github.com/philippe-eecs/IDQL, launcher/examples/train_ddpm_iql_offline.py:15-47 with
# jaxrl5/agents/ddpm_iql_simple/ddpm_iql_learner.py): batch 512, 3M gradient steps with the actor's rate decayed over
# them, its LN-ResNet denoiser (3 LayerNorm residual blocks of 256 with dropout 0.1, swish, Fourier time features),
# candidates sampled from an EMA of the actor (actor_tau 0.001), expectile 0.7 outside AntMaze (:79-82), returns
# normalised on locomotion only (train_diffusion_offline.py:56-63). IDQL's code has no Adroit or Kitchen runs: they
# take the same settings, without the locomotion return normalisation.

sb3_coql/Navigation-v0:
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Same budget, learning rate, network and observation normalisation as CoQL's entry, so the comparison differs
  # only in the policy update.
  learning_rate: 0.001
  normalize_observations: true

sb3_coql/Bandit-v0:
  # Same budget, learning rate and T as CoQL's bandit entry.
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  n_diffusion_steps: 20
  normalize_observations: true

AdroitHandPen-v1: &idql_d4rl
  n_timesteps: 3000000
  actor_lr_decay_steps: 3000000
  policy: MlpPolicy
  dataset: D4RL/pen/human-v2
  learning_rate: 0.0003
  batch_size: 512
  expectile: 0.7
  actor_ema_tau: 0.001
  policy_kwargs:
    net_arch: {type: ln_resnet, hidden_dim: 256, n_blocks: 3, dropout_rate: 0.1}

FrankaKitchen-v1:
  <<: *idql_d4rl
  dataset: D4RL/kitchen/mixed-v2

Hopper-v5: &locomotion
  <<: *idql_d4rl
  dataset: mujoco/hopper/medium-expert-v0
  # IQL's reward scaling, 1000 / (max - min episode return), which IDQL applies on locomotion (normalize_returns=True).
  normalize_returns: true

HalfCheetah-v5:
  <<: *locomotion
  dataset: mujoco/halfcheetah/medium-expert-v0

Walker2d-v5:
  <<: *locomotion
  dataset: mujoco/walker2d/medium-expert-v0
