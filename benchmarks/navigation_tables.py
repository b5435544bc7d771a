"""The navigation tables (issue 13): every configuration x dataset x seed trained offline on the four navigation
datasets and evaluated under one protocol, with learning curves and 95% intervals, in the env each dataset was
recorded in: ``sb3_coql/Navigation-v0`` for ``navigation/*-v1`` (the tables' datasets), ``sb3_coql/Navigation-v1``
(the goal disc with half a step of slack) for ``navigation/*-v2`` (``--datasets``).

Tables (``--table``):

- ``single``: single actions (H = 1), the seven configurations: CoQL, CoQL without the consistent critic,
  DiffusionQL, EDP, IDQL, DiffusionBC and IQL;
- ``chunked``: the paper's Tables 2-3, action chunks (``--chunk-size`` H = 4, ``--n-action-steps`` k = 2): BC
  (DiffusionBC), IDQL, CoQL without the consistent critic and CoQL;
- ``chunk-sweep``: CoQL and IDQL with H in (1, 2, 4, 8), k = max(1, H // 2), on one dataset (``--datasets``,
  default ``navigation/noisy-v1``), so that the chunk size is chosen from evidence;
- ``eta-sweep``: DiffusionQL and EDP with their Q-loss weight eta at the class default (1 and 2, their authors'
  locomotion values) and at 0.05 and 0.2, single actions, on every dataset, on one tuning seed (0). Their authors
  choose eta per dataset (Diffusion-QL's table: 0.005 for Kitchen, 1 for locomotion), and where the data has one
  action per state (nav-opt) nothing in it bounds the Q-gradient the actor follows. The report names the best eta
  per dataset beside the zoo config's (``per_dataset``), which the single table trains with on its five seeds.
- ``coql-weights``: CoQL with Eq. 11's weight on the policy's reverse step (the paper) and on the data's action
  noised to t - 1 (``weighted_action="forward"``), single actions, beside IDQL and DiffusionBC (the single table's
  runs). The reverse step depends on the data's action only through a_t, which leaves the weighted regression's
  minimiser at behaviour cloning's.

Protocol, the same for every run (one function, :func:`train_and_evaluate`, trains every run of every table):

- hyperparameters from ``sb3_coql/zoo/configs/<algo>.yml`` (``load_hyperparameters``, the dataset's env's entry);
  the actor's cosine learning-rate decay (IQL, IDQL, DiffusionBC) spans the run's budget, whatever it is;
- SB3's ``EvalCallback`` evaluates every ``eval_freq`` gradient steps with each method's protocol on a
  ``Monitor``-wrapped env seeded once at ``seed + 1000``, reading success from ``info["is_success"]``: the curve;
- the protocol is the paper's stochastic energy-based selection (``deterministic=False``: a softmax over Q of the N
  candidates, Section 4.4); IDQL with ``selection="softmax"``, as the CoQL paper describes its IDQL baseline; the
  other settings (temperature, standardisation, N) are each algorithm's defaults, recorded in every run;
  DiffusionBC samples once (nothing to select); IQL acts with its Gaussian's mean (``deterministic=True``), as IQL's
  own evaluation does (``temperature=0.0``; runs recorded before 2026-12-24 sampled it, ``Variant.deterministic``);
- at the end, ``n_final_episodes`` episodes with the protocol (the tables' first numbers) and as many with the
  other selection, for comparison: the arg-max over Q (``deterministic=True``; DiffusionBC: the densest of
  ``n_action_samples`` samples, its mode as they estimate it; runs recorded before that rule drew one sample), for
  IQL a sample of its Gaussian; the best evaluation of the curve by mean return is stored too ("online model
  selection": it picks the checkpoint with the evaluation episodes themselves, so it is optimistic);
- a cell is the mean over seeds with a 95% stratified-bootstrap confidence interval (``rliable``); CoQL and IDQL are
  compared per dataset with both intervals and rliable's probability of improvement P(CoQL > IDQL).

Resumable: every run writes ``<runs-dir>/<configuration>__<dataset>__H<H>_k<k>__seed<seed>__<budget>.json``
(atomically) as soon as it finishes; running the same command again skips the runs already there. A run with the
same training finished for another table or another row (CoQL and IDQL on navigation/noisy-v1 at H = 1 or H = 4,
k = 2; DiffusionQL and EDP at the eta the zoo config gives a dataset: the same algorithm, dataset, chunking, seed,
budget and resolved constructor arguments) is copied under this row's name instead of trained again.
``--workers`` trains runs in parallel spawned processes, one torch thread each, seed by seed. ``--report-only`` trains
nothing and writes the tables and the figure from the run files present (a missing cell shows as an en dash).

    python benchmarks/navigation_tables.py --table single                 # quick budget, every core
    python benchmarks/navigation_tables.py --table chunked
    python benchmarks/navigation_tables.py --table chunk-sweep
    python benchmarks/navigation_tables.py --table eta-sweep
    python benchmarks/navigation_tables.py --table coql-weights
    python benchmarks/navigation_tables.py --table single --full          # the full budget
    python benchmarks/navigation_tables.py --table single --report-only   # tables + figure from the runs present

Writes ``benchmarks/results/navigation/<table>.{json,md}`` (runs in ``benchmarks/results/navigation/<table>/runs``)
and ``docs/navigation_<table>.png``: success rate and return against gradient steps, one panel per dataset.
"""

import argparse
import inspect
import json
import os
import re
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from sb3_coql.common.offline_algorithm import cosine_decay
from sb3_coql.datasets.navigation import navigation_env_id
from sb3_coql.envs.navigation import optimal_return
from sb3_coql.files import atomic_write_text

# results_io sits beside this script; its folder is on sys.path when the script runs, not when a test loads the
# file by path (tests/test_navigation_tables.py).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from confidence import CONFIDENCE, curve_interval, interval_estimate, probability_of_improvement
from curves import CurveCallback
from results_io import DOCS, REPO, RESULTS, code_version, run_metadata, utc_now, write_report

# The env of the tables' datasets (navigation/*-v1); a run trains, is evaluated and takes its zoo entry in the env
# its dataset was recorded in (navigation_env_id: version 1 of the env for navigation/*-v2).
ENV_ID = "sb3_coql/Navigation-v0"
DATASETS = ("navigation/opt-v1", "navigation/noisy-v1", "navigation/slow-v1", "navigation/slow-noisy-v1")
SWEEP_DATASET = "navigation/noisy-v1"
# The eta sweep tunes on one seed, on every dataset (as Diffusion-QL's authors tune eta per dataset); the single
# table then reports the chosen eta on its five seeds, the tuning seed among them.
ETA_SWEEP_SEEDS = (0,)
# The best return any policy can reach from the start (26 steps at the action box's full speed, the last one onto
# the goal): nav-opt's demonstrations, proven minimal in tests/test_navigation.py.
OPTIMAL_RETURN = optimal_return()
NAVIGATION_RESULTS = RESULTS / "navigation"
TABLES = ("single", "chunked", "chunk-sweep", "eta-sweep", "coql-weights")
SWEEP_CHUNK_SIZES = (1, 2, 4, 8)
# The eta sweep's values besides each algorithm's zoo value: a BC-dominated and an intermediate weight.
SWEEP_ETAS = (0.05, 0.2)
# The tables' mark for a cell without a finished run (an en dash).
MISSING = "\u2013"
# How a budget is read from the curves: a cell's curve has flattened unless the change of its per-seed mean between
# the last fifth of the budget's evaluations and the fifth before has a 95% interval that excludes 0 *and* is at
# least a material change (one episode in 20 of success, 5 of return: about one extra step per episode).
LATE_WINDOW = 0.2
MATERIAL_CHANGE = {"success_rate": 0.05, "mean_return": 5.0}
# Verdict words (up, down, level) for a curve's last fifth and for a longer budget against a shorter one.
CURVE_VERDICTS = ("rising", "falling", "flat")
BUDGET_VERDICTS = ("higher", "lower", "level")


@dataclass(frozen=True)
class Variant:
    """
    One row of a table: an algorithm with the arguments that make it this configuration, and its chunking.

    :param label: the row's name in this table
    :param algo: the algorithm's short name (``sb3_coql.ALGORITHMS``)
    :param arguments: constructor arguments over the zoo config's
    :param chunk_size: H, actions per chunk
    :param n_action_steps: k, actions executed before replanning
    :param top_fraction: train on this share of the dataset's best episodes by return
        (``sb3_coql.datasets.top_episodes``; filtered BC); None: every episode
    :param deterministic: its authors evaluate with ``predict(deterministic=True)`` (IQL: its Gaussian's mean), so
        its curve and its protocol column do, and ``deterministic=False`` is its comparison column; False: the
        paper's stochastic energy-based selection is the protocol, the arg-max the comparison
    """

    label: str
    algo: str
    arguments: dict[str, Any] = field(default_factory=dict)
    chunk_size: int = 1
    n_action_steps: int = 1
    top_fraction: float | None = None
    deterministic: bool = False

    @property
    def key(self) -> str:
        """What the run trains, whatever the table calls it: algorithm, arguments and episode filter
        (``coql__use_consistent_critic-False``, ``diffusion_bc__top-0.1``)."""
        parts = [self.algo, *(f"{name}-{key_text(value)}" for name, value in sorted(self.arguments.items()))]
        if self.top_fraction is not None:
            parts.append(f"top-{self.top_fraction:g}")
        return "__".join(parts)


