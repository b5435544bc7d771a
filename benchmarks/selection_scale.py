"""Does the softmax of energy-based selection depend on the reward scale, and does standardising Q fix it?

Energy-based selection samples one of N candidates from softmax(T * Q). Q carries the reward's units, so the same
inverse temperature T is a different sharpness on every dataset: multiply the rewards by 10 and T = 1 acts like
T = 10. ``standardize_selection`` takes the softmax over z = (Q - mean_N Q) / std_N Q instead, which is invariant
to any positive affine transform of Q. This script trains CoQL (zoo settings for ``sb3_coql/Navigation-v0``) on one
navigation dataset with ``reward_scale`` 1, ``reward_scale`` 10 and ``normalize_returns=True``, and IDQL (its
"softmax" selection) once, then evaluates each model with the raw, the standardised and a globally scaled softmax
(:data:`FORMS`) at several temperatures, with the uniform choice and with the arg-max. For each it reports:

- the effective number of candidates 1 / sum_i p_i^2 (N: uniform; 1: arg-max), averaged over the states the
  evaluation episodes visit, and over a fixed set of dataset states (the same states for every setting);
- success rate and return over stochastic evaluation episodes (``evaluate_with_success(deterministic=False)``).

Every setting of a model is evaluated from the same env seed and the same sampling seed. One torch thread.
Writes ``benchmarks/results/selection_scale.{json,md}`` (after every model, so a partial run leaves its rows).

    python benchmarks/selection_scale.py            # about 15 minutes on one core
    python benchmarks/selection_scale.py --report-only --conclusion reading.txt   # the Markdown again, with a reading
"""

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_coql import ALGORITHMS
from sb3_coql.common.evaluation import evaluate_with_success
from sb3_coql.common.hyperparameters import load_hyperparameters
from sb3_coql.common.selection import selection_probabilities
from sb3_coql.datasets import load_offline_data

# results_io sits beside this script; its folder is on sys.path when the script runs, not when imported by path.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from results_io import RESULTS, run_metadata, write_report

ENV_ID = "sb3_coql/Navigation-v0"
# (label, algorithm, arguments over the zoo entry): the reward scales a user meets, and IDQL's softmax selection.
MODELS = [
    ("CoQL, reward_scale 1", "coql", {"reward_scale": 1.0}),
    ("CoQL, reward_scale 10", "coql", {"reward_scale": 10.0}),
    ("CoQL, normalize_returns", "coql", {"normalize_returns": True}),
    ("IDQL (softmax), reward_scale 1", "idql", {"selection": "softmax"}),
]
TEMPERATURES = (0.3, 1.0, 3.0, 10.0)
# How each form turns a temperature T into the policy's (selection_temperature, standardize_selection):
# - "raw": softmax(T Q), the package's selection before standardize_selection;
# - "standardised": softmax(T z), z = Q standardised over the N candidates of each state (standardize_selection);
# - "global": softmax(T Q / s), s = the mean over dataset states of the std of Q over the N candidates, one number
#   per model: as scale-free as "standardised" (s scales with Q), but it keeps how much more the critic separates
#   the candidates in one state than in another, which "standardised" divides away.
FORMS = ("raw", "standardised", "global")
ENV_SEED = 1000
SAMPLING_SEED = 0
# Dataset states on which every setting's effective number of candidates is also measured (the same for all).
N_PROBE_STATES = 256


def selection_arguments(form: str, temperature: float, q_spread: float) -> tuple[float, bool]:
    """The policy's ``(selection_temperature, standardize_selection)`` for ``form`` at temperature T (see FORMS)."""
    if form == "uniform":
        return 0.0, False
    if form == "global":
        return temperature / q_spread, False
    return temperature, form == "standardised"


def effective_candidates(scores: th.Tensor, temperature: float, standardize: bool) -> np.ndarray:
    """1 / sum p^2 of the selection's distribution over the candidates of each row of ``scores`` (batch, N)."""
    probabilities = selection_probabilities(scores.double(), temperature, standardize)
    return (1.0 / probabilities.pow(2).sum(dim=1)).numpy()


def probe_scores(model: Any, observations: np.ndarray) -> th.Tensor:
    """Q of N candidates sampled for each of ``observations``, as ``predict`` samples and scores them."""
    policy = model.policy
    policy.seed_sampling(SAMPLING_SEED)
    with th.no_grad():
        obs_tensor, _ = policy.obs_to_tensor(observations)
        features = policy.observation_features(obs_tensor)
        candidates = policy.sample_candidates(features, policy.sampling_generator())
        return policy.candidate_scores(features, candidates)


