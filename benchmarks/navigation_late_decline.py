"""Why CoQL's stochastic success falls late in the full budget on nav-slow-noisy while its arg-max holds, and why
it ends below the data on nav-slow, most episodes timing out, and why DiffusionQL's seed 3 on nav-noisy fell from
1.00 to 0.00 at 24k-28k and came back at 30k (issue 13).

At the full budget (30k gradient steps, single actions) CoQL and its no-consistent-critic ablation reach 1.00 success
somewhere between 14k and 26k steps and end at 0.60-0.98 with the stochastic selection (a softmax over the Q of 50
candidates), while their arg-max ends at 0.98-1.00 and IDQL's softmax stays at 0.95-1.00 from 10k on. Either the
candidates get worse (the actor), or the softmax makes less use of the critic's ranking (the spread of Q over the
candidates shrinks against the temperature), or both. This retrains runs of the full-budget table exactly (the
tables' own ``train_and_evaluate``, same spec and seed; the probe restores every random state it touches, and the
report says whether the curve is the table's run's) and at every evaluation of the curve measures:

- the checkpoint's softmax again, its arg-max and one sample per decision (``n_action_samples=1``: the actor alone,
  nothing to select), on 20 episodes from one fixed env seed each, with where the episodes ended, how fast each moves
  (mean ||clip(a, -1, 1)||_2 per step, against the data's own) and how far from the goal its time-outs stopped;
- the softmax's effective number of candidates 1 / sum p^2 and the Q it gives up, max Q - E_p[Q], averaged over a
  fixed set of dataset states, with the spread (std) of Q over each state's candidates;
- the denoiser's unweighted error ||eps - eps_theta||^2 at t = 1 and averaged over t, on a fixed batch of the data;
- for CoQL, Eq. 11's weights on a fixed batch: effective sample share, the share on the top 1 % of windows, and the
  data's speed under the weights against its plain mean (which actions the weights pull the actor towards);
- for DiffusionQL and EDP, what their actor's Q term climbs: on the fixed transitions, the critic's twin-min Q of the
  data's actions, of one sample of the actor and of its EMA copy (which samples the critic's targets), the share of
  states where the actor's sample out-scores the data's action, and the sample's speed.

    python benchmarks/navigation_late_decline.py                       # CoQL and IDQL, seed 2 (about 1 h on one core)
    python benchmarks/navigation_late_decline.py --only IDQL --seeds 2
    python benchmarks/navigation_late_decline.py --dataset navigation/slow-v1 --seeds 0   # nav-slow's time-outs
    python benchmarks/navigation_late_decline.py --dataset navigation/noisy-v1 --only DiffusionQL --seeds 3
    python benchmarks/navigation_late_decline.py --report-only

Writes ``benchmarks/results/navigation/late_decline.{json,md}`` (runs in ``.../late_decline/runs``, resumable).
"""

import argparse
import json
import random
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from navigation_coql_fit import denoising_error, evaluate, fixed_transitions, step_speeds
from navigation_coql_stability import weight_statistics
from navigation_slow_noisy import OUTCOMES
from navigation_tables import (
    COQL,
    COQL_NO_CONSISTENT_CRITIC,
    ENV_ID,
    FULL,
    IDQL,
    NAVIGATION_RESULTS,
    Q_GRADIENT,
    missing_runs,
    run_spec,
    short_name,
    train_and_evaluate,
)
from results_io import run_metadata, write_report
from sb3_coql.common.buffers import scale_actions
from sb3_coql.common.critics import twin_q_min
from sb3_coql.common.selection import selection_probabilities
from sb3_coql.diffusion_ql import DiffusionQL
from sb3_coql.envs.navigation import MAX_SPEED
from sb3_coql.files import atomic_write_text
from selection_scale import effective_candidates, probe_scores

