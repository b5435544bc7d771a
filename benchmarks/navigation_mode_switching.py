"""Why chunked policies fail on nav-opt: mode switching between replans (issue 13, scope 3).

nav-opt has two modes at the start (the two slits) and one action per state after that. A chunked policy replans
every k steps; if the chunk it picks heads for the other slit than the one it was heading for, it zigzags and hits
the wall between the slits. This script trains chunked IDQL and CoQL (H = 4, k = 2, the chunked table's settings)
and records, at every replan before the wall, which slit each candidate chunk heads for (the sign of its summed y
actions), which one was chosen, and Q(chosen) - Q(best candidate of the mode being executed). Controls: one
candidate (N = 1, no selection), k = H, H = 1, and nav-noisy, on the same seeds.

Writes ``benchmarks/results/navigation_mode_switching.{json,md}``; trained models are cached in ``--model-dir``
(outside the repository), so the analysis can be rerun without training.
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from results_io import RESULTS, run_metadata, write_report

ENV_ID = "sb3_coql/Navigation-v0"
# Chunks planned with x < MODE_X_LIMIT and |y| < MODE_Y_LIMIT still have a slit to choose: before the wall's face
# (x = -0.025) with a margin, and not yet lined up with a slit (centres at y = +-0.5).
MODE_X_LIMIT = -0.1
MODE_Y_LIMIT = 0.4
MISSING = "\u2013"
# A first action with |y| below this heads for neither slit decisively (the data's first actions have |y| = 1).
HESITANT_ABS_Y = 0.5


def train(algo: str, dataset: str, chunk_size: int, n_action_steps: int, steps: int, seed: int, model_dir: Path):
    """The chunked model of the chunked navigation table's settings (zoo config, lr decay over ``steps``)."""
    import gymnasium as gym
    import torch as th

    from sb3_coql import ALGORITHMS
    from sb3_coql.common.hyperparameters import load_hyperparameters

    path = model_dir / f"{algo}_{dataset.replace('/', '_')}_H{chunk_size}k{n_action_steps}_{steps}_seed{seed}.zip"
    algorithm = ALGORITHMS[algo]
    if path.exists():
        return algorithm.load(path), 0.0
    th.set_num_threads(1)
    _, hyperparameters = load_hyperparameters(algo, ENV_ID)
    hyperparameters.pop("dataset", None)
    if algo == "idql":
        hyperparameters["actor_lr_decay_steps"] = steps
    model = algorithm(
        "MlpPolicy", gym.make(ENV_ID), dataset=dataset, seed=seed, chunk_size=chunk_size,
        n_action_steps=n_action_steps, **hyperparameters,
    )
    start = time.perf_counter()
    model.learn(steps)
    seconds = time.perf_counter() - start
    model.save(path)
    return model, seconds


class SelectionRecorder:
    """Wraps ``policy.select_action`` to keep every replan's candidates, their Q and the chosen one."""

    def __init__(self, policy) -> None:
        self.policy, self.original = policy, policy.select_action
        self.calls: list[dict] = []
        policy.select_action = self

    def __call__(self, features, candidates, deterministic, generator):
        chosen = self.original(features, candidates, deterministic, generator)
        scores = self.policy.candidate_scores(features, candidates)
        self.calls.append(
            {
                "candidates": candidates[0].cpu().numpy(),
                "scores": scores[0].cpu().numpy(),
                "chosen": chosen[0].cpu().numpy(),
            }
        )
        return chosen


def chunk_mode(chunk: np.ndarray, action_dim: int = 2) -> int:
    """+1 for a chunk heading up (towards the slit at y = 0.5), -1 down, 0 for no y movement."""
    return int(np.sign(chunk.reshape(-1, action_dim)[:, 1].sum()))


