"""Where nav-opt's last failures come from in version 1 of the env (issue 13, done-when point 4).

On ``navigation/opt-v2`` every successful final episode of the tables' runs ends at the optimum, -25, and every
failure on the wall between the slits (-113/-114): the return gap to the optimum is the 1-5 % of episodes that
fail. A 5-seed interval reaches -25 only where at least 3 of the 5 seeds fail none of their 50 episodes, so the
question is what makes a policy that learned the data's two modes still fly between them now and then.

This script trains the tables' own runs again (the same spec, seed and curve callback: the same model, checked
against the table's run file, episode for episode), keeps the models (outside the repository) and plays each one
for ``--n-episodes`` episodes per execution rule, recording at every replan before the wall which slit the
chosen actions head for, and how decisively the first action does (``navigation_mode_switching.diagnose``):

- the table's rule (the stochastic selection, the table's k);
- chunks executed whole (k = H) instead of k = 2: fewer replans where the slit is still open;
- the coherent selection (``coherence_keep_fraction`` 0.25: the quarter of the candidates closest to the previous
  chunk's unexecuted actions), for chunked models that select among candidates;
- the densest of N samples (``deterministic=True``), for models without a critic: the sample with the most
  neighbours among ``n_action_samples``, never one between the two slits' modes;
- for models with a critic: the arg-max over Q (``deterministic=True``), both selections among the densest
  half of the candidates (``density_keep_fraction`` 0.5), so that the critic never scores an action between the
  modes, and one sample with no selection (the actor alone), which says whether a failure is the actor's or the
  critic's ranking.

    python benchmarks/navigation_opt_failures.py                 # the models below, seeds 0-4
    python benchmarks/navigation_opt_failures.py --only chunked/BC single/DiffusionBC   # the committed report's
    python benchmarks/navigation_opt_failures.py --report-only
    python benchmarks/navigation_opt_failures.py --only single/IDQL --dataset navigation/noisy-v1   # a control
    python benchmarks/navigation_opt_failures.py --only chunked/CoQL chunked/IDQL --dataset navigation/slow-noisy-v1 \
        --budget full --seeds 0 1 --n-episodes 100   # chunked CoQL's crashes on nav-slow-noisy at 30k

``--dataset`` plays the tables' runs on another dataset (one whose table runs are committed) with the same rules:
the control for a rule that helps on nav-opt, where improving on the data may need the rare candidates.

Writes ``benchmarks/results/navigation/opt_failures.{json,md}``; each row records whether its model reproduced the
table's run (``reproduced``).
"""

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from confidence import interval_estimate
from critic_probes import denoising_errors
from navigation_mode_switching import HESITANT_ABS_Y, diagnose
from navigation_tables import (
    BUDGETS,
    NAVIGATION_RESULTS,
    QUICK,
    Budget,
    run_name,
    run_spec,
    short_name,
    table_variants,
    train_and_evaluate,
)
from results_io import merged_rows, run_metadata, write_report
from sb3_coql.datasets.navigation import navigation_env_id

DATASET = "navigation/opt-v2"
SEEDS = (0, 1, 2, 3, 4)
# (table, row): the tables' best rows on nav-opt-v2, with and without chunks, with and without a critic.
MODELS = (("chunked", "BC"), ("single", "DiffusionBC"), ("chunked", "IDQL"), ("single", "IDQL"))
COHERENT_KEEP_FRACTION = 0.25
DENSITY_KEEP_FRACTION = 0.5
OUTPUT = NAVIGATION_RESULTS / "opt_failures"
MISSING = "\u2013"
ACTOR_FIT_BATCH = 4096


def table_variant(table: str, label: str):
    """The table's row ``label``, as the table trains it."""
    return next(variant for variant in table_variants(table) if variant.label == label)


class Rule(NamedTuple):
    """How a model is played: its name in the report and the policy settings it sets."""

    name: str
    n_action_steps: int
    coherence_keep_fraction: float = 1.0
    deterministic: bool = False
    density_keep_fraction: float = 1.0
    # None: the policy's own number of candidates.
    n_action_samples: int | None = None


