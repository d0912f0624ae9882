"""Decision rules, exact evaluation, exact best responses and equilibrium checks.

A joint policy is a list over t = 0..h-1 of joint decision rules; a joint decision rule is a
sequence over agents of stochastic rules ``[n_aoh_t^i, A^i]`` (see :mod:`sb3_sigma.core.statistic`).
A deterministic OH policy of one agent is a list over t of int arrays ``[n_oh_t]`` of actions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from string import ascii_letters

import numpy as np

from .histories import aoh_to_oh, n_aoh, oh_policy_aohs
from .problem import DecPOMDP
from .statistic import initial_sigma, update_sigma

#: Actions whose values are within this of the best count as tied; the lowest index wins.
TIE_TOLERANCE = 1e-12

JointRule = Sequence[np.ndarray]
JointPolicy = Sequence[JointRule]


@dataclass(frozen=True)
class BestResponse:
    """An exact best response of one agent.

    :param value: the expected return of the joint policy with the agent's rules replaced.
    :param rules: per t the action after each of the agent's AOHs, int64 ``[n_aoh_t]``.
    """

    value: float
    rules: list[np.ndarray]


def deterministic_rule(actions: np.ndarray, n_actions: int) -> np.ndarray:
    """One-hot rule ``[n_aoh, A]`` (float64) taking ``actions[aoh]`` after each AOH."""
    actions = np.asarray(actions, dtype=np.int64)
    rule = np.zeros((actions.size, n_actions))
    rule[np.arange(actions.size), actions] = 1.0
    return rule


def expected_reward(problem: DecPOMDP, sigma: np.ndarray, joint_rule: JointRule) -> float:
    """``R(sigma_t, delta_t) = sum_{s, theta} sigma_t(s, theta) sum_a R(s, a) delta_t(a | theta)``
    (Eq. 3.3.3, with Eq. 3.1.2 summed over joint AOHs)."""
    n = problem.n_agents
    s, histories, actions = _subscripts(n)
    operands = [sigma.reshape((problem.n_states,) + _counts(joint_rule))]
    operands += list(joint_rule)
    operands.append(problem.R.reshape((problem.n_states,) + problem.n_actions))
    terms = [s + "".join(histories)]
    terms += [histories[i] + actions[i] for i in range(n)]
    terms.append(s + "".join(actions))
    return float(np.einsum(",".join(terms) + "->", *operands, optimize="greedy"))


def evaluate(problem: DecPOMDP, joint_policy: JointPolicy) -> float:
    """Exact expected return ``sum_t gamma^t R(sigma_t, delta_t)`` of a joint policy."""
    sigma = initial_sigma(problem)
    value = 0.0
    for t, joint_rule in enumerate(joint_policy):
        value += problem.discount**t * expected_reward(problem, sigma, joint_rule)
        if t + 1 < len(joint_policy):
            sigma = update_sigma(problem, sigma, joint_rule)
    return value


def best_response(problem: DecPOMDP, joint_policy: JointPolicy, agent: int) -> BestResponse:
    """Exact best response of ``agent`` to the other agents' rules in ``joint_policy``.

    Forward: the statistic with the agent's own rule replaced by all ones gives
    ``W_t(s, theta^-i, theta^i) = P(s, theta^-i, o^i_{1..t} | a^i_{0..t-1})``, which does not
    depend on the agent's own policy. Backward over its AOHs:
    ``Q_t(theta^i, a) = r_t(theta^i, a) + gamma sum_o V_{t+1}(theta^i, a, o)`` with
    ``r_t(theta^i, a) = sum_{s, theta^-i} W_t sum_{a^-i} R(s, a, a^-i) delta^-i(a^-i | theta^-i)``
    and ``V_t = max_a Q_t``; the value is ``V_0(empty)``. Ties go to the lowest action.
    """
    if not joint_policy:
        raise ValueError("best_response needs a joint policy of at least one step")
    weights = _own_policy_free_weights(problem, joint_policy, agent)
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    horizon = len(joint_policy)
    rules: list[np.ndarray] = [np.empty(0, dtype=np.int64)] * horizon
    future = None
    for t in range(horizon - 1, -1, -1):
        q_values = _immediate_reward_of_own_actions(problem, weights[t], joint_policy[t], agent)
        if future is not None:
            q_values += problem.discount * future
        rules[t] = argmax_lowest(q_values)
        values = q_values[np.arange(len(q_values)), rules[t]]
        if t > 0:
            future = values.reshape(-1, A, O).sum(axis=2)
    return BestResponse(value=float(values[0]), rules=rules)


def deviation_gains(problem: DecPOMDP, joint_policy: JointPolicy) -> list[float]:
    """Per agent: best-response value minus the joint policy's value (>= 0 up to rounding)."""
    value = evaluate(problem, joint_policy)
    return [
        best_response(problem, joint_policy, agent).value - value
        for agent in range(problem.n_agents)
    ]


def is_equilibrium(problem: DecPOMDP, joint_policy: JointPolicy, tol: float = 1e-9) -> bool:
    """Whether no agent gains more than ``tol`` by deviating alone (a Nash equilibrium)."""
    return max(deviation_gains(problem, joint_policy)) <= tol


