"""The exact optimum of small Dec-POMDPs by enumeration plus an exact best response.

Agents 0..n-2 (the "group") enumerate every deterministic observation-history policy; the last
agent best-responds to each. With the group deterministic, the group's part of the statistic is
over its joint OH (Eq. 3.1.17) and only the responder's part is over AOHs, so the forward weights
are ``W_t[s, group_oh, aoh_last]`` with the responder's own rule replaced by ones (as in
:func:`sb3_sigma.core.policy.best_response`). All group policies are handled at once as arrays:
a policy is a digit string ``(c_0, ..., c_{h-1})`` where ``c_t`` chooses the group's actions
after all its OHs at t, the forward weights are computed once per prefix ``(c_0..c_{t-1})`` and
the responder's backward induction once per policy.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import EnumerationTooLarge
from .histories import format_oh, n_aoh, n_oh
from .policy import (
    aoh_rules_to_oh_policy,
    best_response,
    evaluate,
    oh_policy_to_joint_policy,
)
from .problem import DecPOMDP
from .statistic import transition_observation

DEFAULT_MAX_POLICIES = 200_000

#: Rough bound on the entries of the largest array one chunk of policies may create.
CHUNK_ENTRIES = 1 << 23

#: Policies whose values are within this (relative to max(1, |best|)) of the best are tied; the
#: first in enumeration order (lowest actions, earliest steps and agents first) wins.
VALUE_TIE_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Solution:
    """An optimal joint policy.

    :param value: its exact expected (discounted) return.
    :param oh_policies: per agent, per t, the int array ``[n_oh_t]`` of actions after each OH.
    :param joint_policy: the same policy over AOHs (see
        :func:`sb3_sigma.core.policy.oh_policy_to_joint_policy`).
    :param horizon: the horizon solved.
    :param n_policies: how many group policies were enumerated.
    """

    value: float
    oh_policies: list[list[np.ndarray]]
    joint_policy: list[list[np.ndarray]]
    horizon: int = 0
    n_policies: int = 0


def count_policies(problem: DecPOMDP, horizon: int, agents: Iterable[int] | None = None) -> int:
    """Number of deterministic OH policies of ``agents`` jointly: ``prod_i prod_t A_i^(O_i^t)``.

    :param agents: agent indices; ``None`` means the agents :func:`solve` enumerates (0..n-2).
    """
    if agents is None:
        agents = range(problem.n_agents - 1)
    exponent_of = {
        i: sum(n_oh(problem.n_observations[i], t) for t in range(horizon)) for i in agents
    }
    return math.prod(problem.n_actions[i] ** e for i, e in exponent_of.items())


def check_enumeration(problem: DecPOMDP, horizon: int, max_policies: int) -> int:
    """The number of policies :func:`solve` enumerates, :func:`count_policies`.

    :raises EnumerationTooLarge: agents 0..n-2 have more than ``max_policies`` deterministic
        OH policies together.
    """
    n_policies = count_policies(problem, horizon)
    if n_policies > max_policies:
        group = "agent 0" if problem.n_agents == 2 else f"agents 0..{problem.n_agents - 2}"
        raise EnumerationTooLarge(
            f"solving {problem.name} exactly at horizon {horizon} would enumerate "
            f"{n_policies:,} deterministic policies of {group}, more than the limit of "
            f"{max_policies:,} (max_policies)"
        )
    return n_policies


def solve(problem: DecPOMDP, horizon: int, max_policies: int = DEFAULT_MAX_POLICIES) -> Solution:
    """The exact optimal joint policy for ``horizon`` steps (ties: lowest actions first).

    :raises EnumerationTooLarge: before any work, when agents 0..n-2 have more than
        ``max_policies`` deterministic OH policies together.
    :raises ValueError: ``horizon < 1``.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    n_policies = check_enumeration(problem, horizon, max_policies)
    enumeration = _GroupEnumeration(problem, horizon)
    values = np.concatenate(
        [enumeration.values(lo, hi) for lo, hi in enumeration.chunks(CHUNK_ENTRIES)]
    )
    tol = VALUE_TIE_TOLERANCE * max(1.0, float(np.abs(values).max()))
    best = int(np.argmax(values >= values.max() - tol))
    oh_policies = enumeration.group_policies(best)

    # The responder's exact best response to the chosen group policy, as an OH policy.
    responder = problem.n_agents - 1
    A, O = problem.n_actions[responder], problem.n_observations[responder]
    placeholder = [np.zeros(n_oh(O, t), dtype=np.int64) for t in range(horizon)]
    group_joint = oh_policy_to_joint_policy(problem, oh_policies + [placeholder])
    response = best_response(problem, group_joint, responder)
    oh_policies.append(aoh_rules_to_oh_policy(response.rules, A, O))
    joint_policy = oh_policy_to_joint_policy(problem, oh_policies)
    value = evaluate(problem, joint_policy)
    if abs(value - values[best]) > 1e-6 * max(1.0, abs(value)):
        raise RuntimeError(f"internal error: enumerated {values[best]} but evaluated {value}")
    return Solution(value, oh_policies, joint_policy, horizon, n_policies)


