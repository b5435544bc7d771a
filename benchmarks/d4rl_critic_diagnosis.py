"""Why an RL method stays below filtered BC on a medium-expert dataset (issue 14): its critic's own numbers.

A medium-expert dataset is the medium dataset's episodes followed by the expert dataset's (``builder.combine``), so
every transition's source is known. Filtered BC on the top 10 % of episodes trains on expert episodes only; an
offline RL method can only match it if its critic tells the two apart and its actor follows the critic. For every
trained model of a ``d4rl_table.py`` run folder this measures, on the dataset's own transitions:

- Q(s, a) (the target twins' min, what the model acts on), V(s) and the advantage Q - V, per source; P(A_expert >
  A_medium) over random pairs (0.5: the advantage does not separate the sources; 1: it always does);
- Q's calibration: Q(s, a) - G, G the discounted return-to-go of the data, on transitions whose return is known
  (episodes that terminated, or at least ``HORIZON_MARGIN`` steps before a time-limit cut);
- the actor's weights (CoQL's Eq. 11, IQL's Eq. 8) on uniform batches: the share of the total weight on expert
  transitions against their share of the transitions, the effective sample share and the clipped share;
- Q(s, pi(s)) - Q(s, a_data) per source, pi(s) the model's own stochastic prediction: how far above the data the
  critic rates the actions the policy takes (over-estimation if the policy still scores below the data).

    MINARI_DATASETS_PATH=/work/minari_data python benchmarks/d4rl_critic_diagnosis.py \\
        --runs-dir /work/d4rl_medium/runs --datasets sb3coql/hopper/medium-expert-v0

Writes ``benchmarks/results/d4rl_medium_diagnosis.{json,md}``. Reads the models each run saved
(``<runs-dir>/<run>/model.zip``) and needs the datasets stored locally.
"""

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import minari
import numpy as np
import torch as th

from sb3_coql import ALGORITHMS
from sb3_coql.common.buffers import scale_actions
from sb3_coql.datasets import top_episodes

sys.path.insert(0, str(Path(__file__).resolve().parent))
from critic_probes import actor_weights, data_advantages, weight_concentration
from d4rl_table import CONFIGURATIONS
from results_io import RESULTS, run_metadata, write_report

# gamma^300 < 0.05 for gamma = 0.99: a return-to-go cut 300 steps later by the time limit misses < 5 % of its value.
HORIZON_MARGIN = 300
N_PER_SOURCE = 4096
N_PAIRS = 200_000
N_POLICY_STATES = 1024
SOURCES = ("medium", "expert")
TOP_FRACTIONS = {c.label: c.top_fraction for c in CONFIGURATIONS if c.top_fraction is not None}


def medium_episode_count(dataset_id: str) -> int:
    """Episodes of the medium part of ``sb3coql/<env>/medium-expert-v0``: those of its medium dataset."""
    medium_id = dataset_id.replace("medium-expert", "medium")
    if medium_id == dataset_id or "medium-expert" not in dataset_id:
        raise ValueError(f"{dataset_id} is not a medium-expert dataset. Fix: pass sb3coql/<env>/medium-expert-v0.")
    return minari.load_dataset(medium_id).total_episodes


def returns_to_go(rewards: np.ndarray, episode_ids: np.ndarray, terminations: np.ndarray, gamma: float):
    """Discounted return-to-go of every transition, and whether it is known (see ``HORIZON_MARGIN``)."""
    to_go, known = np.zeros(len(rewards)), np.zeros(len(rewards), dtype=bool)
    boundaries = np.flatnonzero(np.diff(episode_ids)) + 1
    for start, end in zip(np.r_[0, boundaries], np.r_[boundaries, len(rewards)], strict=True):
        running = 0.0
        for i in range(end - 1, start - 1, -1):
            running = rewards[i] + gamma * running
            to_go[i] = running
        known[start:end] = True if terminations[end - 1] else np.arange(start, end) <= end - 1 - HORIZON_MARGIN
    return to_go, known


def pair_probability(higher: np.ndarray, lower: np.ndarray, generator: np.random.Generator) -> float:
    """P(X > Y) for X drawn from ``higher``, Y from ``lower``, ties counted half."""
    x = higher[generator.integers(len(higher), size=N_PAIRS)]
    y = lower[generator.integers(len(lower), size=N_PAIRS)]
    return float(np.mean(x > y) + 0.5 * np.mean(x == y))


