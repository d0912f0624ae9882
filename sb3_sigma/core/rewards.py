"""Each agent's expected immediate reward given its own history and action.

Under sigma_t and the joint decision rule delta_t, agent i's expected reward after its history
theta^i and action a^i averages the reward over the state and the other agents' histories and
actions (the agent-wise view of Eq. 3.1.2, weighted as in Eq. 2.3.5):

    r^i_t(theta^i, a^i) = sum_{s, theta^-i} sigma_t(s, theta) sum_{a^-i} prod_{j != i}
        delta^j_t(a^j | theta^j) R(s, <a^i, a^-i>)  /  sum_{s, theta^-i} sigma_t(s, theta)

It is the conditional expectation of the sampled reward r_t given (theta^i, a^i) and the rules,
so a learner may regress it instead of r_t: the same target in expectation, without the noise of
the state and of the other agents' observations.
"""

from __future__ import annotations

import string
from collections.abc import Sequence

import numpy as np

from .problem import DecPOMDP


def agent_expected_rewards(
    problem: DecPOMDP, sigma: np.ndarray, joint_rows: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """r^i_t of every agent, history and action, for K seeds at once (module docstring).

    :param problem: the Dec-POMDP (its ``R[s, ja]``, joint actions in C order of the agents).
    :param sigma: float64 ``[K, S, n_joint_h]`` over (state, joint history), in either variant
        of :mod:`~sb3_sigma.core.statistic` (the joint history index in C order of the agents).
    :param joint_rows: per agent ``[K, n_h^i, A^i]``, its rule over the histories of ``sigma``.
    :return: per agent float64 ``[K, n_h^i, A^i]``; 0 after a history of probability 0.
    """
    n = problem.n_agents
    K, S = sigma.shape[:2]
    counts = tuple(rows.shape[1] for rows in joint_rows)
    joint = sigma.reshape(K, S, *counts)
    reward = problem.R.reshape(S, *problem.n_actions)
    letters = [c for c in string.ascii_letters if c not in "ks"]  # "k": seeds, "s": states
    histories, actions = letters[:n], letters[n : 2 * n]
    sigma_axes, reward_axes = "ks" + "".join(histories), "s" + "".join(actions)
    tables = []
    for i in range(n):
        others = [j for j in range(n) if j != i]
        subscripts = [sigma_axes, *(f"k{histories[j]}{actions[j]}" for j in others), reward_axes]
        operands = [joint, *(joint_rows[j] for j in others), reward]
        spec = f"{','.join(subscripts)}->k{histories[i]}{actions[i]}"
        total = np.einsum(spec, *operands, optimize="greedy")
        mass = joint.sum(axis=(1, *(2 + j for j in others)))[:, :, None]
        tables.append(np.divide(total, mass, out=np.zeros_like(total), where=mass > 0))
    return tables
