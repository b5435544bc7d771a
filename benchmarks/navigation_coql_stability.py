"""Why CoQL rises and collapses on nav-slow (issue 13): its curve and its advantage weights, checkpoint by checkpoint.

In the chunked navigation table (H = 4, k = 2, quick budget) CoQL and its no-consistent-critic ablation reach 0.7-1.0
success on nav-slow at some evaluation and 0.0 at the next, and end at 0.0-0.8, while IDQL and BC, trained on the
same critic settings and data, climb to 1.0 and stay there. Two differences are candidates:

- the actor's learning rate: IDQL and BC decay it (cosine, over the run), CoQL kept the zoo config's 1e-3;
- the advantage weights exp(alpha (Q~ - V)) clipped at 100: if a few windows carry most of a batch's weight, each
  update is an update on those few windows, at full learning rate.

Every run trains one variant and, at each evaluation of its curve (SB3's ``EvalCallback``, the navigation tables'
protocol), scores one fixed batch of 4096 windows: the weights exactly as ``CoQL._train_actor`` computes them (same
reverse step, same Q~, a fixed generator) with their mean, max, share clipped and effective sample size
(sum w)^2 / (n sum w^2), the share of the batch's weight carried by its top 1 % windows, the spread of the
data's own advantages Q(s, a) - V(s), and per noise level t the weights and their correlation with the data's
advantage (how much a window's weight says about the window's own action).

    python benchmarks/navigation_coql_stability.py                      # the variants below, seeds 2 and 3
    python benchmarks/navigation_coql_stability.py --budget full --only "CoQL, actor lr cosine decay" --seeds 0
    python benchmarks/navigation_coql_stability.py --report-only

``--budget full`` runs the full chunked table's protocol (30k steps, the curve every 2k on 20 episodes); the report
keeps the budgets apart (a full run's label ends in ", 30k steps") and compares each with the chunked table's CoQL
runs of its own budget.

Writes ``benchmarks/results/navigation/coql_stability.{json,md}`` (runs in ``.../coql_stability/runs``).
"""

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from confidence import interval_estimate, probability_of_improvement
from critic_probes import coql_data_weights, data_advantages, weight_concentration
from navigation_coql_fit import step_speeds
from navigation_tables import (
    BUDGETS,
    COQL,
    DATASETS,
    NAVIGATION_RESULTS,
    QUICK,
    Variant,
    missing_runs,
    run_spec,
    short_name,
    train_and_evaluate,
)
from results_io import run_metadata, write_report
from sb3_coql.files import atomic_write_text

DATASET = "navigation/slow-v1"
SEEDS = (2, 3)
CHUNKING = {"chunk_size": 4, "n_action_steps": 2}
# The zoo config's CoQL decays the actor's learning rate (since this probe); the constant-rate rows are the config
# the chunked table first ran with.
VARIANTS = (
    Variant("CoQL, actor lr cosine decay", "coql", {"actor_lr_decay": True}, **CHUNKING),
    Variant("CoQL, constant actor lr", "coql", {"actor_lr_decay": False}, **CHUNKING),
    Variant("CoQL, constant actor lr, alpha = 1", "coql", {"actor_lr_decay": False, "temperature": 1.0}, **CHUNKING),
    Variant(
        "CoQL, actor lr cosine decay, value prior",
        "coql",
        {"actor_lr_decay": True, "policy_kwargs": {"consistent_critic_prior": "value"}},
        **CHUNKING,
    ),
    # The full budget's collapse on nav-slow (chunked table at 30k): every learning rate at IQL's 3e-4 (the class
    # default) instead of the zoo entry's 1e-3; the actor's decay still spans the run.
    Variant(
        "CoQL, actor lr cosine decay, lr 3e-4", "coql", {"actor_lr_decay": True, "learning_rate": 3e-4}, **CHUNKING
    ),
    # The same collapse with the weight on the data's own action noised to t - 1 (at t = 1 IQL's AWR weight): the
    # single table's diagnosis names it as what would change an actor fitted through the paper's weight.
    Variant(
        "CoQL, actor lr cosine decay, forward weights",
        "coql",
        {"actor_lr_decay": True, "weighted_action": "forward"},
        **CHUNKING,
    ),
)
PROBE_BATCH = 4096
OUTPUT = NAVIGATION_RESULTS / "coql_stability"


