"""Where a navigation policy's episodes run out of time, and whether the data ever went there (issue 13).

At the full budget (30k steps) chunked filtered BC on nav-noisy's top tenth of episodes falls to 0.48 success from
0.94 at 10k, and its failed final episodes end at -300: the time limit, not a wall. This script trains the tables'
runs again (the same spec and seed: the same model, checked against the table's run file), keeps the models
(outside the repository), plays each for ``--n-episodes`` episodes with the table's rule (the stochastic selection)
and records for every episode that times out where the agent spends its last ``TAIL_STEPS`` steps: how far that
place is from the goal, how much it moves there, and how far it is from the nearest state of the episodes the model
was trained on (and of the whole dataset). The states the successful episodes visit give the same distances as a
reference: a policy that stalls off its training data stalls where the distance is large.

    python benchmarks/navigation_stalls.py --dataset navigation/noisy-v1 --budget full --seeds 0 1 2 3 4
    python benchmarks/navigation_stalls.py --dataset navigation/noisy-v1 --budget quick --seeds 1 4   # the control
    python benchmarks/navigation_stalls.py --report-only

Writes ``benchmarks/results/navigation/stalls.{json,md}``.
"""

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from navigation_opt_failures import table_variant, trained_model
from navigation_tables import BUDGETS, FULL, NAVIGATION_RESULTS, format_interval, interval_cell, short_name
from results_io import merged_rows, run_metadata, write_report
from sb3_coql.datasets.navigation import navigation_env_id

MODELS = (("chunked", "Filtered BC, top 10%"),)
SEEDS = (0, 1, 2, 3, 4)
TAIL_STEPS = 100
OUTPUT = NAVIGATION_RESULTS / "stalls"