def format_policy(
    problem: DecPOMDP, oh_policies: Sequence[Sequence[np.ndarray]], agent: int
) -> str:
    """Readable tree of one agent's deterministic OH policy, one line per OH, indented by t::

    t=0: listen
      t=1 after hear-left: listen
        t=2 after hear-left,hear-left: open-right
    """
    policy = oh_policies[agent]
    action_names = problem.action_names[agent]
    observation_names = problem.observation_names[agent]
    O = len(observation_names)
    lines: list[str] = []

    def visit(t: int, oh: int) -> None:
        action = action_names[int(policy[t][oh])]
        after = "" if t == 0 else " after " + format_oh(oh, observation_names, t)
        lines.append(f"{'  ' * t}t={t}{after}: {action}")
        if t + 1 < len(policy):
            for o in range(O):
                visit(t + 1, oh * O + o)

    visit(0, 0)
    return "\n".join(lines)


def _max_over_last_axis(values: np.ndarray) -> np.ndarray:
    """``values.max(axis=-1)`` for a short last axis, as elementwise maxima (much faster)."""
    best = values[..., 0].copy()
    for k in range(1, values.shape[-1]):
        np.maximum(best, values[..., k], out=best)
    return best


def _sum_over_last_axis(values: np.ndarray) -> np.ndarray:
    """``values.sum(axis=-1)`` for a short last axis, as elementwise additions (much faster)."""
    total = values[..., 0].copy()
    for k in range(1, values.shape[-1]):
        total += values[..., k]
    return total


