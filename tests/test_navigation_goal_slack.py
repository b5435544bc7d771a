"""benchmarks/navigation_goal_slack.py: how far short of nav-opt's goal a success is after the optimum's step count."""

import numpy as np
import pytest

from sb3_coql.envs.navigation import NavigationDemonstrator, minimum_steps_to_goal
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def goal_slack():
    return load_benchmark("navigation_goal_slack")


def test_the_demonstrator_reaches_the_goal_at_the_optimum(goal_slack):
    demonstrator = NavigationDemonstrator(seed=0)
    episodes = goal_slack.play(lambda obs, _: demonstrator(obs), demonstrator.reset, 6, seed=0)
    row = goal_slack.summary(episodes, minimum_steps_to_goal())
    assert row["success_rate"] == 1.0 and row["success_lengths"] == {"26": 6}
    assert row["mean_x_steps_lost"] == 0.0 and row["mean_x_at_bound"] == 1.0
    assert all(share == 1.0 for share in row["share_within_slack"].values())


def test_an_x_action_just_inside_the_bound_costs_a_step_that_half_a_step_of_slack_gives_back(goal_slack):
    # 1 % below the bound on each of the 26 steps: 0.26 of a step short, so the 27th step is needed.
    demonstrator = NavigationDemonstrator(seed=0)
    episodes = goal_slack.play(lambda obs, _: demonstrator(obs) * np.array([0.99, 1.0]), demonstrator.reset, 4, seed=0)
    row = goal_slack.summary(episodes, minimum_steps_to_goal())
    assert row["success_rate"] == 1.0 and row["success_lengths"] == {"27": 4}
    assert row["mean_x_steps_lost"] == pytest.approx(0.26) and row["mean_x_at_bound"] == 0.0
    assert row["steps_short_quantiles"]["0.5"] == pytest.approx(0.26, abs=1e-4)
    assert row["share_within_slack"] == {"0.1": 0.0, "0.25": 0.0, "0.5": 1.0}
    table = goal_slack.markdown([("x at 0.99", row)], minimum_steps_to_goal(), seed=0)
    assert "| x at 0.99 | 1.00 | 27: 4 | 0.260 | 0.00 | 0.000 | 0.260 / 0.260 / 0.260 | 0.00 | 0.00 | 1.00 |" in table
