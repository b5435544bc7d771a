# IDQL (Hansen-Estruch et al. 2023): IQL critic, behaviour-cloning diffusion policy, re-weighting of N candidates at
# inference. Class defaults: T 5, VP schedule, N 64, lr 3e-4 with the actor's cosine decay, raw observations.
# D4RL entries: IDQL's own run (github.com/philippe-eecs/IDQL, launcher/examples/train_ddpm_iql_offline.py:15-47 with
# jaxrl5/agents/ddpm_iql_simple/ddpm_iql_learner.py): batch 512, 3M gradient steps with the actor's rate decayed over
# them, its LN-ResNet denoiser (3 LayerNorm residual blocks of 256 with dropout 0.1, swish, Fourier time features),
# a LayerNorm at the input of V (value_layer_norm=True, :44; ddpm_iql_learner.py:140-143), the actor's AdamW with
# optax's default weight decay 1e-4 and Adam for Q and V (ddpm_iql_learner.py:117-119, :130, :145), candidates sampled
# from an EMA of the actor (actor_tau 0.001), expectile 0.7 outside AntMaze (:79-82), returns normalised on
# locomotion only (train_diffusion_offline.py:56-63). IDQL's code has no Adroit or Kitchen runs: they take the same
# settings, without the locomotion return normalisation. Not copied: its script trains on a random 95% of the
# transitions and keeps 5% only to log validation losses (train_diffusion_offline.py:65 and :72-76); we train on all.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Same budget, learning rate, network, optimizer (Adam: no weight decay on the actor) and observation normalisation
  # as CoQL's entry, so the comparison differs only in the policy update.
  learning_rate: 0.001
  normalize_observations: true
  policy_kwargs:
    actor_weight_decay: 0.0

# Version 1 of the env (a goal disc with half a step of slack; the navigation/*-v2 datasets): the same settings.
sb3_coql/Navigation-v1:
  <<: *navigation
  dataset: navigation/noisy-v2

sb3_coql/Bandit-v0:
  # Same budget, learning rate, T and optimizer (Adam) as CoQL's bandit entry.
  n_timesteps: 10000
  # the actor's cosine learning-rate decay spans the whole budget (as in IQL / IDQL)
  actor_lr_decay_steps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  n_diffusion_steps: 20
  normalize_observations: true
  policy_kwargs:
    actor_weight_decay: 0.0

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
    value_layer_norm: true
    actor_weight_decay: 0.0001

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
