"""Random models shared by the tests: Dec-POMDPs with Dirichlet rows and stochastic policies.

Test files import these as ``from random_models import random_problem, random_policy`` (pytest's
default import mode puts ``tests/`` on ``sys.path``).
"""

from __future__ import annotations

import numpy as np

from sb3_sigma.core.histories import n_aoh
from sb3_sigma.core.problem import DecPOMDP


def random_problem(
    seed: int = 0,
    n_states: int = 3,
    n_actions=(2, 3, 2),
    n_observations=(2, 2, 3),
    discount: float = 1.0,
    name: str | None = None,
) -> DecPOMDP:
    """A random Dec-POMDP whose distributions are Dirichlet draws (rewards standard normal).

    The draws come from ``np.random.default_rng(seed)`` in the order b0, T, O, R. The default is a
    3-agent problem with unequal action and observation counts; ``name`` defaults to
    ``f"random{seed}"``.
    """
    rng = np.random.default_rng(seed)
    JA, JO = int(np.prod(n_actions)), int(np.prod(n_observations))
    return DecPOMDP(
        name=f"random{seed}" if name is None else name,
        state_names=[f"s{k}" for k in range(n_states)],
        action_names=[[f"a{i}{k}" for k in range(A)] for i, A in enumerate(n_actions)],
        observation_names=[[f"o{i}{k}" for k in range(O)] for i, O in enumerate(n_observations)],
        b0=rng.dirichlet(np.ones(n_states)),
        T=rng.dirichlet(np.ones(n_states), size=(n_states, JA)),
        O=rng.dirichlet(np.ones(JO), size=(JA, n_states)),
        R=rng.normal(size=(n_states, JA)),
        discount=discount,
    ).validate()


def random_policy(problem: DecPOMDP, horizon: int, rng_or_seed) -> list[list[np.ndarray]]:
    """Stochastic rules [n_aoh_t, A] with Dirichlet rows for every step and agent.

    ``rng_or_seed`` is a ``np.random.Generator`` (drawn from, and so advanced) or a seed.
    """
    rng = np.random.default_rng(rng_or_seed)
    return [
        [
            rng.dirichlet(np.ones(A), size=n_aoh(A, O, t))
            for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
        ]
        for t in range(horizon)
    ]
