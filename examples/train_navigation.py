"""Train an algorithm offline on a navigation dataset, evaluate it on the environment, and compare it with
the demonstrations it learned from (success rate and return), then save the model. Hyperparameters come
from the zoo configs shipped in the package (sb3_coql/zoo/configs/<algo>.yml)."""

import argparse
import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor

from sb3_coql import ALGORITHMS
from sb3_coql.common.evaluation import evaluate_with_success
from sb3_coql.common.hyperparameters import load_hyperparameters
from sb3_coql.datasets import load_offline_data

ENV_ID = "sb3_coql/Navigation-v1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--algo", default="coql", choices=sorted(ALGORITHMS))
    parser.add_argument("--dataset", default="navigation/noisy-v2", help="Minari id (built locally when missing)")
    parser.add_argument(
        "--steps", type=int, default=None, help="gradient steps (default: the zoo config's n_timesteps)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-eval-episodes", type=int, default=50)
    parser.add_argument("--save", default=None, help="save the trained model here")
    args = parser.parse_args()

    env = gym.make(ENV_ID)
    data = load_offline_data(args.dataset, env.observation_space, env.action_space)
    n_timesteps, hyperparameters = load_hyperparameters(args.algo, ENV_ID)
    steps = args.steps or n_timesteps
    model = ALGORITHMS[args.algo]("MlpPolicy", env, dataset=data, seed=args.seed, verbose=1, **hyperparameters)
    start = time.perf_counter()
    model.learn(steps, progress_bar=True, log_interval=max(steps // 5, 1))
    train_seconds = time.perf_counter() - start

    eval_env = Monitor(gym.make(ENV_ID))
    eval_env.reset(seed=args.seed + 1000)
    result = evaluate_with_success(model, eval_env, args.n_eval_episodes, deterministic=True)
    dataset_success = np.mean(data.episode_successes) if data.episode_successes is not None else float("nan")
    print(f"\n{args.algo} on {args.dataset}: {steps} gradient steps in {train_seconds:.0f} s")
    print(f"{'':<14}{'success rate':>14}{'return':>18}")
    returns = data.episode_returns
    print(f"{'dataset':<14}{dataset_success:>14.2f}{returns.mean():>10.1f} +/- {returns.std():.1f}")
    print(f"{args.algo:<14}{result.success_rate:>14.2f}{result.mean_return:>10.1f} +/- {result.std_return:.1f}")
    if args.save:
        model.save(args.save)
        print(f"saved to {args.save}.zip")


if __name__ == "__main__":
    main()
