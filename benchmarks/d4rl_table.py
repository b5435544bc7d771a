"""The paper's Table 1 on D4RL-style Minari datasets: every configuration x dataset x seed, D4RL-normalised score.

Protocol, the same for every row, so that the rows compare like with like:

- every run is evaluated every ``eval_every`` gradient steps on the same seeded episodes, and at its last step; the
  table reports both the **final** score (the last evaluation: what a user who cannot evaluate online gets) and the
  **best** evaluation during training (Diffusion-QL's "online model selection", main.py:122-132 of its code);
- methods that choose among sampled candidates (CoQL, Diffusion-QL, EDP, IDQL) act with the paper's stochastic
  energy-based selection (``deterministic=False``: a softmax over Q, Section 4.4; IDQL with ``selection="softmax"``,
  as the paper's IDQL baseline); IQL acts with its Gaussian's mean, as IQL's evaluation does;
- filtered behaviour cloning (DiffusionBC on the top 10% and the top 50% of episodes by return,
  ``sb3_coql.datasets.top_episodes``) stands beside the RL methods: the bar an offline RL method has to clear;
- a cell is the mean over seeds with a 95% bootstrap confidence interval (the per-seed score is the mean over the
  evaluation episodes); the first table is the final score as mean +- std, the form of the published numbers.

Each run (configuration, dataset, seed) writes one JSON into ``--output-dir`` and keeps a checkpoint there while it
trains, so a killed table continues where it stopped: finished runs are skipped, and a half-finished run is loaded
from its last checkpoint (with the evaluations it had made) and trained on with ``reset_num_timesteps=False``. The
published Diffusion-QL numbers appear beside ours only where the dataset is the same one: Minari's own D4RL
successors, never our ``sb3coql/*`` rebuilds.

    # quick budget (1000 steps; proves the pipeline, ranks nothing)
    python benchmarks/d4rl_table.py --datasets sb3coql/hopper/medium-expert-v0 sb3coql/halfcheetah/medium-expert-v0
    # medium budget, 3 seeds, on a CPU (see MEDIUM for its cost)
    python benchmarks/d4rl_table.py --medium --seeds 0 1 2 --datasets sb3coql/hopper/medium-expert-v0
    # full budget on a GPU: the zoo configs' n_timesteps (the papers' budgets), 10 episodes every 50k steps, 5 seeds
    python benchmarks/d4rl_table.py --full --seeds 0 1 2 3 4 --device cuda --output-dir ~/d4rl_runs

Hyperparameters: ``load_hyperparameters(algo, env_id, dataset=...)`` (``sb3_coql/zoo/configs/<algo>.yml``) when it
has an entry for the dataset's env, else the class defaults; budgets shorter than the full one then shorten what only
makes sense over millions of steps (``short_budget_overrides``).
"""

import argparse
import hashlib
import inspect
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import minari
import numpy as np
from minari.storage import get_dataset_path
from stable_baselines3.common.callbacks import BaseCallback

from sb3_coql import ALGORITHMS
from sb3_coql.common.diffusion import reaches_noise
from sb3_coql.common.evaluation import evaluate_d4rl
from sb3_coql.common.hyperparameters import load_hyperparameters
from sb3_coql.common.offline_algorithm import OfflineAlgorithm
from sb3_coql.datasets import (
    d4rl_task,
    is_d4rl_successor,
    load_offline_data,
    make_d4rl_env,
    reference_scores,
    top_episodes,
)
from sb3_coql.files import atomic_write_text

# results_io sits beside this script; its folder is on sys.path when the script runs, not when a test loads the
# file by path (tests/test_d4rl.py).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from confidence import CELL_REPS, CONFIDENCE, METHOD, interval_estimate
from results_io import DOCS, RESULTS, code_version, run_metadata, utc_now, write_report


@dataclass(frozen=True)
class Configuration:
    """
    One row of the table: an algorithm with the arguments that make it this configuration.

    :param label: the row's name
    :param algo: the algorithm's short name (``sb3_coql.ALGORITHMS``)
    :param arguments: constructor arguments over the zoo config's
    :param top_fraction: train on this share of the dataset's best episodes by return (filtered BC); None: all
    :param deterministic: evaluate with ``predict(deterministic=True)`` (IQL's Gaussian mean) instead of sampling
    """

    label: str
    algo: str
    arguments: dict[str, Any] = field(default_factory=dict)
    top_fraction: float | None = None
    deterministic: bool = False

    @property
    def slug(self) -> str:
        return self.label.lower().replace(",", "").replace("%", "pct").replace(" ", "_")