def key_text(value: Any) -> str:
    """An argument's value in a file name: dicts (``policy_kwargs``) as ``name-value`` pairs, sorted."""
    if isinstance(value, dict):
        return "-".join(f"{name}-{key_text(inner)}" for name, inner in sorted(value.items()))
    return str(value)


@dataclass(frozen=True)
class Budget:
    """
    How long every run trains and how it is evaluated.

    :param name: "quick", "full" or "custom" (a budget changed on the command line)
    :param steps: gradient steps per run
    :param eval_freq: gradient steps between the curve's evaluations
    :param n_eval_episodes: episodes per evaluation of the curve
    :param n_final_episodes: episodes of each final evaluation (the protocol and the comparison)
    :param seeds: the seeds of every cell
    """

    name: str
    steps: int
    eval_freq: int
    n_eval_episodes: int
    n_final_episodes: int
    seeds: tuple[int, ...]


SEEDS = (0, 1, 2, 3, 4)
# The zoo configs' 10k steps, the curve every 1000 on 10 episodes. Measured on the 2-core machine under load (a
# 200-step smoke run, one torch thread), gradient steps/s: CoQL ~30, CoQL without the consistent critic ~43,
# DiffusionQL ~10, EDP ~11, IDQL ~47, DiffusionBC ~95, IQL ~55, and ~10 ms per evaluation step for the methods that
# score 50-64 candidates. So a quick run costs about 7, 5, 19, 17, 5, 2 and 3 min; one (dataset, seed) of the single
# table ~1 core-hour, the whole table (4 datasets x 5 seeds) ~20 core-hours, the chunked one ~7, the sweep ~4 (~2
# when the other two tables' CoQL and IDQL runs are reused).
QUICK = Budget("quick", 10_000, 1000, 10, 50, SEEDS)
# Three times the zoo configs' budget, for the curves to flatten; the curve every 2000 steps on 20 episodes.
# About 3x the quick budget's cost.
FULL = Budget("full", 30_000, 2000, 20, 50, SEEDS)
# By name, for the scripts that study the tables' runs at either budget (``--budget``).
BUDGETS = {budget.name: budget for budget in (QUICK, FULL)}

COQL = Variant("CoQL", "coql")
# DiffusionBC's arg-max column (``deterministic=True``), as its runs record it.
DENSEST_RULE = "the densest of its samples"
# What a run that recorded no selection settings played, by algorithm (any other: no candidates to choose from).
NO_SELECTION = {
    "diffusion_bc": "one sample, arg-max too (recorded before deterministic=True took the densest of N samples)",
}
# Eq. 11's weight on the data's action noised to t - 1 instead of the policy's reverse step (beyond the paper).
COQL_FORWARD_WEIGHTS = Variant("CoQL, forward weights", "coql", {"weighted_action": "forward"})
COQL_NO_CONSISTENT_CRITIC = Variant("CoQL, no consistent critic", "coql", {"use_consistent_critic": False})
# The softmax over Q the CoQL paper describes for its IDQL baseline (IDQL's own default draws by expectile weights).
IDQL = Variant("IDQL", "idql", {"selection": "softmax"})
# Behaviour cloning on the best episodes only ("%BC", Chen et al. 2021): the bar an offline RL method must clear.
FILTERED_BC = (
    Variant("Filtered BC, top 10%", "diffusion_bc", top_fraction=0.1),
    Variant("Filtered BC, top 50%", "diffusion_bc", top_fraction=0.5),
)
SINGLE = (
    COQL,
    COQL_NO_CONSISTENT_CRITIC,
    Variant("DiffusionQL", "diffusion_ql"),
    Variant("EDP", "edp"),
    IDQL,
    Variant("DiffusionBC", "diffusion_bc"),
    # IQL's own evaluation acts with its Gaussian's mean (implicit_q_learning, evaluation.py:14: temperature=0.0).
    Variant("IQL", "iql", deterministic=True),
    *FILTERED_BC,
)
# The Q-gradient methods, whose Q-loss weight the eta sweep varies.
Q_GRADIENT = tuple(variant for variant in SINGLE if variant.algo in ("diffusion_ql", "edp"))
# The paper's order and names (Tables 2-3).
CHUNKED = (Variant("BC", "diffusion_bc"), *FILTERED_BC, IDQL, COQL_NO_CONSISTENT_CRITIC, COQL)