def nearest_distance(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance from each of ``points`` to its nearest row of ``reference`` (both (n, 2) positions)."""
    distances = np.linalg.norm(points[:, None, :] - reference[None, :, :], axis=-1)
    return distances.min(axis=1)


def play(model, n_episodes: int, seed: int, env_id: str) -> list[dict[str, Any]]:
    """The table's rule (``deterministic=False``), env seeds ``seed + 1000 + episode``: each episode's positions,
    actions and how it ended."""
    import gymnasium as gym

    env = gym.make(env_id)
    episodes = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + 1000 + episode)
        state, start, done, total = None, np.ones(1, bool), False, 0.0
        positions, actions = [np.asarray(obs, dtype=np.float64)], []
        while not done:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=False)
            start = np.zeros(1, bool)
            obs, reward, terminated, truncated, info = env.step(action)
            positions.append(np.asarray(obs, dtype=np.float64))
            actions.append(np.asarray(action, dtype=np.float64).reshape(-1))
            total += float(reward)
            done = terminated or truncated
        ending = "success" if info["is_success"] else "collision" if info["collision"] else "time limit"
        episodes.append({"ending": ending, "return": total, "positions": np.array(positions),
                         "actions": np.array(actions)})
    return episodes


def stall_measures(
    episodes: Sequence[dict[str, Any]], training: np.ndarray, everything: np.ndarray, goal: np.ndarray
) -> dict[str, Any]:
    """Per seed: how the episodes ended and, for those that ran out of time, where their last ``TAIL_STEPS`` steps
    were (mean position), how far they moved there (net displacement and mean action norm) and how far that place
    is from the training data and the whole dataset; the successful episodes' visited states give the reference
    distance."""
    endings = [episode["ending"] for episode in episodes]
    stalled = [episode for episode in episodes if episode["ending"] == "time limit"]
    succeeded = [episode for episode in episodes if episode["ending"] == "success"]
    measures: dict[str, Any] = {
        "n_episodes": len(episodes),
        "successes": endings.count("success"),
        "collisions": endings.count("collision"),
        "time_limits": endings.count("time limit"),
        "mean_return": float(np.mean([episode["return"] for episode in episodes])),
    }
    if succeeded:
        visited = np.concatenate([episode["positions"] for episode in succeeded])
        measures["success_states_to_training_data"] = float(np.median(nearest_distance(visited, training)))
    if stalled:
        tails = [episode["positions"][-TAIL_STEPS:] for episode in stalled]
        places = np.array([tail.mean(axis=0) for tail in tails])
        measures.update(
            stall_places=places.round(3).tolist(),
            stall_to_goal=float(np.median(np.linalg.norm(places - goal, axis=1))),
            stall_net_displacement=float(np.median([np.linalg.norm(tail[-1] - tail[0]) for tail in tails])),
            stall_action_norm=float(np.median([np.linalg.norm(e["actions"][-TAIL_STEPS:], axis=1).mean()
                                               for e in stalled])),
            stall_to_training_data=float(np.median(nearest_distance(places, training))),
            stall_to_dataset=float(np.median(nearest_distance(places, everything))),
        )
    return measures


def row_key(row: dict[str, Any]) -> tuple[str, str, str, int]:
    return row["dataset"], row["model"], row["budget"], row["seed"]


def cell(rows: Sequence[dict[str, Any]], key: str) -> str:
    """Mean over the seeds that have ``key`` [95% interval]."""
    return format_interval(interval_cell(row.get(key) for row in rows), ".3f")


def report(rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        f"The tables' runs trained again (the zoo settings, the budget in the row; each row says whether every "
        f"seed's model reproduced its table run's curve and final episodes) and played with the table's rule, "
        f"env seeds 1000 + seed + episode. A stall is an episode that reached the time limit; its place is the mean "
        f"position over its last {TAIL_STEPS} steps. Distances in the arena's units (the goal disc's radius is 0.1, "
        "one full step 0.05); per seed the median over the stalled episodes, then the mean over seeds [95% interval, "
        "rliable]. Training data: the episodes the model was fitted on (the top tenth for filtered BC).",
        "",
        "**Where the episodes that run out of time stop**",
        "",
        "| dataset | model | budget | seeds | reproduced | success / collision / time limit | stalled place to "
        "goal | net displacement over the last steps | mean action norm over the last steps | stalled place to "
        "the training data | stalled place to the whole dataset | successful episodes' states to the training "
        "data |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = list(dict.fromkeys((row["dataset"], row["model"], row["budget"]) for row in rows))
    for dataset, model, budget in keys:
        group = sorted((r for r in rows if (r["dataset"], r["model"], r["budget"]) == (dataset, model, budget)),
                       key=lambda r: r["seed"])
        lines.append(
            f"| {short_name(dataset)} | {model} | {budget} | {', '.join(str(r['seed']) for r in group)} | "
            f"{sum(r['reproduced'] for r in group)} of {len(group)} | "
            f"{sum(r['successes'] for r in group)} / {sum(r['collisions'] for r in group)} / "
            f"{sum(r['time_limits'] for r in group)} of {sum(r['n_episodes'] for r in group)} | "
            f"{cell(group, 'stall_to_goal')} | {cell(group, 'stall_net_displacement')} | "
            f"{cell(group, 'stall_action_norm')} | {cell(group, 'stall_to_training_data')} | "
            f"{cell(group, 'stall_to_dataset')} | {cell(group, 'success_states_to_training_data')} |"
        )
    lines += ["", "**Stalled places per seed** (x, y; the start is (-0.7, 0), the goal (0.7, 0), the wall at x = 0)",
              ""]
    for row in sorted(rows, key=row_key):
        places = row.get("stall_places", [])
        shown = "; ".join(f"({x:+.2f}, {y:+.2f})" for x, y in places[:12]) + (" ..." if len(places) > 12 else "")
        lines.append(f"- {short_name(row['dataset'])}, {row['model']}, {row['budget']}, seed {row['seed']}: "
                     f"{len(places)} stalls{': ' + shown if places else ''}")
    return lines


def write_rows(output: Path, rows: Sequence[dict[str, Any]], echo: bool) -> list[dict[str, Any]]:
    """Write the rows with ``rows`` added (replacing the same dataset, model, budget and seed)."""
    merged = merged_rows(output, rows, row_key)
    write_report({**run_metadata("navigation_stalls"), "rows": merged}, output, report(merged), echo=echo)
    return merged


def main(argv: Sequence[str] | None = None) -> None:
    import gymnasium as gym

    import sb3_coql  # noqa: F401  (registers the env and the navigation datasets)
    from sb3_coql.datasets import load_offline_data, top_episodes
    from sb3_coql.envs.navigation import GOAL_POSITION

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="navigation/noisy-v1")
    parser.add_argument("--budget", choices=list(BUDGETS), default=FULL.name)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--only", nargs="+", default=None, help="models, as 'table/row'")
    parser.add_argument("--n-episodes", type=int, default=50)
    parser.add_argument("--model-dir", default=os.path.expanduser("~/.cache/sb3_coql/stalls"))
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    budget, env_id = BUDGETS[args.budget], navigation_env_id(args.dataset)
    models = [(table, label) for table, label in MODELS if args.only is None or f"{table}/{label}" in args.only]
    rows: list[dict[str, Any]] = []
    if models and not args.report_only:
        env = gym.make(env_id)
        data = load_offline_data(args.dataset, env.observation_space, env.action_space)
        everything = np.asarray(data.observations, dtype=np.float64)
    for table, label in [] if args.report_only else models:
        fraction = table_variant(table, label).top_fraction
        training_data = data if fraction is None else top_episodes(data, fraction)
        training = np.asarray(training_data.observations, dtype=np.float64)
        for seed in args.seeds:
            model, reproduced = trained_model(table, label, seed, Path(args.model_dir), args.dataset, budget)
            episodes = play(model, args.n_episodes, seed, env_id)
            row = {
                "dataset": args.dataset, "model": f"{label}, {table}", "budget": budget.name, "seed": seed,
                "reproduced": reproduced,
                **stall_measures(episodes, training, everything, np.asarray(GOAL_POSITION)),
            }
            rows.append(row)
            print({key: row.get(key) for key in ("model", "budget", "seed", "reproduced", "successes",
                                                 "time_limits", "stall_to_goal", "stall_to_training_data")},
                  flush=True)
            write_rows(OUTPUT, rows, echo=False)
    write_rows(OUTPUT, rows, echo=True)


if __name__ == "__main__":
    main()
