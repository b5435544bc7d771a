"""Load a saved model and roll it out on its environment: returns, success rate, and optionally a video."""

import argparse

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RecordVideo
from stable_baselines3.common.monitor import Monitor

from sb3_coql import ALGORITHMS
from sb3_coql.common.evaluation import evaluate_with_success


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("model", help="path of a model saved with model.save()")
    parser.add_argument("--algo", default="coql", choices=sorted(ALGORITHMS), help="algorithm that saved it")
    parser.add_argument("--env", default="sb3_coql/Navigation-v1", help="registered environment id")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--video-folder", default=None, help="record every episode as mp4 into this folder")
    parser.add_argument("--stochastic", action="store_true", help="sample among candidates instead of the arg-max")
    args = parser.parse_args()

    model = ALGORITHMS[args.algo].load(args.model)
    env = gym.make(args.env, render_mode="rgb_array" if args.video_folder else None)
    if args.video_folder:
        env = RecordVideo(env, args.video_folder, episode_trigger=lambda _: True, disable_logger=True)
    env.reset(seed=args.seed)
    result = evaluate_with_success(model, Monitor(env), args.episodes, deterministic=not args.stochastic)
    print(
        f"{args.episodes} episodes: return {result.mean_return:.1f} +/- {result.std_return:.1f}, "
        f"length {np.mean(result.lengths):.1f}, success rate {result.success_rate:.2f}"
    )
    env.close()


if __name__ == "__main__":
    main()