def weight_statistics(model, batch) -> dict[str, float]:
    """The advantage weights of ``CoQL._train_actor`` on ``batch`` (its own ``denoising_weights``, a fixed
    generator), and the data's advantages."""
    import torch as th

    generator = th.Generator(device=model.device).manual_seed(0)
    t, weights = coql_data_weights(model, batch.features, batch.actions, generator)
    w = weights.cpu().numpy().astype(np.float64)
    advantage = data_advantages(model, batch.features, batch.actions)["advantage"]
    # How much the weight of a window says about the window's own action: the log-weight's correlation with the
    # data's advantage, per noise level t (the weight scores the policy's denoised a_{t-1}, not the data's a_0).
    log_weight = np.log(np.maximum(w, 1e-30))  # float32 weights underflow to 0 far below V
    steps = t.cpu().numpy()
    per_step = {}
    for step in np.unique(steps):
        rows = steps == step
        spread = log_weight[rows].std() > 0 and advantage[rows].std() > 0
        per_step[int(step)] = {
            "weight_mean": float(w[rows].mean()),
            "clipped_share": float(np.mean(w[rows] >= model.max_weight * (1 - 1e-6))),
            "correlation_with_data_advantage": (
                float(np.corrcoef(log_weight[rows], advantage[rows])[0, 1]) if spread else float("nan")
            ),
        }
    # Which actions the weights pull the actor towards: the data's speed (mean ||a_0|| per step of a window) under
    # the weights against its plain mean (a slower weighted mean makes a slower actor).
    steps_of_window = batch.actions.reshape(len(w), -1, model.action_space.shape[0]).cpu().numpy()
    speed = step_speeds(steps_of_window).mean(axis=1)
    return {
        **weight_concentration(w, model.max_weight),
        "data_speed": float(speed.mean()),
        "weighted_data_speed": float((w * speed).sum() / w.sum()),
        "data_advantage_std": float(advantage.std()),
        "data_advantage_max": float(advantage.max()),
        "per_step": per_step,
    }


class WeightProbe:
    """A ``train_and_evaluate`` probe: weight statistics on one fixed batch of windows at every evaluation, drawn
    once with its own generator (the training RNG is left alone)."""

    def __init__(self) -> None:
        self.batch = None
        self.records: list[dict[str, Any]] = []

    def __call__(self, model) -> None:
        import torch as th

        if self.batch is None:
            self.batch = model._sample_window_batch(PROBE_BATCH, th.Generator(device=model.device).manual_seed(12345))
        self.records.append({"gradient_steps": int(model.num_timesteps), **weight_statistics(model, self.batch)})


# The chunked table's own CoQL runs, the references of the summary: today's (the zoo config: actor lr decay, "zero"
# prior) and those it ran first, at a constant actor lr (archived beside them).
CHUNKED_REFERENCES = {
    "CoQL (chunked table: lr decay, zero prior)": NAVIGATION_RESULTS / "chunked" / "runs",
    "CoQL (chunked table before: constant lr, zero prior)": (
        NAVIGATION_RESULTS / "chunked" / "runs_without_actor_lr_decay"
    ),
}


def labelled_by_budget(run: dict[str, Any], label: str) -> dict[str, Any]:
    """``run`` under ``label``, with its budget in the label unless it is the quick one, so the report's rows never
    mix budgets."""
    suffix = "" if run["budget"] == QUICK.name else f", {run['steps'] // 1000}k steps"
    return {**run, "configuration": label + suffix}