DATASET = "navigation/slow-noisy-v1"
VARIANTS = (COQL, COQL_NO_CONSISTENT_CRITIC, IDQL, *Q_GRADIENT)
DEFAULT_VARIANTS = (COQL.label, IDQL.label)
# Seed 2: CoQL's run in the table falls furthest there (1.00 at 18k, 0.60 at the end); IDQL's ends at 1.00.
SEEDS = (2,)
N_PROBE_EPISODES = 20
N_PROBE_STATES = 256
PROBE_BATCH = 4096  # the weights' window batch; the data batch is navigation_coql_fit's, of the same size
OUTPUT = NAVIGATION_RESULTS / "late_decline"
TABLE_RUNS = NAVIGATION_RESULTS / "single" / "runs"


@contextmanager
def random_state_kept(policy) -> Iterator[None]:
    """Whatever the probe draws, the run goes on from the random state it had: torch's, numpy's, Python's and the
    policy's sampling generator (``predict`` draws the candidates and the softmax's choice from it)."""
    torch_state, numpy_state, python_state = th.get_rng_state(), np.random.get_state(), random.getstate()
    generator = policy.sampling_generator()
    generator_state = generator.get_state()
    try:
        yield
    finally:
        generator.set_state(generator_state)
        policy._sampling_generator = generator
        th.set_rng_state(torch_state)
        np.random.set_state(numpy_state)
        random.setstate(python_state)


def selection_sharpness(model, observations: np.ndarray) -> dict[str, float]:
    """On ``observations``: how many of the N candidates the softmax keeps (1 / sum p^2), the Q it gives up against
    the arg-max (max Q - E_p[Q]) and the spread of Q over the candidates, each averaged over the states."""
    policy = model.policy
    scores = probe_scores(model, observations).double()
    temperature, standardize = policy.selection_temperature, policy.standardize_selection
    probabilities = selection_probabilities(scores, temperature, standardize)
    return {
        "effective_candidates": float(effective_candidates(scores, temperature, standardize).mean()),
        "n_candidates": int(scores.shape[1]),
        "q_given_up": float((scores.max(dim=1).values - (probabilities * scores).sum(dim=1)).mean()),
        "q_spread": float(scores.std(dim=1).mean()),
    }


def q_gradient_statistics(model: DiffusionQL, observations: np.ndarray, actions: np.ndarray) -> dict[str, float]:
    """What a Q-gradient actor (DiffusionQL, EDP) climbs, on fixed transitions: the critic's twin-min Q of the data's
    actions, of one sample of the actor (its full chain, as the actor's Q term draws it) and of the EMA actor (which
    samples the critic's targets), the share of states where the actor's sample out-scores the data's action, and
    that sample's speed. A critic that drifts, or an actor that leaves the data for what the critic over-rates,
    shows here."""
    policy = model.policy
    generator = th.Generator(device=model.device).manual_seed(2025)
    with th.no_grad():
        features = policy.observation_features(th.as_tensor(observations, device=model.device))
        data_actions = th.as_tensor(scale_actions(actions, model.action_space), device=model.device)
        sampled = policy.schedule.sample(policy.actor, features, policy.action_dim, generator)
        q_data = twin_q_min(policy.critic, features, data_actions)
        q_actor = twin_q_min(policy.critic, features, sampled)
        q_ema_actor = twin_q_min(policy.critic, features, policy.sample_target_actions(features, generator))
    return {
        "q_data": float(q_data.mean()),
        "q_actor": float(q_actor.mean()),
        "q_ema_actor": float(q_ema_actor.mean()),
        "actor_above_data": float((q_actor > q_data).float().mean()),
        "actor_speed": float(step_speeds(sampled.cpu().numpy()).mean()),
    }