def execution_rules(policy) -> list[Rule]:
    """The rules a model is played with; the first is the table's."""
    k = policy.n_action_steps
    rules = [Rule("table's rule", k)]
    selects = policy.n_action_samples > 1 and policy.use_critic
    if k < policy.chunk_size:
        rules.append(Rule(f"whole chunks (k = {policy.chunk_size})", policy.chunk_size))
        if selects:
            coherent = Rule(f"coherent {COHERENT_KEEP_FRACTION:g}", k, coherence_keep_fraction=COHERENT_KEEP_FRACTION)
            rules.append(coherent)
    if selects:
        densest = f"densest {DENSITY_KEEP_FRACTION:g}"
        rules += [
            Rule("arg-max", k, deterministic=True),
            Rule(densest, k, density_keep_fraction=DENSITY_KEEP_FRACTION),
            Rule(f"{densest}, arg-max", k, deterministic=True, density_keep_fraction=DENSITY_KEEP_FRACTION),
            # The actor's own distribution, no selection: is a failure the actor's or the critic's ranking?
            Rule("one sample (the actor alone)", k, n_action_samples=1),
        ]
    if not policy.use_critic:
        rules.append(Rule(f"densest of {policy.n_action_samples} samples", k, deterministic=True))
    return rules


def trained_model(
    table: str, label: str, seed: int, model_dir: Path, dataset: str = DATASET, budget: Budget = QUICK
) -> tuple[Any, bool]:
    """The table's run of (``label``, seed) on ``dataset`` at ``budget`` trained again and kept, and whether its
    curve and 50 final episodes are the table's own."""
    import torch as th

    from sb3_coql import ALGORITHMS

    # One thread, as the tables' runs: a model loaded from the cache is not trained, and torch's default of one
    # thread per core makes two such jobs on two cores several times slower.
    th.set_num_threads(1)

    variant = table_variant(table, label)
    name = run_name(variant, dataset, seed, budget.name)
    # The run's record beside its model: the same as the table's committed run, so a cache, not a result.
    path = model_dir / table / name
    model_path = path.with_suffix(".zip")
    if not (path.exists() and model_path.exists()):
        path.parent.mkdir(parents=True, exist_ok=True)
        job = {
            "spec": run_spec(variant, dataset, seed, budget), "label": label, "key": variant.key,
            "budget": budget.name, "path": str(path), "device": "cpu", "model_path": str(model_path),
        }
        train_and_evaluate(job)
    record = json.loads(path.read_text())
    table_run = json.loads((NAVIGATION_RESULTS / table / "runs" / name).read_text())
    # The table's rule, the stochastic selection: the arg-max column of runs recorded before DiffusionBC's
    # densest-sample rule drew one sample.
    same_final = record["final"]["stochastic"] == table_run["final"]["stochastic"]
    reproduced = same_final and record["curve"]["mean_return"] == table_run["curve"]["mean_return"]
    return ALGORITHMS[variant.algo].load(model_path, device="cpu"), reproduced


def actor_fit(model, dataset: str) -> dict[int, float]:
    """
    The actor's unweighted denoising error per noise level t on one fixed batch of ``dataset``'s windows (of the
    model's H), the same windows, t and noise for every model of that dataset: how well the actor fits the data's
    actions. With the paper's weight Eq. 11's minimiser is cloning's, so a worse fit than plain denoising is what
    the weight costs. A generator of its own: the model's sampling RNG is left alone.
    """
    import torch as th

    model.set_dataset(dataset)
    generator = th.Generator(device=model.device).manual_seed(12345)
    batch = model._sample_window_batch(ACTOR_FIT_BATCH, generator)
    return denoising_errors(model, batch.features, batch.actions, generator)


def play(model, rule: Rule, n_episodes: int, seed: int, dataset: str = DATASET) -> dict[str, Any]:
    """``diagnose`` under one execution rule (the model's own k and density share restored after)."""
    policy = model.policy
    saved = policy.n_action_steps, policy.density_keep_fraction
    policy.n_action_steps, policy.density_keep_fraction = rule.n_action_steps, rule.density_keep_fraction
    try:
        return diagnose(
            model, rule.deterministic, n_episodes, seed, rule.n_action_samples, None,
            coherence_keep_fraction=rule.coherence_keep_fraction, env_id=navigation_env_id(dataset),
        )
    finally:
        policy.n_action_steps, policy.density_keep_fraction = saved