def sweep_n_action_steps(chunk_size: int) -> int:
    """k of the H sweep: half of every chunk is executed before replanning (k = max(1, H // 2))."""
    return max(1, chunk_size // 2)


def algorithm_class(algo: str) -> type:
    from sb3_coql import ALGORITHMS

    return ALGORITHMS[algo]


def class_default(algo: str, name: str) -> Any:
    """The default of the algorithm's constructor argument ``name`` (DiffusionQL's eta 1, EDP's 2: their authors'
    locomotion values)."""
    return inspect.signature(algorithm_class(algo)).parameters[name].default


def zoo_value(algo: str, name: str, dataset: str) -> Any:
    """A hyperparameter as a navigation run on ``dataset`` gets it: the zoo config's entry for the dataset's env
    (with its ``per_dataset`` values), else the class default."""
    from sb3_coql.common.hyperparameters import load_hyperparameters

    _, hyperparameters = load_hyperparameters(algo, navigation_env_id(dataset), dataset=dataset)
    return hyperparameters.get(name, class_default(algo, name))


def table_variants(
    table: str,
    chunk_size: int = 4,
    n_action_steps: int = 2,
    chunk_sizes: Sequence[int] = SWEEP_CHUNK_SIZES,
    etas: Sequence[float] = SWEEP_ETAS,
) -> list[Variant]:
    """
    The rows of one table.

    :param table: "single", "chunked", "chunk-sweep", "eta-sweep" or "coql-weights"
    :param chunk_size: H of the chunked table
    :param n_action_steps: k of the chunked table
    :param chunk_sizes: the H values of the sweep
    :param etas: the eta values of the eta sweep, besides each algorithm's zoo value
    """
    if table == "single":
        return list(SINGLE)
    if table == "chunked":
        return [replace(variant, chunk_size=chunk_size, n_action_steps=n_action_steps) for variant in CHUNKED]
    if table == "chunk-sweep":
        return [
            replace(
                variant,
                label=f"{variant.label}, H = {size}, k = {sweep_n_action_steps(size)}",
                chunk_size=size,
                n_action_steps=sweep_n_action_steps(size),
            )
            for variant in (COQL, IDQL)
            for size in chunk_sizes
        ]
    if table == "eta-sweep":
        # Each eta given explicitly, so a row means one eta on every dataset; the single table's runs at the same eta
        # (the class default, or a per_dataset value of the zoo config) are the same runs and are reused.
        return [
            replace(variant, label=f"{variant.label}, eta = {eta:g}{note}", arguments={"eta": eta})
            for variant in Q_GRADIENT
            for eta, note in ((class_default(variant.algo, "eta"), " (default)"), *((eta, "") for eta in etas))
        ]
    if table == "coql-weights":
        # The paper's CoQL, IDQL and DiffusionBC are the single table's runs.
        return [COQL, COQL_FORWARD_WEIGHTS, IDQL, Variant("DiffusionBC", "diffusion_bc")]
    raise ValueError(f"Unknown table {table!r}: choose one of {list(TABLES)}")


def short_name(dataset: str) -> str:
    """``navigation/slow-noisy-v1`` -> ``nav-slow-noisy``, the paper's column names."""
    return "nav-" + re.sub(r"-v\d+$", "", dataset.split("/")[-1])


def run_name(variant: Variant, dataset: str, seed: int, budget: str) -> str:
    """File name of one run's JSON: what it trains, on which dataset, chunking, seed and budget."""
    return (
        f"{variant.key}__{dataset.replace('/', '_')}__H{variant.chunk_size}_k{variant.n_action_steps}"
        f"__seed{seed}__{budget}.json"
    )


def missing_runs(
    runs_dir: Path, variants: Sequence[Variant], datasets: Sequence[str], seeds: Sequence[int], budget: str
) -> list[tuple[Variant, str, int, Path]]:
    """(variant, dataset, seed, path) of every run a diagnosis script has not written into ``runs_dir`` yet, seed by
    seed, for the scripts that resume from their run files without the tables' planning."""
    planned = (
        (variant, dataset, seed, runs_dir / run_name(variant, dataset, seed, budget))
        for seed in seeds for dataset in datasets for variant in variants
    )
    return [run for run in planned if not run[3].exists()]


def run_spec(variant: Variant, dataset: str, seed: int, budget: Budget) -> dict[str, Any]:
    """Everything that makes two runs the same run (a finished run is reused only if its spec is this one)."""
    # The episode filter and the deterministic protocol only where they are, so the other runs' specs are unchanged.
    selection = {} if variant.top_fraction is None else {"top_fraction": variant.top_fraction}
    protocol = {"deterministic": True} if variant.deterministic else {}
    return {
        "algo": variant.algo,
        **selection,
        **protocol,
        "arguments": variant.arguments,
        "chunk_size": variant.chunk_size,
        "n_action_steps": variant.n_action_steps,
        "dataset": dataset,
        "seed": seed,
        "steps": budget.steps,
        "eval_freq": budget.eval_freq,
        "n_eval_episodes": budget.n_eval_episodes,
        "n_final_episodes": budget.n_final_episodes,
    }


# ----------------------------------------------------------------------------------------------- one run


def best_evaluation(curve: dict[str, list]) -> dict[str, Any] | None:
    """The curve's best evaluation by mean return, success rate breaking ties; None for an empty curve."""
    if not curve["gradient_steps"]:
        return None
    index = max(range(len(curve["gradient_steps"])), key=lambda i: (curve["mean_return"][i], curve["success_rate"][i]))
    return {
        "gradient_steps": curve["gradient_steps"][index],
        "success_rate": curve["success_rate"][index],
        "mean_return": curve["mean_return"][index],
        "selected_by": "online model selection: the curve's best evaluation by mean return (optimistic: the same "
        "episodes choose the checkpoint and score it)",
    }


def run_arguments(spec: dict[str, Any]) -> dict[str, Any]:
    """The constructor arguments of a run: the zoo config's entry for its dataset's env, the variant's and the
    chunking."""
    import sb3_coql  # noqa: F401  (registers the env and the navigation datasets)
    from sb3_coql import ALGORITHMS
    from sb3_coql.common.hyperparameters import load_hyperparameters, without_online_settings

    # Offline runs: the zoo entry's fine-tuning settings change nothing, so they neither enter nor invalidate a run.
    _, hyperparameters = load_hyperparameters(spec["algo"], navigation_env_id(spec["dataset"]), dataset=spec["dataset"])
    hyperparameters = without_online_settings(hyperparameters)
    parameters = inspect.signature(ALGORITHMS[spec["algo"]]).parameters
    if "actor_lr_decay" in parameters and {**hyperparameters, **spec["arguments"]}.get(
        "actor_lr_decay", parameters["actor_lr_decay"].default
    ):
        # The actor's learning-rate decay (IQL, IDQL and BC by default) spans the run's budget, whatever it is.
        hyperparameters["actor_lr_decay_steps"] = spec["steps"]
    arguments = {**hyperparameters, **spec["arguments"]}
    if spec["chunk_size"] > 1:
        arguments.update(chunk_size=spec["chunk_size"], n_action_steps=spec["n_action_steps"])
    return arguments


def recorded_arguments(arguments: dict[str, Any]) -> dict[str, Any]:
    """``arguments`` as a run's JSON records them (``hyperparameters``)."""
    return json.loads(json.dumps(arguments, default=repr))


def train_and_evaluate(job: dict[str, Any]) -> dict[str, Any]:
    """One run, the same for every table: train one configuration on one dataset with its curve (its protocol),
    evaluate it with the stochastic and the deterministic selection, write its JSON to ``job["path"]`` and return
    it."""
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import sb3_coql  # noqa: F401  (registers the env and the navigation datasets)
    from sb3_coql import ALGORITHMS
    from sb3_coql.common.evaluation import evaluate_with_success
    from sb3_coql.common.policies import DiffusionPolicy
    from sb3_coql.datasets import load_offline_data, top_episodes

    th.set_num_threads(1)
    started_at, wall_start = utc_now(), time.perf_counter()
    spec, seed, steps = job["spec"], job["spec"]["seed"], job["spec"]["steps"]
    algorithm = ALGORITHMS[spec["algo"]]
    arguments = run_arguments(spec)
    env_id = navigation_env_id(spec["dataset"])
    env = gym.make(env_id)
    data = load_offline_data(spec["dataset"], env.observation_space, env.action_space)
    # Filtered BC trains on the best episodes; the demonstrations row stays the whole dataset.
    training_data = data if spec.get("top_fraction") is None else top_episodes(data, spec["top_fraction"])
    model = algorithm("MlpPolicy", env, dataset=training_data, seed=seed, device=job["device"], **arguments)

    eval_env = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
    eval_env.seed(seed + 1000)
    with tempfile.TemporaryDirectory(prefix="navigation_eval_") as log_dir:
        # A diagnosis's extra measurement at every evaluation (benchmarks/navigation_coql_stability.py).
        probe = job.get("probe")
        callback = CurveCallback(
            eval_env, spec["n_eval_episodes"], spec["eval_freq"], os.path.join(log_dir, "evaluations"),
            on_evaluation=None if probe is None else lambda: probe(model),
            deterministic=spec.get("deterministic", False),
        )
        start = time.perf_counter()
        model.learn(steps, callback=callback)
        learn_seconds = time.perf_counter() - start
    curve = callback.curve()
    if job.get("model_path"):
        # A diagnosis keeps the model it studies (benchmarks/navigation_opt_failures.py); the tables keep none.
        model.save(job["model_path"])

    final, start = {}, time.perf_counter()
    for name, deterministic in (("stochastic", False), ("argmax", True)):
        final_env = Monitor(gym.make(env_id))
        final_env.reset(seed=seed + 1000)
        result = evaluate_with_success(model, final_env, spec["n_final_episodes"], deterministic=deterministic)
        final[name] = {
            "deterministic": deterministic,
            "success_rate": result.success_rate,
            "mean_return": result.mean_return,
            "std_return": result.std_return,
            "mean_length": float(np.mean(result.lengths)),
            "returns": result.returns.tolist(),
            "successes": result.successes.astype(int).tolist(),
        }
    final_seconds = time.perf_counter() - start
    policy = model.policy
    # Only a policy with a critic selects among candidates; DiffusionBC samples once, and for its arg-max takes the
    # densest of N samples; IQL acts with its Gaussian's mean or a sample of it.
    if isinstance(policy, DiffusionPolicy) and not policy.use_critic:
        selection = {"arg-max": DENSEST_RULE, "n_action_samples": policy.n_action_samples}
    else:
        selection = {
            name: getattr(policy, name)
            for name in ("selection", "selection_temperature", "standardize_selection", "n_action_samples")
            if getattr(policy, "use_critic", False) and hasattr(policy, name)
        }
    record = {
        "name": Path(job["path"]).name,
        "configuration": job["label"],
        "variant": job["key"],
        **spec,
        "budget": job["budget"],
        "spec": spec,
        "selection": selection,
        "hyperparameters": recorded_arguments(arguments),
        "hyperparameter_source": f"sb3_coql/zoo/configs/{spec['algo']}.yml[{env_id}]",
        "device": str(model.device),
        "train_seconds": round(learn_seconds - callback.eval_seconds, 1),
        "eval_seconds": round(callback.eval_seconds + final_seconds, 1),
        "wall_seconds": round(time.perf_counter() - wall_start, 1),
        "curve": curve,
        "final": final,
        # Which final evaluation is the method's own protocol (the curve's selection); the other is its comparison.
        "protocol": "argmax" if spec.get("deterministic", False) else "stochastic",
        "best_during_training": best_evaluation(curve),
        "demonstrations": demonstration_summary(data),
        **({} if training_data is data else {"trained_on": demonstration_summary(training_data)}),
        "started": started_at,
        "finished": utc_now(),
        # A table's runs may come from several invocations (it resumes), so each records the code it ran.
        "code": code_version(),
    }
    atomic_write_text(job["path"], json.dumps(record, indent=2) + "\n")
    stochastic, argmax = final["stochastic"], final["argmax"]
    print(
        f"{job['label']} on {spec['dataset']} seed {seed}: success {stochastic['success_rate']:.2f} (arg-max "
        f"{argmax['success_rate']:.2f}), return {stochastic['mean_return']:.1f} (arg-max {argmax['mean_return']:.1f})"
        f" ({record['train_seconds']:.0f} s train, {record['eval_seconds']:.0f} s eval)",
        flush=True,
    )
    return record


def demonstration_summary(data) -> dict[str, Any]:
    """Success rate and return of a dataset's own episodes (the tables' demonstrations row)."""
    returns = data.episode_returns
    successes = data.episode_successes
    return {
        "success_rate": float(np.mean(successes)) if successes is not None else None,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        SUCCESS_RETURN: success_return(returns, successes),
        "n_episodes": len(returns),
    }


def success_return(returns: Sequence[float], successes: Sequence[bool] | None) -> float | None:
    """Mean return of the episodes that reached the goal (None without any): how fast, apart from how often."""
    if successes is None or not np.any(successes):
        return None
    return float(np.mean(np.asarray(returns, dtype=float)[np.asarray(successes, dtype=bool)]))


# ----------------------------------------------------------------------------------------------- planning


def plan_runs(
    variants: Sequence[Variant],
    datasets: Sequence[str],
    budget: Budget,
    runs_dir: Path,
    reuse_dirs: Sequence[Path] = (),
    device: str = "auto",
    allow_stale: bool = False,
) -> tuple[list[dict], list[dict]]:
    """
    The jobs still to train and the runs already finished, seed by seed (so that a budget cut short still has every
    configuration on the same seeds), the slowest configurations of each seed first. A run that trained the same
    thing (``same_training``), finished for another table (``reuse_dirs``) or for another row of this one, is copied
    into ``runs_dir`` under this row's name instead of trained again.

    :param allow_stale: count runs trained with hyperparameters the zoo config no longer gives (``--report-only``
        on a folder of archived runs), with a warning, instead of refusing them
    :raises SystemExit: when ``runs_dir`` holds a run of the same name with other settings
    """
    slowest_first = ("coql", "diffusion_ql", "edp", "idql", "iql", "diffusion_bc")
    cost_order = {algo: rank for rank, algo in enumerate(slowest_first)}
    jobs, finished = [], []
    for seed in budget.seeds:
        ordered = sorted(variants, key=lambda v: (cost_order.get(v.algo, 0), -v.chunk_size))
        for variant in ordered:
            for dataset in datasets:
                name = run_name(variant, dataset, seed, budget.name)
                path, spec = runs_dir / name, run_spec(variant, dataset, seed, budget)
                if path.exists():
                    run = json.loads(path.read_text())
                    if run["spec"] != spec:
                        raise SystemExit(
                            f"{path} was run with other settings ({different_settings(run['spec'], spec)}) than the "
                            f"ones asked for. Fix: give this budget its own --runs-dir, or delete the file to train it "
                            "again."
                        )
                    stale = stale_arguments(run, spec)
                    if stale and allow_stale:
                        print(f"warning: {path.name} was trained with other hyperparameters: {stale}", flush=True)
                    elif stale:
                        raise SystemExit(
                            f"{path} was trained with hyperparameters the zoo config no longer gives ({stale}). Fix: "
                            "move the stale runs out of the runs folder (keep them if a report cites them) or "
                            "delete them, and run again."
                        )
                    finished.append(run)
                    continue
                reused = reusable_run(name, spec, [*reuse_dirs, runs_dir])
                if reused is not None:
                    run = reused_as(json.loads(reused.read_text()), variant, name, spec)
                    # The run's first home, where a chain of copies began.
                    run.setdefault(
                        "reused_from", str(reused.relative_to(REPO) if reused.is_relative_to(REPO) else reused)
                    )
                    atomic_write_text(path, json.dumps(run, indent=2) + "\n")
                    finished.append(run)
                    continue
                jobs.append(
                    {
                        "label": variant.label, "key": variant.key, "spec": spec, "budget": budget.name,
                        "device": device, "path": str(path),
                    }
                )
    return jobs, finished


def reused_as(run: dict[str, Any], variant: Variant, name: str, spec: dict[str, Any]) -> dict[str, Any]:
    """A finished run relabelled as the row ``variant`` of this table (``same_training`` holds), its training
    record unchanged."""
    return {
        **run, **spec, "name": name, "configuration": variant.label, "variant": variant.key, "spec": spec,
    }


def stale_arguments(run: dict[str, Any], spec: dict[str, Any]) -> str:
    """What differs between the arguments ``run`` was trained with and those ``spec`` resolves to today."""
    found, wanted = run.get("hyperparameters", {}), recorded_arguments(run_arguments(spec))
    # An argument one side leaves to the class default and the other gives as that default is the same setting.
    parameters = inspect.signature(algorithm_class(spec["algo"])).parameters
    defaults = {
        name: recorded_arguments({name: parameters[name].default})[name]
        for name in {*found, *wanted} if name in parameters
    }
    return different_settings({**defaults, **found}, {**defaults, **wanted})


def different_settings(found: dict[str, Any], wanted: dict[str, Any]) -> str:
    """Every key whose value differs between two settings (one missing counts as None), as ``key found instead of
    wanted``; empty when they agree."""
    changed = sorted(key for key in {*found, *wanted} if found.get(key) != wanted.get(key))
    return ", ".join(f"{key} {found.get(key)!r} instead of {wanted.get(key)!r}" for key in changed)


def same_training(run: dict[str, Any], spec: dict[str, Any]) -> bool:
    """Whether ``run`` trained what ``spec`` asks for: the same algorithm, dataset, chunking, seed and budget, and
    the same constructor arguments once the zoo config is applied (an eta given by a table's row and the same eta
    given by the zoo config's ``per_dataset`` entry are one run)."""
    found = run.get("spec", {})
    if {k: v for k, v in found.items() if k != "arguments"} != {k: v for k, v in spec.items() if k != "arguments"}:
        return False
    return not stale_arguments(run, spec)


def reusable_run(name: str, spec: dict[str, Any], folders: Sequence[Path]) -> Path | None:
    """A finished run in ``folders`` (another table's, or this one's under another configuration's name) that
    trained what ``spec`` asks for: the file named ``name`` first, then any run of the algorithm on the same
    dataset, chunking, seed and budget."""
    suffix = name[name.index(f"__{spec['dataset'].replace('/', '_')}__"):]
    for folder in folders:
        same_cell = (
            path for path in sorted(folder.glob(f"{spec['algo']}__*"))
            if path.name.endswith(suffix) and path.name != name
        )
        candidates = [folder / name, *same_cell]
        for candidate in candidates:
            if candidate.is_file() and same_training(json.loads(candidate.read_text()), spec):
                return candidate
    return None


def run_jobs(jobs: list[dict], workers: int) -> tuple[list[dict], list[str]]:
    """Train the jobs, in ``workers`` spawned processes (one torch thread each) or in this one; a run that fails is
    reported and the others go on. :return: the finished runs and the failures' messages"""
    finished, failures = [], []
    if workers <= 1:
        for job in jobs:
            try:
                finished.append(train_and_evaluate(job))
            except Exception as error:  # one broken run must not lose the hours of the others
                failures.append(f"{job['path']}: {type(error).__name__}: {error}")
                print(f"FAILED {failures[-1]}", flush=True)
        return finished, failures
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(train_and_evaluate, job): job for job in jobs}
        for done, future in enumerate(as_completed(futures), start=1):
            try:
                finished.append(future.result())
            except Exception as error:
                failures.append(f"{futures[future]['path']}: {type(error).__name__}: {error}")
                print(f"FAILED {failures[-1]}", flush=True)
            print(f"{done} of {len(jobs)} runs done", flush=True)
    return finished, failures


