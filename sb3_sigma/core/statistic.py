"""The plan-time sufficient statistic sigma_t and its update (thesis section 3.1).

Two variants:

* general (stochastic) policies: ``sigma[s, joint_aoh]`` (Def. 3.1.2, Eq. 3.1.14, 3.1.15), a float64
  array ``[S, n_joint_aoh_t]``; joint AOH indices as in :mod:`sb3_sigma.core.histories`;
* deterministic policies: ``sigma_oh[s, joint_oh]`` (Def. 3.1.3, Eq. 3.1.17), ``[S, n_joint_oh_t]``.

A decision rule of agent i at t is ``[n_aoh_t^i, A^i]`` (rows are distributions over actions); a
joint decision rule is a sequence of them, one per agent. The timestep is implied by the shapes.
Every update is a handful of array operations; nothing loops over histories.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence

import numpy as np

from .problem import DecPOMDP

#: Largest block-diagonal transition (entries) :func:`update_sigma` builds for its fast path.
BLOCK_TRANSITION_LIMIT = 1 << 22

_TRANSITION_CACHE: weakref.WeakKeyDictionary[DecPOMDP, np.ndarray] = weakref.WeakKeyDictionary()
_BLOCK_CACHE: weakref.WeakKeyDictionary[DecPOMDP, np.ndarray | None] = weakref.WeakKeyDictionary()


def transition_observation(problem: DecPOMDP) -> np.ndarray:
    """``P[ja, s, s' * jo] = T[s, ja, s'] * O[ja, s', jo]``, i.e. ``P(s', o | s, a)``; cached.

    :return: float64 ``[JA, S, S * JO]`` (read-only).
    """
    cached = _TRANSITION_CACHE.get(problem)
    if cached is None:
        S, JA, JO = problem.n_states, problem.n_joint_actions, problem.n_joint_observations
        joint = np.einsum("sat,ato->asto", problem.T, problem.O).reshape(JA, S, S * JO)
        cached = np.ascontiguousarray(joint, dtype=np.float64)
        cached.flags.writeable = False
        _TRANSITION_CACHE[problem] = cached
    return cached


def _last_agent_block_transition(problem: DecPOMDP) -> np.ndarray | None:
    """``B[ga, (s, a_l), (s', go, a_l', o_l)] = P(s', o | s, (ga, a_l)) [a_l = a_l']`` where ``ga``
    is the joint action of agents 0..n-2 and ``l`` the last agent; ``None`` when it would hold
    more than :data:`BLOCK_TRANSITION_LIMIT` entries. Cached."""
    if problem in _BLOCK_CACHE:
        return _BLOCK_CACHE[problem]
    S, A_last, O_last = problem.n_states, problem.n_actions[-1], problem.n_observations[-1]
    GA = problem.n_joint_actions // A_last
    GO = problem.n_joint_observations // O_last
    block = None
    if S * S * problem.n_joint_actions * problem.n_joint_observations * A_last <= (
        BLOCK_TRANSITION_LIMIT
    ):
        P = transition_observation(problem).reshape(GA, A_last, S, S, GO, O_last)
        block = np.zeros((GA, S, A_last, S, GO, A_last, O_last))
        for a in range(A_last):  # a loop over the last agent's actions
            block[:, :, a, :, :, a, :] = P[:, a]
        block = block.reshape(GA, S * A_last, S * GO * A_last * O_last)
        block.flags.writeable = False
    _BLOCK_CACHE[problem] = block
    return block


def initial_sigma(problem: DecPOMDP) -> np.ndarray:
    """``sigma_0(s, empty) = b0(s)`` (Eq. 3.1.14), shape ``[S, 1]``."""
    return np.asarray(problem.b0, dtype=np.float64).reshape(-1, 1).copy()


def initial_sigma_oh(problem: DecPOMDP) -> np.ndarray:
    """``sigma_0(s, empty) = b0(s)`` for the deterministic variant, shape ``[S, 1]``."""
    return initial_sigma(problem)


def update_sigma(
    problem: DecPOMDP, sigma: np.ndarray, joint_rule: Sequence[np.ndarray]
) -> np.ndarray:
    """One step of Eq. 3.1.15: ``sigma_{t+1}(s', (theta, a, o)) =
    sum_s P(s', o | s, a) prod_i delta^i(a^i | theta^i) sigma_t(s, theta)``.

    :param sigma: ``[S, n_joint_aoh_t]``.
    :param joint_rule: per agent ``[n_aoh_t^i, A^i]``.
    :return: ``[S, n_joint_aoh_{t+1}]``.
    """
    counts = _rule_counts(problem, sigma, joint_rule)
    block = _last_agent_block_transition(problem)
    if block is None:
        return _update_batched_over_joint_actions(problem, sigma, joint_rule, counts)
    return _update_block_last_agent(problem, sigma, joint_rule, counts, block)


def _update_block_last_agent(
    problem: DecPOMDP,
    sigma: np.ndarray,
    joint_rule: Sequence[np.ndarray],
    counts: tuple[int, ...],
    block: np.ndarray,
) -> np.ndarray:
    """Eq. 3.1.15 as one matmul batched over the joint action of agents 0..n-2, the last agent's
    action kept in the contracted axis by a block-diagonal transition (this leaves the final
    transpose contiguous runs of ``A * O`` entries, twice as fast as batching over all of JA)."""
    S, n = problem.n_states, problem.n_agents
    A_last = problem.n_actions[-1]
    # X[a_0..a_{n-2}, h_0..h_{n-1}, s, a_{n-1}] = prod_i delta^i(a_i | h_i) * sigma(s, h): the joint
    # rule enters by broadcasting the individual rules, never as a dense [n_joint_aoh, JA] matrix.
    weighted = sigma.T.reshape((1,) * (n - 1) + counts + (S, 1))
    for i, rule in enumerate(joint_rule[:-1]):
        shape = [1] * (2 * n + 1)
        shape[i], shape[n - 1 + i] = rule.shape[1], rule.shape[0]
        weighted = weighted * rule.T.reshape(shape)
    last_shape = [1] * (2 * n + 1)
    last_shape[2 * n - 2], last_shape[2 * n] = counts[-1], A_last
    weighted = weighted * joint_rule[-1].reshape(last_shape)
    H = int(np.prod(counts))
    nxt = np.matmul(weighted.reshape(block.shape[0], H, S * A_last), block)
    # (a_0..a_{n-2}, h_0..h_{n-1}, s', o_0..o_{n-2}, a_{n-1}, o_{n-1}) -> (s', h_0, a_0, o_0, ...)
    nxt = nxt.reshape(
        problem.n_actions[:-1] + counts + (S,) + problem.n_observations[:-1] + (A_last, -1)
    )
    order = [2 * n - 1]
    order += [axis for i in range(n - 1) for axis in (n - 1 + i, i, 2 * n + i)]
    order += [2 * n - 2, 3 * n - 1, 3 * n]
    return np.ascontiguousarray(nxt.transpose(order)).reshape(S, -1)


def _update_batched_over_joint_actions(
    problem: DecPOMDP, sigma: np.ndarray, joint_rule: Sequence[np.ndarray], counts: tuple[int, ...]
) -> np.ndarray:
    """Eq. 3.1.15 as one matmul batched over joint actions (used when the block-diagonal
    transition of :func:`_update_block_last_agent` would be too large)."""
    S, n = problem.n_states, problem.n_agents
    # X[a_0..a_{n-1}, h_0..h_{n-1}, s] = prod_i delta^i(a_i | h_i) * sigma(s, h)
    weighted = sigma.T.reshape((1,) * n + counts + (S,))
    for i, rule in enumerate(joint_rule):
        shape = [1] * (2 * n + 1)
        shape[i], shape[n + i] = rule.shape[1], rule.shape[0]
        weighted = weighted * rule.T.reshape(shape)
    JA, H = problem.n_joint_actions, int(np.prod(counts))
    # Sum over s, batched over joint actions: [JA, H, S] @ [JA, S, S'*JO] -> [JA, H, S'*JO].
    nxt = np.matmul(weighted.reshape(JA, H, S), transition_observation(problem))
    # (a_0..a_{n-1}, h_0..h_{n-1}, s', o_0..o_{n-1}) -> (s', h_0, a_0, o_0, h_1, a_1, o_1, ...)
    nxt = nxt.reshape(problem.n_actions + counts + (S,) + problem.n_observations)
    order = [2 * n] + [axis for i in range(n) for axis in (n + i, i, 2 * n + 1 + i)]
    return np.ascontiguousarray(nxt.transpose(order)).reshape(S, -1)


def update_sigma_oh(
    problem: DecPOMDP, sigma_oh: np.ndarray, joint_actions: Sequence[np.ndarray]
) -> np.ndarray:
    """One step of Eq. 3.1.17: ``sigma_{t+1}(s', (oh, o)) = sum_s P(s', o | s, delta(oh))
    sigma_t(s, oh)`` for a deterministic joint decision rule over observation histories.

    :param sigma_oh: ``[S, n_joint_oh_t]``.
    :param joint_actions: per agent an int array ``[n_oh_t^i]``, the action after each OH.
    :return: ``[S, n_joint_oh_{t+1}]``.
    """
    S, n = problem.n_states, problem.n_agents
    counts = tuple(len(actions) for actions in joint_actions)
    if len(counts) != n or sigma_oh.shape != (S, int(np.prod(counts))):
        raise ValueError(
            f"sigma_oh of shape {sigma_oh.shape} does not match joint actions over {counts} OHs"
        )
    ja = joint_action_of_histories(problem, joint_actions)
    P = transition_observation(problem)
    nxt = np.empty((ja.size, P.shape[2]))
    for action in np.unique(ja):  # a loop over joint actions, not over histories
        rows = ja == action
        nxt[rows] = sigma_oh[:, rows].T @ P[action]
    # Axes (h_0..h_{n-1}, s', o_0..o_{n-1}) -> (s', h_0, o_0, h_1, o_1, ...)
    nxt = nxt.reshape(counts + (S,) + problem.n_observations)
    order = [n] + [axis for i in range(n) for axis in (i, n + 1 + i)]
    return np.ascontiguousarray(nxt.transpose(order)).reshape(S, -1)


def joint_action_of_histories(problem: DecPOMDP, joint_actions: Sequence[np.ndarray]) -> np.ndarray:
    """Joint action index taken after every joint history, int64 ``[n_joint_histories]``.

    :param joint_actions: per agent an int array over its histories.
    """
    n = problem.n_agents
    strides = np.ravel_multi_index(np.eye(n, dtype=np.int64), problem.n_actions)
    ja = np.zeros((1,) * n, dtype=np.int64)
    for i, actions in enumerate(joint_actions):
        shape = [1] * n
        shape[i] = len(actions)
        ja = ja + strides[i] * np.asarray(actions, dtype=np.int64).reshape(shape)
    return ja.reshape(-1)


def sigma_sequence(
    problem: DecPOMDP, joint_policy: Sequence[Sequence[np.ndarray]]
) -> list[np.ndarray]:
    """``[sigma_0, ..., sigma_h]`` under a joint policy (a list over t of joint decision rules)."""
    sigmas = [initial_sigma(problem)]
    for joint_rule in joint_policy:
        sigmas.append(update_sigma(problem, sigmas[-1], joint_rule))
    return sigmas


def sigma_oh_sequence(
    problem: DecPOMDP, oh_policies: Sequence[Sequence[np.ndarray]]
) -> list[np.ndarray]:
    """``[sigma_0, ..., sigma_h]`` over (state, joint OH) for deterministic OH policies.

    :param oh_policies: ``oh_policies[agent][t]`` is the int array ``[n_oh_t]`` of actions.
    """
    horizon = len(oh_policies[0])
    sigmas = [initial_sigma_oh(problem)]
    for t in range(horizon):
        joint_actions = [policy[t] for policy in oh_policies]
        sigmas.append(update_sigma_oh(problem, sigmas[-1], joint_actions))
    return sigmas


def state_marginal(sigma: np.ndarray) -> np.ndarray:
    """``P(s_t)``: sigma summed over joint histories, shape ``[S]``."""
    return sigma.sum(axis=1)


def _rule_counts(
    problem: DecPOMDP, sigma: np.ndarray, joint_rule: Sequence[np.ndarray]
) -> tuple[int, ...]:
    if len(joint_rule) != problem.n_agents:
        raise ValueError(f"a joint rule needs {problem.n_agents} rules, got {len(joint_rule)}")
    counts = tuple(rule.shape[0] for rule in joint_rule)
    for i, rule in enumerate(joint_rule):
        if rule.ndim != 2 or rule.shape[1] != problem.n_actions[i]:
            raise ValueError(
                f"rule of agent {i} has shape {rule.shape}, "
                f"expected [n_aoh, {problem.n_actions[i]}]"
            )
    if sigma.shape != (problem.n_states, int(np.prod(counts))):
        raise ValueError(f"sigma of shape {sigma.shape} does not match rules over {counts} AOHs")
    return counts


class SigmaTracker:
    """sigma_t rolled forward along the joint rules of one episode, in either variant.

    For the OH variant (Eq. 3.1.17) the rules, given over AOHs, must be deterministic; the tracker
    keeps, per agent, the AOH each observation history reaches under the agent's own actions so
    far, which turns the AOH rules into the actions after each OH.

    :param problem: the Dec-POMDP.
    :param variant: ``"aoh"`` (state, joint AOH) or ``"oh"`` (state, joint observation history).
    """

    def __init__(self, problem: DecPOMDP, variant: str = "aoh") -> None:
        if variant not in ("aoh", "oh"):
            raise ValueError(f"unknown statistic {variant!r}; choose 'aoh' or 'oh'")
        self.problem, self.variant = problem, variant
        self.sigma = initial_sigma(problem)
        self.oh_aoh = [np.zeros(1, dtype=np.int64) for _ in range(problem.n_agents)]

    def step(self, joint_rule: Sequence[np.ndarray]) -> np.ndarray:
        """Advance to t+1 under ``joint_rule`` (per agent ``[n_aoh_t, A]``); returns sigma_{t+1}."""
        problem = self.problem
        if self.variant == "aoh":
            self.sigma = update_sigma(problem, self.sigma, joint_rule)
            return self.sigma
        actions = []
        for i, rule in enumerate(joint_rule):
            rows = np.asarray(rule)[self.oh_aoh[i]]
            if not np.all(rows.max(axis=1) == 1.0):
                raise ValueError("the OH statistic needs deterministic (one-hot) decision rules")
            actions.append(rows.argmax(axis=1))
        self.sigma = update_sigma_oh(problem, self.sigma, actions)
        for i, (A, O) in enumerate(zip(problem.n_actions, problem.n_observations, strict=True)):
            base = self.oh_aoh[i] * (A * O) + actions[i] * O
            self.oh_aoh[i] = (base[:, None] + np.arange(O)[None, :]).ravel()
        return self.sigma