def oh_policy_to_joint_policy(
    problem: DecPOMDP, oh_policies: Sequence[Sequence[np.ndarray]]
) -> list[list[np.ndarray]]:
    """Joint policy over AOHs from deterministic OH policies (``oh_policies[agent][t]``).

    Every AOH takes the action of its observation history, so AOHs inconsistent with the
    agent's own past actions get the action of the OH they share their observations with.
    """
    horizon = len(oh_policies[0])
    return [
        [
            deterministic_rule(np.asarray(oh_policies[i][t])[aoh_to_oh(A, O, t)], A)
            for i, (A, O) in enumerate(zip(problem.n_actions, problem.n_observations, strict=True))
        ]
        for t in range(horizon)
    ]


def aoh_rules_to_oh_policy(rules: Sequence[np.ndarray], A: int, O: int) -> list[np.ndarray]:
    """The deterministic OH policy that follows deterministic AOH rules (``rules[t][aoh]``) along
    the agent's own actions: after each OH it takes the action of the AOH it actually reached."""
    oh_policy: list[np.ndarray] = []
    for t, actions in enumerate(rules):
        oh_policy.append(np.asarray(actions, dtype=np.int64)[oh_policy_aohs(oh_policy, A, O, t)])
    return oh_policy


def constant_policy(
    problem: DecPOMDP, action_sequence: Sequence[int | Sequence[int]]
) -> list[list[np.ndarray]]:
    """Joint policy taking, at step t, ``action_sequence[t]`` whatever was observed.

    :param action_sequence: per t a tuple of individual actions, or one action index that every
        agent takes.
    """
    policy = []
    for t, actions in enumerate(action_sequence):
        if isinstance(actions, int | np.integer):
            actions = (int(actions),) * problem.n_agents
        if len(actions) != problem.n_agents:
            raise ValueError(f"step {t}: {len(actions)} actions for {problem.n_agents} agents")
        policy.append(
            [
                deterministic_rule(np.full(n_aoh(A, O, t), a), A)
                for a, A, O in zip(actions, problem.n_actions, problem.n_observations, strict=True)
            ]
        )
    return policy


def with_agent_rules(
    problem: DecPOMDP, joint_policy: JointPolicy, agent: int, rules: Sequence[np.ndarray]
) -> list[list[np.ndarray]]:
    """``joint_policy`` with ``agent``'s rules replaced by deterministic ones (``rules[t][aoh]``,
    e.g. :attr:`BestResponse.rules`)."""
    A = problem.n_actions[agent]
    new_policy = []
    for joint_rule, actions in zip(joint_policy, rules, strict=True):
        joint_rule = list(joint_rule)
        joint_rule[agent] = deterministic_rule(actions, A)
        new_policy.append(joint_rule)
    return new_policy


def argmax_lowest(values: np.ndarray, tol: float = TIE_TOLERANCE) -> np.ndarray:
    """Per row the lowest column index whose value is within ``tol`` of the row's maximum."""
    best = values.max(axis=-1, keepdims=True)
    return np.argmax(values >= best - tol, axis=-1)


def _own_policy_free_weights(
    problem: DecPOMDP, joint_policy: JointPolicy, agent: int
) -> list[np.ndarray]:
    """``W_0..W_{h-1}``: sigma with ``agent``'s rules replaced by all ones."""
    weights = [initial_sigma(problem)]
    for joint_rule in joint_policy[:-1]:
        joint_rule = list(joint_rule)
        joint_rule[agent] = np.ones_like(joint_rule[agent], dtype=np.float64)
        weights.append(update_sigma(problem, weights[-1], joint_rule))
    return weights


def _immediate_reward_of_own_actions(
    problem: DecPOMDP, weight: np.ndarray, joint_rule: JointRule, agent: int
) -> np.ndarray:
    """``r_t(theta^i, a^i)``, float64 ``[n_aoh_t^i, A^i]`` (see :func:`best_response`)."""
    n = problem.n_agents
    s, histories, actions = _subscripts(n)
    operands = [weight.reshape((problem.n_states,) + _counts(joint_rule))]
    terms = [s + "".join(histories)]
    for j in range(n):
        if j != agent:
            operands.append(joint_rule[j])
            terms.append(histories[j] + actions[j])
    operands.append(problem.R.reshape((problem.n_states,) + problem.n_actions))
    terms.append(s + "".join(actions))
    output = histories[agent] + actions[agent]
    return np.einsum(",".join(terms) + "->" + output, *operands, optimize="greedy")


def _counts(joint_rule: JointRule) -> tuple[int, ...]:
    return tuple(rule.shape[0] for rule in joint_rule)


def _subscripts(n_agents: int) -> tuple[str, list[str], list[str]]:
    """einsum letters: one for the state, then per agent one for its history and its action."""
    if 2 * n_agents + 1 > len(ascii_letters):
        raise ValueError(f"too many agents for einsum subscripts: {n_agents}")
    letters = ascii_letters[: 2 * n_agents + 1]
    return letters[0], list(letters[1 : n_agents + 1]), list(letters[n_agents + 1 :])