# ----------------------------------------------------------------------------------------------- report

def protocol_final(run: dict[str, Any]) -> dict[str, Any]:
    """A run's final evaluation under its method's own protocol (runs recorded before 2026-12-24 name none: the
    stochastic selection, every table's protocol then)."""
    return run["final"][run.get("protocol", "stochastic")]


def comparison_final(run: dict[str, Any]) -> dict[str, Any]:
    """A run's other final evaluation: arg-max where the protocol is stochastic, a sample where it is the mean."""
    return run["final"]["stochastic" if run.get("protocol", "stochastic") == "argmax" else "argmax"]


# (key, title, how a run's value is read); the titles start as they did when every protocol was stochastic, so the
# README's markers find them.
PROTOCOLS = {
    "protocol": (
        "stochastic energy-based selection, the paper's protocol (IQL: its Gaussian's mean, IQL's own protocol)",
        lambda run, m: protocol_final(run)[m],
    ),
    "comparison": (
        "arg-max (deterministic=True: over Q; DiffusionBC: its densest sample; IQL: a sample of its Gaussian), "
        "for comparison",
        lambda run, m: comparison_final(run)[m],
    ),
    "best": (
        "best evaluation during training (online model selection: optimistic), each method's protocol",
        lambda run, m: (run["best_during_training"] or {}).get(m),
    ),
}
METRICS = {"success_rate": ("success rate", ".2f"), "mean_return": ("return", ".1f")}
# The final evaluation's (the protocol's) return over its successful episodes only.
SUCCESS_RETURN = "success_mean_return"


def cell_runs(runs: Sequence[dict], variant: Variant, dataset: str) -> list[dict]:
    """The finished runs of one cell, by seed."""
    return sorted(
        (
            run for run in runs
            if run["variant"] == variant.key and run["dataset"] == dataset
            and run["chunk_size"] == variant.chunk_size and run["n_action_steps"] == variant.n_action_steps
        ),
        key=lambda run: run["seed"],
    )


def interval_cell(values: Iterable[float | None]) -> dict[str, Any] | None:
    """Mean over the seeds that have a value, with its interval; None when none has."""
    present = [value for value in values if value is not None]
    if not present:
        return None
    mean, lower, upper = interval_estimate(present)
    return {"mean": mean, "lower": lower, "upper": upper, "n": len(present)}


def summarize(runs: Sequence[dict], variants: Sequence[Variant], datasets: Sequence[str]) -> dict[str, Any]:
    """Per (variant, dataset): for every protocol and metric the mean over seeds and its interval."""
    cells: dict[str, dict[str, Any]] = {}
    for variant in variants:
        cells[variant.label] = {}
        for dataset in datasets:
            found = cell_runs(runs, variant, dataset)
            cell: dict[str, Any] = {"seeds": [run["seed"] for run in found]}
            for protocol, (_, read) in PROTOCOLS.items():
                for metric in METRICS:
                    # A run whose budget held no evaluation before its end has no best during training.
                    cell[f"{protocol}_{metric}"] = interval_cell(read(run, metric) for run in found)
            finals = (protocol_final(run) for run in found)
            cell[f"protocol_{SUCCESS_RETURN}"] = interval_cell(
                success_return(final["returns"], final["successes"]) for final in finals
            )
            for metric in METRICS:
                cell[f"late_change_{metric}"] = late_change(found, metric)
            cells[variant.label][dataset] = cell
    return cells


def format_interval(value: dict[str, Any] | None, fmt: str, n_seeds: int | None = None) -> str:
    """``mean [lower, upper] (seeds)``; no interval for one seed, an en dash for no value."""
    if value is None:
        return MISSING
    text = format(value["mean"], fmt)
    if value["lower"] is not None:
        text += f" [{format(value['lower'], fmt)}, {format(value['upper'], fmt)}]"
    return text if n_seeds is None else f"{text} ({n_seeds})"


def demonstrations(runs: Sequence[dict], datasets: Sequence[str]) -> dict[str, dict | None]:
    """Each dataset's own episodes, as its runs recorded them (else loaded here; None where neither can be)."""
    rows: dict[str, dict | None] = {}
    for dataset in datasets:
        recorded = [run["demonstrations"] for run in runs if run["dataset"] == dataset and "demonstrations" in run]
        # Runs recorded before 2026-12-22 lack the successful episodes' return: the dataset gives it then.
        if recorded and SUCCESS_RETURN in recorded[0]:
            rows[dataset] = recorded[0]
            continue
        try:
            import gymnasium as gym

            import sb3_coql  # noqa: F401
            from sb3_coql.datasets import load_offline_data

            env = gym.make(navigation_env_id(dataset))
            rows[dataset] = demonstration_summary(load_offline_data(dataset, env.observation_space, env.action_space))
        except Exception as error:  # a report of the runs present must not fail on a dataset not stored here
            print(f"no demonstrations row for {dataset}: {error}", flush=True)
            rows[dataset] = recorded[0] if recorded else None
    return rows


