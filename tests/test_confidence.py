"""benchmarks/confidence.py: the intervals every benchmark reports, and that the same runs always give the same."""
import numpy as np
import pytest

from tests.benchmark_modules import load_benchmark

confidence = load_benchmark("confidence")
finetune = load_benchmark("finetune")


def test_intervals_contain_the_mean_and_probability_of_improvement_orders_seeds():
    values = [0.2, 0.4, 0.6, 0.8, 1.0]
    mean, lower, upper = confidence.interval_estimate(values)
    assert mean == pytest.approx(0.6)
    assert 0.2 < lower < mean < upper < 1.0
    # Every seed the same: no spread, and one seed has no interval at all.
    assert confidence.interval_estimate([0.5] * 5) == pytest.approx((0.5, 0.5, 0.5))
    assert confidence.interval_estimate([0.3]) == (0.3, None, None)
    curve_mean, curve_lower, curve_upper = confidence.curve_interval(np.array([values, values[::-1]]).T)
    np.testing.assert_allclose(curve_mean, [0.6, 0.6])
    assert np.all(curve_lower < curve_mean) and np.all(curve_mean < curve_upper)

    assert confidence.probability_of_improvement([5, 6, 7], [1, 2, 3])[0] == pytest.approx(1.0)
    assert confidence.probability_of_improvement([1, 2, 3], [5, 6, 7])[0] == pytest.approx(0.0)
    point, lower, upper = confidence.probability_of_improvement([1, 1, 1], [1, 1, 1])
    assert point == pytest.approx(0.5) and lower == pytest.approx(0.5) and upper == pytest.approx(0.5)


def test_an_interval_does_not_depend_on_what_numpy_drew_before_and_leaves_its_state_alone():
    # rliable draws from numpy's global generator whatever random_state it is given: before confidence.py seeded it,
    # two reports of the same runs printed different intervals (finetune's CoQL +28.7 [+17.5, +40.5], then
    # [+17.0, +40.5]).
    values = [3.1, -4.0, 7.5, 0.2, 12.0, -1.3, 5.5]
    intervals, improvements = [], []
    for seed in (1, 2):
        np.random.seed(seed)
        intervals.append(confidence.interval_estimate(values))
        improvements.append(confidence.probability_of_improvement(values, [v - 1.0 for v in values[::-1]]))
    assert intervals[0] == intervals[1] and improvements[0] == improvements[1]
    # The caller's stream goes on where it was.
    np.random.seed(7)
    expected = np.random.random(3)
    np.random.seed(7)
    confidence.curve_interval(np.array([values, values]).T)
    np.testing.assert_array_equal(np.random.random(3), expected)


def test_two_finetune_reports_of_the_same_runs_print_the_same_intervals(tmp_path):
    rng = np.random.default_rng(0)
    runs = []
    for method in ("coql", "iql"):
        for seed in range(5):
            returns = [-100.0, *(-80.0 + 10 * rng.standard_normal(2))]
            run = {
                "method": method, "label": finetune.METHODS[method], "env": "env", "dataset": "navigation/slow-v1",
                "seed": seed, "online_steps": 20, "eval_freq": 10, "n_eval_episodes": 2,
                "offline_steps": 30, "hyperparameters": {}, "offline_seconds": 1.0, "online_seconds": 2.0,
                "eval_seconds": 1.0, "train_episodes": [],
                "curve": {"env_steps": [0, 10, 20], "mean_return": returns, "success_rate": list(rng.random(3))},
                "critic_probes": [{"q_offline": -30.0, "v_offline": -30.0}] * 2,
            }
            runs.append(run)
    budget = {"offline_steps": 30, "online_steps": 20, "eval_freq": 10, "n_eval_episodes": 2, "seeds": list(range(5)),
              **finetune.FINETUNE_DEFAULTS}
    tables = []
    for attempt in range(2):
        np.random.seed(attempt)  # whatever ran before the report
        report = {"budget_name": "custom", "budget": budget, "env": finetune.NAVIGATION_ENV,
                  "dataset": "navigation/slow-v1", "runs_finished": "x", "seconds_total": 1.0, "runs": runs}
        finetune.write_outputs(report, tmp_path / f"report{attempt}", tmp_path / f"report{attempt}.png")
        text = (tmp_path / f"report{attempt}.md").read_text()
        tables.append([line for line in text.splitlines() if line.startswith("|")])
    assert tables[0] == tables[1]
    assert any("[" in line for line in tables[0])  # the tables have intervals to compare
