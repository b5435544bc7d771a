"""Why no method reaches nav-opt's optimum (issue 13, done-when 4): how far short of the goal are its successes?

The optimum is 26 steps (return -25, ``minimum_steps_to_goal``): the goal disc's nearest point is exactly 26
full-speed x steps from the start, so an episode takes 26 steps only if its x action is +1, the box's bound, on all
26. Every successful episode of every method in the tables takes 27 (return -26). This measures, on trained models
(the tables' settings, nav-opt, quick budget), how much of a step each success is short after step 26, and where
that comes from: the x actions below the bound, or a y offset from the goal's centre line.

A goal disc larger by ``delta`` steps (radius ``GOAL_RADIUS + delta * MAX_SPEED``, delta < 1) leaves the optimum at
26 steps and the first 26 steps of every episode as they are (no position within reach of it before step 26), so
the share of successes short by at most ``delta`` is exactly the share that would end at the optimum in such an env.

    python benchmarks/navigation_goal_slack.py      # DiffusionBC and IDQL (H = 1), BC (H = 4, k = 2); ~10 min

Writes ``benchmarks/results/navigation/goal_slack.{json,md}``.
"""

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from navigation_slow_noisy import stochastic_actor, train_as_the_tables
from navigation_tables import ENV_ID, MISSING, QUICK, Variant, table_variants
from results_io import RESULTS, run_metadata, write_report
from sb3_coql.datasets.navigation import NAVIGATION_OPT
from sb3_coql.envs.navigation import (
    GOAL_POSITION,
    GOAL_RADIUS,
    MAX_SPEED,
    NavigationDemonstrator,
    minimum_steps_to_goal,
)

SEED = 0
N_EPISODES = 100
# Slack of the goal disc, in steps of MAX_SPEED: each stays below one step, so the optimum stays 26 steps.
SLACKS = (0.1, 0.25, 0.5)
# An x action counts as at the bound within float32 rounding.
AT_BOUND = 1.0 - 1e-6


def models() -> list[tuple[str, Variant]]:
    """The single table's DiffusionBC and IDQL, and the chunked table's BC (the best nav-opt return there)."""
    single = {variant.label: variant for variant in table_variants("single")}
    chunked_bc = table_variants("chunked")[0]
    return [
        ("DiffusionBC (H = 1)", single["DiffusionBC"]),
        ("IDQL (H = 1)", single["IDQL"]),
        (f"BC (H = {chunked_bc.chunk_size}, k = {chunked_bc.n_action_steps})", chunked_bc),
    ]


def play(act, reset, n_episodes: int, seed: int) -> list[dict[str, Any]]:
    """``n_episodes`` episodes of ``act(observation, step)``: each one's positions, actions and whether it
    succeeded."""
    env = gym.make(ENV_ID)
    env.reset(seed=seed + 1000)  # seeded once, as the tables' evaluations are
    episodes = []
    for _ in range(n_episodes):
        observation, _ = env.reset()
        reset()
        positions, actions, done, info = [observation], [], False, {}
        while not done:
            action = np.asarray(act(observation, len(actions)), dtype=np.float64)
            observation, _, terminated, truncated, info = env.step(action)
            positions.append(observation)
            actions.append(np.clip(action, -1.0, 1.0))
            done = terminated or truncated
        episodes.append({"positions": np.array(positions), "actions": np.array(actions), "success": info["is_success"]})
    env.close()
    return episodes


def shortfall(episode: dict[str, Any], optimum_steps: int) -> dict[str, float]:
    """How far (in steps) the position after ``optimum_steps`` is outside the goal disc, and its two sources."""
    position = episode["positions"][optimum_steps]
    x_actions = episode["actions"][:optimum_steps, 0]
    return {
        "steps_short": float((np.linalg.norm(position - np.asarray(GOAL_POSITION)) - GOAL_RADIUS) / MAX_SPEED),
        "x_steps_lost": float(np.sum(1.0 - x_actions)),
        "x_at_bound": float(np.mean(x_actions >= AT_BOUND)),
        "final_y_offset": float(abs(position[1] - GOAL_POSITION[1]) / MAX_SPEED),
    }


