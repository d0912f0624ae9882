"""The objective of ``sb3-sigma tune``: a trial's score from its seeds' evaluations
(:func:`score_trial`), pooled over several problems (:func:`pool_scores`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ...core.problem import DecPOMDP
    from .setup import TuneSetup

#: Periodic evaluations (before the end) that a seed must be optimal at to count as stable.
STABILITY_WINDOW = 3

#: One periodic evaluation of a trial: the iteration and every seed's evaluation (``None``: the
#: seed diverged).
Evaluation = tuple[int, Sequence["dict | None"]]


@dataclass(frozen=True)
class Score:
    """A trial's objective and its parts (:func:`score_trial`).

    :param value: the objective, ``final + (stable + speed + closeness) / (6 K)``.
    :param optimal: how many seeds are optimal at the end.
    :param n_seeds: K.
    :param final: F, the fraction of seeds optimal at the end.
    :param stable: S, the fraction optimal at each of the last evaluations and at the end.
    :param speed: T, the mean of ``1 - first optimal iteration / iterations`` (0: never).
    :param closeness: C, the mean normalised exact value at the end.
    :param first_optimal: per seed, the first evaluation's iteration at which it was optimal.
    """

    value: float
    optimal: int
    n_seeds: int
    final: float
    stable: float
    speed: float
    closeness: float
    first_optimal: tuple[int | None, ...]

    def record(self, iteration: int) -> dict[str, Any]:
        """What a trial stores of its score (user attribute ``"score"``)."""
        return {
            "iteration": iteration, "optimal": self.optimal, "seeds": self.n_seeds,
            "F": self.final, "S": self.stable, "T": self.speed, "C": self.closeness,
            "first_optimal": list(self.first_optimal),
        }  # fmt: skip


def _is_optimal(evaluation: dict | None) -> bool:
    return evaluation is not None and bool(evaluation.get("optimal"))


def score_trial(
    history: Sequence[Evaluation],
    end: Sequence[dict | None],
    iterations: int,
    optimum: float,
    lowest: float,
) -> Score:
    """The objective of a trial of K seeds, to maximise.

    ``objective = F + (S + T + C) / (6 K)``, where

    - F: the fraction of seeds exactly optimal at the end (``end[k]["optimal"]``): what a
      thesis table reports, so what the search is for;
    - S: the fraction of seeds optimal at each of the last :data:`STABILITY_WINDOW` periodic
      evaluations and at the end (stability: a seed that found the optimum and stays there);
    - T: the mean over seeds of ``1 - i_k / iterations`` with ``i_k`` the first periodic
      evaluation at which seed k was optimal, 0 for a seed never optimal (speed);
    - C: the mean over seeds of ``clip((V - V_low) / (V* - V_low), 0, 1)`` with V the seed's
      exact value at the end, V* the optimum and V_low the lowest value any policy can have
      (closeness: a signal for the sampler and the pruner while no seed is optimal yet).

    S, T and C lie in [0, 1], so the three tie-breaks add at most ``1 / (2 K)``, less than the
    ``1 / K`` of one more optimal seed: a trial with more optimal seeds always scores higher. A
    diverged seed (``None``) counts as not optimal, with C = 0. During training the same formula
    scores the evaluations so far, the latest one standing for the end.

    :param history: the periodic evaluations, oldest first: ``(iteration, evaluations)``.
    :param end: every seed's final evaluation (``None``: diverged).
    :param iterations: the trial's budget (T's denominator).
    :param optimum: the optimal value V*.
    :param lowest: V_low (:func:`lowest_value`).
    :return: the objective and its parts.
    """
    K = len(end)
    if K == 0:
        raise ValueError("a trial has at least one seed")
    window = [evaluations for _, evaluations in history[-STABILITY_WINDOW:]] + [end]
    final = sum(_is_optimal(e) for e in end) / K
    stable = sum(all(_is_optimal(w[k]) for w in window) for k in range(K)) / K
    first = tuple(
        next((i for i, evaluations in history if _is_optimal(evaluations[k])), None)
        for k in range(K)
    )
    speed = sum(0.0 if i is None else min(max(1.0 - i / iterations, 0.0), 1.0) for i in first) / K
    span = optimum - lowest
    closeness = 0.0
    for e in end:
        if e is not None:
            closeness += 1.0 if span <= 0 else min(max((e["exact_value"] - lowest) / span, 0), 1)
    closeness /= K
    value = final + (stable + speed + closeness) / (6 * K)
    return Score(value, round(final * K), K, final, stable, speed, closeness, first)


def pool_scores(scores: Sequence[Score], n_problems: int) -> Score:
    """The objective of a trial over ``n_problems`` problems, K seeds each: the P K seeds scored
    as one trial, ``F + (S + T + C) / (6 P K)`` with F, S, T, C the means of the problems'
    own (a problem not trained yet counts as no seed optimal, with C = 0). One more optimal
    seed on any problem still outweighs every tie-break; for one problem it is that problem's
    :func:`score_trial`, to the bit.

    :param scores: the problems' :func:`score_trial` so far, in the study's problem order.
    :param n_problems: P, the problems each trial trains.
    """
    if not scores or len(scores) > n_problems:
        raise ValueError(f"{len(scores)} scores for {n_problems} problems")
    P, K = n_problems, scores[0].n_seeds
    final, stable, speed, closeness = (
        sum(getattr(score, part) for score in scores) / P
        for part in ("final", "stable", "speed", "closeness")
    )
    value = final + (stable + speed + closeness) / (6 * P * K)
    first = tuple(i for score in scores for i in score.first_optimal)
    first += (None,) * (K * (P - len(scores)))
    optimal = sum(score.optimal for score in scores)
    return Score(value, optimal, P * K, final, stable, speed, closeness, first)


def lowest_value(problem: DecPOMDP, horizon: int) -> float:
    """The lowest value any policy can have: ``sum_{t < h} discount^t * min R``."""
    return float(sum(problem.discount**t for t in range(horizon)) * float(problem.R.min()))


def optimal_text(score: dict, setup: TuneSetup) -> str:
    """A trial's optimal seeds at the end: ``17/20``, or with several problems each one's and
    the sum, ``dectiger 12/20, 2generals 0/20 (12/40)``."""
    K = len(setup.seeds)
    total = f"{score.get('optimal', 0)}/{K * len(setup.problems)}"
    by_problem = score.get("problems")
    if len(setup.problems) == 1 or not by_problem:
        return total
    parts = [
        f"{problem.stem} {by_problem[problem.stem]['optimal']}/{K}"
        if problem.stem in by_problem else f"{problem.stem} -"
        for problem in setup.problems
    ]  # fmt: skip
    return f"{', '.join(parts)} ({total})"