# The columns of the paper's Table 1 (CoQL, its ablation, DQL, EDP), the IQL-family baselines and filtered BC.
CONFIGURATIONS = (
    Configuration("CoQL", "coql"),
    Configuration("CoQL, no consistent critic", "coql", {"use_consistent_critic": False}),
    Configuration("DiffusionQL", "diffusion_ql"),
    Configuration("EDP", "edp"),
    # The paper's IDQL baseline draws its action from a softmax over Q (Section 5.2), like the other diffusion rows.
    Configuration("IDQL", "idql", {"selection": "softmax"}),
    Configuration("IQL", "iql", deterministic=True),
    Configuration("Filtered BC, top 10%", "diffusion_bc", top_fraction=0.1),
    Configuration("Filtered BC, top 50%", "diffusion_bc", top_fraction=0.5),
)
DIFFUSION_ALGOS = ("coql", "diffusion_ql", "edp", "idql", "diffusion_bc")
EMA_ALGOS = ("diffusion_ql", "edp")
LR_DECAY_ALGOS = ("iql", "idql", "diffusion_bc")


@dataclass(frozen=True)
class Budget:
    """
    How long every run trains and how it is evaluated.

    :param name: "quick", "medium" or "full"
    :param gradient_steps: gradient steps per run; None: the zoo config's ``n_timesteps`` (the paper's budget)
    :param eval_every: gradient steps between evaluations during training (the last step is always evaluated)
    :param n_eval_episodes: episodes per evaluation
    """

    name: str
    gradient_steps: int | None
    eval_every: int
    n_eval_episodes: int


# This machine's CPU (2 cores shared, one torch thread per run): 1000 steps, evaluated at 500 and 1000 on 5 episodes.
QUICK = Budget("quick", 1000, 500, 5)
# 5000 steps evaluated every 1000 on 5 episodes. Measured here on Hopper (2026-12-15, one torch thread, the 2-core
# machine under a load of ~4): gradient steps/s and ms per env step (N candidates scored) were CoQL 11.5 / 9.3, CoQL
# without consistent critic 38 / 4.9, DiffusionQL 8.3 / 4.6, EDP 12 / 7.0, IDQL (LN-ResNet, batch 512) 6.6 / 27,
# IQL 32 / 0.5, filtered BC 83 / 0.8. Measured end to end on 2026-12-21 (two runs at a time on the 2-core machine):
# 83 min for the 8 rows of one HalfCheetah seed (IDQL 39 of them), 49 min for Hopper's, so 2 datasets x 3 seeds
# are 6.6 core-hours, about 3.5 hours with one process per core.
MEDIUM = Budget("medium", 5000, 1000, 5)
# The papers' budgets; Diffusion-QL evaluates every 50 epochs of 1000 steps on 10 episodes (main.py:84, 216).
FULL = Budget("full", None, 50_000, 10)
# Shorter budgets: T = 5 for every diffusion policy (EDP's paper uses 1000; Diffusion-QL, IDQL and CoQL use 5).
SHORT_BUDGET_DIFFUSION_STEPS = 5
# A schedule meant for T = 1000 (DDPM's linear betas, EDP's) noises an action only to alpha-bar 0.95 at T = 5, so
# sampling would start from N(0, I), which the denoiser never saw (EDP scored at the random policy's level in every
# short table until 2026-12-21). A 5-step chain whose schedule does not reach noise takes Diffusion-QL's VP schedule.
SHORT_BUDGET_BETA_SCHEDULE = "vp"
# Diffusion-QL and EDP start their EMA actor after 1000 of their 1M-2M updates: a tenth of a shorter budget at most.
EMA_START_SHARE = 10
# IDQL's EMA (tau 0.001) still holds 0.999^n of the initial weights after n updates: >0.7% below 5000.
IDQL_EMA_MIN_STEPS = 5000
FULL_STEPS_WITHOUT_CONFIG = 1_000_000  # Diffusion-QL, IQL and CoQL train 1M gradient steps on D4RL
CHECKPOINT_EVERY = 500

