"""Quick start: train CoQL offline on a navigation dataset, act with energy-based selection, save and reload."""

import argparse

import gymnasium as gym

from sb3_coql import CoQL


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=50_000, help="gradient steps (no env interaction)")
    parser.add_argument("--save", default="coql_nav", help="where to save the model")
    args = parser.parse_args()

    env = gym.make("sb3_coql/Navigation-v1")
    model = CoQL("MlpPolicy", env, dataset="navigation/noisy-v2", verbose=1, seed=0)
    model.learn(total_timesteps=args.steps, progress_bar=True)

    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)  # energy-based selection over N sampled actions
    print(f"observation {obs} -> action {action}")

    model.save(args.save)
    model = CoQL.load(args.save)  # predicts without the dataset
    print(f"reloaded model -> action {model.predict(obs, deterministic=True)[0]}")


if __name__ == "__main__":
    main()