def diagnose(model, n_medium_episodes: int, seed: int = 0) -> dict[str, Any]:
    """The numbers of the module docstring for one trained model on its own dataset."""
    buffer = model.offline_buffer
    episode_ids = buffer.episode_ids.cpu().numpy()
    expert = episode_ids >= n_medium_episodes
    rng = np.random.default_rng(seed)
    generator = th.Generator(device=model.device).manual_seed(seed)
    rewards = buffer.rewards.squeeze(-1).cpu().numpy().astype(np.float64)
    to_go, known = returns_to_go(rewards, episode_ids, buffer.dones.squeeze(-1).cpu().numpy() > 0, model.gamma)
    result: dict[str, Any] = {"expert_transition_share": float(expert.mean()), "per_source": {}}
    values = {}
    for source, rows_of_source in zip(SOURCES, (~expert, expert), strict=True):
        rows = rng.choice(np.flatnonzero(rows_of_source), size=N_PER_SOURCE, replace=False)
        index = th.as_tensor(rows, device=model.device)
        features = model.policy.observation_features(buffer.observations[index])
        values[source] = data_advantages(model, features, buffer.actions[index])
        calibrated = known[rows]
        entry = {
            "q_mean": float(values[source]["q"].mean()),
            "q_minus_return_to_go": float(np.mean(values[source]["q"][calibrated] - to_go[rows][calibrated])),
            "return_to_go_mean": float(to_go[rows][calibrated].mean()),
        }
        if "advantage" in values[source]:
            entry["v_mean"] = float(values[source]["v"].mean())
            entry["advantage_mean"] = float(values[source]["advantage"].mean())
            entry["advantage_std"] = float(values[source]["advantage"].std())
        policy_rows = rows[:N_POLICY_STATES]
        observations = buffer.observations[th.as_tensor(policy_rows, device=model.device)]
        actions, _ = model.predict(observations.cpu().numpy(), deterministic=False)
        policy_actions = th.as_tensor(scale_actions(actions, model.action_space), dtype=th.float32, device=model.device)
        policy_q = data_advantages(model, model.policy.observation_features(observations), policy_actions)["q"]
        entry["policy_q_minus_data_q"] = float(np.mean(policy_q - values[source]["q"][:N_POLICY_STATES]))
        result["per_source"][source] = entry
    if "advantage" in values["expert"]:
        result["p_expert_advantage_higher"] = pair_probability(
            values["expert"]["advantage"], values["medium"]["advantage"], rng
        )
    result["p_expert_q_higher"] = pair_probability(values["expert"]["q"], values["medium"]["q"], rng)
    # The actor's weights on uniform batches, as training draws them: where does the weight go?
    rows = th.as_tensor(rng.integers(buffer.n_transitions, size=4 * N_PER_SOURCE), device=model.device)
    weights = actor_weights(
        model, model.policy.observation_features(buffer.observations[rows]), buffer.actions[rows], generator
    )
    if weights is not None:
        on_expert = expert[rows.cpu().numpy()]
        result["weights"] = {
            **weight_concentration(weights, model.max_weight),
            "expert_weight_share": float(weights[on_expert].sum() / weights.sum()),
            "expert_batch_share": float(on_expert.mean()),
        }
    return result


def diagnose_runs(
    runs_dir: Path, datasets: Sequence[str], device: str, previous: Sequence[dict[str, Any]] = ()
) -> list[dict[str, Any]]:
    """
    Diagnose every finished run of ``datasets`` in ``runs_dir`` that has its model.

    :param previous: records of an earlier diagnosis; a run that has one is not diagnosed again (its model may be
        on the machine that trained it only: models are not committed)
    """
    done = {(record["dataset"], record["label"], record["seed"]): record for record in previous}
    records = []
    for dataset_id in datasets:
        n_medium = medium_episode_count(dataset_id)
        for result_path in sorted(runs_dir.glob(f"{dataset_id.replace('/', '__')}__*.json")):
            run = json.loads(result_path.read_text())
            earlier = done.get((dataset_id, run["label"], run["seed"]))
            # The same run only: a retrained one (another final score) is diagnosed again.
            if earlier is not None and earlier["final_normalized_score"] == run["mean_normalized_score"]:
                records.append(earlier)
                continue
            model_path = runs_dir / result_path.stem / "model.zip"
            if not model_path.is_file():
                print(f"skipped {result_path.stem}: no saved model at {model_path}", flush=True)
                continue
            record = {key: run[key] for key in ("dataset", "label", "algo", "seed", "gradient_steps")}
            record["final_normalized_score"] = run["mean_normalized_score"]
            record["best_normalized_score"] = run.get("best_normalized_score")
            fraction = TOP_FRACTIONS.get(run["label"])
            if fraction is not None:
                # What filtered BC trained on: the share of its kept episodes that are expert episodes.
                kept = top_episodes(dataset_id, fraction).selection.kept_episodes
                record["kept_expert_episode_share"] = float(np.mean(kept >= n_medium))
            else:
                model = ALGORITHMS[run["algo"]].load(model_path, dataset=dataset_id, device=device)
                if getattr(model.policy, "use_critic", True):
                    record.update(diagnose(model, n_medium, seed=run["seed"]))
            records.append(record)
            print(f"{result_path.stem}: done", flush=True)
    return records