# Diffusion-QL's own numbers: Table 1 of Wang, Hunt & Zhou, "Diffusion Policies as an Expressive Policy Class for
# Offline RL", ICLR 2023 (arXiv:2208.06193), "Diffusion-QL" column, mean ± std of the D4RL-normalised score, keyed by
# the D4RL dataset whose Minari successor (or conversion) we may train on.
DIFFUSION_QL_PUBLISHED = {
    "halfcheetah-medium-v2": "51.1 ± 0.5",
    "hopper-medium-v2": "90.5 ± 4.6",
    "walker2d-medium-v2": "87.0 ± 0.9",
    "halfcheetah-medium-replay-v2": "47.8 ± 0.3",
    "hopper-medium-replay-v2": "101.3 ± 0.6",
    "walker2d-medium-replay-v2": "95.5 ± 1.5",
    "halfcheetah-medium-expert-v2": "96.8 ± 0.3",
    "hopper-medium-expert-v2": "111.1 ± 1.3",
    "walker2d-medium-expert-v2": "110.1 ± 0.3",
    "pen-human-v1": "72.8 ± 9.6",
    "pen-cloned-v1": "57.3 ± 11.9",
    "kitchen-complete-v0": "84.0 ± 7.4",
    "kitchen-partial-v0": "60.5 ± 6.9",
    "kitchen-mixed-v0": "62.6 ± 5.1",
}
# The CoQL paper's Table 1 is an image: its numbers are not in the text we have (/work/shared/paper), so that column
# stays empty rather than holding numbers we cannot check.
COQL_PUBLISHED: dict[str, str] = {}
# Minari id of a D4RL successor -> the D4RL dataset it stands for: mujoco/* were re-collected on gymnasium v5 with the
# D4RL recipe; D4RL/pen and D4RL/kitchen are conversions of the D4RL v1 / v0 data.
SUCCESSOR_PREFIXES = {"mujoco": "v2", "D4RL/pen": "v1", "D4RL/kitchen": "v0"}


def d4rl_name(dataset_id: str) -> str | None:
    """D4RL dataset of a Minari successor: ``mujoco/hopper/medium-expert-v0`` -> ``hopper-medium-expert-v2``."""
    if not is_d4rl_successor(dataset_id):
        return None
    namespace, task, name = dataset_id.split("/")
    version = SUCCESSOR_PREFIXES.get(namespace) or SUCCESSOR_PREFIXES.get(f"{namespace}/{task}")
    if version is None:
        return None
    return f"{task}-{name.rsplit('-v', 1)[0]}-{version}"


def discover_datasets() -> list[str]:
    """Every locally stored Minari dataset of a D4RL task (``MINARI_DATASETS_PATH``)."""
    return sorted(dataset_id for dataset_id in minari.list_local_datasets() if d4rl_task(dataset_id) is not None)


def constructor_default(algo: str, name: str) -> Any:
    """The default of one constructor argument of an algorithm."""
    return inspect.signature(ALGORITHMS[algo]).parameters[name].default


