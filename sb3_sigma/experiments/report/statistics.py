"""The statistics of a report: Wilson intervals, the Fisher exact test, bootstrap bands, the
classes of final policies and, per evaluation, which runs were exactly optimal."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...core.evaluation import OPTIMAL_TOLERANCE
from .curves import Curves, aligned

#: z of a two-sided 95% interval.
Z_95 = 1.959963984540054
#: The verdict of the Fisher exact test at this level.
SIGNIFICANCE = 0.05
AGREES = "agrees (p >= 0.05)"
DIFFERS = "differs (p < 0.05)"
CLASSES = ("optimal", "sub-optimal equilibrium", "not an equilibrium")
UNKNOWN_OPTIMUM = "equilibrium (optimum unknown)"
BOOTSTRAP_SAMPLES = 2000


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default).

    :return: (low, high) as proportions; ``(nan, nan)`` when ``n`` is 0.
    """
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_p_value(successes: int, n: int, other_successes: int, other_n: int) -> float:
    """Two-sided Fisher exact test that two binomial proportions are equal (``scipy``).

    :param successes: our optimal runs, of ``n``.
    :param other_successes: the thesis's optimal runs, of ``other_n``.
    :return: the p-value; ``nan`` when either ``n`` is 0.
    """
    if n == 0 or other_n == 0:
        return math.nan
    from scipy.stats import fisher_exact

    table = [[successes, n - successes], [other_successes, other_n - other_successes]]
    _, p_value = fisher_exact(table, alternative="two-sided")
    return float(p_value)


def verdict(p_value: float) -> str:
    """:data:`AGREES` when ``p_value >= 0.05``, :data:`DIFFERS` below, ``-`` for ``nan``."""
    if math.isnan(p_value):
        return "-"
    return AGREES if p_value >= SIGNIFICANCE else DIFFERS


def optimal_flags(curves: Curves, optimum: float | None) -> tuple[np.ndarray, np.ndarray] | None:
    """At each evaluation of a run, whether its greedy policy was optimal.

    Optimal as in ``results.json``: the trainer's ``eval/optimal`` flag, or for a curve without
    it, an exact value within :data:`~sb3_sigma.core.evaluation.OPTIMAL_TOLERANCE` of the optimum.

    :param curves: the run's curves (:func:`~.curves.read_curves`).
    :param optimum: the optimal value, ``None`` when unknown.
    :return: (iterations, flags as booleans); ``None`` when it cannot be told (no curve, or the
        optimum is unknown).
    """
    if "eval/optimal" in curves:
        steps, flags = curves["eval/optimal"]
        return steps, flags > 0.5
    if optimum is not None and "eval/exact_value" in curves:
        steps, values = curves["eval/exact_value"]
        return steps, values >= optimum - OPTIMAL_TOLERANCE
    return None


def first_optimal_iteration(curves: Curves, optimum: float | None) -> float | None:
    """The first evaluation at which the run's greedy policy was optimal (:func:`optimal_flags`).

    :param curves: the run's curves (:func:`~.curves.read_curves`).
    :param optimum: the optimal value, ``None`` when unknown.
    :return: the iteration; ``math.inf`` when no evaluation was optimal; ``None`` when it cannot
        be told (no curve, or the optimum is unknown).
    """
    flags = optimal_flags(curves, optimum)
    if flags is None:
        return None
    steps, reached = flags
    hits = np.flatnonzero(reached)
    return float(steps[hits[0]]) if hits.size else math.inf


@dataclass(frozen=True)
class OptimalFraction:
    """Per evaluation, how many runs' greedy policies were exactly optimal, with a 95% Wilson
    interval of the fraction."""

    steps: np.ndarray
    optimal: np.ndarray
    runs: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @property
    def fraction(self) -> np.ndarray:
        """``optimal / runs`` at each evaluation."""
        return self.optimal / self.runs

    @classmethod
    def of(cls, flags: Sequence[tuple[np.ndarray, np.ndarray]]) -> OptimalFraction:
        """:param flags: the runs' :func:`optimal_flags`; at an iteration, the runs counted are
        those evaluated there."""
        steps, values = aligned([(s, f.astype(float)) for s, f in flags])
        evaluated = ~np.isnan(values)
        runs = evaluated.sum(axis=0)
        optimal = (np.nan_to_num(values) > 0.5).sum(axis=0)
        pairs = zip(optimal, runs, strict=True)
        bounds = np.array([wilson_interval(int(k), int(n)) for k, n in pairs]).reshape(-1, 2)
        return cls(steps, optimal, runs, bounds[:, 0], bounds[:, 1])


def bootstrap_mean_band(
    values: np.ndarray, rng: np.random.Generator, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs and a percentile-bootstrap 95% band, at every evaluation step.

    :param values: [runs, steps], ``nan`` where a run has no value at that step.
    :return: (mean, low, high), each [steps]; the band is ``nan`` where fewer than 2 runs have
        a value.
    """
    steps = values.shape[1]
    mean, low, high = (np.full(steps, np.nan) for _ in range(3))
    for k in range(steps):
        column = values[:, k][~np.isnan(values[:, k])]
        if column.size == 0:
            continue
        mean[k] = column.mean()
        if column.size >= 2:
            resampled = rng.choice(column, size=(samples, column.size), replace=True).mean(axis=1)
            low[k], high[k] = np.percentile(resampled, [2.5, 97.5])
    return mean, low, high


def classify(results: dict) -> str:
    """The final policy's class from the exact flags of ``results.json``."""
    if not results.get("equilibrium"):
        return "not an equilibrium"
    if results.get("optimal") is None:
        return UNKNOWN_OPTIMUM
    return "optimal" if results["optimal"] else "sub-optimal equilibrium"
