"""A small one-step task where half the dataset's actions are good: policy improvement must beat cloning."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GOOD_RADIUS = 0.25
SMALL_NETWORKS = {"net_arch": [64, 64], "critic_net_arch": [64, 64]}
# Registered so that a Minari dataset of the task can name its env, and a model recover it from the dataset.
GOOD_BAD_ENV_ID = "tests/GoodBad-v0"


def good_action(observation: np.ndarray) -> np.ndarray:
    """The rewarded action moves with the observation, so the policy must condition on it; -good is always far."""
    return (0.6 + 0.2 * observation).astype(np.float32)


class GoodBadEnv(gym.Env):
    """One-step task: reward 1 for an action within GOOD_RADIUS of good_action(obs), else 0."""

    def __init__(self):
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._observation = np.zeros(2, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._observation = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._observation.copy(), {}

    def step(self, action):
        success = bool(np.linalg.norm(action - good_action(self._observation)) < GOOD_RADIUS)
        return self._observation.copy(), float(success), True, False, {"is_success": success}


if GOOD_BAD_ENV_ID not in gym.registry:
    gym.register(GOOD_BAD_ENV_ID, entry_point="tests.good_bad:GoodBadEnv")


def make_good_bad_dataset(n_transitions: int = 2000, seed: int = 0, episode_length: int = 1) -> dict[str, np.ndarray]:
    """
    Half the actions are near the good action (reward 1), half near its mirror image (reward 0).

    With ``episode_length`` 1 every transition is the one step of its own episode, as in the env. A longer
    ``episode_length`` strings consecutive transitions into episodes of that many steps (each s_{i+1} is the next
    row's observation), so that action chunks, whose H-step windows must lie inside one episode, can train on them.
    """
    rng = np.random.default_rng(seed)
    observations = rng.uniform(-1, 1, (n_transitions, 2)).astype(np.float32)
    good = good_action(observations)
    is_good = rng.random(n_transitions) < 0.5
    actions = np.where(is_good[:, None], good, -good) + rng.normal(0, 0.05, (n_transitions, 2))
    ends = np.arange(n_transitions) % episode_length == episode_length - 1
    next_observations = observations.copy()
    next_observations[:-1][~ends[:-1]] = observations[1:][~ends[:-1]]
    return {
        "observations": observations,
        "actions": np.clip(actions, -1, 1).astype(np.float32),
        "rewards": is_good.astype(np.float32),
        "next_observations": next_observations,
        "terminals": ends,
        "timeouts": np.zeros(n_transitions, bool),
    }


def fraction_good(model, n_observations: int = 200, seed: int = 123, deterministic: bool = True) -> float:
    """Share of predicted actions that earn the reward on fresh observations (one batched predict)."""
    observations = np.random.default_rng(seed).uniform(-1, 1, (n_observations, 2)).astype(np.float32)
    actions, _ = model.predict(observations, deterministic=deterministic)
    return float(np.mean(np.linalg.norm(actions - good_action(observations), axis=1) < GOOD_RADIUS))