def evaluate_setting(
    model: Any, n_episodes: int, setting: dict[str, Any], q_spread: float, probe: th.Tensor
) -> dict[str, Any]:
    """
    Evaluate one selection setting; the Q of every candidate scored during the episodes gives its sharpness.

    :param q_spread: the model's mean std of Q over the candidates of a dataset state ("global"'s s)
    :param probe: the Q of N candidates at each of the dataset states every setting is also measured on
    """
    policy = model.policy
    deterministic = setting["form"] == "argmax"
    if not deterministic:
        temperature, standardize = selection_arguments(setting["form"], setting["temperature"], q_spread)
        policy.selection_temperature, policy.standardize_selection = temperature, standardize
    recorded: list[th.Tensor] = []
    scorer = policy.candidate_scores

    def recording_scores(features: th.Tensor, candidates: th.Tensor) -> th.Tensor:
        scores = scorer(features, candidates)
        recorded.append(scores.detach().cpu())
        return scores

    policy.candidate_scores = recording_scores  # an instance attribute, deleted below
    try:
        policy.seed_sampling(SAMPLING_SEED)
        env = Monitor(gym.make(ENV_ID))
        env.reset(seed=ENV_SEED)
        start = time.perf_counter()
        result = evaluate_with_success(model, env, n_episodes, deterministic=deterministic)
        seconds = time.perf_counter() - start
    finally:
        del policy.candidate_scores
    scores = th.cat(recorded)
    if deterministic:
        n_effective, n_effective_probe = np.ones(len(scores)), np.ones(len(probe))
    else:
        n_effective = effective_candidates(scores, temperature, standardize)
        n_effective_probe = effective_candidates(probe, temperature, standardize)
    return {
        **setting,
        "success_rate": result.success_rate,
        "mean_return": result.mean_return,
        "std_return": result.std_return,
        "mean_length": float(np.mean(result.lengths)),
        "effective_candidates": float(n_effective.mean()),
        # How unevenly over the visited states: "standardised" is nearly one value, "raw" and "global" are not.
        "effective_candidates_percentiles_10_50_90": np.percentile(n_effective, [10, 50, 90]).round(2).tolist(),
        "effective_candidates_dataset_states": float(n_effective_probe.mean()),
        "n_states": len(scores),
        "eval_seconds": round(seconds, 1),
    }


def run_model(label: str, algo: str, extra: dict, data: Any, env: gym.Env, args: argparse.Namespace) -> dict:
    _, hyperparameters = load_hyperparameters(algo, ENV_ID)
    settings = {**hyperparameters, **extra}
    if "actor_lr_decay_steps" in settings:
        # The zoo entry decays IDQL's actor rate over its whole budget: over this run's budget here.
        settings["actor_lr_decay_steps"] = args.steps
    model = ALGORITHMS[algo]("MlpPolicy", env, dataset=data, seed=args.seed, **settings)
    start = time.perf_counter()
    model.learn(args.steps, progress_bar=False)
    train_seconds = time.perf_counter() - start

    probe = data.observations[np.random.default_rng(args.seed).choice(len(data.observations), N_PROBE_STATES)]
    scores = probe_scores(model, probe)
    q_spread = scores.double().std(dim=1, correction=0)
    settings_to_run = [
        {"form": "uniform", "temperature": None},
        *({"form": form, "temperature": temperature} for form in FORMS for temperature in TEMPERATURES),
        {"form": "argmax", "temperature": None},
    ]
    rows = []
    for setting in settings_to_run:
        row = evaluate_setting(model, args.n_eval_episodes, setting, float(q_spread.mean()), scores)
        rows.append(row)
        print(
            f"  {label} {setting['form']} T={setting['temperature']}: N_eff {row['effective_candidates']:.1f}, "
            f"success {row['success_rate']:.2f}, return {row['mean_return']:.1f}",
            flush=True,
        )
    return {
        "model": label,
        "algo": algo,
        "settings": {key: value for key, value in settings.items() if key != "policy_kwargs"},
        "n_action_samples": model.policy.n_action_samples,
        "reward_transform": [float(value) for value in model._reward_transform_for(data)],
        "train_seconds": round(train_seconds, 1),
        "q_mean_dataset_states": float(scores.double().mean()),
        "q_spread_dataset_states": float(q_spread.mean()),
        # How much the critic's separation of the candidates differs between states (what "standardised" removes).
        "q_spread_percentiles_10_50_90": np.percentile(q_spread.numpy(), [10, 50, 90]).round(4).tolist(),
        "rows": rows,
    }


def _row(model: dict, form: str, temperature: float | None) -> dict:
    return next(row for row in model["rows"] if (row["form"], row["temperature"]) == (form, temperature))


def _cell(row: dict) -> str:
    return f"{row['effective_candidates']:.1f} / {row['success_rate']:.2f} / {row['mean_return']:.1f}"


