"""Evaluation on the environment through SB3's ``evaluate_policy``, adding the success rate from ``info["is_success"]``
and the D4RL-normalised score of each episode."""

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_coql.datasets import make_d4rl_env, reference_scores

# D4RL reports 100 x the fraction of the way from the random policy's return to the expert's.
D4RL_SCORE_SCALE = 100.0


@dataclass(frozen=True)
class EvaluationResult:
    """Per-episode returns, lengths, success flags (when the env reports them) and D4RL-normalised scores."""

    returns: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray
    normalized_scores: np.ndarray | None = None

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float:
        """Share of episodes that ended with ``info["is_success"]``; NaN when the env never reports it."""
        return float(np.mean(self.successes)) if len(self.successes) else float("nan")

    @property
    def mean_normalized_score(self) -> float:
        """Mean D4RL-normalised score of the episodes; NaN when they were not scored against a dataset."""
        return float(np.mean(self.normalized_scores)) if self.normalized_scores is not None else float("nan")

    @property
    def std_normalized_score(self) -> float:
        return float(np.std(self.normalized_scores)) if self.normalized_scores is not None else float("nan")


def evaluate_with_success(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
) -> EvaluationResult:
    """
    Roll ``model`` out for ``n_eval_episodes`` episodes, reading success the way SB3's ``EvalCallback`` does.

    :param model: a trained model
    :param env: the environment (wrap it in ``Monitor`` to count whole episodes, as SB3 recommends)
    :param n_eval_episodes: number of episodes
    :param deterministic: arg-max energy-based selection instead of sampling among the candidates
    :param callback: called after every step as SB3's ``evaluate_policy`` calls its own, ``callback(locals(),
        globals())``, e.g. to read where episodes end (``locals()["info"]["terminal_observation"]``)
    """
    successes: list[bool] = []

    def record_success(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
        if local_vars["done"] and "is_success" in local_vars["info"]:
            successes.append(bool(local_vars["info"]["is_success"]))
        if callback is not None:
            callback(local_vars, _globals)

    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes, deterministic=deterministic, return_episode_rewards=True, callback=record_success
    )
    return EvaluationResult(np.asarray(returns, dtype=float), np.asarray(lengths), np.asarray(successes, dtype=bool))


def d4rl_normalized_score(dataset: str | minari.MinariDataset, returns: np.ndarray | float) -> np.ndarray:
    """
    D4RL-normalised score 100 x (return - random) / (expert - random) of undiscounted episode returns.

    The random and expert returns are the dataset's ``ref_min_score`` / ``ref_max_score`` (through
    ``minari.get_normalized_score``) when it stores them, else D4RL's published ones for its task
    (``sb3_coql.datasets.d4rl.D4RL_REFERENCE_SCORES``, from d4rl/infos.py).

    :param dataset: a Minari dataset or the id of one stored locally
    :param returns: one return or an array of them
    :return: the scores, shaped as ``returns``: 0 is the random policy, 100 the expert
    :raises ValueError: when the dataset has no reference returns and is not a D4RL task
    """
    if isinstance(dataset, str):
        dataset = minari.load_dataset(dataset)
    returns = np.asarray(returns, dtype=float)
    random_return, expert_return, source = reference_scores(dataset)
    if source == "minari metadata":
        return D4RL_SCORE_SCALE * minari.get_normalized_score(dataset, returns)
    return D4RL_SCORE_SCALE * (returns - random_return) / (expert_return - random_return)


def evaluate_d4rl(
    model: BaseAlgorithm,
    dataset: str | minari.MinariDataset,
    env: gym.Env | VecEnv | None = None,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    seed: int | None = None,
) -> EvaluationResult:
    """
    Roll ``model`` out in the evaluation env of a D4RL-style Minari dataset and score every episode the D4RL way
    (``d4rl_normalized_score``).

    :param model: a model trained on ``dataset``
    :param dataset: the Minari dataset (or its local id) that defines the env and the reference returns
    :param env: the env to evaluate in; by default the dataset's evaluation env with the same flat observations as
        its data (``make_d4rl_env``)
    :param n_eval_episodes: number of episodes
    :param deterministic: arg-max energy-based selection instead of sampling among the candidates
    :param seed: seed of the evaluation env's first reset (the later episodes follow from it), for reproducible scores
    """
    if isinstance(dataset, str):
        dataset = minari.load_dataset(dataset)
    if env is None:
        env = make_d4rl_env(dataset)
    if seed is not None:
        if not isinstance(env, VecEnv):
            single_env = env
            env = DummyVecEnv([lambda: single_env])
        env.seed(seed)
    result = evaluate_with_success(model, env, n_eval_episodes, deterministic)
    return dataclasses.replace(result, normalized_scores=d4rl_normalized_score(dataset, result.returns))
