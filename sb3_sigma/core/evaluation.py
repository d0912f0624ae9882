"""How good a greedy joint policy is: its exact value, a simulated mean, whether it is optimal and
whether it is an equilibrium (the numbers every evaluation of a run reports)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import ConfigError, EnumerationTooLarge
from .policy import evaluate, evaluate_batch, is_equilibrium, is_equilibrium_batch
from .problem import DecPOMDP
from .problems import DECTIGER_OPTIMUM
from .simulate import simulate_returns, simulate_returns_batch
from .solve import solve

#: A policy is called optimal when its exact value is within this of the optimum (the published
#: Dec-Tiger values have 4 decimals).
OPTIMAL_TOLERANCE = 1e-4

#: An exact value beats another when it is higher by more than this (relative to
#: max(1, |other|)): float noise never makes a new best, and of equal values the earliest stays.
BEST_MARGIN = 1e-9

#: The optimum is computed by enumeration only when it is this cheap (a fraction of a second).
OPTIMUM_MAX_POLICIES = 5_000


def beats(value: float, best: float | None) -> bool:
    """Whether exact value ``value`` beats the best so far, ``best`` (``None``: none yet), by
    more than :data:`BEST_MARGIN`: the one rule for the best evaluation of a run and the best
    restart of a seed."""
    return best is None or value > best + BEST_MARGIN * max(1.0, abs(best))


def published_optimum(problem: DecPOMDP, horizon: int) -> float | None:
    """The published optimal value (the built-in, undiscounted Dec-Tiger), else ``None``."""
    builtin_dectiger = problem.name == "dectiger" and problem.source == "built-in"
    if builtin_dectiger and problem.discount == 1.0:
        return DECTIGER_OPTIMUM.get(horizon)
    return None


def known_optimum(problem: DecPOMDP, horizon: int, given: float | None = None) -> float | None:
    """The optimal value when it is published (built-in Dec-Tiger), cheap to compute, or given.

    :param given: an optimal value known from elsewhere (``--optimum``), for a problem too large
        to enumerate. Where the optimum is also published or computed, the two must agree.
    :raises ConfigError: ``given`` disagrees with the published or computed optimum.
    """
    known = published_optimum(problem, horizon)
    if known is None:
        try:
            known = solve(problem, horizon, max_policies=OPTIMUM_MAX_POLICIES).value
        except EnumerationTooLarge:
            known = None
    if given is not None and known is not None and abs(given - known) > OPTIMAL_TOLERANCE:
        raise ConfigError(
            f"--optimum {given:g} disagrees with the optimum {known:.6f} of {problem.name} at "
            f"horizon {horizon}; drop --optimum or correct it"
        )
    return given if known is None else known


def evaluate_policy(
    problem: DecPOMDP,
    policy: Sequence[Sequence[np.ndarray]],
    episodes: int,
    optimum: float | None,
    rng: np.random.Generator,
) -> dict:
    """Simulated mean over ``episodes``, exact value, optimal (``None``: unknown), equilibrium."""
    exact = evaluate(problem, policy)
    returns = simulate_returns(problem, policy, episodes, rng)
    return _evaluation(returns, exact, optimum, is_equilibrium(problem, policy))


def evaluate_policies_batch(
    problem: DecPOMDP,
    policies: Sequence[Sequence[np.ndarray]],
    episodes: int,
    optimum: float | None,
    rngs: Sequence[np.random.Generator],
) -> list[dict]:
    """:func:`evaluate_policy` of K seeds' policies at once, seed k's episodes drawn from
    ``rngs[k]`` exactly as :func:`evaluate_policy` would draw them (so its simulated mean and std
    are bitwise the same); the exact values and equilibrium checks are batched over the seeds
    (:func:`~sb3_sigma.core.policy.evaluate_batch`, equal to float64 rounding).

    :param problem: the Dec-POMDP.
    :param policies: the K joint policies stacked over seeds, ``[t][i]`` of shape
        ``[K, n_aoh_t^i, A^i]`` (:func:`~sb3_sigma.core.policy.stack_joint_policies`).
    :param episodes: simulated episodes per seed.
    :param optimum: the optimal value, or ``None`` when unknown.
    :param rngs: K generators, one per seed.
    :return: per seed the dict of :func:`evaluate_policy`.
    """
    exact = evaluate_batch(problem, policies)
    returns = simulate_returns_batch(problem, policies, episodes, rngs)
    equilibrium = is_equilibrium_batch(problem, policies)
    return [_evaluation(returns[k], exact[k], optimum, equilibrium[k]) for k in range(len(rngs))]


def _evaluation(
    returns: np.ndarray, exact: float, optimum: float | None, equilibrium: bool
) -> dict:
    """The numbers of one evaluation (see :func:`evaluate_policy`)."""
    return {
        "mean_reward": float(returns.mean()),
        "std_reward": float(returns.std()),
        "exact_value": float(exact),
        "optimal": None if optimum is None else bool(exact >= optimum - OPTIMAL_TOLERANCE),
        "equilibrium": bool(equilibrium),
    }