def diagnose(
    model,
    deterministic: bool,
    n_episodes: int,
    seed: int,
    n_action_samples: int | None,
    selection: str | None,
    coherence_keep_fraction: float = 1.0,
    env_id: str = ENV_ID,
) -> dict:
    """Play ``n_episodes`` in ``env_id`` and return success, return, and per-replan mode statistics before the
    wall."""
    import gymnasium as gym

    from sb3_coql.envs.navigation import SLIT_CENTERS_Y, SLIT_WIDTH

    policy = model.policy
    saved_n_action_samples, saved_selection = policy.n_action_samples, getattr(policy, "selection", None)
    policy.coherence_keep_fraction = coherence_keep_fraction
    if n_action_samples is not None:
        policy.n_action_samples = n_action_samples
    selection = selection if hasattr(policy, "selection") else None  # only IDQL has several
    if selection is not None:
        policy.selection = selection
    # Without a critic (DiffusionBC) the policy samples once and selects nothing.
    recorder = SelectionRecorder(policy) if policy.n_action_samples > 1 and policy.use_critic else None
    env = gym.make(env_id)
    successes, returns, switches_per_episode = [], [], []
    replans = other_mode_choices = 0
    q_gaps: list[float] = []  # Q(chosen) - Q(best candidate of the executing mode), when the chosen mode differs
    other_mode_shares: list[float] = []
    # Mean |y action| of the chosen chunk and of all candidates at slit choices: the arg-max of a critic that
    # interpolates between the two modes picks the chunks heading between them, straight at the wall.
    chosen_abs_y: list[float] = []
    candidate_abs_y: list[float] = []
    between_slits = 0  # episodes ending on the wall between the slits (|y| below the slits' inner edges)
    timed_out = 0  # episodes ending at the time limit, neither at the goal nor on an obstacle
    # |y| of each episode's first action: the data's is 1 (straight at a slit) on nav-opt, whichever slit.
    first_abs_y: list[float] = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + 1000 + episode)
        state, start, done, total, modes = None, np.ones(1, bool), False, 0.0, []
        while not done:
            replanning = policy.chunk_size == 1 or state is None or state[1][0] <= 0
            choosing_slit = replanning and obs[0] < MODE_X_LIMIT and abs(obs[1]) < MODE_Y_LIMIT
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic)
            if start[0]:
                first_abs_y.append(float(abs(action.reshape(-1)[1])))
            start = np.zeros(1, bool)
            if choosing_slit:
                # The chosen chunk: the action returned now and the queue left behind it.
                queued = state[0][0, : policy.chunk_size - 1] if policy.chunk_size > 1 else np.empty((0, action.size))
                chosen_mode = chunk_mode(np.concatenate([action.reshape(1, -1), queued]))
                if modes:
                    replans += 1
                    other_mode_choices += chosen_mode != modes[-1]
                    if recorder is not None:
                        call = recorder.calls[-1]
                        candidate_modes = np.array([chunk_mode(c) for c in call["candidates"]])
                        same_mode = candidate_modes == modes[-1]
                        other_mode_shares.append(float(np.mean(~same_mode)))
                        if chosen_mode != modes[-1] and same_mode.any():
                            q_gaps.append(q_of(call) - float(call["scores"][same_mode].max()))
                if recorder is not None:
                    call = recorder.calls[-1]
                    chosen_abs_y.append(float(np.abs(call["chosen"].reshape(-1, 2)[:, 1]).mean()))
                    candidate_abs_y.append(float(np.abs(call["candidates"].reshape(-1, 2)[:, 1]).mean()))
                modes.append(chosen_mode)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            done = terminated or truncated
        between_slits += bool(info["collision"]) and abs(obs[1]) < min(abs(y) for y in SLIT_CENTERS_Y) - SLIT_WIDTH / 2
        timed_out += not (info["collision"] or info["is_success"])
        successes.append(bool(info["is_success"]))
        returns.append(total)
        switches_per_episode.append(int(np.sum(np.diff(modes) != 0)))
    switches, succeeded = np.array(switches_per_episode), np.array(successes)
    hesitant_start = np.array(first_abs_y) < HESITANT_ABS_Y
    if recorder is not None:
        policy.select_action = recorder.original
    policy.n_action_samples = saved_n_action_samples
    policy.coherence_keep_fraction = 1.0
    if selection is not None:
        policy.selection = saved_selection
    return {
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "mode_switches_per_episode": float(np.mean(switches_per_episode)),
        "failures": int((~succeeded).sum()),
        "failures_with_a_mode_switch": int(((switches > 0) & ~succeeded).sum()),
        "successes_with_a_mode_switch": int(((switches > 0) & succeeded).sum()),
        "failures_with_a_hesitant_start": int((hesitant_start & ~succeeded).sum()),
        "successes_with_a_hesitant_start": int((hesitant_start & succeeded).sum()),
        "share_hitting_wall_between_slits": between_slits / n_episodes,
        "failures_at_the_time_limit": timed_out,
        "mean_abs_y_chosen": float(np.mean(chosen_abs_y)) if chosen_abs_y else None,
        "mean_abs_y_candidates": float(np.mean(candidate_abs_y)) if candidate_abs_y else None,
        "replans_choosing_a_slit_after_the_first": replans,
        "share_switching_mode": float(other_mode_choices / replans) if replans else None,
        "share_of_candidates_in_other_mode": float(np.mean(other_mode_shares)) if other_mode_shares else None,
        "q_chosen_minus_best_same_mode_when_switching": (
            {"mean": np.mean(q_gaps), "min": np.min(q_gaps), "max": np.max(q_gaps), "n": len(q_gaps)}
            if q_gaps
            else None
        ),
    }


def q_of(call: dict) -> float:
    """Q of the chosen candidate (the chosen chunk is one of the candidates, bit for bit)."""
    index = int(np.flatnonzero((call["candidates"] == call["chosen"]).all(axis=1))[0])
    return float(call["scores"][index])


