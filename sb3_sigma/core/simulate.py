"""Sampling: one draw per row of a batch of distributions, and many episodes of a joint policy
at once (the simulated means of an evaluation), with numpy; and the training episodes of K seeds
in one compiled call (:func:`episodes_batch`), drawing what the numpy functions draw.

The ``*_batch`` forms do the same for K independent seeds in lockstep, each seed drawing from its
own ``Generator``: seed k's draws use its generator alone, the same uniforms in the same order as
the single-seed function given that generator, so a seed's numbers do not depend on which seeds
share its batch.

The model is the Dec-POMDP of thesis section 2.2.3: the hidden state starts from ``b0``; at each
step the joint action is executed, ``s' ~ T[s, ja, :]``, ``jo ~ O[ja, s', :]``, and the team
reward is ``R[s, ja]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from .draws import bit_generator_interfaces, uniforms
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
    return _inverse_cdf(cdf, rng.random(len(cdf)))


def sample_rows_batch(probabilities: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
    """:func:`sample_rows` for K seeds at once, each drawing from its own generator: seed k's
    indices are bitwise ``sample_rows(probabilities[k], rngs[k])`` (for ``[K, M]`` input, the
    one index of ``sample_rows(probabilities[k][None], rngs[k])``), and seed k's uniforms come
    from ``rngs[k]`` alone, in row order. Only the draws loop over the generators.

    :param probabilities: ``[K, N, M]`` (N rows per seed) or ``[K, M]`` (one row per seed),
        non-negative rows.
    :param rngs: K generators, one per seed.
    :raises ValueError: the shapes do not fit.
    :return: int64 ``[K, N]`` (or ``[K]``) indices in ``0..M-1``.
    """
    probabilities = np.asarray(probabilities)
    if probabilities.ndim not in (2, 3) or probabilities.shape[0] != len(rngs):
        raise ValueError(
            f"probabilities of shape {probabilities.shape} for {len(rngs)} generators: expected "
            f"[{len(rngs)}, N, M] or [{len(rngs)}, M]"
        )
    cdf = np.cumsum(probabilities, axis=-1)
    return _inverse_cdf(cdf, _uniforms(rngs, probabilities.shape[1:-1]))


def _uniforms(rngs: Sequence[np.random.Generator], shape: tuple[int, ...]) -> np.ndarray:
    """``[K, *shape]`` uniforms, row k drawn from ``rngs[k]`` as ``rngs[k].random(shape)`` would."""
    if len(rngs) == 1:  # the same doubles, in the same order, as ``random(shape)``
        return rngs[0].random((1,) + shape)
    return uniforms(rngs, math.prod(shape)).reshape((len(rngs),) + shape)


def _inverse_cdf(cdf: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Per row of ``cdf`` (last axis) the first index whose cumulative mass exceeds the row's
    uniform times its total."""
    threshold = uniforms * cdf[..., -1]
    return (cdf <= threshold[..., None]).sum(axis=-1, dtype=np.int64)