def reference_label(run: dict[str, Any]) -> str:
    """The label of the chunked table's CoQL runs at ``run``'s budget."""
    return labelled_by_budget(run, next(iter(CHUNKED_REFERENCES)))["configuration"]


def interval_text(values: Sequence[float], fmt: str) -> str:
    mean, lower, upper = interval_estimate(values)
    spread = "" if lower is None else f" [{lower:{fmt}}, {upper:{fmt}}]"
    return f"{mean:{fmt}}{spread} ({len(values)})"


def summary(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Final success and return (stochastic selection) per variant and dataset, mean [95% interval] (seeds)."""
    datasets = [d for d in DATASETS if any(run["dataset"] == d for run in runs)]
    labels = list(dict.fromkeys(run["configuration"] for run in runs))
    lines = ["| variant | " + " | ".join(short_name(d) for d in datasets) + " |", "|---" * (len(datasets) + 1) + "|"]
    for label in labels:
        cells = []
        for dataset in datasets:
            cell = [r for r in runs if r["configuration"] == label and r["dataset"] == dataset]
            cells.append(
                "\u2013"
                if not cell
                else interval_text([r["final"]["stochastic"]["success_rate"] for r in cell], ".2f")
                + " / "
                + interval_text([r["final"]["stochastic"]["mean_return"] for r in cell], ".1f")
            )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def improvement_over_reference(runs: Sequence[dict[str, Any]], references: Sequence[dict[str, Any]]) -> list[str]:
    """
    rliable's P(variant > reference) per dataset and metric (final, stochastic selection), against the first of the
    references at the variant's budget (the chunked table's CoQL as the zoo config trains it), for every variant
    with at least two seeds.
    """
    lines = [
        f"**P(variant > {next(iter(CHUNKED_REFERENCES))})** at the variant's budget, rliable's probability of "
        "improvement [95% bootstrap interval], final, stochastic selection, success / return:",
        "",
        "| variant | dataset | P, success | P, return |",
        "|---|---|---|---|",
    ]
    for label in dict.fromkeys(run["configuration"] for run in runs):
        for dataset in DATASETS:
            cell = [run for run in runs if run["configuration"] == label and run["dataset"] == dataset]
            base = [
                run for run in references
                if cell and run["configuration"] == reference_label(cell[0]) and run["dataset"] == dataset
            ]  # fmt: skip
            if len(cell) < 2 or len(base) < 2:
                continue
            texts = []
            for metric in ("success_rate", "mean_return"):
                point, lower, upper = probability_of_improvement(
                    [run["final"]["stochastic"][metric] for run in cell],
                    [run["final"]["stochastic"][metric] for run in base],
                )
                texts.append(f"{point:.2f} [{lower:.2f}, {upper:.2f}]")
            lines.append(f"| {label} | {short_name(dataset)} | {texts[0]} | {texts[1]} |")
    return lines


def weighted_speed(probe: dict[str, Any]) -> str:
    """The data's speed under the weights, of its plain mean (a dash for the runs probed before it was recorded)."""
    if "weighted_data_speed" not in probe:
        return "\u2013"
    return f"{probe['weighted_data_speed']:.2f} of {probe['data_speed']:.2f}"


