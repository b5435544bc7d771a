"""What the densest half of the candidates keeps (``density_keep_fraction`` 0.5), on nav-opt and on nav-slow-noisy.

``benchmarks/navigation_opt_failures.py`` measured that keeping the densest half of IDQL's candidates before its
selection removes every failure on nav-opt-v2 and multiplies them on nav-slow-noisy (19 to 216 of 250 episodes,
return -97.1 to -154.7). This probe looks at the candidates themselves: on the same models (the tables' quick IDQL
runs, trained again by that script and checked against the table's run), it samples ``n_action_samples``
candidates at the start state and at ``N_STATES`` random states before the wall, and compares the speed
(``||a||``) and the lateral step (``|a_y|``, towards a slit) of all candidates with those of the densest half.

A k-nearest-neighbour density ranks the most concentrated part of the policy's distribution first. nav-slow-noisy's
demonstrator draws one speed per episode (0.2 to 1.0) and scales its noisy actions by it, so an episode's actions
spread in proportion to its speed and the slowest episodes' actions are the densest: the filter keeps the slowest
candidates, whatever their critic says.

    python benchmarks/navigation_density_filter.py            # both datasets, seeds 0-4
    python benchmarks/navigation_density_filter.py --report-only

Writes ``benchmarks/results/navigation/density_filter.{json,md}``.
"""

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from navigation_opt_failures import DENSITY_KEEP_FRACTION, SEEDS, trained_model
from navigation_tables import NAVIGATION_RESULTS, format_interval, interval_cell, short_name
from results_io import run_metadata, write_report
from sb3_coql.envs.navigation import START_POSITION

DATASETS = ("navigation/opt-v2", "navigation/slow-noisy-v1")
# Random states before the wall, where the policy still chooses its slit: x in [-0.7, -0.1], |y| <= 0.3.
STATE_X, STATE_Y = (START_POSITION[0], -0.1), (-0.3, 0.3)
N_STATES = 400
STATE_SEED = 0
OUTPUT = NAVIGATION_RESULTS / "density_filter"
QUANTITIES = ("speed", "lateral step")


def probe_states() -> dict[str, np.ndarray]:
    """``N_STATES`` observations per name: the start repeated (so that its means are over as many candidates as the
    random states'), and the random states before the wall."""
    rng = np.random.default_rng(STATE_SEED)
    states = np.stack([rng.uniform(*STATE_X, N_STATES), rng.uniform(*STATE_Y, N_STATES)], axis=1)
    start = np.repeat(np.asarray([START_POSITION]), N_STATES, axis=0)
    return {"start": start.astype(np.float32), "before the wall": states.astype(np.float32)}


def candidate_statistics(model, states: np.ndarray, seed: int) -> dict[str, float]:
    """Mean speed and lateral step of all candidates and of those the policy's own density filter keeps
    (``keep_densest`` at ``DENSITY_KEEP_FRACTION``), over ``states``."""
    policy = model.policy
    policy.density_keep_fraction = DENSITY_KEEP_FRACTION  # a loaded copy, never saved
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        features = policy.observation_features(th.as_tensor(states, device=policy.device))
        candidates = policy.sample_candidates(features, generator)
    kept = policy.keep_densest(candidates)
    median_speed = candidates.norm(dim=-1).median(dim=1, keepdim=True).values
    statistics = {"n_candidates": candidates.shape[1], "n_observations": len(states)}
    for name, actions in (("all", candidates), ("densest half", kept)):
        statistics[f"speed, {name}"] = float(actions.norm(dim=-1).mean())
        statistics[f"lateral step, {name}"] = float(actions[..., 1].abs().mean())
    slower = kept.norm(dim=-1) < median_speed
    statistics["densest half slower than the candidates' median"] = float(slower.float().mean())
    return statistics


def cell(values: Sequence[float]) -> str:
    return format_interval(interval_cell(values), ".2f")


def report(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        f"The tables' quick IDQL runs (single actions), trained again (`navigation_opt_failures.trained_model`); "
        f"{rows[0]['n_candidates'] if rows else '-'} candidates per state (the policy's `n_action_samples`), the "
        f"densest {DENSITY_KEEP_FRACTION:g} by the k-nearest-neighbour radius (`densest_candidates`). States: the "
        f"start {START_POSITION}, and {N_STATES} uniform in x {STATE_X}, y {STATE_Y} (seed {STATE_SEED}). Speed: "
        "mean ||a|| (the box allows up to 1.41); lateral step: mean |a_y|. Mean over seeds [95% stratified-bootstrap "
        "interval] (seeds).",
        "",
        "| dataset | states | speed, all | speed, densest half | lateral step, all | lateral step, densest half | "
        "densest half slower than the median candidate | same model as the table's run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for dataset, states in dict.fromkeys((row["dataset"], row["states"]) for row in rows):
        group = [row for row in rows if (row["dataset"], row["states"]) == (dataset, states)]
        columns = [cell([row[f"{quantity}, {name}"] for row in group])
                   for quantity in QUANTITIES for name in ("all", "densest half")]
        slower = cell([row["densest half slower than the candidates' median"] for row in group])
        lines.append(f"| {short_name(dataset)} | {states} | {' | '.join(columns)} | {slower} ({len(group)}) | "
                     f"{sum(row['reproduced'] for row in group)} of {len(group)} |")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--datasets", nargs="+", default=list(DATASETS))
    parser.add_argument("--model-dir", default=os.path.expanduser("~/.cache/sb3_coql/opt_failures"))
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    results = OUTPUT.with_suffix(".json")
    rows: list[dict[str, Any]] = json.loads(results.read_text())["rows"] if args.report_only else []
    for dataset in [] if args.report_only else args.datasets:
        for seed in args.seeds:
            model, reproduced = trained_model("single", "IDQL", seed, Path(args.model_dir), dataset)
            for states_name, states in probe_states().items():
                row = {"dataset": dataset, "seed": seed, "states": states_name, "reproduced": reproduced,
                       **candidate_statistics(model, states, seed)}
                print(row, flush=True)
                rows.append(row)
    write_report({**run_metadata("navigation_density_filter"), "rows": rows}, OUTPUT, report(rows))


if __name__ == "__main__":
    main()
