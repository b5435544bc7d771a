"""The critic diagnosis of benchmarks/d4rl_critic_diagnosis.py: returns-to-go, and that its numbers see a critic that
separates the better episodes from the worse."""

import json

import numpy as np
import pytest

from sb3_coql import IQL, CoQL, DiffusionQL
from tests.algorithm_cases import make_model
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def diagnosis():
    return load_benchmark("d4rl_critic_diagnosis")


def test_returns_to_go_and_which_are_known(diagnosis):
    margin = diagnosis.HORIZON_MARGIN
    # Episode 0 terminates after 3 steps; episode 1 is cut by the time limit after margin + 2 steps.
    rewards = np.ones(3 + margin + 2)
    episode_ids = np.r_[np.zeros(3), np.ones(margin + 2)].astype(int)
    terminations = np.zeros(len(rewards), bool)
    terminations[2] = True
    to_go, known = diagnosis.returns_to_go(rewards, episode_ids, terminations, gamma=0.5)
    np.testing.assert_allclose(to_go[:3], [1.75, 1.5, 1.0])
    assert known[:3].all()
    # Only the cut episode's first two steps lie margin steps or more before its cut.
    np.testing.assert_array_equal(np.flatnonzero(known[3:]), [0, 1])
    assert to_go[-1] == 1.0


def test_medium_expert_ids_only(diagnosis):
    with pytest.raises(ValueError, match="not a medium-expert dataset"):
        diagnosis.medium_episode_count("sb3coql/hopper/medium-v0")


@pytest.mark.parametrize("algo_class", [IQL, CoQL])
def test_diagnosis_sees_the_critic_prefer_the_better_episodes(
    diagnosis, algo_class, good_bad_env, good_bad_dataset, monkeypatch
):
    # The bad (reward 0) one-step episodes first, the good ones after: "medium" then "expert", as medium-expert is.
    order = np.argsort(good_bad_dataset["rewards"], kind="stable")
    dataset = {key: value[order] for key, value in good_bad_dataset.items()}
    n_medium = int((dataset["rewards"] == 0).sum())
    monkeypatch.setattr(diagnosis, "N_PER_SOURCE", 256)
    monkeypatch.setattr(diagnosis, "N_POLICY_STATES", 64)
    model = make_model(algo_class, good_bad_env, dataset).learn(300)
    result = diagnosis.diagnose(model, n_medium)
    assert result["expert_transition_share"] == pytest.approx(1 - n_medium / len(order))
    assert result["p_expert_advantage_higher"] > 0.9
    medium, expert = result["per_source"]["medium"], result["per_source"]["expert"]
    assert expert["advantage_mean"] > medium["advantage_mean"]
    # One-step episodes: the return-to-go is the reward, so Q - G is the critic's error on each source.
    assert abs(expert["q_minus_return_to_go"]) < 0.5 and abs(medium["q_minus_return_to_go"]) < 0.5
    weights = result["weights"]
    assert weights["expert_weight_share"] > weights["expert_batch_share"]
    assert 0 < weights["effective_sample_share"] <= 1


def test_diagnosis_of_a_critic_without_value_function(diagnosis, good_bad_env, good_bad_dataset, monkeypatch):
    # Diffusion-QL's TD3 critic: Q per source and the policy's actions against the data's, no V, no actor weights.
    order = np.argsort(good_bad_dataset["rewards"], kind="stable")
    dataset = {key: value[order] for key, value in good_bad_dataset.items()}
    monkeypatch.setattr(diagnosis, "N_PER_SOURCE", 256)
    monkeypatch.setattr(diagnosis, "N_POLICY_STATES", 64)
    model = make_model(DiffusionQL, good_bad_env, dataset).learn(200)
    result = diagnosis.diagnose(model, int((dataset["rewards"] == 0).sum()))
    assert "weights" not in result and "p_expert_advantage_higher" not in result
    assert result["p_expert_q_higher"] > 0.9
    assert result["per_source"]["expert"]["q_mean"] > result["per_source"]["medium"]["q_mean"]
    assert np.isfinite(result["per_source"]["medium"]["policy_q_minus_data_q"])


def test_report_only_rewrites_the_markdown_from_the_json(diagnosis, tmp_path):
    # The models are not committed, the JSON is: the Markdown must be reproducible from it alone.
    record = {
        "dataset": "sb3coql/hopper/medium-expert-v0",
        "label": "IQL",
        "final_normalized_score": 25.0,
        "best_normalized_score": 27.0,
        "p_expert_advantage_higher": 0.55,
        "p_expert_q_higher": 0.75,
        "per_source": {source: {"advantage_mean": -0.1, "q_minus_return_to_go": -30.0} for source in diagnosis.SOURCES},
        "weights": {"expert_weight_share": 0.51, "expert_batch_share": 0.5, "effective_sample_share": 0.3},
    }
    output = tmp_path / "diagnosis"
    (tmp_path / "diagnosis.json").write_text(json.dumps({"benchmark": "d4rl_critic_diagnosis", "runs": [record]}))
    diagnosis.main(["--runs-dir", "unused", "--datasets", "unused", "--output", str(output), "--report-only"])
    row = next(line for line in (tmp_path / "diagnosis.md").read_text().splitlines() if line.startswith("| IQL"))
    assert row.split(" | ")[6:8] == ["0.55", "0.75"]
    assert "0.51 (0.50)" in row


def test_an_earlier_diagnosis_is_kept_for_runs_whose_models_are_elsewhere(diagnosis, tmp_path, monkeypatch):
    # Seeds trained on another machine: their run JSONs are committed, their models are not.
    dataset_id = "sb3coql/hopper/medium-expert-v0"
    run = {"dataset": dataset_id, "label": "IQL", "algo": "iql", "seed": 0, "mean_normalized_score": 25.0}
    (tmp_path / f"{dataset_id.replace('/', '__')}__iql__seed0.json").write_text(json.dumps(run))
    earlier = {"dataset": dataset_id, "label": "IQL", "seed": 0, "final_normalized_score": 25.0, "q": 0.7}
    monkeypatch.setattr(diagnosis, "medium_episode_count", lambda dataset: 10)  # nothing is diagnosed again
    assert diagnosis.diagnose_runs(tmp_path, [dataset_id], "cpu", [earlier]) == [earlier]
    # A retrained run (another score) is not the run the earlier record diagnosed.
    assert diagnosis.diagnose_runs(tmp_path, [dataset_id], "cpu", [{**earlier, "final_normalized_score": 30.0}]) == []