def report(runs: Sequence[dict[str, Any]], references: Sequence[dict[str, Any]] = ()) -> list[str]:
    """Per variant and seed: the curve's success and, beside it, the weights' statistics at each evaluation."""
    lines = [
        "# CoQL on navigation: stability against the advantage weights",
        "",
        "Chunks of H = 4, k = 2, the navigation tables' quick protocol (10k gradient steps, 10 episodes per",
        'evaluation, stochastic selection; a label ending in "30k steps": the full protocol, 30k steps, 20',
        "episodes every 2k); at each evaluation the advantage weights of one fixed batch of",
        f"{PROBE_BATCH} windows. ESS: effective sample share (sum w)^2 / (n sum w^2); top 1 %: share of the batch's",
        "weight on its 1 % heaviest windows; data's speed, weighted: the windows' mean action norm under the weights,",
        "of its plain mean (which actions the weights pull the actor towards). Written by",
        "`benchmarks/navigation_coql_stability.py`.",
        "",
        "**Final success / return, stochastic selection** (mean [95% stratified-bootstrap interval] (seeds); the "
        '"chunked table" rows are that table\'s CoQL runs, trained by the same function without the probe):',
        "",
        *summary([*references, *runs]),
        "",
        *improvement_over_reference(runs, references),
        "",
    ]
    for run in runs:
        final = run["final"]["stochastic"]
        lines += [
            f"## {run['configuration']}, {short_name(run['dataset'])}, seed {run['seed']}: final success "
            f"{final['success_rate']:.2f}, "
            f"return {final['mean_return']:.1f}",
            "",
            "| step | success | return | mean w | clipped | ESS | top 1 % | std(Q - V) data | data's speed, weighted |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        curve = run["curve"]
        for i, probe in enumerate(run["probes"]):
            lines.append(
                f"| {probe['gradient_steps']} | {curve['success_rate'][i]:.1f} | {curve['mean_return'][i]:.1f} | "
                f"{probe['weight_mean']:.2f} | {probe['clipped_share']:.3f} | {probe['effective_sample_share']:.2f} | "
                f"{probe['top1pct_weight_share']:.2f} | {probe['data_advantage_std']:.2f} | {weighted_speed(probe)} |"
            )
        for probe in (run["probes"][0], run["probes"][-1]):
            if "per_step" not in probe:
                continue
            lines += [
                "",
                f"At step {probe['gradient_steps']}, per noise level t of the weighted loss:",
                "",
                "| t | mean w | clipped | corr(log w, data's Q - V) |",
                "|---|---|---|---|",
                *(
                    f"| {step} | {row['weight_mean']:.2f} | {row['clipped_share']:.3f} | "
                    f"{row['correlation_with_data_advantage']:.2f} |"
                    for step, row in sorted(probe["per_step"].items(), key=lambda item: int(item[0]))
                ),
            ]
        lines.append("")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--only", nargs="+", default=None, help="variant labels to run")
    parser.add_argument("--datasets", nargs="+", default=[DATASET], help=f"default {DATASET}")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default=QUICK.name, help="the table's budget to train at")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    budget = BUDGETS[args.budget]
    runs_dir = OUTPUT / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    variants = [v for v in VARIANTS if args.only is None or v.label in args.only]
    missing = [] if args.report_only else missing_runs(runs_dir, variants, args.datasets, args.seeds, budget.name)
    for variant, dataset, seed, path in missing:
        probe = WeightProbe()
        job = {
            "spec": run_spec(variant, dataset, seed, budget), "label": variant.label, "key": variant.key,
            "budget": budget.name, "path": str(path), "device": "cpu", "probe": probe,
        }
        record = train_and_evaluate(job)
        record["probes"] = probe.records
        atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    runs = [json.loads(path.read_text()) for path in sorted(runs_dir.glob("*.json"))]
    order = {v.label: i for i, v in enumerate(VARIANTS)}
    runs.sort(
        key=lambda run: (run["steps"], order.get(run["configuration"], 99), DATASETS.index(run["dataset"]), run["seed"])
    )
    runs = [labelled_by_budget(run, run["configuration"]) for run in runs]
    references = [
        labelled_by_budget(run, label)
        for label, folder in CHUNKED_REFERENCES.items()
        for run in (json.loads(path.read_text()) for path in sorted(folder.glob(f"{COQL.key}__navigation_*H4_k2*")))
        if run["variant"] == COQL.key and run["budget"] in BUDGETS
    ]
    references.sort(key=lambda run: run["steps"])  # stable: each budget's rows in CHUNKED_REFERENCES' order
    write_report(
        {**run_metadata("navigation_coql_stability"), "runs": runs}, OUTPUT, report(runs, references), echo=False
    )


if __name__ == "__main__":
    main()
