"""
Confidence intervals over seeds, for every benchmark's tables and curves: the mean over seeds with its 95%
stratified-bootstrap interval and rliable's probability of improvement (Agarwal et al. 2021, "Deep RL at the Edge
of the Statistical Precipice"; the ``rliable`` package, in the ``benchmarks`` extra).

The draws are reproducible: rliable's bootstraps take their indices from numpy's global generator
(``np.random.choice``) whatever ``random_state`` they are given, so every interval here seeds it and gives the
caller's state back afterwards. Two reports of the same runs therefore print the same intervals.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np

CONFIDENCE = 0.95
# Bootstrap resamples of a table cell's interval, of every point of a learning curve (many points), and of
# P(X > Y) (slower per resample).
CELL_REPS = 5000
CURVE_REPS = 2000
IMPROVEMENT_REPS = 2000
METHOD = "rliable stratified bootstrap (percentile)"


@contextmanager
def seeded_global_rng(seed: int = 0) -> Iterator[None]:
    """numpy's global generator seeded for one interval (rliable draws from it), the caller's state restored."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable():
    try:
        from rliable import library, metrics
    except ImportError as error:
        raise ImportError(
            "The benchmarks' confidence intervals come from rliable. Fix: pip install rliable (or pip install -e "
            '".[benchmarks]").'
        ) from error
    return library, metrics


def curve_interval(scores: np.ndarray, reps: int = CURVE_REPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Mean over runs (axis 0) of every column of ``scores`` (runs x evaluation points) and its 95% stratified-bootstrap
    interval per column (rliable: the runs are resampled within each column). One run has no spread to resample: its
    interval is the run itself.

    :return: (mean, lower, upper), each of shape (columns,)
    """
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2 or len(scores) == 0:
        raise ValueError(f"scores must be a non-empty (runs, points) array, got shape {scores.shape}")
    if len(scores) < 2:
        return scores[0], scores[0], scores[0]
    library, _ = _rliable()
    with warnings.catch_warnings(), seeded_global_rng():
        # arch (under rliable) deprecates the RandomState that rliable passes it (and does not draw from).
        warnings.simplefilter("ignore", FutureWarning)
        points, intervals = library.get_interval_estimates(
            {"runs": scores}, lambda runs: np.mean(runs, axis=0), reps=reps,
            confidence_interval_size=CONFIDENCE, random_state=np.random.RandomState(0),
        )
    return points["runs"], intervals["runs"][0], intervals["runs"][1]


def interval_estimate(values: Sequence[float], reps: int = CELL_REPS) -> tuple[float, float | None, float | None]:
    """
    Mean over seeds of one score with its 95% stratified-bootstrap interval. One value has no spread to resample:
    its interval is None.

    :return: (mean, lower, upper)
    """
    values = np.asarray(values, dtype=float)
    if len(values) < 2:
        return float(values.mean()), None, None
    mean, lower, upper = curve_interval(values[:, None], reps)
    return float(mean[0]), float(lower[0]), float(upper[0])


def probability_of_improvement(
    x: Sequence[float], y: Sequence[float], reps: int = IMPROVEMENT_REPS
) -> tuple[float, float | None, float | None]:
    """
    rliable's P(X > Y): the chance that a seed of X scores above a seed of Y (ties count half), with its 95%
    bootstrap interval (rliable resamples the seeds of X and of Y independently); no interval below two seeds each.
    """
    library, metrics = _rliable()
    x, y = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[:, None]
    point = float(metrics.probability_of_improvement(x, y))
    if len(x) < 2 or len(y) < 2:
        return point, None, None
    with warnings.catch_warnings(), seeded_global_rng():
        warnings.simplefilter("ignore", FutureWarning)
        _, intervals = library.get_interval_estimates(
            {"x,y": (x, y)}, metrics.probability_of_improvement, reps=reps,
            confidence_interval_size=CONFIDENCE, random_state=np.random.RandomState(0),
        )
    return point, float(intervals["x,y"][0][0]), float(intervals["x,y"][1][0])