def metric_table(
    cells: dict, demos: dict, variants: Sequence[Variant], datasets: Sequence[str], protocol: str, metric: str
) -> list[str]:
    """A row per configuration (demonstrations first; the optimum under the returns), a column per dataset."""
    fmt = METRICS.get(metric, ("", ".1f"))[1]
    lines = ["| | " + " | ".join(short_name(dataset) for dataset in datasets) + " |"]
    lines.append("|---" * (len(datasets) + 1) + "|")
    demo_cells = []
    for dataset in datasets:
        row = demos[dataset]
        if row is None or row.get(metric) is None:
            demo_cells.append(MISSING)
        elif metric == "mean_return":
            demo_cells.append(f"{row['mean_return']:.1f} ± {row['std_return']:.1f}")
        else:
            demo_cells.append(format(row[metric], fmt))
    lines.append("| demonstrations | " + " | ".join(demo_cells) + " |")
    if metric in ("mean_return", SUCCESS_RETURN):
        lines.append("| optimum | " + " | ".join(f"{OPTIMAL_RETURN:.1f}" for _ in datasets) + " |")
    for variant in variants:
        values = [cells[variant.label][dataset][f"{protocol}_{metric}"] for dataset in datasets]
        row_cells = [format_interval(value, fmt, value and value["n"]) for value in values]
        lines.append(f"| {variant.label} | " + " | ".join(row_cells) + " |")
    return lines


def comparison_pairs(variants: Sequence[Variant]) -> list[tuple[Variant, Variant]]:
    """The pairs compared per dataset, the first against the second, within one chunking: CoQL against IDQL, and
    CoQL with forward weights against IDQL and against the paper's CoQL."""
    pairs = []
    for first, second_key in ((COQL, IDQL.key), (COQL_FORWARD_WEIGHTS, IDQL.key), (COQL_FORWARD_WEIGHTS, COQL.key)):
        for one in (variant for variant in variants if variant.key == first.key):
            for other in variants:
                same_chunking = (other.chunk_size, other.n_action_steps) == (one.chunk_size, one.n_action_steps)
                if other.key == second_key and same_chunking:
                    pairs.append((one, other))
    return pairs


def compare(runs: Sequence[dict], variants: Sequence[Variant], datasets: Sequence[str]) -> list[dict[str, Any]]:
    """Each pair of ``comparison_pairs`` per dataset: both intervals and P(first > second), each one's protocol."""
    rows = []
    for first, second in comparison_pairs(variants):
        for dataset in datasets:
            first_runs, second_runs = cell_runs(runs, first, dataset), cell_runs(runs, second, dataset)
            row: dict[str, Any] = {
                "dataset": dataset, "chunking": f"H = {first.chunk_size}, k = {first.n_action_steps}",
                "first": first.label, "second": second.label,
            }
            for metric in METRICS:
                if not first_runs or not second_runs:
                    row[metric] = None
                    continue
                x = [protocol_final(run)[metric] for run in first_runs]
                y = [protocol_final(run)[metric] for run in second_runs]
                keys = ("mean", "lower", "upper")
                row[metric] = {
                    "first": dict(zip(keys, interval_estimate(x), strict=True)),
                    "second": dict(zip(keys, interval_estimate(y), strict=True)),
                    "p_first_better": dict(zip(keys, probability_of_improvement(x, y), strict=True)),
                    "seeds": [len(x), len(y)],
                }
            rows.append(row)
    return rows