class DeclineProbe:
    """A ``train_and_evaluate`` probe: the measurements of the module docstring at every evaluation of the curve."""

    def __init__(self, dataset: str, seed: int) -> None:
        self.dataset, self.seed = dataset, seed
        self.records: list[dict[str, Any]] = []
        self.seconds = 0.0
        self.data: tuple[np.ndarray, np.ndarray] | None = None
        self.window_batch = None

    def _fixed_data(self, model) -> tuple[np.ndarray, np.ndarray]:
        if self.data is None:
            from sb3_coql.datasets import load_offline_data

            self.data = fixed_transitions(load_offline_data(self.dataset, model.observation_space, model.action_space))
        return self.data

    def __call__(self, model) -> None:
        start = time.perf_counter()
        policy = model.policy
        with random_state_kept(policy):
            observations, actions = self._fixed_data(model)
            record: dict[str, Any] = {
                "gradient_steps": int(model.num_timesteps),
                "softmax": evaluate(model, self.seed, n_episodes=N_PROBE_EPISODES),
                "argmax": evaluate(model, self.seed, n_episodes=N_PROBE_EPISODES, deterministic=True),
                "one_sample": evaluate(model, self.seed, n_action_samples=1, n_episodes=N_PROBE_EPISODES),
                **selection_sharpness(model, observations[:N_PROBE_STATES]),
            }
            errors = denoising_error(model, observations, actions)
            record["denoising_error_t1"] = errors[min(errors)]
            record["denoising_error_mean"] = float(np.mean(list(errors.values())))
            if type(model).__name__ == "CoQL":
                if self.window_batch is None:
                    generator = th.Generator(device=model.device).manual_seed(12345)
                    self.window_batch = model._sample_window_batch(PROBE_BATCH, generator)
                statistics = weight_statistics(model, self.window_batch)
                statistics.pop("per_step")
                record["weights"] = statistics
            if isinstance(model, DiffusionQL):
                record["critic"] = q_gradient_statistics(model, observations, actions)
        self.seconds += time.perf_counter() - start
        self.records.append(record)


def same_as_table(run: dict[str, Any]) -> str:
    """Whether the probed run's curve is the full-budget table's run of the same spec and seed, point for point."""
    path = TABLE_RUNS / run["name"]  # the probe's runs are named as the table's (run_name)
    if not path.exists():
        return "no table run to compare"
    table = json.loads(path.read_text())["curve"]
    same = all(table[key] == run["curve"][key] for key in ("gradient_steps", "success_rate", "mean_return"))
    return "the table's run, point for point" if same else "differs from the table's run"


# The two stretches the summary compares: the plateau before the decline, and the table's last fifth of the budget.
MIDDLE_STEPS = (10_000, 20_000)
LATE_FROM = 26_000
SUMMARY_COLUMNS = (
    ("softmax (curve)", lambda run, i, probe: run["curve"]["success_rate"][i], ".2f"),
    ("softmax's time-outs", lambda run, i, probe: probe["softmax"]["timeout_rate"], ".2f"),
    ("softmax's speed", lambda run, i, probe: probe["softmax"].get("mean_action_norm", np.nan), ".2f"),
    ("arg-max", lambda run, i, probe: probe["argmax"]["success_rate"], ".2f"),
    ("one sample", lambda run, i, probe: probe["one_sample"]["success_rate"], ".2f"),
    ("candidates kept", lambda run, i, probe: probe["effective_candidates"], ".1f"),
    ("Q given up", lambda run, i, probe: probe["q_given_up"], ".2f"),
    ("Q spread", lambda run, i, probe: probe["q_spread"], ".2f"),
    ("denoising error, t = 1", lambda run, i, probe: probe["denoising_error_t1"], ".3f"),
    ("weights' ESS", lambda run, i, probe: probe.get("weights", {}).get("effective_sample_share", np.nan), ".2f"),
    ("Q of the data's actions", lambda run, i, probe: probe.get("critic", {}).get("q_data", np.nan), ".1f"),
    ("Q of an actor sample", lambda run, i, probe: probe.get("critic", {}).get("q_actor", np.nan), ".1f"),
)


