"""benchmarks/navigation_stalls.py: where an episode that runs out of time stops, and how far that is from the data."""

import numpy as np
import pytest

import sb3_coql  # noqa: F401  (registers the env)
from sb3_coql.envs.navigation import GOAL_POSITION, START_POSITION
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def stalls():
    return load_benchmark("navigation_stalls")


class ConstantModel:
    """Sends the same velocity command at every step, through the ``predict`` signature the script calls."""

    def __init__(self, velocity):
        self.velocity = np.asarray(velocity, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return self.velocity.copy(), state


def test_a_policy_that_does_not_move_stalls_at_the_start_far_from_the_goal(stalls):
    episodes = stalls.play(ConstantModel([0.0, 0.0]), 2, seed=0, env_id="sb3_coql/Navigation-v1")
    assert [episode["ending"] for episode in episodes] == ["time limit", "time limit"]
    assert all(episode["return"] == -300.0 for episode in episodes)
    # Training data along the straight line from the start: the stall is on it, 1.4 from the goal.
    line = np.linspace(START_POSITION, (0.0, 0.0), 50)
    far_away = np.array([[0.9, 0.9]])
    measures = stalls.stall_measures(episodes, line, far_away, np.asarray(GOAL_POSITION))
    assert measures["time_limits"] == 2 and measures["successes"] == 0
    assert measures["stall_places"] == [list(START_POSITION)] * 2
    assert measures["stall_to_goal"] == pytest.approx(1.4)
    assert measures["stall_net_displacement"] == 0.0 and measures["stall_action_norm"] == 0.0
    assert measures["stall_to_training_data"] == pytest.approx(0.0, abs=1e-6)
    assert measures["stall_to_dataset"] == pytest.approx(np.hypot(1.6, 0.9), abs=1e-6)
    assert "success_states_to_training_data" not in measures


def test_episodes_that_end_otherwise_are_counted_apart_and_give_the_reference_distance(stalls):
    # Straight at the wall between the slits: a collision, not a stall.
    crashed = stalls.play(ConstantModel([1.0, 0.0]), 1, seed=0, env_id="sb3_coql/Navigation-v1")
    assert crashed[0]["ending"] == "collision"
    success = {"ending": "success", "return": -25.0, "positions": np.array([[0.0, 0.5], [0.1, 0.5]]),
               "actions": np.ones((1, 2))}
    training = np.array([[0.0, 0.6]])
    measures = stalls.stall_measures([*crashed, success], training, training, np.asarray(GOAL_POSITION))
    assert (measures["successes"], measures["collisions"], measures["time_limits"]) == (1, 1, 0)
    assert "stall_places" not in measures
    # The median over the successful episode's two states of their distance to the training data.
    assert measures["success_states_to_training_data"] == pytest.approx(np.median([0.1, np.hypot(0.1, 0.1)]))
    lines = stalls.report([{"dataset": "navigation/noisy-v1", "model": "m", "budget": "full", "seed": 0,
                            "reproduced": True, **measures}])
    assert any(line.startswith("| nav-noisy | m | full | 0 | 1 of 1 | 1 / 1 / 0 of 2 |") for line in lines)