def report(rows: Sequence[dict[str, Any]], n_episodes: int) -> list[str]:
    """One line per (dataset, model, rule): failures pooled over seeds, per seed, and what the failed episodes
    did."""
    episodes = {row["dataset"]: row["n_episodes"] for row in rows} or {DATASET: n_episodes}
    datasets = ", ".join(
        f"`{name}` in `{navigation_env_id(name)}` ({count} episodes per seed and rule)"
        for name, count in episodes.items()
    )
    lines = [
        f"{datasets}: the tables' quick runs trained again (10,000 gradient steps, the zoo settings; a model named "
        "with its steps is the full budget's run; env seeds 1000 + seed + episode). A replan before the wall "
        "(x < -0.1, |y| < 0.4) heads for the slit of the sign of its chosen actions' summed y; an episode switches "
        "when a replan heads for the other slit than the one before. Failure rate: pooled over the seeds' episodes; "
        "interval over seeds (rliable).",
        "",
        "**Failures, by model and execution rule**",
        "",
        "| dataset | model | rule | seeds | same model as the table's run | failure rate | failures per seed | "
        "seeds without a failure | failures ending between the slits | failures at the time limit | failed / "
        "successful episodes with a switch | failed / successful episodes starting hesitantly (first action's "
        f"abs(y) < {HESITANT_ABS_Y:g}) | switches per episode | return |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = list(dict.fromkeys((row["dataset"], row["model"], row["rule"]) for row in rows))
    for dataset, model, rule in keys:
        cell = [row for row in rows if (row["dataset"], row["model"], row["rule"]) == (dataset, model, rule)]
        failures = [row["failures"] for row in cell]
        episodes = sum(row["n_episodes"] for row in cell)
        rate, low, high = interval_estimate([row["failures"] / row["n_episodes"] for row in cell])
        failed, succeeded = sum(failures), episodes - sum(failures)
        with_switch = sum(row["failures_with_a_mode_switch"] for row in cell)
        successes_with_switch = sum(row["successes_with_a_mode_switch"] for row in cell)
        hesitant = sum(row["failures_with_a_hesitant_start"] for row in cell)
        successes_hesitant = sum(row["successes_with_a_hesitant_start"] for row in cell)
        between = sum(round(row["share_hitting_wall_between_slits"] * row["n_episodes"]) for row in cell)
        # Rows played before the time limit was counted leave the cell empty.
        timed_out = [row.get("failures_at_the_time_limit") for row in cell]
        timed_out_cell = MISSING if None in timed_out else f"{sum(timed_out)} of {failed}"
        interval = MISSING if low is None else f"[{low:.3f}, {high:.3f}]"
        lines.append(
            f"| {short_name(dataset)} | {model} | {rule} | {len(cell)} | "
            f"{sum(row['reproduced'] for row in cell)} of {len(cell)} | "
            f"{rate:.3f} {interval} ({failed} of {episodes}) | {', '.join(map(str, failures))} | "
            f"{sum(f == 0 for f in failures)} | {between} of {failed} | {timed_out_cell} | "
            f"{with_switch} of {failed} / {successes_with_switch} of {succeeded} | "
            f"{hesitant} of {failed} / {successes_hesitant} of {succeeded} | "
            f"{np.mean([row['mode_switches_per_episode'] for row in cell]):.2f} | "
            f"{np.mean([row['mean_return'] for row in cell]):.1f} |"
        )
    return lines + actor_fit_table(rows)


def actor_fit_table(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Per (dataset, model): the actor's denoising error per noise level, mean over the seeds that recorded it."""
    fits: dict[tuple[str, str], dict[int, dict[int, float]]] = {}
    for row in rows:
        if row.get("actor_denoising_error"):
            fits.setdefault((row["dataset"], row["model"]), {})[row["seed"]] = {
                int(step): error for step, error in row["actor_denoising_error"].items()
            }
    if not fits:
        return []
    steps = sorted({step for per_seed in fits.values() for fit in per_seed.values() for step in fit})
    lines = [
        "",
        f"**The actors' fit of the data** (unweighted denoising error ||eps - eps_theta(a_t, t, s)||^2 per noise "
        f"level t on one fixed batch of {ACTOR_FIT_BATCH} of the dataset's windows, the same windows, t and noise "
        "for every model of a dataset; mean over seeds)",
        "",
        "| dataset | model | seeds | " + " | ".join(f"t = {step}" for step in steps) + " |",
        "|---" * (3 + len(steps)) + "|",
    ]
    for (dataset, model), per_seed in fits.items():
        errors = [np.mean([fit[step] for fit in per_seed.values()]) for step in steps]
        lines.append(
            f"| {short_name(dataset)} | {model} | {len(per_seed)} | " + " | ".join(f"{e:.3f}" for e in errors) + " |"
        )
    return lines


def model_name(table: str, label: str, budget: Budget) -> str:
    """A model's name in the report: its row and table, and the budget where it is not the quick one."""
    return f"{label}, {table}" + ("" if budget is QUICK else f", {budget.steps // 1000}k steps")


def row_key(row: dict[str, Any]) -> tuple[str, str, int, str]:
    return row["dataset"], row["model"], row["seed"], row["rule"]


def write_rows(output: Path, rows: Sequence[dict[str, Any]], n_episodes: int, echo: bool) -> list[dict[str, Any]]:
    """Write the rows on disk with ``rows`` added (replacing the same model, seed and rule), so that two invocations
    (one per core, different models) each keep the other's rows; returns what was written."""
    merged = merged_rows(output, rows, row_key)
    write_report({**run_metadata("navigation_opt_failures"), "rows": merged}, output, report(merged, n_episodes),
                 echo=echo)
    return merged


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument(
        "--only", nargs="+", default=None, help="models to run, as 'table/row' (e.g. chunked/BC; any row of the tables)"
    )
    parser.add_argument("--n-episodes", type=int, default=200)
    parser.add_argument("--dataset", default=DATASET, help="the tables' dataset whose runs are played")
    parser.add_argument("--budget", choices=list(BUDGETS), default=QUICK.name, help="the tables' runs at this budget")
    parser.add_argument("--model-dir", default=os.path.expanduser("~/.cache/sb3_coql/opt_failures"))
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument(
        "--replay", action="store_true", help="play the models again where the report has their rows (a new measure)"
    )
    args = parser.parse_args(argv)
    done = set() if args.replay else {row_key(row) for row in merged_rows(OUTPUT, [], row_key)}
    rows: list[dict[str, Any]] = []
    models = MODELS if args.only is None else [tuple(model.split("/", 1)) for model in args.only]
    budget = BUDGETS[args.budget]
    for table, label in [] if args.report_only else models:
        for seed in args.seeds:
            name = model_name(table, label, budget)
            model, reproduced = trained_model(table, label, seed, Path(args.model_dir), args.dataset, budget)
            rules = [rule for rule in execution_rules(model.policy) if (args.dataset, name, seed, rule.name)
                     not in done]
            fit = actor_fit(model, args.dataset) if rules else None
            for rule in rules:
                row = {
                    "model": name, "table": table, "configuration": label, "dataset": args.dataset, "seed": seed,
                    "budget": budget.name, "rule": rule.name,
                    **{key: value for key, value in rule._asdict().items() if key != "name"},
                    "n_episodes": args.n_episodes, "reproduced": reproduced, "actor_denoising_error": fit,
                    **play(model, rule, args.n_episodes, seed, args.dataset),
                }
                rows.append(row)
                print({key: row[key] for key in ("model", "seed", "rule", "failures", "failures_with_a_mode_switch",
                                                  "mean_return", "reproduced")}, flush=True)
                write_rows(OUTPUT, rows, args.n_episodes, echo=False)
    write_rows(OUTPUT, rows, args.n_episodes, echo=True)


if __name__ == "__main__":
    main()