def comparison_lines(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| dataset | chunking | A vs B | metric | A | B | P(A > B) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for metric, (name, fmt) in METRICS.items():
            value = row[metric]
            if value is None:
                cells = [MISSING] * 3
            else:
                cells = [
                    format_interval(value["first"], fmt, value["seeds"][0]),
                    format_interval(value["second"], fmt, value["seeds"][1]),
                    format_interval(value["p_first_better"], ".2f"),
                ]
            pair = f"{row['first']} vs {row['second']}"
            names = f"| {short_name(row['dataset'])} | {row['chunking']} | {pair} | {name} | "
            lines.append(names + " | ".join(cells) + " |")
    return lines


def selection_lines(runs: Sequence[dict], variants: Sequence[Variant]) -> list[str]:
    """The selection settings each configuration's runs evaluated with, as they recorded them."""
    lines = []
    for variant in variants:
        settings = {json.dumps(run["selection"], sort_keys=True) for run in runs if run["variant"] == variant.key}
        if settings:
            described = "; ".join(
                ", ".join(f"{key} {value}" for key, value in json.loads(text).items())
                or NO_SELECTION.get(variant.algo, "no candidates to choose from")
                for text in sorted(settings)
            )
            lines.append(f"- {variant.label}: {described}")
    return lines


def cost_lines(runs: Sequence[dict], variants: Sequence[Variant], datasets: Sequence[str]) -> list[str]:
    lines = [
        "| configuration | runs | train s per run | eval s per run | gradient steps / s |",
        "|---|---|---|---|---|",
    ]
    for variant in variants:
        found = [run for dataset in datasets for run in cell_runs(runs, variant, dataset)]
        if not found:
            continue
        train = np.mean([run["train_seconds"] for run in found])
        evaluation = np.mean([run["eval_seconds"] for run in found])
        speed = np.mean([run["steps"] / run["train_seconds"] for run in found if run["train_seconds"] > 0])
        lines.append(f"| {variant.label} | {len(found)} | {train:.0f} | {evaluation:.0f} | {speed:.1f} |")
    return lines


def chunking_text(chunking: Sequence[tuple[int, int]]) -> str:
    """``single actions (H = 1)``, ``H = 4, k = 2`` or ``(H, k) in (1, 1), (2, 1)``."""
    if list(chunking) == [(1, 1)]:
        return "single actions (H = 1)"
    if len(chunking) == 1:
        return f"chunks of H = {chunking[0][0]} actions, k = {chunking[0][1]} executed before replanning"
    return "(H, k) in " + ", ".join(f"({h}, {k})" for h, k in chunking) + " (H actions per chunk, k executed)"


def decays_actor_lr(run: dict[str, Any]) -> bool:
    """Whether a run's actor learning rate decayed (its recorded arguments; IQL, IDQL and BC decay by default)."""
    arguments = run.get("hyperparameters", {})
    return "actor_lr_decay_steps" in arguments and arguments.get("actor_lr_decay", True) is not False


def decaying_runs(runs: Sequence[dict], variant: Variant) -> list[dict]:
    """The runs of ``variant`` whose actor's learning rate decayed."""
    return [run for run in runs if run["variant"] == variant.key and run["chunk_size"] == variant.chunk_size
            and decays_actor_lr(run)]


def decay_text(runs: Sequence[dict], variants: Sequence[Variant]) -> str:
    """Which rows' actors decayed their learning rate over the run, read from the runs themselves."""
    labels = [v.label for v in variants if decaying_runs(runs, v)]
    if not labels:
        return "no actor learning-rate decay"
    if len(labels) == len(variants):
        return "every actor's learning rate decays (cosine) over the run"
    return "the actor's learning rate decays (cosine) over the run for " + ", ".join(labels) + " only"


def decay_caveat(runs: Sequence[dict], variants: Sequence[Variant], window: dict[str, Any]) -> str:
    """Why a flat last fifth does not show convergence for a row whose actor's learning rate decays to 0 at the end
    of its run: the compared steps are trained at a small share of the rate, whatever a longer run would gain."""
    decaying = {v.label: found for v in variants if (found := decaying_runs(runs, v))}
    if not decaying:
        return ""
    first_step = window["before_steps"][0]
    rate = max(cosine_decay(first_step, run["hyperparameters"]["actor_lr_decay_steps"])
               for found in decaying.values() for run in found)
    return (
        f" Not for the rows whose actor's learning rate decays to 0 at the end of the run ({'; '.join(decaying)}): "
        f"from step {first_step} on they train at {rate:.0%} of it or less, so a flat cell there can be the schedule, "
        "not convergence; a longer budget is the test."
    )


def evaluation_envs_text(datasets: Sequence[str]) -> str:
    """The env(s) a table's runs are evaluated in, for its header: each dataset's own (``navigation_env_id``)."""
    by_env: dict[str, list[str]] = {}
    for dataset in datasets:
        by_env.setdefault(navigation_env_id(dataset), []).append(dataset)
    if len(by_env) == 1:
        return f"`{next(iter(by_env))}`"
    return ", ".join(f"`{env_id}` ({', '.join(names)})" for env_id, names in by_env.items())


def markdown(report: dict[str, Any], runs: Sequence[dict], variants: Sequence[Variant], figure: Path) -> list[str]:
    budget, datasets = report["budget"], report["datasets"]
    cells, demos = report["cells"], report["demonstrations"]
    chunking = sorted({(v.chunk_size, v.n_action_steps) for v in variants})
    lines = [
        f"# Navigation, {report['table']} table",
        "",
        f"{budget['name']} budget: {budget['steps']} gradient steps per run, zoo-config hyperparameters "
        f"(`sb3_coql/zoo/configs/<algo>.yml`; {decay_text(runs, variants)}), "
        + chunking_text(chunking)
        + f"; seeds {list(budget['seeds'])}. Evaluation on {evaluation_envs_text(datasets)} (env seeded once at "
        "seed + 1000): the curve "
        f"every {budget['eval_freq']} steps on {budget['n_eval_episodes']} episodes (SB3's `EvalCallback`), the final "
        f"evaluations on {budget['n_final_episodes']} episodes each. Cells: mean over seeds [{CONFIDENCE:.0%} "
        f"stratified-bootstrap confidence interval, rliable] (number of seeds); demonstrations: the dataset's own "
        f"episodes (return ± std over episodes); optimum: the best return any policy reaches from the start "
        f"({OPTIMAL_RETURN:.1f}, the same env for every dataset). {report['runs_finished']} runs finished; "
        f"{report['train_seconds_total'] / 3600:.2f} h of training and {report['eval_seconds_total'] / 3600:.2f} h of "
        f"evaluation summed over runs; this invocation trained {report['runs_trained_this_invocation']} runs in "
        f"{report['wall_seconds_this_invocation']:.0f} s on {report['workers']} worker(s).",
        "",
        "Selection at evaluation (as each run recorded its policy's settings; `deterministic=False` samples from the "
        "softmax over the candidates' Q, `deterministic=True` takes the arg-max; DiffusionBC draws one sample, "
        "arg-max: the densest of its N samples; IQL acts with its Gaussian's mean, its own protocol, and for "
        "comparison samples it):",
        "",
        *selection_lines(runs, variants),
    ]
    for protocol, (title, _) in PROTOCOLS.items():
        for metric, (name, _) in METRICS.items():
            heading = f"{name.capitalize()}, {title}" if protocol == "best" else f"{name.capitalize()}, final, {title}"
            lines += ["", f"**{heading}**", ""]
            lines += metric_table(cells, demos, variants, datasets, protocol, metric)
    lines += [
        "",
        "**Return of the successful episodes, final, each method's protocol** (per seed, the mean return of the "
        "episodes that reached the goal; the mean over the seeds that had one): how fast a method gets there, apart "
        "from how often",
        "",
        *metric_table(cells, demos, variants, datasets, "protocol", SUCCESS_RETURN),
    ]
    if report["comparison"]:
        lines += [
            "",
            "**Pairs compared per dataset** (final, each method's protocol; P(A > B): rliable's probability "
            "of improvement, the chance that a seed of A scores above a seed of B, ties half, 0.5 = no difference, "
            f"with its {CONFIDENCE:.0%} bootstrap interval)",
            "",
            *comparison_lines(report["comparison"]),
        ]
    changes = (cells[v.label][dataset]["late_change_success_rate"] for v in variants for dataset in datasets)
    windows = [change for change in changes if change is not None]
    if windows:
        lines += [
            "",
            f"**Has the curve flattened?** Change of the success rate over the last {LATE_WINDOW:.0%} of the budget "
            f"(per seed, the curve's mean at steps {windows[0]['last_steps']} minus its mean at "
            f"{windows[0]['before_steps']}), mean over seeds [{CONFIDENCE:.0%} interval]: \"rising\" or "
            f"\"falling\" where the interval excludes 0 and the change is at least "
            f"{MATERIAL_CHANGE['success_rate']:.2f}, else \"flat\"; a cell of one seed has no interval and no verdict. "
            "A row whose cells are flat has stopped improving at this budget."
            + decay_caveat(runs, variants, windows[0]),
            "",
            *late_change_table(cells, variants, datasets, "success_rate"),
        ]
    if report["budget_gain"]:
        gain = report["budget_gain"]
        lines += [
            "",
            f"**Has the {gain['shorter_budget']} budget converged?** Final evaluation (each method's protocol) at "
            f"{gain['shorter_steps']} steps (the {gain['shorter_budget']} budget's runs of the same seeds) → at "
            f"{budget['steps']}, and the change per seed, mean over seeds [{CONFIDENCE:.0%} interval] (seeds): "
            "\"higher\" or \"lower\" where the interval excludes 0 and the change is material (as above), else "
            "\"level\". A cell that is level had converged at the shorter budget; unlike the last fifth, this holds "
            "for the rows whose learning rate decays with the budget (each budget runs its own schedule to 0).",
            "",
            *budget_gain_table(gain["cells"], variants, datasets, "success_rate"),
            "",
            "Return, the same comparison:",
            "",
            *budget_gain_table(gain["cells"], variants, datasets, "mean_return"),
        ]
    lines += [
        "",
        "**Per dataset**, every measure of a row side by side (the tables above, read by dataset): seeds; the final "
        "success and return under each method's protocol and under the arg-max, mean [interval]"
        + (", the change from the shorter budget as in the table above" if report["budget_gain"] else "")
        + "; the last fifth of the success curve.",
    ]
    for dataset in datasets:
        lines += ["", f"**{short_name(dataset)} at {steps_text(budget['steps'])} steps**", ""]
        lines += dataset_summary_table(report, variants, dataset)
    if report["table"] == "eta-sweep":
        lines += [
            "",
            "**Chosen eta per dataset** (the sweep's eta with the highest final success, stochastic selection, "
            "mean return breaking ties; the zoo config's `per_dataset` entry is what the single table trains with)",
            "",
            *eta_choice_lines(eta_choices(cells, variants, datasets)),
        ]
    lines += ["", "**Cost per run** (one torch thread)", "", *cost_lines(runs, variants, datasets)]
    shown = figure.relative_to(REPO) if figure.is_relative_to(REPO) else figure
    lines += ["", f"Figure: `{shown}`"]
    return lines


def eta_choices(cells: dict, variants: Sequence[Variant], datasets: Sequence[str]) -> list[dict[str, Any]]:
    """Per Q-gradient algorithm and dataset: the swept eta with the highest final stochastic success (mean
    return breaking ties) among the rows with results, against the eta the zoo config gives that dataset."""

    def score(variant: Variant, dataset: str) -> tuple[float, float] | None:
        cell = cells[variant.label][dataset]
        success, mean_return = cell["protocol_success_rate"], cell["protocol_mean_return"]
        return None if success is None else (success["mean"], mean_return["mean"])

    choices = []
    for algo in dict.fromkeys(variant.algo for variant in variants):
        rows = [variant for variant in variants if variant.algo == algo]
        for dataset in datasets:
            scored = [(score(variant, dataset), variant) for variant in rows]
            scored = [(value, variant) for value, variant in scored if value is not None]
            best = max(scored, key=lambda pair: pair[0]) if scored else None
            choices.append(
                {
                    "algo": algo,
                    "label": rows[0].label.split(",")[0],
                    "dataset": dataset,
                    "n_seeds": len(cells[best[1].label][dataset]["seeds"]) if best else 0,
                    "etas_tried": len(scored),
                    "etas_swept": len(rows),
                    "best_eta": best[1].arguments["eta"] if best else None,
                    "zoo_eta": zoo_value(algo, "eta", dataset),
                }
            )
    return choices


def eta_choice_lines(choices: Sequence[dict[str, Any]]) -> list[str]:
    lines = ["| algorithm | dataset | best eta (seeds; etas with results) | zoo config's eta |", "|---|---|---|---|"]
    for choice in choices:
        best = MISSING if choice["best_eta"] is None else (
            f"{choice['best_eta']:g} ({choice['n_seeds']}; {choice['etas_tried']} of {choice['etas_swept']})"
        )
        differs = choice["best_eta"] is not None and choice["best_eta"] != choice["zoo_eta"]
        zoo = f"{choice['zoo_eta']:g}" + (" (differs from the sweep's best)" if differs else "")
        lines.append(f"| {choice['label']} | {short_name(choice['dataset'])} | {best} | {zoo} |")
    return lines


def run_curves(runs: Sequence[dict], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a cell's runs: the steps every run evaluated at, values shaped (runs, steps)."""
    if not runs:
        return np.zeros(0), np.zeros((0, 0))
    common = sorted(set.intersection(*(set(run["curve"]["gradient_steps"]) for run in runs)))
    values = [dict(zip(run["curve"]["gradient_steps"], run["curve"][metric], strict=True)) for run in runs]
    return np.asarray(common), np.asarray([[by_step[step] for step in common] for by_step in values], dtype=float)


def late_change(runs: Sequence[dict], metric: str) -> dict[str, Any] | None:
    """
    How much a cell was still moving at the end of its budget: per seed, the mean of the curve over the last
    ``LATE_WINDOW`` of the budget minus its mean over the window before, as the mean over seeds with its interval
    and a verdict ("rising" or "falling" where the interval excludes 0 and the change is material, else "flat"; none
    from one seed). None without two windows.
    """
    steps, values = run_curves(runs, metric)
    if len(steps) == 0:
        return None
    end = steps.max()
    last = steps > (1 - LATE_WINDOW) * end
    before = (steps > (1 - 2 * LATE_WINDOW) * end) & ~last
    if not last.any() or not before.any():
        return None
    mean, lower, upper = interval_estimate(values[:, last].mean(axis=1) - values[:, before].mean(axis=1))
    return {
        "mean": mean, "lower": lower, "upper": upper, "n": len(values),
        "verdict": change_verdict(mean, lower, upper, metric),
        "last_steps": steps[last].tolist(), "before_steps": steps[before].tolist(),
    }


def change_verdict(
    mean: float, lower: float | None, upper: float | None, metric: str, words: tuple[str, str, str] = CURVE_VERDICTS
) -> str:
    """``words`` (up, down, level): up or down where the interval excludes 0 and the change is material
    (``MATERIAL_CHANGE``), else level; no verdict from one seed, whose wiggle is not a trend."""
    up, down, level = words
    if lower is None or upper is None:
        return "one seed, no verdict"
    if lower > 0 and mean >= MATERIAL_CHANGE[metric]:
        return up
    if upper < 0 and mean <= -MATERIAL_CHANGE[metric]:
        return down
    return level


def shorter_budget_runs(
    runs_dir: Path, variants: Sequence[Variant], datasets: Sequence[str], budget: Budget, shorter: Budget
) -> list[dict]:
    """The runs in ``runs_dir`` that trained the cells and seeds of ``budget`` for the ``shorter`` budget (the same
    spec but the budget), to measure what the longer budget changed."""
    found = []
    for variant in variants:
        for dataset in datasets:
            for seed in budget.seeds:
                path = runs_dir / run_name(variant, dataset, seed, shorter.name)
                if path.exists():
                    run = json.loads(path.read_text())
                    if run["spec"] == run_spec(variant, dataset, seed, shorter):
                        found.append(run)
    return found


def budget_gain(
    runs: Sequence[dict], shorter_runs: Sequence[dict], variants: Sequence[Variant], datasets: Sequence[str]
) -> dict[str, dict[str, Any]]:
    """
    Per cell and metric, over the seeds run at both budgets: the final score (protocol) at the shorter budget, at
    this one, and their difference per seed as the mean over seeds with its interval and a verdict ("higher",
    "lower" or "level", as ``change_verdict``). The test of convergence that a curve's last fifth cannot give when
    the learning rate decays to 0 at the end of every budget; None for a cell without such seeds.
    """
    gains: dict[str, dict[str, Any]] = {}
    for variant in variants:
        gains[variant.label] = {}
        for dataset in datasets:
            shorter = {run["seed"]: run for run in cell_runs(shorter_runs, variant, dataset)}
            pairs = [(shorter[run["seed"]], run) for run in cell_runs(runs, variant, dataset) if run["seed"] in shorter]
            if not pairs:
                gains[variant.label][dataset] = None
                continue
            cell: dict[str, Any] = {"seeds": [run["seed"] for _, run in pairs]}
            for metric in METRICS:
                before = [protocol_final(short)[metric] for short, _ in pairs]
                after = [protocol_final(long)[metric] for _, long in pairs]
                mean, lower, upper = interval_estimate(np.subtract(after, before))
                cell[metric] = {
                    "shorter": float(np.mean(before)), "longer": float(np.mean(after)),
                    "mean": mean, "lower": lower, "upper": upper, "n": len(pairs),
                    "verdict": change_verdict(mean, lower, upper, metric, BUDGET_VERDICTS),
                }
            gains[variant.label][dataset] = cell
    return gains


def budget_gain_table(gains: dict, variants: Sequence[Variant], datasets: Sequence[str], metric: str) -> list[str]:
    """A row per configuration: shorter -> longer budget, the change per seed [interval] (seeds) and its verdict."""
    fmt = METRICS[metric][1]
    lines = ["| | " + " | ".join(short_name(dataset) for dataset in datasets) + " |"]
    lines.append("|---" * (len(datasets) + 1) + "|")
    for variant in variants:
        row_cells = []
        for dataset in datasets:
            cell = gains[variant.label][dataset]
            if cell is None:
                row_cells.append(MISSING)
                continue
            row_cells.append(gain_text(cell[metric], fmt))
        lines.append(f"| {variant.label} | " + " | ".join(row_cells) + " |")
    return lines


def gain_text(change: dict[str, Any], fmt: str, with_seeds: bool = True) -> str:
    """``shorter → longer: change [interval] (seeds) verdict``."""
    interval = format_interval(change, "+" + fmt, change["n"] if with_seeds else None)
    return f"{format(change['shorter'], fmt)} → {format(change['longer'], fmt)}: {interval} {change['verdict']}"


def late_change_text(change: dict[str, Any] | None, fmt: str) -> str:
    """``change [interval] verdict``; an en dash without two windows."""
    return MISSING if change is None else f"{format_interval(change, '+' + fmt)} {change['verdict']}"


def late_change_table(cells: dict, variants: Sequence[Variant], datasets: Sequence[str], metric: str) -> list[str]:
    """A row per configuration: the late change of each dataset's curve and its verdict."""
    fmt = METRICS[metric][1]
    lines = ["| | " + " | ".join(short_name(dataset) for dataset in datasets) + " |"]
    lines.append("|---" * (len(datasets) + 1) + "|")
    for variant in variants:
        changes = (cells[variant.label][dataset][f"late_change_{metric}"] for dataset in datasets)
        row_cells = [late_change_text(change, fmt) for change in changes]
        lines.append(f"| {variant.label} | " + " | ".join(row_cells) + " |")
    return lines


def steps_text(steps: int) -> str:
    """30000 -> ``30k``; a count that is not whole thousands as it is."""
    return f"{steps // 1000}k" if steps >= 1000 and steps % 1000 == 0 else str(steps)


def dataset_summary_table(report: dict[str, Any], variants: Sequence[Variant], dataset: str) -> list[str]:
    """
    One dataset's every measure, a row per configuration (demonstrations first): seeds, the protocol's final success
    and return, the arg-max's, the change from the shorter budget's runs of the same seeds (where the report has
    them) and the last fifth of the curve, the columns the README reads a dataset by.
    """
    cells, demo, gain = report["cells"], report["demonstrations"][dataset], report["budget_gain"]
    steps = steps_text(report["budget"]["steps"])
    columns = ["seeds", "success", "return", "success, arg-max", "return, arg-max"]
    if gain:
        columns.append(f"{steps_text(gain['shorter_steps'])} → {steps}, success (return)")
    columns.append("last fifth")
    lines = [f"| {short_name(dataset)}, {steps} steps | " + " | ".join(columns) + " |"]
    lines.append("|---" * (len(columns) + 1) + "|")
    if demo is not None:
        demo_cells = ["", f"{demo['success_rate']:.2f}", f"{demo['mean_return']:.1f} ± {demo['std_return']:.1f}"]
        lines.append("| demonstrations | " + " | ".join(demo_cells + [""] * (len(columns) - 3)) + " |")
    for variant in variants:
        cell = cells[variant.label][dataset]
        row = [
            str(len(cell["seeds"])) if cell["seeds"] else MISSING,
            format_interval(cell["protocol_success_rate"], ".2f"),
            format_interval(cell["protocol_mean_return"], ".1f"),
            format_interval(cell["comparison_success_rate"], ".2f"),
            format_interval(cell["comparison_mean_return"], ".1f"),
        ]
        if gain:
            change = gain["cells"][variant.label][dataset]
            row.append(
                MISSING if change is None
                else f"{gain_text(change['success_rate'], '.2f', False)} "
                f"({format_interval(change['mean_return'], '+.1f')} {change['mean_return']['verdict']})"
            )
        row.append(late_change_text(cell["late_change_success_rate"], ".2f"))
        lines.append(f"| {variant.label} | " + " | ".join(row) + " |")
    return lines


def plot_curves(
    runs: Sequence[dict], variants: Sequence[Variant], datasets: Sequence[str], demos: dict, path: Path, title: str
) -> Path:
    """Success rate (top) and return (bottom) against gradient steps, a panel per dataset, a line per configuration
    (mean over seeds, 95% bootstrap band per evaluation point), demonstrations dashed, the optimum dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = max(4.6 * len(datasets), 7.0)
    figure, axes = plt.subplots(2, len(datasets), figsize=(width, 7.5), squeeze=False, sharex="col")
    sizes = sorted({variant.chunk_size for variant in variants})
    sweep = len(sizes) > 1
    for index, variant in enumerate(variants):
        if sweep:
            # Colour by H, line style by configuration: the sweep reads as two families of four.
            color = plt.cm.viridis(sizes.index(variant.chunk_size) / max(1, len(sizes) - 1) * 0.9)
            style = "-" if variant.key == COQL.key else "-."
        else:
            color, style = plt.cm.tab10(index % 10), "-"
        counts = [n for n in (len(cell_runs(runs, variant, dataset)) for dataset in datasets) if n]
        seeds = "" if not counts else f"{min(counts)}" + (f"-{max(counts)}" if max(counts) > min(counts) else "")
        legend_label = f"{variant.label} ({seeds} seed{'' if seeds == '1' else 's'})"
        for column, dataset in enumerate(datasets):
            found = cell_runs(runs, variant, dataset)
            for row, metric in enumerate(METRICS):
                steps, values = run_curves(found, metric)
                if len(steps) == 0:
                    continue
                mean, lower, upper = curve_interval(values)
                axis = axes[row][column]
                axis.plot(steps, mean, style, color=color, marker="o", markersize=2.5, linewidth=1.4,
                          label=legend_label)
                axis.fill_between(steps, lower, upper, color=color, alpha=0.15, linewidth=0)
    for column, dataset in enumerate(datasets):
        demo = demos.get(dataset)
        for row, (metric, (name, _)) in enumerate(METRICS.items()):
            axis = axes[row][column]
            if demo is not None and demo.get(metric) is not None:
                axis.axhline(demo[metric], color="gray", linestyle="--", linewidth=1.2,
                             label="demonstrations" if column == 0 and row == 0 else None)
            if metric == "mean_return":
                axis.axhline(OPTIMAL_RETURN, color="black", linestyle=":", linewidth=1.2,
                             label="optimum" if column == 0 else None)
            else:
                axis.set_ylim(-0.03, 1.03)
                axis.set_title(short_name(dataset))
            axis.set_ylabel(name)
            axis.grid(alpha=0.3)
        axes[1][column].set_xlabel("gradient steps")
    handles, labels = [], []
    for axis in axes.flat:
        for handle, label in zip(*axis.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    # The legend below the panels, as many columns as fit, the figure taller by its rows.
    n_columns = max(1, min(len(labels), int(width // 2.6)))
    legend_inches = 0.18 * -(-len(labels) // n_columns) + 0.1
    figure.set_size_inches(width, 7.5 + legend_inches)
    figure.legend(handles, labels, loc="lower center", ncol=n_columns, fontsize=8, frameon=False)
    figure.suptitle(textwrap.fill(title, int(width * 14)), fontsize=9)
    figure.tight_layout(rect=(0, legend_inches / (7.5 + legend_inches), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def write_outputs(
    table: str,
    runs: Sequence[dict],
    variants: Sequence[Variant],
    datasets: Sequence[str],
    budget: Budget,
    output: Path,
    figure: Path,
    extra: dict[str, Any],
    shorter_runs: Sequence[dict] = (),
) -> dict[str, Any]:
    """The JSON report, its Markdown tables and the figure, from the finished runs of this table and budget
    (against ``shorter_runs``, the same cells at a shorter budget, where there are some: ``budget_gain``)."""
    wanted = {(v.key, v.chunk_size, v.n_action_steps, d, s) for v in variants for d in datasets for s in budget.seeds}
    runs = [
        run for run in runs
        if (run["variant"], run["chunk_size"], run["n_action_steps"], run["dataset"], run["seed"]) in wanted
    ]
    demos = demonstrations(runs, datasets)
    report = {
        **run_metadata(f"navigation_tables_{table}"),
        "table": table,
        "budget": asdict(budget),
        "datasets": list(datasets),
        "configurations": [{"label": v.label, **asdict(v)} for v in variants],
        "optimal_return": OPTIMAL_RETURN,
        "runs_finished": f"{len(runs)} of {len(wanted)}",
        "train_seconds_total": round(sum(run["train_seconds"] for run in runs), 1),
        "eval_seconds_total": round(sum(run["eval_seconds"] for run in runs), 1),
        **extra,
        "demonstrations": demos,
        "cells": summarize(runs, variants, datasets),
        "comparison": compare(runs, variants, datasets),
        "budget_gain": {
            "shorter_budget": shorter_runs[0]["budget"], "shorter_steps": shorter_runs[0]["steps"],
            "cells": budget_gain(runs, shorter_runs, variants, datasets),
        } if shorter_runs else None,
        "runs": sorted(run["name"] for run in runs),
    }
    write_report(report, output, markdown(report, runs, variants, figure))
    if runs:
        # The seeds that finished, not the ones asked for: a partial table must not claim seeds it lacks.
        finished_seeds = sorted({run["seed"] for run in runs})
        title = (
            f"Navigation, {table} table: {budget.name} budget, seeds {finished_seeds} (each line's count in its "
            f"legend), each method's protocol; mean over seeds and {CONFIDENCE:.0%} bootstrap band"
        )
        plot_curves(runs, variants, datasets, demos, figure, title)
        print(f"figure: {figure}", flush=True)
    else:
        print("no finished runs: no figure drawn", flush=True)
    return report


# ----------------------------------------------------------------------------------------------- main


def resolve_budget(args: argparse.Namespace) -> Budget:
    """The chosen budget with the command line's overrides; any override but the seeds makes it "custom"."""
    budget = FULL if args.full else QUICK
    changes = {
        key: getattr(args, key)
        for key in ("steps", "eval_freq", "n_eval_episodes", "n_final_episodes")
        if getattr(args, key) is not None and getattr(args, key) != getattr(budget, key)
    }
    if changes:
        budget = replace(budget, name="custom", **changes)
    if args.seeds is not None:
        budget = replace(budget, seeds=tuple(args.seeds))
    else:
        budget = replace(budget, seeds=table_seeds(args.table))
    return budget


def table_seeds(table: str) -> tuple[int, ...]:
    """The seeds a table reports by default: the tuning seed for the eta sweep, the five seeds for the others."""
    return ETA_SWEEP_SEEDS if table == "eta-sweep" else SEEDS


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--table", choices=TABLES, required=True)
    budgets = parser.add_mutually_exclusive_group()
    budgets.add_argument("--quick", action="store_true", help=f"the default: {QUICK}")
    budgets.add_argument("--full", action="store_true", help=f"{FULL}")
    parser.add_argument("--steps", type=int, default=None, help="gradient steps per run (overrides the budget's)")
    parser.add_argument("--eval-freq", type=int, default=None, help="gradient steps between the curve's evaluations")
    parser.add_argument("--n-eval-episodes", type=int, default=None, help="episodes per evaluation of the curve")
    parser.add_argument("--n-final-episodes", type=int, default=None, help="episodes of each final evaluation")
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=None,
        help=f"default {list(SEEDS)} ({list(ETA_SWEEP_SEEDS)} for eta-sweep, a tuning sweep)",
    )
    parser.add_argument(
        "--datasets", nargs="+", default=None,
        help=f"default: the four v1 datasets ({SWEEP_DATASET} for chunk-sweep)",
    )
    parser.add_argument(
        "--only", nargs="+", default=None,
        help="configuration labels to train (default: every row); the report still covers every row",
    )
    parser.add_argument("--chunk-size", type=int, default=4, help="H of the chunked table")
    parser.add_argument("--n-action-steps", type=int, default=2, help="k of the chunked table")
    parser.add_argument("--chunk-sizes", type=int, nargs="+", default=list(SWEEP_CHUNK_SIZES), help="H of the sweep")
    parser.add_argument(
        "--etas", type=float, nargs="+", default=list(SWEEP_ETAS),
        help="eta of the eta sweep, besides the class default",
    )
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel training processes")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--runs-dir", default=None, help="a JSON per run (default: results/navigation/<table>/runs)")
    parser.add_argument("--output", default=None, help="report path, no suffix (default: results/navigation/<table>)")
    parser.add_argument("--figure", default=None, help="default: docs/navigation_<table>.png")
    parser.add_argument(
        "--report-only", action="store_true",
        help=f"train nothing: write the tables and the figure from the runs present (missing cells: {MISSING})",
    )
    args = parser.parse_args(argv)

    budget = resolve_budget(args)
    variants = table_variants(args.table, args.chunk_size, args.n_action_steps, args.chunk_sizes, args.etas)
    if args.only:
        unknown = set(args.only) - {variant.label for variant in variants}
        if unknown:
            rows = [variant.label for variant in variants]
            parser.error(f"--only {sorted(unknown)}: not rows of the {args.table} table, whose rows are {rows}")
    datasets = args.datasets or ([SWEEP_DATASET] if args.table == "chunk-sweep" else list(DATASETS))
    default_runs_dir = NAVIGATION_RESULTS / args.table / "runs"
    runs_dir = Path(args.runs_dir) if args.runs_dir else default_runs_dir
    output = Path(args.output) if args.output else NAVIGATION_RESULTS / args.table
    figure = Path(args.figure) if args.figure else DOCS / f"navigation_{args.table}.png"
    runs_dir.mkdir(parents=True, exist_ok=True)
    # The committed tables share identical runs (CoQL and IDQL of the sweep are those of the other two tables).
    reuse_dirs = [NAVIGATION_RESULTS / table / "runs" for table in TABLES if table != args.table]
    if runs_dir.resolve() != default_runs_dir.resolve():
        reuse_dirs = []

    # --seeds picks what to train, as --only does; the report covers the table's seeds as well, so a per-seed
    # invocation cannot overwrite the committed report with that seed alone.
    report_budget = replace(budget, seeds=tuple(sorted(set(budget.seeds) | set(table_seeds(args.table)))))
    jobs, finished = plan_runs(variants, datasets, report_budget, runs_dir, reuse_dirs, args.device, args.report_only)
    jobs = [job for job in jobs if job["spec"]["seed"] in budget.seeds]
    if args.report_only:
        jobs = []
    if args.only:
        # --only picks what to train; the report stays the whole table, so a partial rerun cannot overwrite it.
        jobs = [job for job in jobs if job["label"] in args.only]
    print(
        f"{args.table} table, {budget}: {len(finished)} runs already in {runs_dir}, {len(jobs)} to train on "
        f"{min(args.workers, max(1, len(jobs)))} worker(s)",
        flush=True,
    )
    start = time.perf_counter()
    trained, failures = run_jobs(jobs, args.workers)
    wall = time.perf_counter() - start
    extra = {
        "workers": args.workers,
        "runs_trained_this_invocation": len(trained),
        "wall_seconds_this_invocation": round(wall, 1),
        "failures": failures,
    }
    # A longer budget is read against the quick one's runs of the same cells: did the extra steps change them?
    shorter = [] if budget.name == QUICK.name else shorter_budget_runs(runs_dir, variants, datasets, report_budget,
                                                                       QUICK)
    write_outputs(args.table, finished + trained, variants, datasets, report_budget, output, figure, extra, shorter)
    if failures:
        sys.exit(f"{len(failures)} runs failed (the others are saved; run the same command again to retry them):\n"
                 + "\n".join(failures))


if __name__ == "__main__":
    main()
