# CoQL (Consistent Q-Learning, the project's spec paper). The paper has no per-task hyperparameter table: it builds on an
# IQL critic and Diffusion-QL's policy, so each domain takes IQL's expectile and inverse temperature (alpha of
# Eq. 11 plays IQL's beta; Kostrikov et al. 2022, its experimental details) and Diffusion-QL's policy settings (T 5, VP
# schedule, lr 3e-4). Unlisted keys are the class defaults. n_timesteps counts gradient steps.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
  policy: MlpPolicy
  dataset: navigation/noisy-v1
  # Measured here: at 3e-4 the diffusion policy is still blurry after 10k steps (0% success); at 1e-3
  # both seeds tried reach the goal in every evaluation episode at 10k (measured on the v0 data, 2026-12-13;
  # the v1 tables: benchmarks/results/navigation/).
  learning_rate: 0.001
  # The actor's cosine learning-rate decay over the budget, as IDQL's, BC's and IQL's entries, so the navigation
  # tables compare policy updates only. Measured (benchmarks/results/navigation/coql_stability.md, chunked nav-slow,
  # seed 3): at a constant 1e-3 CoQL reached 1.00 success at 7k steps and 0.00 at 9k-10k (final 0.00), with the
  # decay 0.74 at 10k, on the same critic and the same advantage weights.
  actor_lr_decay: true
  actor_lr_decay_steps: 10000
  # Online fine-tuning (learn(online=True)) keeps the actor as offline training left it; the critics fine-tune and
  # reach the actions through the selection. Measured (slow-noisy-v1, seed 0, 10k offline steps, 5k env steps;
  # benchmarks/results/finetune_runs/diagnostics/v1_online_actor_rate/): the actor restarted at 1e-3 went from 0.9
  # success to 0.0 within 1000 updates, restarted at 1e-4 too; frozen, it ended at 1.0 (return -113.6 -> -88.9).
  online_actor_learning_rate: 0.0

# Version 1 of the env (a goal disc with half a step of slack; the navigation/*-v2 datasets): the same settings.
sb3_coql/Navigation-v1:
  <<: *navigation
  dataset: navigation/noisy-v2

sb3_coql/Bandit-v0:
  # The settings of the paper's bandit figure as `python -m sb3_coql.experiments.bandit_critic` runs them.
  n_timesteps: 10000
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  # Fig. 3 shows Q~ up to t = 20, so the chain has 20 steps.
  n_diffusion_steps: 20
  # 0.005 left Q~ at t = 20 0.42 off the true value after 4000 steps; 0.05 (consistency models' 0.95 decay) 0.08.
  consistency_tau: 0.05
  policy_kwargs: "dict(net_arch=[64, 64], critic_net_arch=[128, 128], consistent_critic_net_arch=[128, 128])"

# Gym locomotion: IQL's values (expectile 0.7, beta 3, rewards scaled by 1000 / return range, 1M steps).
Hopper-v5: &locomotion
  n_timesteps: 1000000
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

# Adroit and Kitchen: IQL's values for both (expectile 0.7, beta 0.5, 1M steps; rewards unscaled).
AdroitHandPen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/pen/human-v2
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 0.5

FrankaKitchen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/kitchen/mixed-v2
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 0.5
