"""benchmarks/guidance.py without training: what it resumes, and the quality it reports (success or D4RL score)."""

import json
import types

import pytest

from tests.benchmark_modules import load_benchmark

guidance = load_benchmark("guidance")
NAN = float("nan")
BUDGET = {"env_steps": 30, "n_eval_episodes": 2, "n_eval_envs": 2, "timing_rounds": 3}


def arguments(dataset: str, env: str = "env", chunk_size: int = 1) -> types.SimpleNamespace:
    return types.SimpleNamespace(env=env, dataset=dataset, chunk_size=chunk_size, n_action_steps=None, full=False,
                                 device="cpu")


def finished_run(seed: int, dataset: str, returns: dict[str, list[float]], success: dict[str, float]) -> dict:
    """A run's JSON as run_one writes it for the env task, with made-up numbers per setting."""
    families = {"CoQL, N=50, unguided": "baseline", "guidance lambda=0.1": "guidance"}
    results = [
        {
            **vars(guidance.Setting(name, families[name])), "success": success[name],
            "mean_return": sum(returns[name]) / len(returns[name]), "returns": returns[name],
            "rows": {"denoiser": 250, "consistent_critic": 0 if families[name] == "baseline" else 250},
            "ms": [1.0, 2.0, 3.0],
        }
        for name in families
    ]
    return {
        "task": "env", "seed": seed, "env": "env", "dataset": dataset, "budget": BUDGET, "inference_steps": 5,
        "pruning_step": 2, "steps": {"coql": 30, "idql": 30}, "train_seconds": {"coql": 1.0, "idql": 1.0},
        "wall_seconds": 2.0, "chunking": {}, "results": results,
    }


def test_a_stored_run_on_other_data_is_refused_with_the_file_and_the_difference(tmp_path):
    path = tmp_path / "guidance_run__navigation__custom__seed0.json"
    run = finished_run(0, "navigation/noisy-v0", {"CoQL, N=50, unguided": [1.0], "guidance lambda=0.1": [1.0]},
                       {"CoQL, N=50, unguided": 0.5, "guidance lambda=0.1": 0.5})
    path.write_text(json.dumps(run))
    assert guidance.stored_run(path, "env", arguments("navigation/noisy-v0"), BUDGET)["seed"] == 0
    with pytest.raises(ValueError, match=r"seed0\.json was run with dataset 'navigation/noisy-v0' \(asked: "
                                         r"'navigation/noisy-v1'\).*_v0 suffix"):
        guidance.stored_run(path, "env", arguments("navigation/noisy-v1"), BUDGET)
    with pytest.raises(ValueError, match=r"chunking \{\} \(asked: \{'chunk_size': 4, 'n_action_steps': 2\}\)"):
        guidance.stored_run(path, "env", arguments("navigation/noisy-v0", chunk_size=4), BUDGET)
    with pytest.raises(ValueError, match="budget"):
        guidance.stored_run(path, "env", arguments("navigation/noisy-v0"), {**BUDGET, "env_steps": 60})


def test_an_env_without_success_is_judged_by_the_d4rl_score(tmp_path, monkeypatch):
    import minari

    from sb3_coql.common import evaluation

    monkeypatch.setattr(minari, "load_dataset", lambda dataset_id: dataset_id)
    monkeypatch.setattr(evaluation, "reference_scores", lambda dataset: (0.0, 1000.0, "test"))
    names = ("CoQL, N=50, unguided", "guidance lambda=0.1")
    runs = [
        finished_run(seed, "sb3coql/hopper/medium-replay-v0", {names[0]: [100.0, 300.0], names[1]: [400.0 + seed]},
                     dict.fromkeys(names, NAN))
        for seed in (0, 1)
    ]
    guidance.write_all({"env": runs}, arguments("sb3coql/hopper/medium-replay-v0", env="Hopper-v5"), BUDGET,
                       "custom", tmp_path / "hopper", tmp_path / "hopper.png", 0.0)
    text = (tmp_path / "hopper.md").read_text()
    assert "| normalised score | return | normalised score - unguided |" in text and "| success |" not in text
    # Per seed: unguided 20.0, guided 40.0 and 40.1: the guided row's paired gain is +20.0 and +20.1.
    assert "| guidance lambda=0.1 | 250 | 250 | 2.0 | 40.0 [40.0, 40.1] |" in text
    assert (tmp_path / "hopper.png").stat().st_size > 0


def test_an_env_with_success_is_judged_by_success(tmp_path):
    names = ("CoQL, N=50, unguided", "guidance lambda=0.1")
    runs = [
        finished_run(seed, "navigation/noisy-v1", {names[0]: [-50.0], names[1]: [-40.0]},
                     {names[0]: 0.5, names[1]: 0.75 + 0.05 * seed})
        for seed in (0, 1)
    ]
    guidance.write_all({"env": runs}, arguments("navigation/noisy-v1"), BUDGET, "custom", tmp_path / "nav",
                       tmp_path / "nav.png", 0.0)
    text = (tmp_path / "nav.md").read_text()
    assert "| success | return | success - unguided |" in text and "normalised score" not in text
    assert "| guidance lambda=0.1 | 250 | 250 | 2.0 | 0.78 [0.75, 0.80] | -40.0 [-40.0, -40.0] | +0.28" in text
