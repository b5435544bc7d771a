"""benchmarks/navigation_late_decline.py: its probe measures a run without changing it."""

import random

import numpy as np
import pytest
import torch as th

from sb3_coql import CoQL, DiffusionQL
from tests.algorithm_cases import make_model
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def late_decline():
    return load_benchmark("navigation_late_decline")


def probe_draws(late_decline, model) -> None:
    """What the probe does to the random state: predicts (the sampling generator), reseeds that generator (as
    ``selection_scale.probe_scores`` does), samples the actors of a Q-gradient model and draws from torch's, numpy's
    and Python's global generators."""
    observations = np.zeros((4, 2), dtype=np.float32)
    model.predict(observations, deterministic=False)
    model.policy.seed_sampling(0)
    if isinstance(model, DiffusionQL):
        late_decline.q_gradient_statistics(model, observations, np.zeros((4, 2), dtype=np.float32))
    th.rand(3), np.random.rand(3), random.random()


@pytest.mark.parametrize("algorithm", [CoQL, DiffusionQL])
def test_a_probe_inside_random_state_kept_leaves_the_run_as_it_was(
    late_decline, good_bad_env, good_bad_dataset, algorithm
):
    observations = np.random.default_rng(0).uniform(-1, 1, size=(8, 2)).astype(np.float32)

    def run(probe: str | None) -> tuple[np.ndarray, th.Tensor]:
        model = make_model(algorithm, good_bad_env, good_bad_dataset)
        model.learn(10)
        model.predict(observations, deterministic=False)
        if probe == "kept":
            with late_decline.random_state_kept(model.policy):
                probe_draws(late_decline, model)
        elif probe == "bare":
            probe_draws(late_decline, model)
        model.learn(10, reset_num_timesteps=False)
        actions, _ = model.predict(observations, deterministic=False)
        return actions, th.cat([p.detach().flatten() for p in model.policy.parameters()])

    actions, parameters = run(None)
    kept_actions, kept_parameters = run("kept")
    np.testing.assert_array_equal(kept_actions, actions)
    assert th.equal(kept_parameters, parameters)
    # The control: without it the same probe changes what the run does next.
    bare_actions, bare_parameters = run("bare")
    assert not (np.array_equal(bare_actions, actions) and th.equal(bare_parameters, parameters))


class ConstantPolicy:
    """A model that sends the same velocity command at every step (what ``evaluate_policy`` needs of one)."""

    def __init__(self, action) -> None:
        self.action = np.asarray(action, dtype=np.float32)
        self.policy = object()

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.tile(self.action, (len(observation), 1)), state


def test_the_probe_measures_the_speed_sent_to_the_env_and_where_time_outs_stop():
    import gymnasium as gym

    from sb3_coql.envs.navigation import GOAL_POSITION

    coql_fit = load_benchmark("navigation_coql_fit")
    start, _ = gym.make(coql_fit.ENV_ID).reset(seed=1000)
    standing = coql_fit.evaluate(ConstantPolicy([0.0, 0.0]), 0, n_episodes=2)
    assert standing["timeout_rate"] == 1.0 and standing["mean_action_norm"] == 0.0
    assert standing["timeout_goal_distance"] == pytest.approx(np.linalg.norm(start - GOAL_POSITION))
    # The env clips each command to the box before moving: (3, 4) moves as (1, 1), at sqrt(2) per step.
    clipped = coql_fit.evaluate(ConstantPolicy([3.0, 4.0]), 0, n_episodes=2)
    assert clipped["mean_action_norm"] == pytest.approx(np.sqrt(2.0))
    assert clipped["timeout_rate"] == 0.0 and clipped["timeout_goal_distance"] is None


def test_the_q_gradient_probe_scores_the_datas_actions_and_the_actors_samples_by_the_critic(
    late_decline, good_bad_env, good_bad_dataset
):
    from tests.algorithm_cases import Q_GRADIENT

    model = make_model(DiffusionQL, good_bad_env, good_bad_dataset, **Q_GRADIENT)
    model.learn(500)
    observations, actions = good_bad_dataset["observations"][:512], good_bad_dataset["actions"][:512]
    good = good_bad_dataset["rewards"][:512] == 1
    on_good = late_decline.q_gradient_statistics(model, observations[good], actions[good])
    on_bad = late_decline.q_gradient_statistics(model, observations[~good], actions[~good])
    # The critic has learnt the reward (1 for the good actions, 0 for their mirror images), and the actor's samples
    # out-score the bad half's actions far more often than the good half's.
    assert on_good["q_data"] > on_bad["q_data"] + 0.5
    assert on_bad["actor_above_data"] > on_good["actor_above_data"] + 0.3
    assert 0.0 < on_good["actor_speed"] <= np.sqrt(2.0)