class _GroupEnumeration:
    """All deterministic OH policies of agents 0..n-2, evaluated against the last agent's best
    response in vectorised chunks of consecutive policy indices."""

    def __init__(self, problem: DecPOMDP, horizon: int) -> None:
        self.problem = problem
        self.horizon = horizon
        n = problem.n_agents
        self.group = range(n - 1)
        self.A_last, self.O_last = problem.n_actions[-1], problem.n_observations[-1]
        S = problem.n_states
        GA = problem.n_joint_actions // self.A_last
        GO = problem.n_joint_observations // self.O_last
        # P[s, ga, a_l, s', go, o_l] and R[s, ga, a_l] for the group's and the responder's parts.
        P = transition_observation(problem).reshape(GA, self.A_last, S, S, GO, self.O_last)
        self.P = np.ascontiguousarray(P.transpose(2, 0, 1, 3, 4, 5))
        self.R = problem.R.reshape(S, GA, self.A_last)
        self.group_strides = [
            int(np.prod(problem.n_actions[i + 1 : n - 1], dtype=np.int64)) for i in self.group
        ]
        # Per step t: how many OHs each group agent has and how many choices c_t there are.
        self.oh_counts = [
            [n_oh(problem.n_observations[i], t) for i in self.group] for t in range(horizon)
        ]
        self.choices = [
            math.prod(problem.n_actions[i] ** k for i, k in zip(self.group, counts, strict=True))
            for counts in self.oh_counts
        ]
        # suffix[t] = number of policies sharing one prefix (c_0..c_{t-1}).
        self.suffix = [math.prod(self.choices[t:]) for t in range(horizon + 1)]
        self.n_policies = self.suffix[0]

    def chunks(self, max_entries: int) -> list[tuple[int, int]]:
        """Consecutive policy ranges small enough that no array exceeds ~``max_entries``; when
        possible a multiple of the last step's choices, so each chunk holds whole last-step
        subtrees (see :meth:`_rewards_of_all_choices`)."""
        size = self.n_policies
        while size > 1 and self._chunk_entries(size) > max_entries:
            size = (size + 1) // 2
        last = self.choices[-1]
        if size >= last:
            size -= size % last
        return [(lo, min(lo + size, self.n_policies)) for lo in range(0, self.n_policies, size)]

    def _chunk_entries(self, size: int) -> int:
        S, p = self.problem.n_states, self.problem
        biggest = size * n_aoh(self.A_last, self.O_last, self.horizon - 1) * self.A_last
        for t in range(self.horizon - 1):
            prefixes = size // self.suffix[t + 1] + 2
            group_ohs = math.prod(self.oh_counts[t])
            update = S * S * group_ohs * p.n_joint_observations * self.A_last
            biggest = max(biggest, prefixes * update * n_aoh(self.A_last, self.O_last, t))
        return biggest

    def values(self, lo: int, hi: int) -> np.ndarray:
        """Best-response value of the responder for every group policy in ``[lo, hi)``."""
        rewards, bases = self._forward(lo, hi)
        policies = np.arange(lo, hi, dtype=np.int64)
        future = None
        for t in range(self.horizon - 1, -1, -1):
            q_values = self._rewards_per_policy(rewards[t], bases[t], lo, hi, t)
            if future is not None:
                q_values = q_values + self.problem.discount * future
            best = _max_over_last_axis(q_values)  # [n_policies, n_aoh_t]
            if t > 0:
                best = best.reshape(len(policies), -1, self.A_last, self.O_last)
                future = _sum_over_last_axis(best)
        return best[:, 0]

    def _rewards_per_policy(
        self, rewards: np.ndarray, base: int, lo: int, hi: int, t: int
    ) -> np.ndarray:
        """``r_t`` of each policy in ``[lo, hi)`` from the rows of its prefixes ``(c_0..c_t)``,
        ``[hi - lo, n_aoh_t, A_last]`` (a broadcast view where the chunk is aligned)."""
        per_prefix = self.suffix[t + 1]
        first, last = lo // per_prefix - base, (hi - 1) // per_prefix - base
        rows = rewards[first : last + 1]
        if first == last:
            return np.broadcast_to(rows, (hi - lo,) + rows.shape[1:])
        if lo % per_prefix == 0 and hi % per_prefix == 0:
            shape = (len(rows), per_prefix) + rows.shape[1:]
            return np.broadcast_to(rows[:, None], shape).reshape((hi - lo,) + rows.shape[1:])
        policies = np.arange(lo, hi, dtype=np.int64)
        return rewards[policies // per_prefix - base]

    def _forward(self, lo: int, hi: int) -> tuple[list[np.ndarray], list[int]]:
        """Per t the immediate rewards ``r_t[prefix, aoh_last, a_last]`` for the prefixes
        ``(c_0..c_t)`` of policies in ``[lo, hi)``, and the first such prefix index."""
        S = self.problem.n_states
        weights = self.problem.b0.reshape(1, S, 1, 1).astype(np.float64)  # [prefix, s, goh, aoh]
        base = 0
        rewards, bases = [], []
        for t in range(self.horizon):
            next_lo, next_hi = lo // self.suffix[t + 1], (hi - 1) // self.suffix[t + 1] + 1
            prefixes = np.arange(next_lo, next_hi, dtype=np.int64)
            parents = prefixes // self.choices[t] - base
            if self._whole_parents(next_lo, next_hi, t):
                rewards.append(self._rewards_of_all_choices(weights[parents[0] : parents[-1] + 1]))
            else:
                group_action = self._group_actions(t, prefixes % self.choices[t])  # [q, goh]
                reward_table = self.R[:, group_action]  # [s, q, goh, a_last]
                rewards.append(
                    np.einsum("qshy,sqha->qya", weights[parents], reward_table, optimize=True)
                )
            bases.append(next_lo)
            if t + 1 < self.horizon:
                group_action = self._group_actions(t, prefixes % self.choices[t])
                weights = self._step(t, weights[parents], group_action)
                base = next_lo
        return rewards, bases

    def _whole_parents(self, lo: int, hi: int, t: int) -> bool:
        """Whether prefixes ``[lo, hi)`` at t+1 are all the choices of whole prefixes at t, with
        one group agent (then the rewards are an outer sum over the group's OHs)."""
        K = self.choices[t]
        return len(self.group) == 1 and lo % K == 0 and hi % K == 0

    def _rewards_of_all_choices(self, weights: np.ndarray) -> np.ndarray:
        """``r_t[(m, c), y, a] = sum_h Z[m, h, digit_h(c), y, a]`` for every choice c of the
        single group agent after each parent prefix m, with
        ``Z[m, h, a0, y, a] = sum_s W[m, s, h, y] R[s, a0, a]``, built as an outer sum over the
        digits (OH 0 most significant): about one addition per entry."""
        Z = np.einsum("mshy,sga->mhgya", weights, self.R, optimize=True)
        M, H, _, Y, A = Z.shape
        total = Z[:, 0]
        for h in range(1, H):  # a loop over the group agent's OHs; the arrays grow by A0 each
            total = (total[:, :, None] + Z[:, h][:, None, :]).reshape(M, -1, Y, A)
        return total.reshape(-1, Y, A)

    def _step(self, t: int, weights: np.ndarray, group_action: np.ndarray) -> np.ndarray:
        """Eq. 3.1.17 for the group with Eq. 3.1.15 (own rule = ones) for the responder."""
        q, S = weights.shape[0], self.problem.n_states
        transition = self.P[:, group_action]  # [s, q, goh, a_l, s', go, o_l]
        nxt = np.einsum("qshy,sqhatgv->qthgyav", weights, transition, optimize=True)
        # Group OH axes (oh_0..oh_{g-1}, o_0..o_{g-1}) -> (oh_0, o_0, oh_1, o_1, ...)
        g = len(self.group)
        group_obs = self.problem.n_observations[:-1]
        nxt = nxt.reshape((q, S) + tuple(self.oh_counts[t]) + group_obs + (-1,))
        order = [0, 1] + [axis for i in range(g) for axis in (2 + i, 2 + g + i)] + [2 + 2 * g]
        group_ohs = math.prod(self.oh_counts[t]) * math.prod(group_obs)
        return np.ascontiguousarray(nxt.transpose(order)).reshape(q, S, group_ohs, -1)

    def _choice_actions(self, t: int, choices: np.ndarray) -> list[np.ndarray]:
        """Per group agent the int array ``[q, n_oh_t]`` of actions a step choice ``c_t`` makes;
        the digits of ``c_t`` are (agent 0 OH 0, agent 0 OH 1, ..., agent 1 OH 0, ...), most
        significant first."""
        actions = []
        remaining = choices.copy()
        for i in reversed(self.group):
            A, k = self.problem.n_actions[i], self.oh_counts[t][i]
            weights = A ** np.arange(k - 1, -1, -1, dtype=np.int64)
            actions.append((remaining[:, None] // weights[None, :]) % A)
            remaining //= A**k
        return actions[::-1]

    def _group_actions(self, t: int, choices: np.ndarray) -> np.ndarray:
        """Group joint action after every group joint OH, int64 ``[q, n_group_oh_t]``."""
        g = len(self.group)
        ja = np.zeros((len(choices),) + (1,) * g, dtype=np.int64)
        for i, actions in enumerate(self._choice_actions(t, choices)):
            shape = [len(choices)] + [1] * g
            shape[1 + i] = actions.shape[1]
            ja = ja + self.group_strides[i] * actions.reshape(shape)
        return ja.reshape(len(choices), -1)

    def group_policies(self, policy: int) -> list[list[np.ndarray]]:
        """The OH policies (``[agent][t]``) of the group agents for policy index ``policy``."""
        policies: list[list[np.ndarray]] = [[] for _ in self.group]
        for t in range(self.horizon):
            choice = np.array([(policy // self.suffix[t + 1]) % self.choices[t]], dtype=np.int64)
            for i, actions in enumerate(self._choice_actions(t, choice)):
                policies[i].append(actions[0])
        return policies
