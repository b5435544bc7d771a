"""Fewer sampling steps than training steps at inference (DDIM over ``n_inference_steps`` strided steps of
the trained chain): ``predict``'s speed-up and its effect on the return, for one trained model.

It trains a model on a navigation dataset (or loads one with ``--model``), then, for each number of
inference steps, evaluates it on the environment (same evaluation seeds for every setting) and times
``predict`` on one observation, interleaving the settings so that machine noise hits them alike.
Writes ``benchmarks/results/inference_steps.{json,md}``.

Example: ``python benchmarks/inference_steps.py --algo coql --n-diffusion-steps 5 --train-steps 10000
--save /tmp/coql_nav --inference-steps 5 3 2 1``

``--task good-bad`` uses the one-step good/bad-actions task of the tests instead (``tests/good_bad.py``: reward 1
for an action near the good one, half the dataset's actions are bad), which a model learns in a few thousand
steps on a CPU; the success rate is then the share of rewarded actions on ``--n-eval-episodes`` fresh observations.
Example: ``python benchmarks/inference_steps.py --task good-bad --n-diffusion-steps 20 --train-steps 1500``
"""

import argparse
import statistics
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor

from results_io import REPO, RESULTS, run_metadata, write_report
from sb3_coql import ALGORITHMS
from sb3_coql.common.evaluation import evaluate_with_success
from sb3_coql.common.hyperparameters import load_hyperparameters
from sb3_coql.common.offline_algorithm import OfflineAlgorithm
from sb3_coql.datasets import load_offline_data

ENV_ID = "sb3_coql/Navigation-v0"
# The good/bad task lives with the tests; the repository root makes ``tests`` importable.
sys.path.insert(0, str(REPO))


def train_good_bad(args: argparse.Namespace) -> OfflineAlgorithm:
    from tests.good_bad import SMALL_NETWORKS, GoodBadEnv, make_good_bad_dataset

    model = ALGORITHMS[args.algo]("MlpPolicy", GoodBadEnv(), dataset=make_good_bad_dataset(), seed=args.seed,
                                  device=args.device, learning_rate=1e-3, batch_size=128,
                                  n_diffusion_steps=args.n_diffusion_steps, policy_kwargs=dict(SMALL_NETWORKS))
    start = time.perf_counter()
    model.learn(args.train_steps, log_interval=0)
    print(f"trained {args.algo} (T={args.n_diffusion_steps}) on good/bad for {args.train_steps} steps in "
          f"{time.perf_counter() - start:.0f} s")
    return model


def evaluate_good_bad(model, n_observations: int, seed: int) -> dict[str, float]:
    """Success rate (= mean return: one step, reward 1 for a good action) on fresh observations, one batched predict."""
    from tests.good_bad import GOOD_RADIUS, good_action

    observations = np.random.default_rng(seed + 1000).uniform(-1, 1, (n_observations, 2)).astype(np.float32)
    actions, _ = model.predict(observations, deterministic=True)
    rewards = (np.linalg.norm(actions - good_action(observations), axis=1) < GOOD_RADIUS).astype(float)
    return {"success_rate": float(rewards.mean()), "mean_return": float(rewards.mean()),
            "std_return": float(rewards.std())}


def train_model(args: argparse.Namespace) -> OfflineAlgorithm:
    env = gym.make(ENV_ID)
    data = load_offline_data(args.dataset, env.observation_space, env.action_space)
    _, hyperparameters = load_hyperparameters(args.algo, ENV_ID)
    hyperparameters["n_diffusion_steps"] = args.n_diffusion_steps
    if args.net_arch:
        hyperparameters["policy_kwargs"] = {"net_arch": args.net_arch, "critic_net_arch": args.net_arch}
    model = ALGORITHMS[args.algo]("MlpPolicy", env, dataset=data, seed=args.seed, device=args.device,
                                  **hyperparameters)
    start = time.perf_counter()
    model.learn(args.train_steps, log_interval=0)
    print(f"trained {args.algo} (T={args.n_diffusion_steps}) for {args.train_steps} steps in "
          f"{time.perf_counter() - start:.0f} s")
    if args.save:
        model.save(args.save)
    return model


