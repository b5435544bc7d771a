"""What Eq. 11's weight does to CoQL's policy on navigation (issue 13): the denoiser's fit and the raw policy.

With the paper's weight (``weighted_action="reverse_step"``) the weight is a function of (s, a_t, t) and the reverse
step's fresh noise, so the weighted regression's minimiser is behaviour cloning's, E[eps | s, a_t]: the weights can
only move the network's capacity between inputs. ``weighted_action="forward"`` weighs the data's own action noised to
t - 1, which moves the minimiser towards the advantage-weighted policy. This trains DiffusionBC and CoQL with either
weight on one dataset (the navigation tables' zoo settings and budget, no curve) and measures, per model:

- the unweighted denoising error ||eps - eps_theta(a_t, t, s)||^2 per noise level t on one fixed batch of the
  dataset's transitions (the same t and eps for every model): how well each denoiser fits the data;
- the raw policy, one sample per decision (``n_action_samples=1``, nothing to select): success, return, length,
  the episodes that end on an obstacle and at which step, and its actions' mean L2 norm (the speed) on the batch's
  states against the data's;
- the policy with the tables' protocol (stochastic selection among N candidates), for reference.

    python benchmarks/navigation_coql_fit.py                       # nav-slow, seed 0 (about 15 min here)
    python benchmarks/navigation_coql_fit.py --seeds 0 1 --datasets navigation/slow-v1 navigation/noisy-v1

Writes ``benchmarks/results/navigation/coql_fit.{json,md}`` (one JSON per model in ``.../coql_fit/runs``, resumable).
"""

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from critic_probes import denoising_errors
from navigation_slow_noisy import OUTCOMES, outcome
from navigation_tables import (
    COQL,
    COQL_FORWARD_WEIGHTS,
    ENV_ID,
    NAVIGATION_RESULTS,
    QUICK,
    Variant,
    missing_runs,
    recorded_arguments,
    run_arguments,
    run_spec,
    short_name,
)
from results_io import run_metadata, write_report
from sb3_coql.envs.navigation import GOAL_POSITION
from sb3_coql.files import atomic_write_text

VARIANTS = (Variant("DiffusionBC", "diffusion_bc"), COQL, COQL_FORWARD_WEIGHTS)
PROBE_BATCH = 4096
N_EPISODES = 50
OUTPUT = NAVIGATION_RESULTS / "coql_fit"


def step_speeds(actions: np.ndarray) -> np.ndarray:
    """||clip(a, -1, 1)||_2 of each action (last axis): the env moves ``MAX_SPEED`` times that per step."""
    return np.linalg.norm(np.clip(actions, -1.0, 1.0), axis=-1)