def short_budget_overrides(algo: str, gradient_steps: int, arguments: dict[str, Any] | None = None) -> dict[str, Any]:
    """
    What a budget shorter than the papers' changes in a configuration: T = 5 for every diffusion policy (with the VP
    schedule where the configuration's, e.g. DDPM's linear one, does not reach noise in 5 steps), the EMA
    actors started within the budget (Diffusion-QL, EDP) or not used when they cannot forget their initial weights
    (IDQL), and the actor's cosine learning-rate decay spread over the budget, as the papers spread it over theirs.

    :param algo: key of ``sb3_coql.ALGORITHMS``
    :param gradient_steps: the budget
    :param arguments: the configuration's constructor arguments (the class defaults fill what they leave out)
    """
    overrides: dict[str, Any] = {}
    if algo in DIFFUSION_ALGOS:
        overrides["n_diffusion_steps"] = SHORT_BUDGET_DIFFUSION_STEPS
        beta_schedule = (arguments or {}).get("beta_schedule", constructor_default(algo, "beta_schedule"))
        if not reaches_noise(SHORT_BUDGET_DIFFUSION_STEPS, beta_schedule):
            overrides["beta_schedule"] = SHORT_BUDGET_BETA_SCHEDULE
    if algo in EMA_ALGOS:
        overrides["step_start_ema"] = min(1000, gradient_steps // EMA_START_SHARE)
    if algo == "idql" and gradient_steps < IDQL_EMA_MIN_STEPS:
        overrides["actor_ema_tau"] = None
    if algo in LR_DECAY_ALGOS:
        overrides["actor_lr_decay_steps"] = gradient_steps
    return overrides


def run_hyperparameters(
    configuration: Configuration, dataset: minari.MinariDataset, budget: Budget, steps: int | None = None
) -> tuple[int, dict[str, Any], str]:
    """
    Gradient steps and constructor arguments of one run.

    :return: ``(gradient_steps, arguments, source)`` where ``source`` says where the arguments come from
    """
    env_id = dataset.env_spec.id
    try:
        n_timesteps, arguments = load_hyperparameters(configuration.algo, env_id, dataset=dataset.id)
        source = f"sb3_coql/zoo/configs/{configuration.algo}.yml[{env_id}]"
    except KeyError:
        n_timesteps, arguments, source = FULL_STEPS_WITHOUT_CONFIG, {}, "class defaults (no zoo entry)"
    arguments = {**arguments, **configuration.arguments}
    if budget.gradient_steps is not None:
        n_timesteps = budget.gradient_steps
    if steps is not None:
        n_timesteps = steps
    if budget.gradient_steps is not None or steps is not None:
        arguments.update(short_budget_overrides(configuration.algo, n_timesteps, arguments))
    return n_timesteps, arguments, source


class TrainingCheckpoint(BaseCallback):
    """
    Evaluate the model every ``eval_every`` gradient steps (before ``stop_at``, whose evaluation is the final one),
    and save it with the run's evaluations and training time every ``save_every`` steps and at the end, so that a
    killed run resumes from its last checkpoint exactly. Files are written beside and then renamed, so a kill never
    leaves half of one; an evaluation is made before the checkpoint of the same step, which then holds it.

    :param run_dir: where ``checkpoint.zip`` and ``progress.json`` go
    :param save_every: gradient steps between checkpoints
    :param train_seconds_before: training time of the earlier parts of this run
    :param evaluate: scores the model: returns the evaluation's record (None: no evaluation during training)
    :param eval_every: gradient steps between evaluations
    :param stop_at: the run's last step, evaluated by the caller after training
    :param evaluations: the evaluations of the earlier parts of this run
    """

    def __init__(
        self,
        run_dir: Path,
        save_every: int,
        train_seconds_before: float = 0.0,
        evaluate: Callable[[], dict[str, Any]] | None = None,
        eval_every: int = 0,
        stop_at: int = 0,
        evaluations: list[dict[str, Any]] | None = None,
    ):
        super().__init__()
        self.run_dir = run_dir
        self.save_every = save_every
        self.train_seconds_before = train_seconds_before
        self.evaluate = evaluate
        self.eval_every = eval_every
        self.stop_at = stop_at
        self.evaluations = list(evaluations or [])
        self._started = time.perf_counter()
        self._eval_seconds = 0.0

    @property
    def train_seconds(self) -> float:
        """Training time of the whole run so far, without its evaluations."""
        return self.train_seconds_before + time.perf_counter() - self._started - self._eval_seconds

    def _on_training_start(self) -> None:
        self._started = time.perf_counter()
        self._eval_seconds = 0.0

    def _on_step(self) -> bool:
        step = self.num_timesteps
        if self.evaluate is not None and self.eval_every > 0 and step % self.eval_every == 0 and step < self.stop_at:
            started = time.perf_counter()
            self.evaluations.append({"step": step, **self.evaluate()})
            self._eval_seconds += time.perf_counter() - started
        if step % self.save_every == 0:
            self.save()
        return True

    def _on_training_end(self) -> None:
        self.save()

    def save(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.model.save(self.run_dir / "checkpoint.zip")
        progress = {
            "num_timesteps": self.num_timesteps,
            "train_seconds": self.train_seconds,
            "evaluations": self.evaluations,
        }
        atomic_write_text(self.run_dir / "progress.json", json.dumps(progress, indent=2))


def dataset_fingerprint(dataset_id: str) -> str:
    """
    SHA-256 of the dataset's transitions (observations, actions, rewards, terminations, truncations, episodes).

    A dataset sb3-coql builds (``sb3coql/*``) is rebuilt on every fresh machine, and SAC's medium policy is not
    bit-for-bit reproducible across CPUs, so the same id can hold other data: a table must not mix runs of two builds.
    """
    data = load_offline_data(dataset_id)
    digest = hashlib.sha256()
    for array in (data.observations, data.actions, data.rewards, data.terminations, data.truncations, data.episode_ids):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def run_name(dataset_id: str, configuration: Configuration, seed: int) -> str:
    return f"{dataset_id.replace('/', '__')}__{configuration.slug}__seed{seed}"


def run_one(
    dataset_id: str,
    configuration: Configuration,
    seed: int,
    output_dir: Path,
    budget: Budget = QUICK,
    steps: int | None = None,
    n_eval_episodes: int | None = None,
    checkpoint_every: int = CHECKPOINT_EVERY,
    device: str = "auto",
    eval_every: int | None = None,
) -> dict[str, Any]:
    """
    Train and evaluate one (configuration, dataset, seed), or return its result if an earlier call finished it.

    :param budget: gradient steps and evaluation protocol (``steps``, ``n_eval_episodes`` and ``eval_every``
        override its values)
    :return: the run's result, also written to ``<output_dir>/<run name>.json``; the trained model is saved as
        ``<output_dir>/<run name>/model.zip``
    """
    name = run_name(dataset_id, configuration, seed)
    result_path, run_dir = output_dir / f"{name}.json", output_dir / name
    fingerprint = dataset_fingerprint(dataset_id)
    if result_path.is_file():
        finished = json.loads(result_path.read_text())
        if finished.get("budget", QUICK.name) != budget.name or steps not in (None, finished["gradient_steps"]):
            raise ValueError(
                f"{result_path} holds a {finished.get('budget', QUICK.name)} run of {finished['gradient_steps']} "
                f"steps, not the {budget.name} budget{f' of {steps} steps' if steps else ''} asked for. Fix: give "
                "each budget its own --output-dir."
            )
        if finished.get("dataset_fingerprint", fingerprint) != fingerprint:
            raise ValueError(
                f"{result_path} was trained on another build of {dataset_id} (data fingerprint "
                f"{finished['dataset_fingerprint'][:12]}, the stored dataset's is {fingerprint[:12]}). Fix: run with "
                "the dataset that run used, or give this build its own --output-dir."
            )
        return finished
    dataset = minari.load_dataset(dataset_id)
    gradient_steps, arguments, source = run_hyperparameters(configuration, dataset, budget, steps)
    n_episodes = n_eval_episodes or budget.n_eval_episodes
    eval_every = eval_every or budget.eval_every
    training_data = dataset_id
    if configuration.top_fraction is not None:
        training_data = top_episodes(dataset_id, configuration.top_fraction)
    algorithm: type[OfflineAlgorithm] = ALGORITHMS[configuration.algo]
    env = make_d4rl_env(dataset)
    checkpoint, progress_path = run_dir / "checkpoint.zip", run_dir / "progress.json"
    resumed_from, evaluations = None, []
    if checkpoint.is_file() and progress_path.is_file():
        progress = json.loads(progress_path.read_text())
        model = algorithm.load(checkpoint, env=env, dataset=training_data, device=device)
        resumed_from, train_seconds_before = model.num_timesteps, float(progress["train_seconds"])
        evaluations = progress.get("evaluations", [])
    else:
        model = algorithm("MlpPolicy", env, dataset=training_data, seed=seed, device=device, **arguments)
        train_seconds_before = 0.0

    def evaluate() -> dict[str, Any]:
        # The same seeded episodes at every evaluation, so that the curve compares checkpoints, not start states.
        result = evaluate_d4rl(model, dataset, env, n_episodes, deterministic=configuration.deterministic, seed=seed)
        return {
            "mean_normalized_score": result.mean_normalized_score,
            "normalized_scores": result.normalized_scores.tolist(),
            "returns": result.returns.tolist(),
        }

    callback = TrainingCheckpoint(
        run_dir, checkpoint_every, train_seconds_before, evaluate, eval_every, gradient_steps, evaluations
    )
    remaining = gradient_steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=callback, reset_num_timesteps=resumed_from is None, log_interval=0)
    train_seconds = callback.train_seconds
    started = time.perf_counter()
    final = {"step": int(model.num_timesteps), **evaluate()}
    curve = [*callback.evaluations, final]
    best = max(curve, key=lambda evaluation: evaluation["mean_normalized_score"])
    random_return, expert_return, reference_source = reference_scores(dataset)
    result = {
        "dataset": dataset_id,
        "label": configuration.label,
        "algo": configuration.algo,
        "seed": seed,
        "budget": budget.name,
        "gradient_steps": int(model.num_timesteps),
        "resumed_from_step": resumed_from,
        "train_seconds": round(train_seconds, 1),
        "gradient_steps_per_second": round(gradient_steps / train_seconds, 2) if train_seconds > 0 else None,
        "eval_seconds": round(time.perf_counter() - started, 1),
        "n_eval_episodes": n_episodes,
        "eval_every": eval_every,
        "selection": "deterministic" if configuration.deterministic else "stochastic",
        # The final evaluation, under both names: older results and the published numbers call it the score.
        "returns": final["returns"],
        "normalized_scores": final["normalized_scores"],
        "mean_normalized_score": final["mean_normalized_score"],
        "final_normalized_score": final["mean_normalized_score"],
        "std_normalized_score": float(np.std(final["normalized_scores"])),
        "best_normalized_score": best["mean_normalized_score"],
        "best_step": best["step"],
        "evaluations": [{"step": e["step"], "mean_normalized_score": e["mean_normalized_score"]} for e in curve],
        "training_data": training_data.source if configuration.top_fraction is not None else dataset_id,
        "dataset_fingerprint": fingerprint,
        "reference_returns": {"random": random_return, "expert": expert_return, "source": reference_source},
        "hyperparameters": {"source": source, **{key: repr(value) for key, value in arguments.items()}},
        "device": str(model.device),
        "date": utc_now(),
        # A table's runs may come from several invocations (it resumes), so each records the code it ran.
        "code": code_version(),
    }
    env.close()
    # The last checkpoint is the trained model: keep it beside the result, and the result marks the run finished.
    model.save(run_dir / "model.zip")
    atomic_write_text(result_path, json.dumps(result, indent=2))
    checkpoint.unlink(missing_ok=True)
    progress_path.unlink(missing_ok=True)
    return result


def bootstrap_interval(values: list[float]) -> tuple[float, float] | None:
    """
    The 95% bootstrap confidence interval of the mean of ``values`` (the per-seed scores; ``confidence.py``, as every
    benchmark: the same runs give the same interval); None for fewer than two values, which have no spread to resample.
    """
    _, lower, upper = interval_estimate(values)
    return None if lower is None else (lower, upper)


def summarize(
    results: list[dict[str, Any]], datasets: list[str], configurations: tuple[Configuration, ...]
) -> dict[str, Any]:
    """Per (dataset, configuration): the final and the best score over seeds, and the published numbers."""
    rows = []
    for dataset_id in datasets:
        cells = {}
        for configuration in configurations:
            runs = [r for r in results if r["dataset"] == dataset_id and r["label"] == configuration.label]
            # The score of a seed is its mean over the evaluation episodes; the spread is over seeds (D4RL papers).
            scores = [r["mean_normalized_score"] for r in runs]
            # Runs of the runner before it evaluated during training have no best: their cells show none.
            bests = [r["best_normalized_score"] for r in runs if r.get("best_normalized_score") is not None]
            cells[configuration.label] = {
                "mean": float(np.mean(scores)) if runs else None,
                "std": float(np.std(scores)) if runs else None,
                "ci": bootstrap_interval(scores),
                "best_mean": float(np.mean(bests)) if runs and len(bests) == len(runs) else None,
                "best_ci": bootstrap_interval(bests) if len(bests) == len(runs) else None,
                "seeds": [r["seed"] for r in runs],
                "gradient_steps": [r["gradient_steps"] for r in runs],
                "eval_every": sorted({r["eval_every"] for r in runs if "eval_every" in r}),
                "train_seconds": [r["train_seconds"] for r in runs],
                "eval_seconds": [r["eval_seconds"] for r in runs],
            }
        published_key = d4rl_name(dataset_id)
        fingerprints = {
            r["dataset_fingerprint"] for r in results if r["dataset"] == dataset_id and "dataset_fingerprint" in r
        }
        rows.append(
            {
                "dataset": dataset_id,
                "dataset_fingerprints": sorted(fingerprints),
                "same_data_as_d4rl": published_key,
                "diffusion_ql_published": DIFFUSION_QL_PUBLISHED.get(published_key) if published_key else None,
                "coql_published": COQL_PUBLISHED.get(published_key) if published_key else None,
                "cells": cells,
            }
        )
    return {"rows": rows, "configurations": [c.label for c in configurations]}


def _cell(cell: dict[str, Any]) -> str:
    if cell["mean"] is None:
        return "—"
    spread = f" ± {cell['std']:.1f}" if len(cell["seeds"]) > 1 else ""
    return f"{cell['mean']:.1f}{spread}"


def _with_interval(mean: float | None, interval: tuple[float, float] | None) -> str:
    if mean is None:
        return "—"
    return f"{mean:.1f}" + (f" [{interval[0]:.1f}, {interval[1]:.1f}]" if interval is not None else "")


def observation_handling(results: list[dict[str, Any]]) -> dict[str, str]:
    """Per configuration, whether its runs trained on normalised or raw observations (zoo entry or class default)."""
    handling: dict[str, set[str]] = {}
    for result in results:
        if "algo" not in result:  # a run file written before runs recorded their algorithm
            handling.setdefault(result["label"], set()).add("not recorded")
            continue
        normalized = result.get("hyperparameters", {}).get(
            "normalize_observations", constructor_default(result["algo"], "normalize_observations")
        )
        handling.setdefault(result["label"], set()).add("normalised" if normalized else "raw")
    return {label: " and ".join(sorted(kinds)) for label, kinds in handling.items()}


def markdown_table(report: dict[str, Any]) -> str:
    """
    The final scores beside the published Diffusion-QL / CoQL numbers (mean ± std over seeds, their form), then the
    final and best scores with 95% bootstrap intervals, then the cost of every run.
    """
    labels = report["configurations"]
    lines = [
        "Final score, mean ± std over seeds:",
        "",
        "| dataset | " + " | ".join(labels) + " | Diffusion-QL (published) | CoQL (published) |",
        "|---" * (len(labels) + 3) + "|",
    ]
    for row in report["rows"]:
        if row["same_data_as_d4rl"] is None:
            published = ["n/a: our dataset", "n/a: our dataset"]
        else:
            published = [row["diffusion_ql_published"] or "—", row["coql_published"] or "not in the paper's text"]
        lines.append(
            f"| {row['dataset']} | "
            + " | ".join(_cell(row["cells"][label]) for label in labels)
            + " | "
            + " | ".join(published)
            + " |"
        )
    observations = report.get("protocol", {}).get("observations", {})
    if observations:
        lines += ["", "Observations: " + "; ".join(f"{label} {kind}" for label, kind in observations.items()) + "."]
    for row in report["rows"]:
        if len(row.get("dataset_fingerprints", [])) > 1:
            lines += [
                "",
                f"**Warning: the runs of {row['dataset']} come from {len(row['dataset_fingerprints'])} builds of it.**",
            ]
    lines += [
        "",
        f"Final and best-during-training score, mean over seeds [{CONFIDENCE:.0%} bootstrap interval]:",
        "",
        "| dataset | configuration | final | best during training | seeds | evaluated every |",
        "|---|---|---|---|---|---|",
    ]
    for row, label, cell in _finished_cells(report, labels):
        lines.append(
            f"| {row['dataset']} | {label} | {_with_interval(cell['mean'], cell['ci'])} "
            f"| {_with_interval(cell['best_mean'], cell['best_ci'])} | {len(cell['seeds'])} "
            f"| {', '.join(map(str, cell['eval_every'])) or '—'} |"
        )
    lines += [
        "",
        "| dataset | configuration | seeds | gradient steps | train s | eval s |",
        "|---|---|---|---|---|---|",
    ]
    for row, label, cell in _finished_cells(report, labels):
        lines.append(
            f"| {row['dataset']} | {label} | {', '.join(map(str, cell['seeds']))} | "
            f"{', '.join(map(str, cell['gradient_steps']))} "
            f"| {', '.join(f'{s:.0f}' for s in cell['train_seconds'])} "
            f"| {', '.join(f'{s:.0f}' for s in cell['eval_seconds'])} |"
        )
    return "\n".join(lines) + "\n"


def _finished_cells(report: dict[str, Any], labels: list[str]):
    """(row, label, cell) of every cell of the report with at least one finished run, in table order."""
    for row in report["rows"]:
        for label in labels:
            if row["cells"][label]["mean"] is not None:
                yield row, label, row["cells"][label]


def learning_curves(results: list[dict[str, Any]], dataset_id: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, scores) of one row: the steps every seed evaluated, and the seeds' scores there, shape (seeds, steps)."""
    runs = [r for r in results if r["dataset"] == dataset_id and r["label"] == label and "evaluations" in r]
    if not runs:
        return np.zeros(0), np.zeros((0, 0))
    common = sorted(set.intersection(*({e["step"] for e in r["evaluations"]} for r in runs)))
    by_step = [{e["step"]: e["mean_normalized_score"] for e in r["evaluations"]} for r in runs]
    return np.asarray(common), np.asarray([[scores[step] for step in common] for scores in by_step])


def plot_learning_curves(report: dict[str, Any], path: Path) -> Path | None:
    """
    One panel per dataset: every row's normalised score against gradient steps (mean over seeds, shaded from the
    lowest to the highest seed), filtered BC dashed. Needs matplotlib (the ``plots`` extra); None without it.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install -e .[plots]): no learning curves drawn", file=sys.stderr)
        return None
    datasets = [row["dataset"] for row in report["rows"]]
    figure, axes = plt.subplots(1, len(datasets), figsize=(6 * len(datasets), 4.5), squeeze=False)
    for axis, dataset_id in zip(axes[0], datasets, strict=True):
        for label in report["configurations"]:
            steps, scores = learning_curves(report["runs"], dataset_id, label)
            if len(steps) == 0:
                continue
            style = "--" if label.startswith("Filtered BC") else "-"
            seeds = f"{len(scores)} seed{'s' if len(scores) > 1 else ''}"
            (line,) = axis.plot(
                steps, scores.mean(axis=0), style, marker="o", markersize=3, label=f"{label} ({seeds})"
            )
            if len(scores) > 1:
                axis.fill_between(steps, scores.min(axis=0), scores.max(axis=0), color=line.get_color(), alpha=0.15)
        axis.set_title(dataset_id)
        axis.set_xlabel("gradient steps")
        axis.set_ylabel("D4RL-normalised score")
        axis.grid(alpha=0.3)
    for axis in axes[0]:
        axis.legend(fontsize=7, loc="best")
    figure.suptitle(f"{report['budget']} budget: mean over each row's finished seeds, shaded from lowest to highest")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--datasets", nargs="+", default=None, help="Minari ids (default: every local D4RL-task dataset)"
    )
    parser.add_argument(
        "--algos", nargs="+", default=None, help="configuration labels or slugs to run (default: every row)"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    budgets = parser.add_mutually_exclusive_group()
    budgets.add_argument(
        "--medium", action="store_true", help=f"{MEDIUM.gradient_steps} steps, evaluated every {MEDIUM.eval_every}"
    )
    budgets.add_argument(
        "--full", action="store_true", help="paper budgets: the zoo configs' n_timesteps, T as configured"
    )
    parser.add_argument("--steps", type=int, default=None, help="gradient steps per run (overrides the budget's)")
    parser.add_argument("--eval-every", type=int, default=None, help="gradient steps between evaluations")
    parser.add_argument("--n-eval-episodes", type=int, default=None)
    parser.add_argument("--checkpoint-every", type=int, default=CHECKPOINT_EVERY)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--output-dir", default="/tmp/d4rl_table_runs", help="one JSON (and checkpoint) per run")
    parser.add_argument("--table", default=str(RESULTS / "d4rl_table"), help="writes <table>.json and .md")
    parser.add_argument("--figure", default=None, help="learning curves (default: docs/<table name>_curves.png)")
    parser.add_argument(
        "--report-only", action="store_true", help="report the finished runs of --output-dir, train none"
    )
    args = parser.parse_args(argv)

    budget = FULL if args.full else MEDIUM if args.medium else QUICK
    datasets = args.datasets or discover_datasets()
    if not datasets:
        sys.exit(
            f"No D4RL-task dataset is stored in {get_dataset_path()}. Fix: pass --datasets, build one "
            "(python -m sb3_coql.datasets build ...) or copy Minari's D4RL datasets there."
        )
    configurations = tuple(
        c for c in CONFIGURATIONS if args.algos is None or c.label in args.algos or c.slug in args.algos
    )
    output_dir = Path(args.output_dir)
    results = []
    for dataset_id in datasets:
        for configuration in configurations:
            for seed in args.seeds:
                if args.report_only:
                    finished = output_dir / f"{run_name(dataset_id, configuration, seed)}.json"
                    if finished.is_file():
                        results.append(json.loads(finished.read_text()))
                    continue
                result = run_one(
                    dataset_id,
                    configuration,
                    seed,
                    output_dir,
                    budget,
                    args.steps,
                    args.n_eval_episodes,
                    args.checkpoint_every,
                    args.device,
                    args.eval_every,
                )
                best = result.get("best_normalized_score")
                print(
                    f"{dataset_id} | {configuration.label} | seed {seed}: final {result['mean_normalized_score']:.1f}"
                    + (f", best {best:.1f} at step {result['best_step']}" if best is not None else "")
                    + f" ({result['gradient_steps']} steps, {result['train_seconds']:.0f} s train, "
                    f"{result['eval_seconds']:.0f} s final eval)",
                    flush=True,
                )
                results.append(result)
    report = {
        **run_metadata("d4rl_table", device=args.device),
        "budget": budget.name,
        "protocol": {
            "gradient_steps": args.steps or budget.gradient_steps or "zoo configs' n_timesteps",
            "eval_every": args.eval_every or budget.eval_every,
            "n_eval_episodes": args.n_eval_episodes or budget.n_eval_episodes,
            "selection": "stochastic (softmax over Q) for candidate-selecting methods; IQL: the Gaussian's mean",
            "interval": f"{CONFIDENCE:.0%} {METHOD} over seeds ({CELL_REPS} resamples)",
            "observations": observation_handling(results),
        },
        "seeds": args.seeds,
        **summarize(results, datasets, configurations),
        "runs": results,
    }
    table = Path(args.table)
    write_report(report, table, markdown_table(report))
    plot_learning_curves(report, Path(args.figure) if args.figure else DOCS / f"{table.name}_curves.png")


if __name__ == "__main__":
    main()
