"""The learning-curve callback every benchmark evaluates with: SB3's ``EvalCallback`` under the paper's protocol."""

import time
from collections.abc import Callable

import numpy as np
from stable_baselines3.common.callbacks import EvalCallback


class CurveCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` with the paper's stochastic energy-based selection (``deterministic=False``) unless told
    otherwise, timing its evaluations so that training time can leave them out. ``EvalCallback`` reads success from
    ``info["is_success"]`` and keeps its results only with a ``log_path`` (its ``evaluations.npz`` goes there).

    :param eval_env: the evaluation env (seeded once by the caller)
    :param n_eval_episodes: episodes per evaluation
    :param eval_freq: evaluate every this many calls (gradient steps offline, env steps online)
    :param log_path: folder of ``evaluations.npz``
    :param evaluate_at_start: evaluate once before the first step too (the starting point of a fine-tuning curve)
    :param on_evaluation: called after every evaluation (a diagnosis's extra measurement on ``self.model``)
    :param deterministic: evaluate with ``predict(deterministic=True)``, for a method whose authors do (IQL's mean)
    """

    def __init__(
        self,
        eval_env,
        n_eval_episodes: int,
        eval_freq: int,
        log_path: str,
        evaluate_at_start: bool = False,
        on_evaluation: Callable[[], None] | None = None,
        deterministic: bool = False,
    ):
        super().__init__(
            eval_env, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, log_path=log_path,
            deterministic=deterministic, verbose=0, warn=False,
        )
        self.evaluate_at_start = evaluate_at_start
        self.on_evaluation = on_evaluation
        self.eval_seconds = 0.0

    def _on_training_start(self) -> None:
        if self.evaluate_at_start:
            # n_calls is 0 here, so EvalCallback's own rule (n_calls % eval_freq == 0) evaluates.
            self._on_step()

    def _on_step(self) -> bool:
        n_evaluations = len(self.evaluations_timesteps)
        start = time.perf_counter()
        continue_training = super()._on_step()
        if len(self.evaluations_timesteps) > n_evaluations:
            self.eval_seconds += time.perf_counter() - start
            self._on_evaluation()
        return continue_training

    def _on_evaluation(self) -> None:
        """Called after every evaluation: ``on_evaluation`` (subclasses record more, e.g. critic probes)."""
        if self.on_evaluation is not None:
            self.on_evaluation()

    def curve(self, step_key: str = "gradient_steps") -> dict[str, list]:
        """Per evaluation: its step (under ``step_key``), success rate (NaN for an env that never reports
        ``is_success``), mean return, mean length and every episode's return."""
        results = [np.asarray(episodes, dtype=float) for episodes in self.evaluations_results]
        successes = [float(np.mean(flags)) if len(flags) else float("nan") for flags in self.evaluations_successes]
        if len(successes) < len(results):
            successes = [float("nan")] * len(results)
        return {
            step_key: [int(step) for step in self.evaluations_timesteps],
            "success_rate": successes,
            "mean_return": [float(episodes.mean()) for episodes in results],
            "mean_length": [float(np.mean(lengths)) for lengths in self.evaluations_length],
            "returns": [episodes.tolist() for episodes in results],
        }