def transition(
    problem: DecPOMDP,
    states: np.ndarray,
    joint_actions: np.ndarray,
    rngs: Sequence[np.random.Generator],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of K episodes, one per seed (thesis section 2.2.3): the team reward
    ``R[s, ja]``, then ``s' ~ T[s, ja, :]`` and ``jo ~ O[ja, s', :]``, seed k drawing one uniform
    for each from ``rngs[k]``, in that order (what :class:`~sb3_sigma.core.env.DecPOMDPEnv` draws
    per step).

    :param states: int ``[K]`` hidden states.
    :param joint_actions: int ``[K]`` joint actions.
    :param rngs: K generators, one per seed.
    :return: rewards float64 ``[K]``, next states and joint observations, int64 ``[K]``.
    """
    rewards = problem.R[states, joint_actions]
    next_states = sample_rows_batch(problem.T[states, joint_actions], rngs)
    joint_observations = sample_rows_batch(problem.O[joint_actions, next_states], rngs)
    return rewards, next_states, joint_observations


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
    return _simulate_seeds(problem, joint_policy, n_episodes, [np.random.default_rng(rng)], ())


def simulate_returns_batch(
    problem: DecPOMDP,
    joint_policies: Sequence[Sequence[np.ndarray]],
    n_episodes: int,
    rngs: Sequence[np.random.Generator],
) -> np.ndarray:
    """:func:`simulate_returns` for K seeds at once: row k is bitwise
    ``simulate_returns(problem, seed k's policy, n_episodes, rngs[k])``, drawn from ``rngs[k]``
    alone in the same order (the initial states, then per step the sampled actions agent by agent,
    the next states and the joint observations).

    :param problem: the Dec-POMDP.
    :param joint_policies: a list over t of joint rules stacked over seeds; ``joint_policies[t][i]``
        is float ``[K, n_aoh_t, A^i]`` (distributions) or int ``[K, n_aoh_t]`` (actions).
    :param n_episodes: how many episodes to simulate per seed.
    :param rngs: K generators, one per seed.
    :raises ValueError: when a rule's shape does not fit the problem, timestep and K.
    :return: float64 ``[K, n_episodes]``, the return of each seed's episodes.
    """
    if len(rngs) == 1:  # the lone seed's own function, without the batch's overhead
        lone = [
            [_checked_rule(joint_rule, i, t, problem, (1,))[0] for i in range(len(joint_rule))]
            for t, joint_rule in enumerate(joint_policies)
        ]
        return _simulate_seeds(problem, lone, n_episodes, rngs, ())[None]
    return _simulate_seeds(problem, joint_policies, n_episodes, rngs, (len(rngs),))


def _simulate_seeds(
    problem: DecPOMDP,
    joint_policies: Sequence[Sequence[np.ndarray]],
    n_episodes: int,
    rngs: Sequence[np.random.Generator],
    seed_shape: tuple[int, ...],
) -> np.ndarray:
    """The episodes of :func:`simulate_returns_batch`, every array ``[K, n_episodes]``; with
    ``seed_shape = ()`` the rules have no seed axis and neither has any array (one seed,
    :func:`simulate_returns`, drawing from ``rngs[0]``)."""
    n_actions, n_observations = problem.n_actions, problem.n_observations
    shape = seed_shape + (n_episodes,)
    states = _sample(np.broadcast_to(problem.b0, shape + (problem.n_states,)), rngs, seed_shape)
    aoh_indices = [np.zeros(shape, dtype=np.int64) for _ in range(problem.n_agents)]
    returns = np.zeros(shape)
    for t, joint_rule in enumerate(joint_policies):
        actions = [
            _sample_actions(
                _checked_rule(joint_rule, i, t, problem, seed_shape), aoh_indices[i], rngs
            )
            for i in range(problem.n_agents)
        ]
        joint_actions = np.ravel_multi_index(actions, n_actions)
        returns += problem.discount**t * problem.R[states, joint_actions]
        states = _sample(problem.T[states, joint_actions], rngs, seed_shape)
        joint_observations = _sample(problem.O[joint_actions, states], rngs, seed_shape)
        observations = np.unravel_index(joint_observations, n_observations)
        for i, (A, O) in enumerate(zip(n_actions, n_observations, strict=True)):
            aoh_indices[i] = extend_aoh(aoh_indices[i], actions[i], observations[i], A, O)
    return returns


def _sample(
    probabilities: np.ndarray, rngs: Sequence[np.random.Generator], seed_shape: tuple[int, ...]
) -> np.ndarray:
    """:func:`sample_rows_batch` when there is a seed axis, else :func:`sample_rows`."""
    if seed_shape:
        return sample_rows_batch(probabilities, rngs)
    return sample_rows(probabilities, rngs[0])


def _sample_actions(
    rule: np.ndarray, aoh_indices: np.ndarray, rngs: Sequence[np.random.Generator]
) -> np.ndarray:
    """The actions after the episodes' AOHs (``[n_episodes]``, or ``[K, n_episodes]`` with a
    seed axis on ``rule`` and ``aoh_indices``) under the rule of each episode's seed."""
    seed_shape = aoh_indices.shape[:-1]
    seeds = (np.arange(seed_shape[0])[:, None],) if seed_shape else ()
    rows = rule[seeds + (aoh_indices,)]
    if rows.ndim == aoh_indices.ndim:
        return rows.astype(np.int64)
    return _sample(rows, rngs, seed_shape)


