# EDP (Kang et al. 2023). Class defaults: EDP's code (github.com/sail-sg/edp: TD3+BC variant, eta (its `alpha`) 2,
# one lr 3e-4 for every network, T 1000 with DDIM sampling in 15 steps, raw observations). The paper's CoQL comparison
# uses EDP's best variant per domain: TD3+BC on locomotion, IQL on pen and kitchen. EDP's trainer takes only the
# gradient-norm clip per dataset from Diffusion-QL's table (diffusion/trainer.py:222, diffusion/hps.py), as here; it
# clips every network on its own, the policy, each twin Q and V (diffusion/dql.py:125-134, :136-172), as EDP does.
# EDP's trainer runs 2000 epochs of 1000 steps on every dataset (trainer.py:81-82); pen and kitchen keep
# Diffusion-QL's 1M steps, so that the two diffusion baselines compare at equal budgets everywhere.

sb3_coql/Navigation-v0: &navigation
  n_timesteps: 10000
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
  policy: MlpPolicy
  dataset: bandit/gaussian-v0
  learning_rate: 0.001
  normalize_observations: true

# Locomotion: TD3+BC (the README's --algo_cfg.loss_type=TD3), raw rewards, gn of Diffusion-QL's table.
Hopper-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/hopper/medium-expert-v0
  policy_improvement: td3bc
  learning_rate: 0.0003
  eta: 2.0
  max_grad_norm: 5.0

HalfCheetah-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/halfcheetah/medium-expert-v0
  policy_improvement: td3bc
  learning_rate: 0.0003
  eta: 2.0
  max_grad_norm: 7.0

Walker2d-v5:
  n_timesteps: 2000000
  policy: MlpPolicy
  dataset: mujoco/walker2d/medium-expert-v0
  policy_improvement: td3bc
  learning_rate: 0.0003
  eta: 2.0
  max_grad_norm: 5.0

# Pen and kitchen: the IQL variant as EDP's code runs it: expectile 0.7 and temperature 3 (its defaults,
# diffusion/dql.py:84-85; the repository sets no other per dataset, where IQL itself uses 0.5 on these domains), and
# every reward mapped onto [-1, 1] by the dataset's min and max (trainer.py:438-453, for Kitchen and Adroit).
AdroitHandPen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/pen/human-v2
  policy_improvement: iql
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 3.0
  reward_normalization: min_max
  max_grad_norm: 7.0

FrankaKitchen-v1:
  n_timesteps: 1000000
  policy: MlpPolicy
  dataset: D4RL/kitchen/mixed-v2
  policy_improvement: iql
  learning_rate: 0.0003
  expectile: 0.7
  temperature: 3.0
  reward_normalization: min_max
  max_grad_norm: 10.0

# Gradient-norm clips of the other datasets (Diffusion-QL's table, main.py:17-38, which EDP's hps.py copies).
per_dataset:
  sb3_coql/Navigation-v0:
    # eta from the eta sweep (benchmarks/navigation_tables.py --table eta-sweep, seed 0, 10k steps, final success
    # with the stochastic selection, return breaking ties; benchmarks/results/navigation/eta-sweep.md). The class
    # default 2 (EDP's locomotion value) is the worst of 2, 0.2 and 0.05 on every dataset but nav-slow: nav-opt
    # 0.22 / -98.9 at 2 against 0.94 / -31.2 at 0.05 (0.2: 0.92 / -33.0); nav-noisy 0.92 / -43.7 against
    # 1.00 / -30.0 at 0.2 (0.05: 1.00 / -30.9); nav-slow 0.88 / -53.2 against 0.92 / -59.1 at 0.2 (0.05: 0.86);
    # nav-slow-noisy 0.20 / -120.2 against 0.44 / -112.7 at 0.2 (0.05: 0.36).
    navigation/opt-v1: {eta: 0.05}
    navigation/noisy-v1: {eta: 0.2}
    navigation/slow-v1: {eta: 0.2}
    navigation/slow-noisy-v1: {eta: 0.2}
  # The eta sweep's values, kept for the same datasets recorded in version 1 of the env.
  sb3_coql/Navigation-v1:
    navigation/opt-v2: {eta: 0.05}
    navigation/noisy-v2: {eta: 0.2}
    navigation/slow-v2: {eta: 0.2}
    navigation/slow-noisy-v2: {eta: 0.2}
  Hopper-v5:
    mujoco/hopper/medium-v0: &hopper_medium {max_grad_norm: 9.0}
    sb3coql/hopper/medium-v0: *hopper_medium
    sb3coql/hopper/medium-replay-v0: {max_grad_norm: 4.0}
  HalfCheetah-v5:
    mujoco/halfcheetah/medium-v0: &halfcheetah_medium {max_grad_norm: 9.0}
    sb3coql/halfcheetah/medium-v0: *halfcheetah_medium
    sb3coql/halfcheetah/medium-replay-v0: {max_grad_norm: 2.0}
  Walker2d-v5:
    mujoco/walker2d/medium-v0: &walker2d_medium {max_grad_norm: 1.0}
    sb3coql/walker2d/medium-v0: *walker2d_medium
    sb3coql/walker2d/medium-replay-v0: {max_grad_norm: 4.0}
  AdroitHandPen-v1:
    D4RL/pen/cloned-v2: {max_grad_norm: 8.0}
  FrankaKitchen-v1:
    D4RL/kitchen/complete-v2: {max_grad_norm: 9.0}