def _mean(records: Sequence[dict[str, Any]], *path: str) -> str:
    values = []
    for record in records:
        value: Any = record
        for key in path:
            value = value.get(key) if isinstance(value, dict) else None
        if value is not None:
            values.append(value)
    return f"{np.mean(values):.2f}" if values else "\u2013"


def markdown(records: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "# Critic diagnosis on the medium-expert datasets",
        "",
        "Mean over seeds of each row's trained models (`benchmarks/d4rl_critic_diagnosis.py`), on the dataset's own",
        f"transitions ({N_PER_SOURCE} per source; the medium part is the medium dataset's episodes).",
        "A: Q(s, a) - V(s);",
        "P(A_e > A_m), P(Q_e > Q_m): an expert transition's advantage (value) above a medium one's, over random pairs;",
        "Q - G: Q(s, a) minus the discounted return-to-go of the data (reward units of the buffer);",
        "pi - data: Q(s, pi(s)) - Q(s, a_data);",
        "expert weight share: the actor loss's weight on expert transitions, against their share of the batch.",
        "",
    ]
    for dataset_id in dict.fromkeys(record["dataset"] for record in records):
        rows = [record for record in records if record["dataset"] == dataset_id]
        lines += [
            f"## {dataset_id}",
            "",
            "| row | seeds | final | best | A medium | A expert | P(A_e > A_m) | P(Q_e > Q_m) | Q - G medium | "
            "Q - G expert | pi - data medium | pi - data expert | expert weight share (batch share) | ESS | clipped |",
            "|---" * 15 + "|",
        ]
        for label in dict.fromkeys(record["label"] for record in rows):
            cell = [record for record in rows if record["label"] == label]
            weight_share = _mean(cell, "weights", "expert_weight_share")
            if weight_share != "\u2013":
                weight_share += f" ({_mean(cell, 'weights', 'expert_batch_share')})"
            elif "kept_expert_episode_share" in cell[0]:
                weight_share = f"{_mean(cell, 'kept_expert_episode_share')} of kept episodes"
            lines.append(
                f"| {label} | {len(cell)} | {_mean(cell, 'final_normalized_score')} | "
                f"{_mean(cell, 'best_normalized_score')} | "
                + " | ".join(
                    _mean(cell, "per_source", source, key)
                    for key, source in (("advantage_mean", "medium"), ("advantage_mean", "expert"))
                )
                + f" | {_mean(cell, 'p_expert_advantage_higher')} | {_mean(cell, 'p_expert_q_higher')} | "
                + " | ".join(
                    _mean(cell, "per_source", source, key)
                    for key in ("q_minus_return_to_go", "policy_q_minus_data_q")
                    for source in SOURCES
                )
                + f" | {weight_share} | {_mean(cell, 'weights', 'effective_sample_share')} | "
                f"{_mean(cell, 'weights', 'clipped_share')} |"
            )
        lines.append("")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs-dir", required=True, help="the --output-dir of d4rl_table.py")
    parser.add_argument("--datasets", nargs="+", required=True)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output", default=str(RESULTS / "d4rl_medium_diagnosis"))
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="rewrite the Markdown from the output's JSON (the models are not committed, the JSON is)",
    )
    args = parser.parse_args(argv)
    output = Path(args.output)
    if args.report_only:
        report = json.loads(output.with_suffix(".json").read_text())
        write_report(report, output, markdown(report["runs"]))
        return
    earlier = output.with_suffix(".json")
    previous = json.loads(earlier.read_text())["runs"] if earlier.is_file() else []
    records = diagnose_runs(Path(args.runs_dir), args.datasets, args.device, previous)
    write_report({**run_metadata("d4rl_critic_diagnosis"), "runs": records}, output, markdown(records))


if __name__ == "__main__":
    main()