def _checked_rule(
    joint_rule: Sequence[np.ndarray],
    agent: int,
    t: int,
    problem: DecPOMDP,
    seed_shape: tuple[int, ...] = (),
):
    """The agent's rule as an array, its shape checked (with a leading ``seed_shape``)."""
    if len(joint_rule) != problem.n_agents:
        raise ValueError(
            f"joint rule at t={t} has {len(joint_rule)} agents' rules, expected {problem.n_agents}"
        )
    rule = np.asarray(joint_rule[agent])
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    n_aoh = (A * O) ** t
    deterministic = rule.ndim == len(seed_shape) + 1
    expected = seed_shape + ((n_aoh,) if deterministic else (n_aoh, A))
    if rule.shape != expected:
        raise ValueError(
            f"rule of agent {agent} at t={t} has shape {rule.shape}, expected {expected} "
            f"(or {list(seed_shape + (n_aoh,))} of actions)"
        )
    return rule


def episodes_batch(
    problem: DecPOMDP,
    rules: Sequence[Sequence[np.ndarray]],
    env_rngs: Sequence[np.random.Generator],
    rngs: Sequence[np.random.Generator],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One episode of each of K seeds in lockstep, every agent acting by its rule of each step
    after its AOH, in one compiled call. Seed k draws from its own generators alone, in the order
    of :func:`sample_rows_batch` and :func:`transition` step by step: from ``env_rngs[k]`` the
    start state, then at every step the next state and the joint observation; from
    ``rngs[k]`` every agent's action, agent by agent; the same draws and the same indices.

    :param rules: ``rules[t][i]``, agent i's rule at t of every seed, ``float64 [K, n_aoh, A^i]``.
    :param env_rngs: K generators of the environment, one per seed.
    :param rngs: K generators of the agents' actions, one per seed.
    :raises ValueError: generators of mixed bit-generator kinds in one list.
    :return: each agent's AOH index and action at each step, ``int64 [K, n, h]`` each; the team
        reward ``R[s, ja]`` and the joint action of each step, ``[K, h]`` (float64, int64).
    """
    env, agents = bit_generator_interfaces(env_rngs), bit_generator_interfaces(rngs)
    if env is None or agents is None:
        raise ValueError("each list of generators must hold generators of one kind")
    K, n, h = len(rngs), problem.n_agents, len(rules)
    flat = tuple(np.ascontiguousarray(rule, dtype=np.float64) for joint in rules for rule in joint)
    histories, actions = np.zeros((K, n, h), np.int64), np.zeros((K, n, h), np.int64)
    rewards, joint_actions = np.zeros((K, h)), np.zeros((K, h), np.int64)
    _episodes(
        problem.b0, problem.T, problem.O, problem.R, np.array(problem.n_actions, np.int64),
        np.array(problem.n_observations, np.int64), flat, env[1], env[2], agents[1], agents[2],
        histories, actions, rewards, joint_actions,
    )  # fmt: skip
    return histories, actions, rewards, joint_actions


@njit(cache=True, inline="always")
def _sample_index(row, u):
    """:func:`_inverse_cdf` of one row: the cumulative sums left to right (``np.cumsum``), then
    how many are at most ``u`` times the total."""
    total = 0.0
    for j in range(row.shape[0]):
        total += row[j]
    threshold = u * total
    cumulative, index = 0.0, 0
    for j in range(row.shape[0]):
        cumulative += row[j]
        index += cumulative <= threshold
    return index


@njit(cache=True)
def _episodes(b0, T, O, R, n_actions, n_observations, rules, env_double, env_states,
              agent_double, agent_states, histories, actions, rewards, joint_actions):  # fmt: skip
    K, n, h = histories.shape
    current = np.zeros(n, np.int64)
    for k in range(K):
        env, agent = env_states[k], agent_states[k]
        state = _sample_index(b0, env_double(env))
        current[:] = 0
        for t in range(h):
            joint = 0
            for i in range(n):
                histories[k, i, t] = current[i]
                a = _sample_index(rules[t * n + i][k, current[i]], agent_double(agent))
                actions[k, i, t] = a
                joint = joint * n_actions[i] + a
            joint_actions[k, t] = joint
            rewards[k, t] = R[state, joint]
            state = _sample_index(T[state, joint], env_double(env))
            observation = _sample_index(O[joint, state], env_double(env))
            for i in range(n - 1, -1, -1):  # the joint observation, unravelled (C order)
                o = observation % n_observations[i]
                observation //= n_observations[i]
                A, Oi = n_actions[i], n_observations[i]
                current[i] = current[i] * (A * Oi) + actions[k, i, t] * Oi + o  # extend_aoh
