"""Decision rules, exact evaluation, exact best responses and equilibrium checks.

A joint policy is a list over t = 0..h-1 of joint decision rules; a joint decision rule is a
sequence over agents of stochastic rules ``[n_aoh_t^i, A^i]`` (see :mod:`sb3_sigma.core.statistic`).
A deterministic OH policy of one agent is a list over t of int arrays ``[n_oh_t]`` of actions.

The ``*_batch`` functions take K joint policies stacked over seeds (:func:`stack_joint_policies`:
``[t][i]`` is ``[K, n_aoh_t^i, A^i]``) and give, per seed, what the single-seed function gives for
that seed's policy; their exact values agree to float64 rounding (batched matmuls sum in another
order than the single-seed einsums). K = 1 runs the single-seed function itself: the lone seed's
very numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from string import ascii_letters

import numpy as np

from .histories import aoh_to_oh, n_aoh, oh_policy_aohs
from .problem import DecPOMDP
from .rewards import weighted_rewards
from .statistic import initial_sigma, update_sigma, update_sigma_batch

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
    """One-hot rule ``[..., n_aoh, A]`` (float64) taking ``actions[..., aoh]`` after each AOH
    (``[n_aoh]`` actions give one rule, ``[K, n_aoh]`` the rules of K seeds)."""
    actions = np.asarray(actions, dtype=np.int64)
    rule = np.zeros((*actions.shape, n_actions))
    np.put_along_axis(rule, actions[..., None], 1.0, axis=-1)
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


def expected_reward_batch(
    problem: DecPOMDP, sigmas: np.ndarray, joint_rules: JointRule
) -> np.ndarray:
    """:func:`expected_reward` of K seeds at once (Eq. 3.3.3), by matmuls batched over the seeds.

    :param sigmas: ``[K, S, n_joint_aoh_t]``.
    :param joint_rules: per agent ``[K, n_aoh_t^i, A^i]``.
    :return: float64 ``[K]``.
    """
    if any(rules.shape[0] != sigmas.shape[0] for rules in joint_rules):
        raise ValueError(
            f"rules of shapes {[rules.shape for rules in joint_rules]} for sigmas of shape "
            f"{sigmas.shape}: every rule needs one row block per seed"
        )
    return weighted_rewards(problem, sigmas, joint_rules)


def evaluate(problem: DecPOMDP, joint_policy: JointPolicy) -> float:
    """Exact expected return ``sum_t gamma^t R(sigma_t, delta_t)`` of a joint policy."""
    sigma = initial_sigma(problem)
    value = 0.0
    for t, joint_rule in enumerate(joint_policy):
        value += problem.discount**t * expected_reward(problem, sigma, joint_rule)
        if t + 1 < len(joint_policy):
            sigma = update_sigma(problem, sigma, joint_rule)
    return value


def evaluate_batch(problem: DecPOMDP, joint_policies: JointPolicy) -> np.ndarray:
    """:func:`evaluate` of K joint policies at once: ``sum_t gamma^t R(sigma_t, delta_t)`` per
    seed (Eq. 3.3.3), sigma rolled forward for all seeds by
    :func:`~sb3_sigma.core.statistic.update_sigma_batch` (Eq. 3.1.15).

    :param joint_policies: a list over t of per-agent rules stacked over seeds,
        ``[K, n_aoh_t^i, A^i]`` (see :func:`stack_joint_policies`).
    :return: float64 ``[K]``, each seed's exact value.
    """
    lone = _lone_policy(joint_policies)
    if lone is not None:
        return np.array([evaluate(problem, lone)])
    sigmas = _initial_sigmas(problem, joint_policies)
    values = np.zeros(sigmas.shape[0])
    for t, joint_rules in enumerate(joint_policies):
        values += problem.discount**t * expected_reward_batch(problem, sigmas, joint_rules)
        if t + 1 < len(joint_policies):
            sigmas = update_sigma_batch(problem, sigmas, joint_rules)
    return values


def stack_joint_policies(joint_policies: Sequence[JointPolicy]) -> list[list[np.ndarray]]:
    """K joint policies of one horizon as one stacked over seeds: ``[t][i]`` is
    ``np.stack([policy[t][i] for policy in joint_policies])``, ``[K, n_aoh_t^i, A^i]``."""
    if not joint_policies:
        raise ValueError("stack_joint_policies needs at least one joint policy")
    return [
        [np.stack(rules) for rules in zip(*joint_rules, strict=True)]
        for joint_rules in zip(*joint_policies, strict=True)
    ]


def best_response(problem: DecPOMDP, joint_policy: JointPolicy, agent: int) -> BestResponse:
    """Exact best response of ``agent`` to the other agents' rules in ``joint_policy``.

    Forward: the statistic with the agent's own rule replaced by all ones gives
    ``W_t(s, theta^-i, theta^i) = P(s, theta^-i, o^i_{1..t} | a^i_{0..t-1})``, which does not
    depend on the agent's own policy. Backward over its AOHs:
    ``Q_t(theta^i, a) = r_t(theta^i, a) + gamma sum_o V_{t+1}(theta^i, a, o)`` with
    ``r_t(theta^i, a) = sum_{s, theta^-i} W_t sum_{a^-i} R(s, a, a^-i) delta^-i(a^-i | theta^-i)``
    and ``V_t = max_a Q_t``; the value is ``V_0(empty)``. Ties go to the lowest action.
    """
    values, rules = _backward_induction(problem, joint_policy, agent, batched=False)
    return BestResponse(value=float(values[0]), rules=rules)


def best_response_batch(
    problem: DecPOMDP, joint_policies: JointPolicy, agent: int
) -> list[BestResponse]:
    """:func:`best_response` of ``agent`` for K seeds at once (the same backward induction, every
    array with a leading seed axis).

    :param joint_policies: stacked over seeds (see :func:`evaluate_batch`).
    :return: per seed its :class:`BestResponse`.
    """
    values, rules = _backward_induction(problem, joint_policies, agent, batched=True)
    return [
        BestResponse(value=float(values[k, 0]), rules=[actions[k] for actions in rules])
        for k in range(values.shape[0])
    ]


def _backward_induction(
    problem: DecPOMDP, joint_policy: JointPolicy, agent: int, batched: bool
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The backward pass of :func:`best_response`: ``V_0`` (``[1]``, or ``[K, 1]`` when
    ``batched``) and per t the best action after each AOH (``[n_aoh_t]`` or ``[K, n_aoh_t]``)."""
    if not joint_policy:
        raise ValueError("best_response needs a joint policy of at least one step")
    lone = _lone_policy(joint_policy) if batched else None
    if lone is not None:
        values, rules = _backward_induction(problem, lone, agent, batched=False)
        return values[None], [actions[None] for actions in rules]
    weights = _own_policy_free_weights(problem, joint_policy, agent, batched)
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    horizon = len(joint_policy)
    rules: list[np.ndarray] = [np.empty(0, dtype=np.int64)] * horizon
    future = None
    for t in range(horizon - 1, -1, -1):
        q_values = _immediate_reward_of_own_actions(
            problem, weights[t], joint_policy[t], agent, batched
        )
        if future is not None:
            q_values += problem.discount * future
        rules[t] = argmax_lowest(q_values)
        values = np.take_along_axis(q_values, rules[t][..., None], axis=-1)[..., 0]
        if t > 0:
            future = values.reshape(values.shape[:-1] + (-1, A, O)).sum(axis=-1)
    return values, rules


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


