"""Sampling: one draw per row of a batch of distributions, and many episodes of a joint policy
at once (the simulated means of an evaluation), with numpy only.

The model is that of SPEC section 1: the hidden state starts from ``b0``; at each step the joint
action is executed, ``s' ~ T[s, ja, :]``, ``jo ~ O[ja, s', :]``, and the team reward is
``R[s, ja]``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .histories import extend_aoh
from .problem import DecPOMDP


def sample_rows(probabilities: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one index from every row of a batch of categorical distributions.

    Inverse-CDF sampling with one uniform per row; rows are renormalised by their sum, so a
    row that sums to 1 only up to round-off can never yield a zero-probability index.

    :param probabilities: ``[N, K]`` non-negative rows.
    :param rng: the generator to draw from.
    :return: int64 ``[N]`` indices in ``0..K-1``.
    """
    cdf = np.cumsum(probabilities, axis=1)
    threshold = rng.random(len(cdf)) * cdf[:, -1]
    return (cdf <= threshold[:, None]).sum(axis=1).astype(np.int64)


def simulate_returns(
    problem: DecPOMDP,
    joint_policy: Sequence[Sequence[np.ndarray]],
    n_episodes: int,
    rng: np.random.Generator | int | None = None,
) -> np.ndarray:
    """Sample ``n_episodes`` episodes of a joint policy at once and return their returns.

    The return of an episode is the discounted sum ``sum_t problem.discount**t * r_t`` over the
    ``h = len(joint_policy)`` steps (the plain sum when the discount is 1, as in every experiment),
    so its expectation is what :func:`sb3_sigma.core.policy.evaluate` computes exactly.

    Episodes run in parallel as numpy arrays; the only Python loops are over timesteps and agents.
    Each agent's AOH index is kept as in :mod:`sb3_sigma.core.histories`.

    :param problem: the Dec-POMDP.
    :param joint_policy: a list over t of joint decision rules; ``joint_policy[t][i]`` is agent
        ``i``'s rule at ``t``, either a float array ``[n_aoh_t, A^i]`` of action distributions
        (actions are sampled from it) or an int array ``[n_aoh_t]`` of deterministic actions.
    :param n_episodes: how many episodes to simulate.
    :param rng: a numpy ``Generator``, or a seed for a fresh one.
    :raises ValueError: when a rule's shape does not fit the problem and timestep.
    :return: float64 ``[n_episodes]``, the return of each episode.
    """
    rng = np.random.default_rng(rng)
    n_actions, n_observations = problem.n_actions, problem.n_observations
    states = sample_rows(np.broadcast_to(problem.b0, (n_episodes, problem.n_states)), rng)
    aoh_indices = [np.zeros(n_episodes, dtype=np.int64) for _ in range(problem.n_agents)]
    returns = np.zeros(n_episodes)
    for t, joint_rule in enumerate(joint_policy):
        actions = [
            _sample_actions(_checked_rule(joint_rule, i, t, problem), aoh_indices[i], rng)
            for i in range(problem.n_agents)
        ]
        joint_actions = np.ravel_multi_index(actions, n_actions)
        returns += problem.discount**t * problem.R[states, joint_actions]
        states = sample_rows(problem.T[states, joint_actions], rng)
        joint_observations = sample_rows(problem.O[joint_actions, states], rng)
        observations = np.unravel_index(joint_observations, n_observations)
        for i, (A, O) in enumerate(zip(n_actions, n_observations, strict=True)):
            aoh_indices[i] = extend_aoh(aoh_indices[i], actions[i], observations[i], A, O)
    return returns


def _sample_actions(
    rule: np.ndarray, aoh_indices: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    if rule.ndim == 1:
        return rule[aoh_indices].astype(np.int64)
    return sample_rows(rule[aoh_indices], rng)


def _checked_rule(joint_rule: Sequence[np.ndarray], agent: int, t: int, problem: DecPOMDP):
    if len(joint_rule) != problem.n_agents:
        raise ValueError(
            f"joint rule at t={t} has {len(joint_rule)} agents' rules, expected {problem.n_agents}"
        )
    rule = np.asarray(joint_rule[agent])
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    n_aoh = (A * O) ** t
    expected = (n_aoh,) if rule.ndim == 1 else (n_aoh, A)
    if rule.shape != expected:
        raise ValueError(
            f"rule of agent {agent} at t={t} has shape {rule.shape}, expected {expected} "
            f"(or [{n_aoh}] of actions)"
        )
    return rule