def stretch_mean(run: dict[str, Any], value, low: int, high: int) -> float:
    values = [value(run, i, probe) for i, probe in enumerate(run["probes"]) if low <= probe["gradient_steps"] <= high]
    return float(np.mean(values)) if values else float("nan")


def report(runs: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "# Navigation, full budget: what falls when the softmax's success falls late",
        "",
        f"Runs of the full-budget single table ({FULL.steps} gradient steps, H = 1, zoo config), retrained with a "
        "probe at each evaluation of the curve: the checkpoint's softmax, arg-max and one sample per decision on "
        f"{N_PROBE_EPISODES} episodes each (env seeded at seed + 1000 each time); on {N_PROBE_STATES} fixed dataset "
        "states the softmax's effective number of candidates 1 / sum p^2 (kept, of N), the Q it gives up against the "
        "arg-max, max Q - E_p[Q], and the std of Q over the candidates (spread); the denoiser's unweighted error at "
        f"t = 1 on {PROBE_BATCH} fixed transitions; for CoQL, Eq. 11's weights' effective sample share (ESS) on "
        f"{PROBE_BATCH} fixed windows. Speed: the mean of ||clip(a, -1, 1)||_2 per step (the env moves "
        f"{MAX_SPEED} times that; the data's own on the same {PROBE_BATCH} transitions is given per run), and where an "
        "evaluation's episodes ran out of time (300 steps), how far from the goal they stopped (mean). "
        "Written by `benchmarks/navigation_late_decline.py`.",
        "",
        f"**Plateau ({MIDDLE_STEPS[0] // 1000}k-{MIDDLE_STEPS[1] // 1000}k steps) -> late (from {LATE_FROM // 1000}k), "
        "means over the evaluations in each stretch:**",
        "",
        "| run | " + " | ".join(name for name, _, _ in SUMMARY_COLUMNS) + " |",
        "|---" * (len(SUMMARY_COLUMNS) + 1) + "|",
    ]
    for run in runs:
        cells = []
        for _, value, fmt in SUMMARY_COLUMNS:
            middle = stretch_mean(run, value, *MIDDLE_STEPS)
            late = stretch_mean(run, value, LATE_FROM, FULL.steps)
            cells.append("\u2013" if np.isnan(middle) else f"{middle:{fmt}} -> {late:{fmt}}")
        lines.append(
            f"| {run['configuration']}, {short_name(run['dataset'])}, seed {run['seed']} | " + " | ".join(cells) + " |"
        )
    columns = (
        "step", "softmax, curve", "softmax", "its ends: " + " / ".join(OUTCOMES[1:]), "arg-max", "one sample",
        "one sample's ends: " + " / ".join(OUTCOMES[1:]), "kept, of N", "Q given up", "Q spread",
        "denoising error t = 1 / mean", "ESS", "top 1 %", "speed: softmax / one sample",
        "time-outs' distance to goal: softmax / one sample", "data speed under Eq. 11's weights (unweighted)",
        "Q: data / actor sample / EMA actor sample", "actor sample above data", "actor sample's speed",
    )
    for run in runs:
        final, argmax = run["final"]["stochastic"], run["final"]["argmax"]
        lines += [
            "",
            f"## {run['configuration']}, {short_name(run['dataset'])}, seed {run['seed']}",
            "",
            f"Final (50 episodes): softmax {final['success_rate']:.2f} / {final['mean_return']:.1f}, arg-max "
            f"{argmax['success_rate']:.2f} / {argmax['mean_return']:.1f}. Curve: {same_as_table(run)}. "
            f"Probe: {run['probe_seconds']:.0f} s."
            + (f" The data's speed: {run['data_action_norm']:.2f}." if "data_action_norm" in run else ""),
            "",
            "| " + " | ".join(columns) + " |",
            "|---" * len(columns) + "|",
        ]
        for i, probe in enumerate(run["probes"]):
            weights = probe.get("weights")

            def ends(evaluation: dict[str, Any]) -> str:
                return " / ".join(f"{evaluation[f'{name}_rate']:.2f}" for name in OUTCOMES[1:])

            def speed(evaluation: dict[str, Any]) -> str:
                return f"{evaluation['mean_action_norm']:.2f}" if "mean_action_norm" in evaluation else "\u2013"

            def weighted_speed(weights: dict[str, Any] | None) -> str:
                if weights is None or "weighted_data_speed" not in weights:
                    return "\u2013"
                return f"{weights['weighted_data_speed']:.2f} ({weights['data_speed']:.2f})"

            def distance(evaluation: dict[str, Any]) -> str:
                value = evaluation.get("timeout_goal_distance")
                return "\u2013" if value is None else f"{value:.2f}"

            def critic(statistics: dict[str, Any] | None) -> str:
                if statistics is None:
                    return "\u2013 | \u2013 | \u2013"
                return (
                    f"{statistics['q_data']:.2f} / {statistics['q_actor']:.2f} / {statistics['q_ema_actor']:.2f} | "
                    f"{statistics['actor_above_data']:.2f} | {statistics['actor_speed']:.2f}"
                )

            lines.append(
                f"| {probe['gradient_steps']} | {run['curve']['success_rate'][i]:.2f} | "
                f"{probe['softmax']['success_rate']:.2f} | {ends(probe['softmax'])} | "
                f"{probe['argmax']['success_rate']:.2f} | {probe['one_sample']['success_rate']:.2f} | "
                f"{ends(probe['one_sample'])} | {probe['effective_candidates']:.1f} of {probe['n_candidates']} | "
                f"{probe['q_given_up']:.2f} | {probe['q_spread']:.2f} | "
                f"{probe['denoising_error_t1']:.3f} / {probe['denoising_error_mean']:.3f} | "
                + ("\u2013 | \u2013" if weights is None else
                   f"{weights['effective_sample_share']:.2f} | {weights['top1pct_weight_share']:.2f}")
                + f" | {speed(probe['softmax'])} / {speed(probe['one_sample'])} | "
                f"{distance(probe['softmax'])} / {distance(probe['one_sample'])} | {weighted_speed(weights)} | "
                f"{critic(probe.get('critic'))} |"
            )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=DATASET, help="a dataset of the single table")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--only", nargs="+", default=list(DEFAULT_VARIANTS), help="variant labels to run")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    runs_dir = OUTPUT / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    unknown = set(args.only) - {v.label for v in VARIANTS}
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}; choose among {[v.label for v in VARIANTS]}")
    variants = [v for v in VARIANTS if v.label in args.only]
    missing = [] if args.report_only else missing_runs(runs_dir, variants, [args.dataset], args.seeds, FULL.name)
    for variant, dataset, seed, path in missing:
        probe = DeclineProbe(dataset, seed)
        job = {
            "spec": run_spec(variant, dataset, seed, FULL), "label": variant.label, "key": variant.key,
            "budget": FULL.name, "path": str(path), "device": "cpu", "probe": probe,
        }
        record = train_and_evaluate(job)
        # train_and_evaluate counts the probe's time as training; it is not.
        record["train_seconds"] = round(record["train_seconds"] - probe.seconds, 1)
        record["probe_seconds"] = round(probe.seconds, 1)
        record["probes"] = probe.records
        record["data_action_norm"] = float(step_speeds(probe.data[1]).mean())
        atomic_write_text(path, json.dumps(record, indent=2) + "\n")
    runs = [json.loads(path.read_text()) for path in sorted(runs_dir.glob("*.json"))]
    order = {v.key: i for i, v in enumerate(VARIANTS)}
    runs.sort(key=lambda run: (order.get(run["variant"], 99), run["seed"]))
    write_report({**run_metadata("navigation_late_decline"), "env": ENV_ID, "runs": runs}, OUTPUT, report(runs),
                 echo=False)


if __name__ == "__main__":
    main()
