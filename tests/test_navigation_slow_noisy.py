"""benchmarks/navigation_slow_noisy.py: where an episode ends, and the demonstrator processes it compares BC with."""

import numpy as np
import pytest

from sb3_coql.envs.navigation import SLIT_CENTERS_Y, SLIT_WIDTH
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def slow_noisy():
    return load_benchmark("navigation_slow_noisy")


def test_outcomes_name_where_the_episode_ended(slow_noisy):
    collision = {"is_success": False, "collision": True}
    assert slow_noisy.outcome(np.array([0.7, 0.0]), {"is_success": True, "collision": False}) == "success"
    assert slow_noisy.outcome(np.array([0.3, 0.2]), {"is_success": False, "collision": False}) == "timeout"
    assert slow_noisy.outcome(np.array([0.0, 0.0]), collision) == "middle_wall"
    assert slow_noisy.outcome(np.array([0.0, SLIT_CENTERS_Y[1] - 0.6 * SLIT_WIDTH]), collision) == "slit_edge"
    assert slow_noisy.outcome(np.array([0.0, 0.95]), collision) == "elsewhere"
    assert slow_noisy.outcome(np.array([-0.5, 1.0]), collision) == "elsewhere"


def test_demonstrator_processes(slow_noisy):
    # Slowed to 0.2 the noisy demonstrator never touches the wall (its noise is scaled with it) and takes ~200 steps.
    slowest = slow_noisy.play(None, 0.2, n_episodes=10, seed=0)
    assert slowest["success_rate"] == 1.0 and slowest["mean_length"] > 150
    # Drawing the speed anew every step keeps its mean (0.6) but not the episode's: episodes are as long as at 0.6.
    redrawn = slow_noisy.play(1, None, n_episodes=20, seed=0)
    assert 45 < redrawn["mean_length"] < 90
    assert sum(redrawn[f"{name}_rate"] for name in slow_noisy.OUTCOMES) == pytest.approx(1.0)
