"""benchmarks/navigation_late_decline.py: its probe measures a run without changing it."""

import random

import numpy as np
import pytest
import torch as th

from sb3_coql import CoQL
from tests.algorithm_cases import make_model
from tests.benchmark_modules import load_benchmark


@pytest.fixture(scope="module")
def late_decline():
    return load_benchmark("navigation_late_decline")


def probe_draws(model) -> None:
    """What the probe does to the random state: predicts (the sampling generator), reseeds that generator (as
    ``selection_scale.probe_scores`` does) and draws from torch's, numpy's and Python's global generators."""
    model.predict(np.zeros((4, 2), dtype=np.float32), deterministic=False)
    model.policy.seed_sampling(0)
    th.rand(3), np.random.rand(3), random.random()


def test_a_probe_inside_random_state_kept_leaves_the_run_as_it_was(late_decline, good_bad_env, good_bad_dataset):
    observations = np.random.default_rng(0).uniform(-1, 1, size=(8, 2)).astype(np.float32)

    def run(probe: str | None) -> tuple[np.ndarray, th.Tensor]:
        model = make_model(CoQL, good_bad_env, good_bad_dataset)
        model.learn(10)
        model.predict(observations, deterministic=False)
        if probe == "kept":
            with late_decline.random_state_kept(model.policy):
                probe_draws(model)
        elif probe == "bare":
            probe_draws(model)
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