# (label, algo, dataset, H, k): the chunked table's setting on nav-opt, and the controls.
MODELS = [
    ("IDQL H4 k2 opt", "idql", "navigation/opt-v1", 4, 2),
    ("CoQL H4 k2 opt", "coql", "navigation/opt-v1", 4, 2),
    ("IDQL H4 k4 opt", "idql", "navigation/opt-v1", 4, 4),
    ("IDQL H1 opt", "idql", "navigation/opt-v1", 1, 1),
    ("IDQL H4 k2 noisy", "idql", "navigation/noisy-v1", 4, 2),
    ("CoQL H4 k2 noisy", "coql", "navigation/noisy-v1", 4, 2),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=6000, help="gradient steps per model (the quick chunked table's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--n-episodes", type=int, default=20)
    parser.add_argument("--only", nargs="*", default=None, help="model labels (default: all)")
    parser.add_argument("--model-dir", default=os.path.expanduser("~/.cache/sb3_coql/mode_switching"))
    parser.add_argument("--output", default=str(RESULTS / "navigation_mode_switching"))
    args = parser.parse_args()
    model_dir = Path(args.model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    output = Path(args.output)
    rows = json.loads(output.with_suffix(".json").read_text())["rows"] if output.with_suffix(".json").exists() else []
    done = {(row["model"], row["seed"], row["selection"]) for row in rows}
    for label, algo, dataset, chunk_size, n_action_steps in MODELS:
        if args.only and label not in args.only:
            continue
        for seed in args.seeds:
            model, train_seconds = train(algo, dataset, chunk_size, n_action_steps, args.steps, seed, model_dir)
            policy = model.policy
            # (label, deterministic, N, IDQL's selection, coherence_keep_fraction): IDQL's own expectile weights
            # beside the paper's softmax; the coherent selection keeps the quarter of the candidates closest to the
            # previous chunk's unexecuted actions (no tail with H = 1 or k = H: the same as without).
            evaluations = [
                ("arg-max", True, None, None, 1.0),
                ("softmax", False, None, "softmax", 1.0),
                ("N = 1", False, 1, None, 1.0),
            ]
            if algo == "idql":
                evaluations.insert(2, ("IDQL expectile weights", False, None, "expectile", 1.0))
            if n_action_steps < chunk_size:
                evaluations += [
                    ("arg-max, coherent 0.25", True, None, None, 0.25),
                    ("softmax, coherent 0.25", False, None, "softmax", 0.25),
                ]
            for selection, deterministic, n_samples, idql_selection, coherence in evaluations:
                if (label, seed, selection) in done:
                    continue
                row = {
                    "model": label, "algo": algo, "dataset": dataset, "chunk_size": chunk_size,
                    "n_action_steps": n_action_steps, "seed": seed, "gradient_steps": args.steps,
                    "train_seconds": round(train_seconds, 1), "selection": selection,
                    "n_action_samples": n_samples or policy.n_action_samples,
                    "selection_temperature": policy.selection_temperature,
                    "standardize_selection": getattr(policy, "standardize_selection", False),
                    "coherence_keep_fraction": coherence,
                    **diagnose(model, deterministic, args.n_episodes, seed, n_samples, idql_selection, coherence),
                }
                rows.append(row)
                print({key: row[key] for key in ("model", "seed", "selection", "success_rate", "mean_return",
                                                  "mode_switches_per_episode", "share_switching_mode")}, flush=True)
                write(output, rows, args)


def write(output: Path, rows: list[dict], args: argparse.Namespace) -> None:
    """JSON with every row and a Markdown table (written after every row, so a killed run keeps its rows)."""
    lines = [
        f"{args.steps} gradient steps per model, seeds {args.seeds}, {args.n_episodes} evaluation episodes per row "
        "(env seeds 1000 + seed + episode). A 'slit choice' is a replan before the wall (x < -0.1, |y| < 0.4); its "
        "mode is the sign of the chunk's summed y actions. Switch share: replans after the first whose chunk heads "
        "for the other slit than the previous chunk; Q gap: Q(chosen) - Q(best candidate of the previous mode) at "
        "those switches.",
        "",
        "| model | seed | selection | N | success | return | hit wall between slits | switches / episode "
        "| switch share "
        "| other-mode candidates | Q gap at switches (mean [min, max], n) | mean abs(y) chosen / candidates |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        gap = row["q_chosen_minus_best_same_mode_when_switching"]
        gap_cell = f"{gap['mean']:+.2f} [{gap['min']:+.2f}, {gap['max']:+.2f}], {gap['n']}" if gap else MISSING
        abs_y = (
            f"{row['mean_abs_y_chosen']:.2f} / {row['mean_abs_y_candidates']:.2f}"
            if row["mean_abs_y_chosen"] is not None
            else MISSING
        )
        share, other = (
            MISSING if value is None else format(value, ".2f")
            for value in (row["share_switching_mode"], row["share_of_candidates_in_other_mode"])
        )
        lines.append(
            f"| {row['model']} | {row['seed']} | {row['selection']} | {row['n_action_samples']} | "
            f"{row['success_rate']:.2f} | {row['mean_return']:.1f} | {row['share_hitting_wall_between_slits']:.2f} | "
            f"{row['mode_switches_per_episode']:.2f} | {share} | {other} | {gap_cell} | {abs_y} |"
        )
    write_report({**run_metadata("navigation_mode_switching"), "rows": rows}, output, lines)


if __name__ == "__main__":
    main()
