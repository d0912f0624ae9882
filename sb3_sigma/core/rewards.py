"""Expected immediate rewards under a statistic and decision rules, for K seeds at once.

:func:`weighted_rewards` sums ``w(s, theta) prod_j delta^j(a^j | theta^j) R(s, a)`` over the
states, the joint histories and the joint actions (Eq. 3.3.3 when ``w`` is sigma_t), or over all
but one agent's history and action: the unnormalised ``r_t(theta^i, a^i)`` of exact best responses.

:func:`agent_expected_rewards` divides the latter by P(theta^i) to give each agent's expected
reward given its own history and action (the agent-wise view of Eq. 3.1.2, weighted as in
Eq. 2.3.5):

    r^i_t(theta^i, a^i) = sum_{s, theta^-i} sigma_t(s, theta) sum_{a^-i} prod_{j != i}
        delta^j_t(a^j | theta^j) R(s, <a^i, a^-i>)  /  sum_{s, theta^-i} sigma_t(s, theta)

It is the conditional expectation of the sampled reward r_t given (theta^i, a^i) and the rules,
so a learner may regress it instead of r_t (``--expected-rewards``): the same target in
expectation, without the noise of the state and of the other agents' observations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .problem import DecPOMDP


def weighted_rewards(
    problem: DecPOMDP,
    weights: np.ndarray,
    joint_rules: Sequence[np.ndarray],
    agent: int | None = None,
) -> np.ndarray:
    """The reward summed under ``weights`` and the rules (module docstring), for K seeds.

    Matmuls batched over the seeds (numpy's einsum contracts operands that share a seed index in
    its own loops, not in BLAS): each agent's history axis but ``agent``'s is contracted with its
    rule in turn,
    ``w[k, p, a, q] = sum_h delta_k^j(a | h) w[k, p, h, q]``, then the state and the actions with
    ``R``.

    :param problem: the Dec-POMDP (its ``R[s, ja]``, joint actions in C order of the agents).
    :param weights: ``[K, S, n_joint_h]`` over (state, joint history; the joint index in C order
        of the agents): sigma_t, in either variant of :mod:`~sb3_sigma.core.statistic`, or
        :func:`~sb3_sigma.core.policy.best_response`'s ``W_t``.
    :param joint_rules: per agent ``[K, n_h^i, A^i]``, its rule over the histories of ``weights``.
    :param agent: leave this agent's history and action uncontracted (default: sum over all).
    :return: float64 ``[K]``, or ``[K, n_h^agent, A^agent]`` for an ``agent``.
    """
    K, S = weights.shape[0], problem.n_states
    sizes = [rules.shape[1] for rules in joint_rules]  # an agent's histories, then its actions
    w = weights
    for j, rules in enumerate(joint_rules):
        if j != agent:
            before, after = S * math.prod(sizes[:j]), math.prod(sizes[j + 1 :])
            w = np.matmul(rules.transpose(0, 2, 1)[:, None], w.reshape(K, before, sizes[j], after))
            sizes[j] = rules.shape[2]
    # w[k, s, x_0, ..., x_{n-1}]: x_j is a_j, but theta^agent for ``agent``
    if agent is None:
        return w.reshape(K, -1) @ problem.R.reshape(-1)
    A = problem.n_actions[agent]
    before, after = S * math.prod(sizes[:agent]), math.prod(sizes[agent + 1 :])
    # out[k, h, a] = sum_{p, q} w[k, p, h, q] R[p, a, q], with p = (s, a_<agent), q = a_>agent
    w = w.reshape(K, before, sizes[agent], after).transpose(0, 2, 1, 3)
    rewards = problem.R.reshape(before, A, after).transpose(0, 2, 1).reshape(before * after, A)
    return w.reshape(K, sizes[agent], before * after) @ rewards


def agent_expected_rewards(
    problem: DecPOMDP, sigma: np.ndarray, joint_rows: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """r^i_t of every agent, history and action, for K seeds at once (module docstring).

    :param problem: the Dec-POMDP.
    :param sigma: float64 ``[K, S, n_joint_h]``, as :func:`weighted_rewards`' ``weights``.
    :param joint_rows: per agent ``[K, n_h^i, A^i]``, its rule over the histories of ``sigma``.
    :return: per agent float64 ``[K, n_h^i, A^i]``; 0 after a history of probability 0.
    """
    K, S = sigma.shape[:2]
    counts = tuple(rows.shape[1] for rows in joint_rows)
    joint = sigma.reshape(K, S, *counts)
    tables = []
    for i in range(problem.n_agents):
        total = weighted_rewards(problem, sigma, joint_rows, i)
        others = tuple(2 + j for j in range(problem.n_agents) if j != i)
        mass = joint.sum(axis=(1, *others))[:, :, None]  # P(theta^i)
        tables.append(np.divide(total, mass, out=np.zeros_like(total), where=mass > 0))
    return tables