def predict_latency_ms(model, observation: np.ndarray, repeats: int) -> list[float]:
    timings = []
    for _ in range(repeats):
        start = time.perf_counter()
        model.predict(observation, deterministic=True)
        timings.append(1000 * (time.perf_counter() - start))
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="coql", choices=sorted(ALGORITHMS))
    parser.add_argument("--task", default="navigation", choices=["navigation", "good-bad"])
    parser.add_argument("--dataset", default="navigation/noisy-v1")
    parser.add_argument("--model", default=None, help="a saved model to evaluate instead of training one")
    parser.add_argument("--n-diffusion-steps", type=int, default=20, help="T of the model trained here")
    parser.add_argument("--train-steps", type=int, default=10_000)
    parser.add_argument("--net-arch", nargs="+", type=int, default=None,
                        help="hidden layers of every network of the model trained here (default: the algorithm's)")
    parser.add_argument("--save", default=None, help="save the trained model here (outside the repository)")
    parser.add_argument("--inference-steps", nargs="+", type=int, default=None, help="default: T, T/2, 5, 2, 1")
    parser.add_argument("--n-eval-episodes", type=int, default=30)
    parser.add_argument("--latency-repeats", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--output", default=str(RESULTS / "inference_steps"))
    args = parser.parse_args()

    good_bad = args.task == "good-bad"
    if args.model:
        model = ALGORITHMS[args.algo].load(args.model, env=gym.make(ENV_ID), device=args.device)
    else:
        model = train_good_bad(args) if good_bad else train_model(args)
    n_diffusion_steps = model.policy.n_diffusion_steps
    default_settings = {n_diffusion_steps, max(n_diffusion_steps // 2, 1), 5, 2, 1}
    settings = args.inference_steps or sorted(default_settings, reverse=True)
    settings = [n for n in settings if n <= n_diffusion_steps]

    rows = {}
    for n_steps in settings:
        model.policy.n_inference_steps = n_steps
        model.policy.seed_sampling(args.seed)
        if good_bad:
            scores = evaluate_good_bad(model, args.n_eval_episodes, args.seed)
        else:
            eval_env = Monitor(gym.make(ENV_ID))
            eval_env.reset(seed=args.seed + 1000)  # the same episodes for every setting
            result = evaluate_with_success(model, eval_env, args.n_eval_episodes, deterministic=True)
            scores = {"success_rate": result.success_rate, "mean_return": result.mean_return,
                      "std_return": result.std_return}
        rows[n_steps] = {"n_inference_steps": n_steps, "sampler": "DDPM" if n_steps == n_diffusion_steps else "DDIM",
                         **scores, "latency_ms": []}
        print(f"n_inference_steps={n_steps}: success {scores['success_rate']:.2f}, return {scores['mean_return']:.2f}")
    observation = model.observation_space.sample() * 0
    for _ in range(5):  # interleaved
        for n_steps in settings:
            model.policy.n_inference_steps = n_steps
            rows[n_steps]["latency_ms"] += predict_latency_ms(model, observation, args.latency_repeats // 5)
    full = statistics.median(rows[n_diffusion_steps]["latency_ms"]) if n_diffusion_steps in rows else None
    for row in rows.values():
        timings = row.pop("latency_ms")
        row["predict_ms"] = {"min": min(timings), "median": statistics.median(timings), "max": max(timings)}
        row["speedup_vs_T"] = full / row["predict_ms"]["median"] if full else None

    report = {
        **run_metadata("inference_steps", device=model.device),
        "model": {"algo": args.algo, "task": args.task,
                  "dataset": "good/bad (tests/good_bad.py)" if good_bad else args.dataset,
                  "n_diffusion_steps": n_diffusion_steps,
                  "net_arch": model.policy.net_arch, "critic_net_arch": model.policy.critic_net_arch,
                  "n_action_samples": model.policy.n_action_samples,
                  "train_steps": None if args.model else args.train_steps, "seed": args.seed},
        "settings": {"n_eval_episodes": args.n_eval_episodes, "latency_repeats": args.latency_repeats},
        "results": list(rows.values()),
    }
    lines = [
        f"{args.algo} trained on {report['model']['dataset']} with T={n_diffusion_steps}"
        f"{'' if args.model else f' ({args.train_steps} gradient steps, seed {args.seed})'}, networks "
        f"{model.policy.net_arch} / critics {model.policy.critic_net_arch}, "
        f"N={model.policy.n_action_samples} candidates, deterministic selection; {args.n_eval_episodes} evaluation "
        f"{'observations' if good_bad else 'episodes'} per setting on {report['machine']['device']} "
        f"({th.get_num_threads()} thread), {report['date']}",
        "",
        "| inference steps | sampler | success rate | return (mean ± std) | predict one obs (ms, median [min, max]) "
        "| speed-up vs T |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows.values():
        latency = row["predict_ms"]
        speedup = f"{row['speedup_vs_T']:.2f}" if row["speedup_vs_T"] else ""
        lines.append(
            f"| {row['n_inference_steps']} | {row['sampler']} | {row['success_rate']:.2f} "
            f"| {row['mean_return']:.1f} ± {row['std_return']:.1f} "
            f"| {latency['median']:.2f} [{latency['min']:.2f}, {latency['max']:.2f}] | {speedup} |"
        )
    write_report(report, args.output, lines)


if __name__ == "__main__":
    main()