def summary(episodes: list[dict[str, Any]], optimum_steps: int) -> dict[str, Any]:
    """Success rate, episode lengths, and the successes' shortfall after the optimum's step count."""
    successes = [episode for episode in episodes if episode["success"]]
    lengths = [len(episode["actions"]) for episode in successes]
    rows = [shortfall(episode, optimum_steps) for episode in successes]
    short = np.array([row["steps_short"] for row in rows])
    return {
        "n_episodes": len(episodes),
        "success_rate": len(successes) / len(episodes),
        "success_lengths": {str(n): lengths.count(n) for n in sorted(set(lengths))},
        **{
            f"mean_{name}": float(np.mean([row[name] for row in rows])) if rows else None
            for name in ("x_steps_lost", "x_at_bound", "final_y_offset")
        },
        "steps_short_quantiles": (
            {str(q): float(np.quantile(short, q)) for q in (0.1, 0.5, 0.9)} if len(short) else None
        ),
        "share_within_slack": {str(delta): float(np.mean(short <= delta)) if len(short) else None for delta in SLACKS},
    }


def model_episodes(model, n_episodes: int, seed: int) -> list[dict[str, Any]]:
    """A model's episodes with the stochastic selection (the tables' protocol), its chunk state carried."""
    return play(*stochastic_actor(model), n_episodes, seed)


def markdown(rows: list[tuple[str, dict[str, Any]]], optimum_steps: int, seed: int) -> list[str]:
    def number(value: float | None, fmt: str) -> str:
        return MISSING if value is None else format(value, fmt)

    lines = [
        "# nav-opt: how far short of the goal the successes are after the optimum's step count",
        "",
        f"Models trained as the navigation tables train them (zoo config, quick budget of {QUICK.steps} steps, "
        f"seed {seed}) on `{NAVIGATION_OPT}`, {N_EPISODES} episodes each with the stochastic selection. Per "
        f"successful episode, after step {optimum_steps} (the optimum's length): *steps short*, the distance to the "
        f"goal disc in steps of {MAX_SPEED} (<= 0: reached at the optimum); *x steps lost*, the sum of 1 - x action "
        f"over those steps; *x at bound*, the share of them at +1; *y offset*, |y - goal's y| in steps. *Within "
        "slack delta*: the share of successes at most delta steps short, which a goal disc larger by delta steps "
        "would have ended at the optimum (delta < 1 keeps the optimum and the first steps unchanged). Written by "
        "`benchmarks/navigation_goal_slack.py`.",
        "",
        "| model | success | lengths of the successes | x steps lost | x at bound | y offset | steps short "
        "(10 / 50 / 90 %) | " + " | ".join(f"within slack {delta}" for delta in SLACKS) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(SLACKS),
    ]
    for label, row in rows:
        quantiles = row["steps_short_quantiles"]
        lines.append(
            f"| {label} | {row['success_rate']:.2f} | "
            + ", ".join(f"{n}: {count}" for n, count in row["success_lengths"].items())
            + f" | {number(row['mean_x_steps_lost'], '.3f')} | {number(row['mean_x_at_bound'], '.2f')} | "
            f"{number(row['mean_final_y_offset'], '.3f')} | "
            + (MISSING if quantiles is None else " / ".join(f"{value:.3f}" for value in quantiles.values()))
            + " | "
            + " | ".join(number(row["share_within_slack"][str(delta)], ".2f") for delta in SLACKS)
            + " |"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=SEED)
    args = parser.parse_args(argv)
    import torch as th

    th.set_num_threads(1)
    optimum_steps = minimum_steps_to_goal()
    demonstrator = NavigationDemonstrator(seed=args.seed)
    rows = [
        (
            "demonstrator (the data's policy)",
            summary(play(lambda obs, _: demonstrator(obs), demonstrator.reset, N_EPISODES, args.seed), optimum_steps),
        )
    ]
    for label, variant in models():
        model = train_as_the_tables(variant, NAVIGATION_OPT, args.seed)
        rows.append((label, summary(model_episodes(model, N_EPISODES, args.seed), optimum_steps)))
        print(label, rows[-1][1], flush=True)
    report = {
        **run_metadata("navigation_goal_slack"),
        "dataset": NAVIGATION_OPT,
        "seed": args.seed,
        "budget": QUICK.name,
        "steps": QUICK.steps,
        "optimum_steps": optimum_steps,
        "slacks": list(SLACKS),
        "rows": [{"model": label, **row} for label, row in rows],
    }
    write_report(report, RESULTS / "navigation" / "goal_slack", markdown(rows, optimum_steps, args.seed))


if __name__ == "__main__":
    main()