def evaluate(
    model, seed: int, n_action_samples: int | None = None, n_episodes: int = N_EPISODES, deterministic: bool = False
) -> dict[str, float]:
    """``n_episodes`` episodes with the stochastic selection (the arg-max if ``deterministic``), over
    ``n_action_samples`` candidates if given, where each episode ended, how fast the policy moves (the mean of
    ||clip(a, -1, 1)||_2 per step: the env moves ``MAX_SPEED`` times that, so a policy slower than its data shows
    here) and how far from the goal the episodes that ran out of time stopped."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    from sb3_coql.common.evaluation import evaluate_with_success

    policy = model.policy
    saved = getattr(policy, "n_action_samples", None)
    if n_action_samples is not None and saved is not None:
        policy.n_action_samples = n_action_samples
    ends: list[str] = []
    speeds: list[float] = []
    timeout_distances: list[float] = []

    def record_end(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
        speeds.append(float(step_speeds(local_vars["actions"][local_vars["i"]])))
        if local_vars["done"]:
            info = local_vars["info"]
            ends.append(outcome(info["terminal_observation"], info))
            if ends[-1] == "timeout":
                timeout_distances.append(float(np.linalg.norm(info["terminal_observation"] - GOAL_POSITION)))

    try:
        env = Monitor(gym.make(ENV_ID))
        env.reset(seed=seed + 1000)
        result = evaluate_with_success(model, env, n_episodes, deterministic=deterministic, callback=record_end)
    finally:
        if saved is not None:
            policy.n_action_samples = saved
    collided = np.array([end not in ("success", "timeout") for end in ends])
    return {
        "success_rate": result.success_rate,
        "mean_return": result.mean_return,
        "mean_length": float(np.mean(result.lengths)),
        "collision_rate": float(collided.mean()),
        "mean_collision_step": float(result.lengths[collided].mean()) if collided.any() else None,
        # Where the episodes ended, as navigation_slow_noisy.py classifies them (its OUTCOMES).
        **{f"{name}_rate": ends.count(name) / len(ends) for name in OUTCOMES},
        "mean_action_norm": float(np.mean(speeds)),
        "timeout_goal_distance": float(np.mean(timeout_distances)) if timeout_distances else None,
    }


def denoising_error(model, observations: np.ndarray, actions: np.ndarray) -> dict[int, float]:
    """Mean unweighted ||eps - eps_theta(a_t, t, s)||^2 per t, t and eps drawn by one fixed generator."""
    import torch as th

    from sb3_coql.common.buffers import scale_actions

    generator = th.Generator(device=model.device).manual_seed(2024)
    with th.no_grad():
        features = model.policy.observation_features(th.as_tensor(observations, device=model.device))
    clean = th.as_tensor(scale_actions(actions, model.action_space), device=model.device)
    return denoising_errors(model, features, clean, generator)


def raw_speed(model, observations: np.ndarray) -> float:
    """Mean L2 norm of one sampled action per state (no selection among candidates)."""
    policy = model.policy
    saved = getattr(policy, "n_action_samples", None)
    if saved is not None:
        policy.n_action_samples = 1
    try:
        actions, _ = model.predict(observations, deterministic=False)
    finally:
        if saved is not None:
            policy.n_action_samples = saved
    return float(np.linalg.norm(actions, axis=-1).mean())


def fixed_transitions(data, size: int = PROBE_BATCH) -> tuple[np.ndarray, np.ndarray]:
    """The same ``size`` of the dataset's transitions for every model: (observations, actions in the env's units)."""
    rows = np.random.default_rng(7).choice(len(data.actions), size=min(size, len(data.actions)), replace=False)
    return data.observations[rows], data.actions[rows]


def train_and_probe(variant: Variant, dataset: str, seed: int) -> dict[str, Any]:
    import gymnasium as gym
    import torch as th

    import sb3_coql  # noqa: F401  (registers the env and the navigation datasets)
    from sb3_coql import ALGORITHMS
    from sb3_coql.datasets import load_offline_data

    th.set_num_threads(1)
    spec = run_spec(variant, dataset, seed, QUICK)
    arguments = run_arguments(spec)
    env = gym.make(ENV_ID)
    data = load_offline_data(dataset, env.observation_space, env.action_space)
    model = ALGORITHMS[variant.algo]("MlpPolicy", env, dataset=data, seed=seed, device="cpu", **arguments)
    start = time.perf_counter()
    model.learn(spec["steps"])
    train_seconds = time.perf_counter() - start
    observations, actions = fixed_transitions(data)
    return {
        "configuration": variant.label,
        "variant": variant.key,
        "dataset": dataset,
        "seed": seed,
        "spec": spec,
        "hyperparameters": recorded_arguments(arguments),
        "train_seconds": round(train_seconds, 1),
        "denoising_error": denoising_error(model, observations, actions),
        "raw_policy": {**evaluate(model, seed, n_action_samples=1), "mean_speed": raw_speed(model, observations)},
        "data_mean_speed": float(np.linalg.norm(actions, axis=-1).mean()),
        "protocol": evaluate(model, seed),
    }


def collisions(evaluation: dict[str, Any]) -> str:
    """``rate (mean step)``, then the share on the wall between the slits; "-" where the run did not record it."""
    if "collision_rate" not in evaluation:
        return "-"
    step = evaluation["mean_collision_step"]
    text = f"{evaluation['collision_rate']:.2f}" + ("" if step is None else f" ({step:.0f})")
    if "middle_wall_rate" in evaluation:
        text += f", middle wall {evaluation['middle_wall_rate']:.2f}"
    return text


def markdown(runs: Sequence[dict[str, Any]]) -> list[str]:
    steps = sorted({int(step) for run in runs for step in run["denoising_error"]})
    lines = [
        "# CoQL on navigation: what Eq. 11's weight does to the denoiser and to the raw policy",
        "",
        f"Each model trains {QUICK.steps} gradient steps with the navigation tables' zoo settings (no curve). "
        f"Denoising error: unweighted ||eps - eps_theta(a_t, t, s)||^2 on {PROBE_BATCH} of the dataset's transitions, "
        f"the same t and eps for every model. Raw policy: one sample per decision (n_action_samples = 1), "
        f"{N_EPISODES} episodes; collisions: the share of episodes that end on an obstacle (the mean step they end "
        "at), and the share that end on the solid wall between the slits (middle wall); speed: the mean L2 norm "
        "of its actions on the same states (the data's beside it). "
        f"Protocol: the tables' stochastic selection among N candidates, {N_EPISODES} episodes. "
        "Written by `benchmarks/navigation_coql_fit.py`.",
        "",
        "| model | dataset | seed | " + " | ".join(f"error t = {step}" for step in steps)
        + " | raw success | raw return | raw collisions (at step) | raw speed (data) | protocol success | "
        "protocol return | protocol collisions (at step) |",
        "|---" * (10 + len(steps)) + "|",
    ]
    for run in runs:
        errors = " | ".join(f"{run['denoising_error'].get(str(step), run['denoising_error'].get(step)):.3f}"
                            for step in steps)
        raw, protocol = run["raw_policy"], run["protocol"]
        lines.append(
            f"| {run['configuration']} | {short_name(run['dataset'])} | {run['seed']} | {errors} | "
            f"{raw['success_rate']:.2f} | {raw['mean_return']:.1f} | {collisions(raw)} | {raw['mean_speed']:.2f} "
            f"({run['data_mean_speed']:.2f}) | {protocol['success_rate']:.2f} | {protocol['mean_return']:.1f} | "
            f"{collisions(protocol)} |"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--datasets", nargs="+", default=["navigation/slow-v1"])
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    runs_dir = OUTPUT / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    missing = [] if args.report_only else missing_runs(runs_dir, VARIANTS, args.datasets, args.seeds, QUICK.name)
    for variant, dataset, seed, path in missing:
        record = train_and_probe(variant, dataset, seed)
        atomic_write_text(path, json.dumps(record, indent=2) + "\n")
        print(f"{variant.label} on {dataset} seed {seed}: {record['raw_policy']}", flush=True)
    order = {variant.label: i for i, variant in enumerate(VARIANTS)}
    runs = sorted(
        (json.loads(path.read_text()) for path in runs_dir.glob("*.json")),
        key=lambda run: (run["dataset"], run["seed"], order.get(run["configuration"], 99)),
    )
    write_report({**run_metadata("navigation_coql_fit"), "runs": runs}, OUTPUT, markdown(runs), echo=False)


if __name__ == "__main__":
    main()
