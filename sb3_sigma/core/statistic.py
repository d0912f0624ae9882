"""The plan-time sufficient statistic sigma_t and its update (thesis section 3.1).

Two variants:

* general (stochastic) policies: ``sigma[s, joint_aoh]`` (Def. 3.1.2, Eq. 3.1.14, 3.1.15), a float64
  array ``[S, n_joint_aoh_t]``; joint AOH indices as in :mod:`sb3_sigma.core.histories`;
* deterministic policies: ``sigma_oh[s, joint_oh]`` (Def. 3.1.3, Eq. 3.1.17), ``[S, n_joint_oh_t]``.

A decision rule of agent i at t is ``[n_aoh_t^i, A^i]`` (rows are distributions over actions); a
joint decision rule is a sequence of them, one per agent. The timestep is implied by the shapes.
Every update is a handful of array operations; nothing loops over histories.

The ``*_batch`` functions and :class:`BatchedSigmaTracker` advance K independent seeds in lockstep:
every array gains a leading seed axis (``sigma [K, S, n_joint_h_t]``, rules ``[K, n_aoh_t^i, A^i]``)
and seed k's result is that of the single-seed function on seed k's arrays: bitwise for the AOH
variant (the seed axis is a batch axis of the same matmuls), for the OH variant wherever BLAS
computes a row of a matrix product independently of the other rows (OpenBLAS does).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence

import numpy as np

from .problem import DecPOMDP
from .rewards import agent_expected_rewards

#: Largest block-diagonal transition (entries) :func:`update_sigma` builds for its fast path.
BLOCK_TRANSITION_LIMIT = 1 << 22

#: Entries of sigma_{t+1} (512 KiB) that :func:`update_sigma_batch` computes in one array
#: operation: more seeds than fit are split into chunks of this size, since beyond it the update
#: is bound by memory traffic (fresh pages, cache misses) rather than per-call overhead. Measured
#: on Dec-Tiger, t = 1 -> 2, K = 50: 0.37 ms in chunks of 11 seeds, 0.9 ms in one pass.
SEED_CHUNK_ENTRIES = 1 << 16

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
    return _update_sigma_seeds(problem, sigma[None], [rule[None] for rule in joint_rule], counts)[0]


def update_sigma_batch(
    problem: DecPOMDP, sigmas: np.ndarray, joint_rules: Sequence[np.ndarray]
) -> np.ndarray:
    """Eq. 3.1.15 for K independent seeds at once: seed k's ``sigma_{t+1}`` is bitwise
    ``update_sigma(problem, sigmas[k], [rules[k] for rules in joint_rules])``.

    One array operation for all seeds (the seed axis is a batch axis of the same matmuls as
    :func:`update_sigma`'s), in chunks of :data:`SEED_CHUNK_ENTRIES` entries when the result is
    large.

    :param problem: the Dec-POMDP.
    :param sigmas: float64 ``[K, S, n_joint_aoh_t]``, one sigma_t per seed.
    :param joint_rules: per agent ``[K, n_aoh_t^i, A^i]``, each seed's rule of that agent.
    :return: float64 ``[K, S, n_joint_aoh_{t+1}]``.
    """
    counts = _rule_counts_batch(problem, sigmas, joint_rules)
    n_seeds = sigmas.shape[0]
    per_seed = sigmas[0].size * _step_radix(problem) if n_seeds > 1 else 0
    chunk = max(1, SEED_CHUNK_ENTRIES // per_seed) if per_seed else 1
    if chunk >= n_seeds:
        return _update_sigma_seeds(problem, sigmas, joint_rules, counts)
    out = np.empty((n_seeds, problem.n_states, per_seed // problem.n_states))
    for start in range(0, n_seeds, chunk):
        seeds = slice(start, start + chunk)
        rules = [rule[seeds] for rule in joint_rules]
        _update_sigma_seeds(problem, sigmas[seeds], rules, counts, out[seeds])
    return out


def _step_radix(problem: DecPOMDP) -> int:
    """How many joint histories at t+1 extend one at t: ``JA * JO``."""
    return math.prod(problem.n_actions) * math.prod(problem.n_observations)


def _update_sigma_seeds(
    problem: DecPOMDP,
    sigmas: np.ndarray,
    joint_rules: Sequence[np.ndarray],
    counts: tuple[int, ...],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`update_sigma` with a leading seed axis (checked arrays); into ``out`` if given."""
    block = _last_agent_block_transition(problem)
    if block is None:
        return _update_seeds_over_joint_actions(problem, sigmas, joint_rules, counts, out)
    return _update_seeds_block_last_agent(problem, sigmas, joint_rules, counts, block, out)


def _update_seeds_block_last_agent(
    problem: DecPOMDP,
    sigmas: np.ndarray,
    joint_rules: Sequence[np.ndarray],
    counts: tuple[int, ...],
    block: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 3.1.15 as one matmul batched over the seed and the joint action of agents 0..n-2, the
    last agent's action kept in the contracted axis by a block-diagonal transition (this leaves the
    final transpose contiguous runs of ``A * O`` entries, twice as fast as batching over all of
    JA). Seeds only add a batch axis, so each gets the very products of a lone seed."""
    S, n, K = problem.n_states, problem.n_agents, sigmas.shape[0]
    A_last = problem.n_actions[-1]
    # X[k, a_0..a_{n-2}, h_0..h_{n-1}, s, a_{n-1}] = prod_i delta_k^i(a_i | h_i) * sigma_k(s, h):
    # the joint rule enters by broadcasting the individual rules, never as a dense
    # [n_joint_aoh, JA] matrix; C order keeps the matmul's operand a plain reshape.
    weighted = sigmas.transpose(0, 2, 1).reshape((K,) + (1,) * (n - 1) + counts + (S, 1))
    for i, rule in enumerate(joint_rules[:-1]):
        shape = [K] + [1] * (2 * n + 1)
        shape[1 + i], shape[n + i] = rule.shape[2], rule.shape[1]
        weighted = np.multiply(weighted, rule.transpose(0, 2, 1).reshape(shape), order="C")
    last_shape = [K] + [1] * (2 * n + 1)
    last_shape[2 * n - 1], last_shape[2 * n + 1] = counts[-1], A_last
    weighted = np.multiply(weighted, joint_rules[-1].reshape(last_shape), order="C")
    H = math.prod(counts)
    nxt = np.matmul(weighted.reshape(K, block.shape[0], H, S * A_last), block)
    # (k, a_0..a_{n-2}, h_0..h_{n-1}, s', o_0..o_{n-2}, a_{n-1}, o_{n-1})
    #   -> (k, s', h_0, a_0, o_0, ..., h_{n-1}, a_{n-1}, o_{n-1})
    nxt = nxt.reshape(
        (K,) + problem.n_actions[:-1] + counts + (S,) + problem.n_observations[:-1] + (A_last, -1)
    )
    order = [0, 2 * n]
    order += [axis for i in range(n - 1) for axis in (n + i, 1 + i, 2 * n + 1 + i)]
    order += [2 * n - 1, 3 * n, 3 * n + 1]
    return _contiguous_into(nxt.transpose(order), out)


def _update_batched_over_joint_actions(
    problem: DecPOMDP, sigma: np.ndarray, joint_rule: Sequence[np.ndarray], counts: tuple[int, ...]
) -> np.ndarray:
    """Eq. 3.1.15 as one matmul batched over joint actions (used when the block-diagonal
    transition of :func:`_update_seeds_block_last_agent` would be too large)."""
    seed_rules = [rule[None] for rule in joint_rule]
    return _update_seeds_over_joint_actions(problem, sigma[None], seed_rules, counts)[0]


def _update_seeds_over_joint_actions(
    problem: DecPOMDP,
    sigmas: np.ndarray,
    joint_rules: Sequence[np.ndarray],
    counts: tuple[int, ...],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`_update_batched_over_joint_actions` with a leading seed axis (a matmul batch axis)."""
    S, n, K = problem.n_states, problem.n_agents, sigmas.shape[0]
    # X[k, a_0..a_{n-1}, h_0..h_{n-1}, s] = prod_i delta_k^i(a_i | h_i) * sigma_k(s, h)
    weighted = sigmas.transpose(0, 2, 1).reshape((K,) + (1,) * n + counts + (S,))
    for i, rule in enumerate(joint_rules):
        shape = [K] + [1] * (2 * n + 1)
        shape[1 + i], shape[n + 1 + i] = rule.shape[2], rule.shape[1]
        weighted = np.multiply(weighted, rule.transpose(0, 2, 1).reshape(shape), order="C")
    JA, H = problem.n_joint_actions, math.prod(counts)
    # Sum over s, batched over seeds and joint actions:
    # [K, JA, H, S] @ [JA, S, S'*JO] -> [K, JA, H, S'*JO].
    nxt = np.matmul(weighted.reshape(K, JA, H, S), transition_observation(problem))
    # (k, a_0..a_{n-1}, h_0..h_{n-1}, s', o_0..o_{n-1}) -> (k, s', h_0, a_0, o_0, h_1, ...)
    nxt = nxt.reshape((K,) + problem.n_actions + counts + (S,) + problem.n_observations)
    order = [0, 2 * n + 1]
    order += [axis for i in range(n) for axis in (n + 1 + i, 1 + i, 2 * n + 2 + i)]
    return _contiguous_into(nxt.transpose(order), out)


def _contiguous_into(view: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """Copy a transposed ``[K, S, ...]`` view into ``out`` (C-contiguous ``[K, S, n]``, allocated
    when ``None``) and return ``out``."""
    if out is None:
        return np.ascontiguousarray(view).reshape(view.shape[0], view.shape[1], -1)
    np.copyto(out.reshape(view.shape), view)
    return out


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
    if len(counts) != n or sigma_oh.shape != (S, math.prod(counts)):
        raise ValueError(
            f"sigma_oh of shape {sigma_oh.shape} does not match joint actions over {counts} OHs"
        )
    ja = joint_action_of_histories(problem, joint_actions)
    return _update_oh_seeds(problem, sigma_oh[None], ja[None], counts)[0]


def update_sigma_oh_batch(
    problem: DecPOMDP, sigmas_oh: np.ndarray, joint_actions: Sequence[np.ndarray]
) -> np.ndarray:
    """Eq. 3.1.17 for K independent seeds at once: seed k's result is
    ``update_sigma_oh(problem, sigmas_oh[k], [actions[k] for actions in joint_actions])``: one
    matmul per joint action over the rows of all seeds (bitwise the lone seeds' numbers where BLAS
    gives a row of a matrix product independently of the other rows, as OpenBLAS does; otherwise
    to float64 rounding).

    :param problem: the Dec-POMDP.
    :param sigmas_oh: float64 ``[K, S, n_joint_oh_t]``.
    :param joint_actions: per agent an int array ``[K, n_oh_t^i]``, each seed's action after each
        OH.
    :return: float64 ``[K, S, n_joint_oh_{t+1}]``.
    """
    S, n = problem.n_states, problem.n_agents
    joint_actions = [np.asarray(actions, dtype=np.int64) for actions in joint_actions]
    K = sigmas_oh.shape[0] if sigmas_oh.ndim == 3 else -1
    counts = tuple(actions.shape[-1] for actions in joint_actions)
    shapes_ok = all(actions.shape == (K, actions.shape[-1]) for actions in joint_actions)
    if len(counts) != n or not shapes_ok or sigmas_oh.shape != (K, S, math.prod(counts)):
        raise ValueError(
            f"sigmas_oh of shape {sigmas_oh.shape} does not match joint actions of shapes "
            f"{[actions.shape for actions in joint_actions]} (expected [K, S, n_joint_oh] and "
            f"per agent [K, n_oh])"
        )
    ja = _joint_action_of_histories_seeds(problem, joint_actions)
    return _update_oh_seeds(problem, sigmas_oh, ja, counts)


def _update_oh_seeds(
    problem: DecPOMDP, sigmas_oh: np.ndarray, ja: np.ndarray, counts: tuple[int, ...]
) -> np.ndarray:
    """Eq. 3.1.17 for ``[K, S, H]`` sigmas and the joint action after each joint OH, ``[K, H]``."""
    S, n, K = problem.n_states, problem.n_agents, sigmas_oh.shape[0]
    P = transition_observation(problem)
    H = ja.shape[1]
    ja = ja.reshape(-1)  # rows (k, h), seed-major
    columns = sigmas_oh.transpose(1, 0, 2).reshape(S, -1)  # [S, K * H]; a view when K = 1
    nxt = np.empty((ja.size, P.shape[2]))
    for action in np.unique(ja):  # a loop over joint actions, not over histories or seeds
        rows = ja == action
        if K > 1:
            # numpy multiplies a lone row as a vector (BLAS gemv), which sums in another order
            # than a product of several rows (gemm): the rows that are their seed's only one with
            # this action are multiplied as vectors, one seed each, as a lone seed would be.
            lone = rows & np.repeat(rows.reshape(K, H).sum(axis=1) == 1, H)
            if lone.any():
                vectors = np.ascontiguousarray(columns[:, lone].T)[:, None, :]
                nxt[lone] = np.matmul(vectors, P[action])[:, 0]
                rows &= ~lone
                if not rows.any():
                    continue
        nxt[rows] = columns[:, rows].T @ P[action]
    # Axes (k, h_0..h_{n-1}, s', o_0..o_{n-1}) -> (k, s', h_0, o_0, h_1, o_1, ...)
    nxt = nxt.reshape((K,) + counts + (S,) + problem.n_observations)
    order = [0, n + 1] + [axis for i in range(n) for axis in (1 + i, n + 2 + i)]
    return np.ascontiguousarray(nxt.transpose(order)).reshape(K, S, -1)


def joint_action_of_histories(problem: DecPOMDP, joint_actions: Sequence[np.ndarray]) -> np.ndarray:
    """Joint action index taken after every joint history, int64 ``[n_joint_histories]``.

    :param joint_actions: per agent an int array over its histories.
    """
    seed_actions = [np.asarray(actions, dtype=np.int64).reshape(1, -1) for actions in joint_actions]
    return _joint_action_of_histories_seeds(problem, seed_actions)[0]


def _joint_action_of_histories_seeds(
    problem: DecPOMDP, joint_actions: Sequence[np.ndarray]
) -> np.ndarray:
    """:func:`joint_action_of_histories` per seed: per agent int64 ``[K, n_h^i]`` -> ``[K, H]``."""
    n = problem.n_agents
    K = joint_actions[0].shape[0]
    strides = np.ravel_multi_index(np.eye(n, dtype=np.int64), problem.n_actions)
    ja = np.zeros((K,) + (1,) * n, dtype=np.int64)
    for i, actions in enumerate(joint_actions):
        shape = [K] + [1] * n
        shape[1 + i] = actions.shape[1]
        ja = ja + strides[i] * actions.reshape(shape)
    return ja.reshape(K, -1)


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
    if sigma.shape != (problem.n_states, math.prod(counts)):
        raise ValueError(f"sigma of shape {sigma.shape} does not match rules over {counts} AOHs")
    return counts


def _rule_counts_batch(
    problem: DecPOMDP, sigmas: np.ndarray, joint_rules: Sequence[np.ndarray]
) -> tuple[int, ...]:
    """:func:`_rule_counts` for ``[K, S, H]`` sigmas and per agent ``[K, n_aoh, A]`` rules."""
    if sigmas.ndim != 3 or sigmas.shape[0] < 1:
        raise ValueError(f"sigmas of shape {sigmas.shape}: expected [K >= 1, S, n_joint_aoh]")
    K = sigmas.shape[0]
    firsts = []
    for i, rules in enumerate(joint_rules):
        if rules.ndim != 3 or rules.shape[0] != K:
            raise ValueError(
                f"rules of agent {i} have shape {rules.shape}, expected [{K}, n_aoh, A] "
                f"(one rule per seed)"
            )
        firsts.append(rules[0])
    return _rule_counts(problem, sigmas[0], firsts)


class SigmaTracker:
    """sigma_t rolled forward along the joint rules of one episode, in either variant.

    For the OH variant (Eq. 3.1.17) the rules, given over AOHs, must be deterministic; the tracker
    keeps, per agent, the AOH each observation history reaches under the agent's own actions so
    far, which turns the AOH rules into the actions after each OH.

    :param problem: the Dec-POMDP.
    :param variant: ``"aoh"`` (state, joint AOH) or ``"oh"`` (state, joint observation history).
    """

    def __init__(self, problem: DecPOMDP, variant: str = "aoh") -> None:
        _check_variant(variant)
        self.problem, self.variant = problem, variant
        self.sigma = initial_sigma(problem)
        self.oh_aoh = [np.zeros(1, dtype=np.int64) for _ in range(problem.n_agents)]

    def step(self, joint_rule: Sequence[np.ndarray]) -> np.ndarray:
        """Advance to t+1 under ``joint_rule`` (per agent ``[n_aoh_t, A]``); returns sigma_{t+1}."""
        problem = self.problem
        if self.variant == "aoh":
            self.sigma = update_sigma(problem, self.sigma, joint_rule)
            return self.sigma
        rows = [np.asarray(rule)[aohs] for rule, aohs in zip(joint_rule, self.oh_aoh, strict=True)]
        actions = _deterministic_actions(rows)
        self.sigma = update_sigma_oh(problem, self.sigma, actions)
        self.oh_aoh[:] = _extend_oh_aohs(problem, self.oh_aoh, actions)
        return self.sigma


class BatchedSigmaTracker:
    """:class:`SigmaTracker` for K independent seeds in lockstep: seed k's ``sigma`` (and
    ``oh_aoh``) is what a :class:`SigmaTracker` given seed k's rules would hold (the AOH variant
    bitwise, by :func:`update_sigma_batch`; the OH variant by :func:`update_sigma_oh_batch`).

    :param problem: the Dec-POMDP.
    :param n_seeds: K, the number of seeds.
    :param variant: ``"aoh"`` (state, joint AOH) or ``"oh"`` (state, joint observation history).
    :ivar sigma: float64 ``[K, S, n_joint_h_t]``, sigma_t of every seed.
    :ivar oh_aoh: per agent int64 ``[K, n_oh_t]``, the AOH each OH reached (OH variant).
    """

    def __init__(self, problem: DecPOMDP, n_seeds: int, variant: str = "aoh") -> None:
        _check_variant(variant)
        if n_seeds < 1:
            raise ValueError(f"a batch needs at least one seed, got {n_seeds}")
        self.problem, self.variant, self.n_seeds = problem, variant, n_seeds
        self.sigma = np.repeat(initial_sigma(problem)[None], n_seeds, axis=0)
        self.oh_aoh = [np.zeros((n_seeds, 1), dtype=np.int64) for _ in range(problem.n_agents)]
        self._seeds = np.arange(n_seeds)[:, None]

    def step(self, joint_rules: Sequence[np.ndarray]) -> np.ndarray:
        """Advance every seed to t+1 under its rules (per agent ``[K, n_aoh_t, A]``); returns
        sigma_{t+1}, ``[K, S, n_joint_h_{t+1}]``."""
        problem = self.problem
        if self.variant == "aoh":
            self.sigma = update_sigma_batch(problem, self.sigma, joint_rules)
            return self.sigma
        actions = _deterministic_actions(self._oh_rows(joint_rules))
        self.sigma = update_sigma_oh_batch(problem, self.sigma, actions)
        self.oh_aoh[:] = _extend_oh_aohs(problem, self.oh_aoh, actions)
        return self.sigma

    def agent_rewards(self, joint_rules: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Each agent's expected reward at t after each of its AOHs and actions, under sigma_t
        and ``joint_rules`` (per agent ``[K, n_aoh_t, A]``), by
        :func:`~sb3_sigma.core.rewards.agent_expected_rewards`: per agent float64
        ``[K, n_aoh_t, A]`` (0 after an AOH of probability 0)."""
        if self.variant == "aoh":
            return agent_expected_rewards(self.problem, self.sigma, joint_rules)
        tables = agent_expected_rewards(self.problem, self.sigma, self._oh_rows(joint_rules))
        by_aoh = []
        for rules, aohs, table in zip(joint_rules, self.oh_aoh, tables, strict=True):
            full = np.zeros(np.shape(rules))
            full[self._seeds, aohs] = table
            by_aoh.append(full)
        return by_aoh

    def _oh_rows(self, joint_rules: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Per agent the rule rows of the AOH each OH reached, ``[K, n_oh_t, A]``."""
        return [
            np.asarray(rules)[self._seeds, aohs]
            for rules, aohs in zip(joint_rules, self.oh_aoh, strict=True)
        ]


def _check_variant(variant: str) -> None:
    if variant not in ("aoh", "oh"):
        raise ValueError(f"unknown statistic {variant!r}; choose 'aoh' or 'oh'")


def _deterministic_actions(rows: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Per agent the action of each one-hot row (``[..., n_oh, A]`` -> ``[..., n_oh]``).

    :raises ValueError: a row is not one-hot.
    """
    actions = []
    for agent_rows in rows:
        if not np.all(agent_rows.max(axis=-1) == 1.0):
            raise ValueError("the OH statistic needs deterministic (one-hot) decision rules")
        actions.append(agent_rows.argmax(axis=-1))
    return actions


def _extend_oh_aohs(
    problem: DecPOMDP, oh_aoh: Sequence[np.ndarray], actions: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """The AOH reached after each OH at t+1 (``[..., n_oh_{t+1}]``) from that at t and the actions
    taken after it (each ``[..., n_oh_t]``): OH ``oh`` then ``o`` reaches AOH ``(aoh, a, o)``."""
    extended = []
    sizes = zip(problem.n_actions, problem.n_observations, strict=True)
    for aohs, acts, (A, O) in zip(oh_aoh, actions, sizes, strict=True):
        base = aohs * (A * O) + acts * O
        extended.append((base[..., None] + np.arange(O)).reshape(base.shape[:-1] + (-1,)))
    return extended