def write_tables(report: dict, output: Path) -> None:
    models = report["results"]
    n_samples = models[0]["n_action_samples"] if models else "?"
    lines = [
        "# Energy-based selection across reward scales: raw softmax over Q vs Q standardised over the candidates",
        "",
        "Forms: raw = softmax(T Q); standardised = softmax(T z), z = Q standardised over the N candidates of each "
        "state (`standardize_selection=True`); global = softmax(T Q / s), s = the model's mean std of Q over the "
        "candidates of a dataset state (one number per model; not a package option, measured here as the "
        "alternative); uniform = T 0; arg-max = `deterministic=True`.",
        "",
        f"Protocol: {report['dataset']}, {report['gradient_steps']} gradient steps per model (zoo settings of "
        f"`{ENV_ID}`), training seed {report['seed']}, one seed per model; {report['n_eval_episodes']} stochastic "
        f"evaluation episodes per setting (`evaluate_with_success(deterministic=False)`; arg-max: "
        f"`deterministic=True`), env seed {ENV_SEED} and sampling seed {SAMPLING_SEED} for every setting; "
        f"N = {n_samples} candidates (CoQL's default; IDQL's is 64). Effective candidates = 1 / sum p^2 "
        f"(N: uniform, 1: arg-max), averaged over the states the evaluation episodes visit. "
        f"Run {report['date']}, total {report.get('total_seconds', '?')} s on one torch thread.",
        "",
        "## Effective candidates / success rate / return, per model",
        "",
        "| selection | T | " + " | ".join(model["model"] for model in models) + " |",
        "|---|---|" + "---|" * len(models),
    ]
    settings = [(row["form"], row["temperature"]) for row in models[0]["rows"]] if models else []
    for form, temperature in settings:
        cells = [_cell(_row(model, form, temperature)) for model in models]
        shown = "" if temperature is None else f"{temperature:g}"
        lines.append(f"| {form} | {shown} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"## Effective candidates on the same {N_PROBE_STATES} dataset states for every setting",
        "",
        "| selection | T | " + " | ".join(model["model"] for model in models) + " |",
        "|---|---|" + "---|" * len(models),
    ]
    for form, temperature in settings:
        if temperature is None:
            continue  # uniform is N and arg-max 1 everywhere
        cells = [f"{_row(model, form, temperature)['effective_candidates_dataset_states']:.1f}" for model in models]
        lines.append(f"| {form} | {temperature:g} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## How evenly: 10th / 50th / 90th percentile of the effective candidates over the visited states",
        "",
        "| selection | T | " + " | ".join(model["model"] for model in models) + " |",
        "|---|---|" + "---|" * len(models),
    ]
    for form, temperature in settings:
        if temperature is None:
            continue
        cells = [
            " / ".join(
                f"{value:.1f}" for value in _row(model, form, temperature)["effective_candidates_percentiles_10_50_90"]
            )
            for model in models
        ]
        lines.append(f"| {form} | {temperature:g} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## The models",
        "",
        "Q of N candidates at each of the dataset states: its mean, and the std of Q over the candidates of a state "
        '(mean over the states, which is "global"\'s s, and its 10th / 50th / 90th percentiles over the states).',
        "",
        "| model | reward transform (scale, bias) | mean Q | std of Q over the candidates: mean (10 / 50 / 90 %) "
        "| train time (s) |",
        "|---|---|---|---|---|",
    ]
    for model in models:
        scale, bias = model["reward_transform"]
        percentiles = " / ".join(f"{value:.3g}" for value in model["q_spread_percentiles_10_50_90"])
        lines.append(
            f"| {model['model']} | {scale:.3g}, {bias:.3g} | {model['q_mean_dataset_states']:.2f} "
            f"| {model['q_spread_dataset_states']:.3g} ({percentiles}) | {model['train_seconds']} |"
        )
    if report.get("conclusion"):
        lines += ["", "## Reading", "", report["conclusion"]]
    write_report(report, output, lines, echo=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="navigation/noisy-v1")
    parser.add_argument("--steps", type=int, default=4000, help="gradient steps per model")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-eval-episodes", type=int, default=20)
    parser.add_argument("--only", nargs="*", default=None, help="model labels to run (default: all)")
    parser.add_argument("--output", default=str(RESULTS / "selection_scale"))
    parser.add_argument(
        "--report-only", action="store_true", help="only rewrite the Markdown from the JSON at --output"
    )
    parser.add_argument("--conclusion", default=None, help="a text file: its reading, stored with the report")
    args = parser.parse_args()
    if args.report_only:
        report = json.loads(Path(args.output).with_suffix(".json").read_text())
        if args.conclusion:
            report["conclusion"] = Path(args.conclusion).read_text().strip()
        write_tables(report, Path(args.output))
        return
    th.set_num_threads(1)

    env = gym.make(ENV_ID)
    data = load_offline_data(args.dataset, env.observation_space, env.action_space)
    report = {
        **run_metadata("selection_scale", device="cpu"),
        "dataset": args.dataset,
        "gradient_steps": args.steps,
        "seed": args.seed,
        "n_eval_episodes": args.n_eval_episodes,
        "temperatures": list(TEMPERATURES),
        "env_seed": ENV_SEED,
        "sampling_seed": SAMPLING_SEED,
        "results": [],
    }
    start = time.perf_counter()
    for label, algo, extra in MODELS:
        if args.only and label not in args.only:
            continue
        print(f"{label}: training {args.steps} steps", flush=True)
        report["results"].append(run_model(label, algo, extra, data, env, args))
        report["total_seconds"] = round(time.perf_counter() - start)
        write_tables(report, Path(args.output))
    print(Path(args.output).with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
