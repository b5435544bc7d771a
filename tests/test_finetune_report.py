"""benchmarks/finetune.py without training: the metrics its report shows (navigation, D4RL), what it resumes."""
import json

import pytest

from tests.benchmark_modules import load_benchmark

finetune = load_benchmark("finetune")
NAN = float("nan")


def finished_run(method: str, seed: int, returns: list[float], successes: list[float], dataset: str) -> dict:
    """A run's JSON as train_one writes it, with made-up numbers."""
    probe = {"q_offline": -30.0, "v_offline": -30.0, "q_online": -40.0, "v_online": -40.0, "mc_return_online": -50.0}
    return {
        "method": method, "label": finetune.METHODS[method], "env": "env", "dataset": dataset, "seed": seed,
        "online_steps": 20, "eval_freq": 10, "n_eval_episodes": 2, "offline_steps": 0 if method == "sac" else 30,
        "hyperparameters": {}, "offline_seconds": 1.0, "online_seconds": 2.0, "eval_seconds": 1.0,
        "curve": {"env_steps": [0, 10, 20], "mean_return": returns, "success_rate": successes},
        "train_episodes": [{"return": returns[1], "success": False}],
        "critic_probes": [probe, probe] if method != "sac" else [],
    }


def report_of(runs: list[dict], env: str, dataset: str) -> dict:
    budget = {
        "offline_steps": 30, "online_steps": 20, "eval_freq": 10, "n_eval_episodes": 2, "seeds": [0, 1],
        **finetune.FINETUNE_DEFAULTS,
    }
    return {
        "budget_name": "custom", "budget": budget, "env": env, "dataset": dataset, "runs_finished": "x",
        "seconds_total": 1.0, "runs": runs,
    }


# The budget the resume tests run with: the recommended fine-tuning settings, a tiny schedule.
RESUMED_BUDGET = {
    "online_steps": 20, "eval_freq": 10, "n_eval_episodes": 2, "offline_steps": 30,
    **{key: finetune.RECOMMENDED_SETTINGS[key] for key in finetune.FINETUNE_DEFAULTS},
}


def test_navigation_reports_success_and_no_normalised_score(tmp_path):
    dataset = "navigation/slow-noisy-v1"
    runs = [
        finished_run(method, seed, [-100.0, -80.0, -60.0 - seed], [0.2, 0.5, 0.8], dataset)
        for method in ("coql", "sac") for seed in (0, 1)
    ]
    finetune.write_outputs(report_of(runs, finetune.NAVIGATION_ENV, dataset), tmp_path / "nav", tmp_path / "nav.png")
    text = (tmp_path / "nav.md").read_text()
    assert "| success, offline start |" in text and "normalised score" not in text
    assert "| CoQL: fine-tuned - offline start | +39.5 [+39.0, +40.0] (2) | +0.60 [+0.60, +0.60] (2) |" in text
    assert "an MC return of -100 means" in text
    assert (tmp_path / "nav.png").stat().st_size > 0


def test_a_d4rl_task_reports_the_normalised_score_and_no_success(tmp_path, monkeypatch):
    import minari

    from sb3_coql.datasets import d4rl

    dataset = "sb3coql/hopper/medium-replay-v0"
    monkeypatch.setattr(minari, "load_dataset", lambda dataset_id: dataset_id)
    monkeypatch.setattr(d4rl, "reference_scores", lambda loaded: (0.0, 1000.0, "test"))
    runs = [finished_run("iql", seed, [100.0, 150.0, 200.0 + 10 * seed], [NAN] * 3, dataset) for seed in (0, 1)]
    finetune.write_outputs(report_of(runs, "Hopper-v5", dataset), tmp_path / "hopper", tmp_path / "hopper.png")
    text = (tmp_path / "hopper.md").read_text()
    # 100 (R - R_random) / (R_expert - R_random): 100 -> 10, 205 (mean of the last) -> 20.5.
    assert "| normalised score, offline start |" in text and "success" not in text.split("Diagnostics")[0]
    assert "| IQL (2 seeds) | 100.0 [100.0, 100.0] | 205.0 [200.0, 210.0] |" in text
    assert "| 10.0 [10.0, 10.0] | 20.5 [20.0, 21.0] |" in text
    assert "| IQL: fine-tuned - offline start | +105.0 [+100.0, +110.0] (2) | +10.5 [+10.0, +11.0] (2) |" in text
    assert "MC return of -100" not in text
    report = json.loads((tmp_path / "hopper.json").read_text())
    assert report["curves"]["iql"]["normalized_score"]["mean"] == pytest.approx([10.0, 15.0, 20.5])


def test_a_run_is_resumed_only_with_the_budget_and_the_zoo_config_it_ran_with():
    dataset, env = "navigation/slow-noisy-v1", finetune.NAVIGATION_ENV
    budget = RESUMED_BUDGET
    _, zoo = finetune.offline_hyperparameters("coql", env, dataset, 30)
    run = finished_run("coql", 0, [0.0] * 3, [0.0] * 3, dataset)
    run["hyperparameters"] = {**zoo, **{key: budget[key] for key in finetune.FINETUNE_DEFAULTS}}
    assert finetune.same_budget(run, budget, env)
    assert not finetune.same_budget(run, {**budget, "learning_starts": 0}, env)
    assert not finetune.same_budget(run, {**budget, "online_steps": 40}, env)
    # The zoo entry changed since the run (here: its learning rate): the run is trained again.
    stale = {**run, "hyperparameters": {**run["hyperparameters"], "learning_rate": 0.123}}
    assert not finetune.same_budget(stale, budget, env)


def test_iql_and_sac_are_evaluated_by_their_mean_and_older_sampled_runs_are_trained_again():
    dataset, env = "navigation/slow-noisy-v1", finetune.NAVIGATION_ENV
    budget = RESUMED_BUDGET
    assert finetune.EVALUATION_DETERMINISTIC == {"coql": False, "iql": True, "sac": True}
    sampled = finished_run("sac", 0, [0.0] * 3, [0.0] * 3, dataset)  # recorded before the protocol: no key
    assert not finetune.same_budget(sampled, budget, env)
    assert finetune.same_budget({**sampled, "deterministic": True}, budget, env)


def test_the_report_compares_each_protocol_with_the_other_selection(tmp_path):
    dataset = "navigation/slow-noisy-v1"
    runs = []
    for seed in (0, 1):
        run = finished_run("sac", seed, [-100.0, -80.0, -60.0], [0.0, 0.5, 1.0], dataset)
        run["deterministic"] = True
        run["comparison_final"] = {"deterministic": False, "mean_return": -90.0 - seed, "success_rate": 0.5}
        runs.append(run)
    runs.append(finished_run("coql", 0, [-100.0, -80.0, -70.0], [0.0, 0.5, 0.5], dataset))  # no comparison
    finetune.write_outputs(report_of(runs, finetune.NAVIGATION_ENV, dataset), tmp_path / "nav", tmp_path / "nav.png")
    text = (tmp_path / "nav.md").read_text()
    assert "IQL and SAC with `deterministic=True`" in text
    row = "| SAC from scratch (2 seeds) | mean / a sample | -60.0 [-60.0, -60.0] | -90.5 [-91.0, -90.0] |"
    assert row + " 1.00 [1.00, 1.00] | 0.50 [0.50, 0.50] |" in text
    assert "| CoQL (1 seeds) | softmax" not in text  # a run without a comparison gets no row