def deviation_gains_batch(problem: DecPOMDP, joint_policies: JointPolicy) -> np.ndarray:
    """:func:`deviation_gains` of K seeds at once: float64 ``[K, n_agents]``, per seed and agent
    the best-response value minus the joint policy's value.

    :param joint_policies: stacked over seeds (see :func:`evaluate_batch`).
    """
    lone = _lone_policy(joint_policies)
    if lone is not None:
        return np.array([deviation_gains(problem, lone)])
    values = evaluate_batch(problem, joint_policies)
    best = [
        _backward_induction(problem, joint_policies, agent, batched=True)[0][:, 0]
        for agent in range(problem.n_agents)
    ]
    return np.stack(best, axis=1) - values[:, None]


def is_equilibrium_batch(
    problem: DecPOMDP, joint_policies: JointPolicy, tol: float = 1e-9
) -> np.ndarray:
    """:func:`is_equilibrium` of K seeds at once: bool ``[K]``.

    :param joint_policies: stacked over seeds (see :func:`evaluate_batch`).
    :param tol: the largest gain of a lone deviation that still counts as none.
    """
    return deviation_gains_batch(problem, joint_policies).max(axis=1) <= tol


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
    problem: DecPOMDP, joint_policy: JointPolicy, agent: int, batched: bool = False
) -> list[np.ndarray]:
    """``W_0..W_{h-1}``: sigma with ``agent``'s rules replaced by all ones (with a leading seed
    axis when ``batched``)."""
    if batched:
        weights, update = [_initial_sigmas(problem, joint_policy)], update_sigma_batch
    else:
        weights, update = [initial_sigma(problem)], update_sigma
    for joint_rule in joint_policy[:-1]:
        joint_rule = list(joint_rule)
        joint_rule[agent] = np.ones_like(joint_rule[agent], dtype=np.float64)
        weights.append(update(problem, weights[-1], joint_rule))
    return weights


def _immediate_reward_of_own_actions(
    problem: DecPOMDP, weight: np.ndarray, joint_rule: JointRule, agent: int, batched: bool = False
) -> np.ndarray:
    """``r_t(theta^i, a^i)``, float64 ``[n_aoh_t^i, A^i]`` (``[K, n_aoh_t^i, A^i]`` when
    ``batched``; see :func:`best_response`)."""
    if batched:
        return weighted_rewards(problem, weight, joint_rule, agent)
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


def _lone_policy(joint_policies: JointPolicy) -> list[list[np.ndarray]] | None:
    """The one seed's joint policy (no seed axis) of stacked policies of K = 1 seed, else
    ``None``."""
    if not joint_policies or np.shape(joint_policies[0][0])[0] != 1:
        return None
    return [[rules[0] for rules in joint_rules] for joint_rules in joint_policies]


def _initial_sigmas(problem: DecPOMDP, joint_policies: JointPolicy) -> np.ndarray:
    """sigma_0 for each of the K seeds of stacked policies, ``[K, S, 1]``."""
    if not joint_policies:
        raise ValueError("a batch of joint policies needs at least one step")
    n_seeds = np.shape(joint_policies[0][0])[0]
    return np.repeat(initial_sigma(problem)[None], n_seeds, axis=0)


def _counts(joint_rule: JointRule) -> tuple[int, ...]:
    return tuple(rule.shape[0] for rule in joint_rule)


def _subscripts(n_agents: int) -> tuple[str, list[str], list[str]]:
    """einsum letters: one for the state, then per agent one for its history and its action."""
    if 2 * n_agents + 1 > len(ascii_letters):
        raise ValueError(f"too many agents for einsum subscripts: {n_agents}")
    letters = ascii_letters[: 2 * n_agents + 1]
    return letters[0], list(letters[1 : n_agents + 1]), list(letters[n_agents + 1 :])
