"""The input of learner Q^i_t as plain data: where each part of the vector lies.

The input of agent i at timestep t is the concatenation (thesis chapters 4 and 9)

    [ one-hot AOH of agent i at t | sigma_t flattened (sigma learners) | rules of agents 0..i-1 ]

:class:`InputLayout` says where each part lies. The planner reads it to compute the Q-values of
all histories at once, the replay memory to write minibatches straight into place, and the
Gymnasium view to build one observation.

The vector is empty only for i-DQN at t = 0, where the history is empty; the thesis does not say
how that learner is fed (:data:`EMPTY_HISTORY_INPUTS`). It gets one constant input: ``one``
(Q^i_0(a) = w_a + b_a) or ``zero`` (Q^i_0(a) = b_a, its bias alone; the weight's gradient is 0),
or ``one-tied``, a constant 1 whose weights start at zero. Sigma learners see sigma_0 = b0 at
t = 0, never an empty input.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .histories import aoh_encoding, n_aoh, n_joint_aoh, n_joint_oh
from .problem import DecPOMDP

#: How an empty input (i-DQN at t = 0) is fed: a constant 1, a constant 0, or a constant 1 whose
#: first-layer weights start at zero (see the module docstring).
EMPTY_HISTORY_INPUTS = ("one", "zero", "one-tied")


@dataclass(frozen=True, eq=False)
class InputLayout:
    """The parts of the input of one (agent, timestep).

    :param agent: agent index i.
    :param t: timestep.
    :param history_table: the history part of every AOH of agent i at t, float32
        ``[n_histories, history_width]`` (row k is AOH k; ``[[1]]`` or ``[[0]]`` for a
        constant input).
    :param sigma_size: length of flattened sigma_t, 0 when the learner does not see sigma.
    :param rule_size: length of the flattened rules of agents 0..i-1, 0 when it sees none.
    :param sees_sigma: the learner sees sigma (sigma-DQN, sigma-delta-DQN).
    :param sees_rules: the run's learners see earlier agents' rules (sigma-delta-DQN; agent 0's
        ``rule_size`` is 0 all the same).
    :param statistic: what sigma is over: ``"aoh"`` or ``"oh"`` (see :func:`input_layout`).
    :param constant_input: the input is one constant (the history is empty and nothing else is
        seen): ``history_table`` is ``[[1]]`` or ``[[0]]`` (:data:`EMPTY_HISTORY_INPUTS`).
    """

    agent: int
    t: int
    history_table: np.ndarray
    sigma_size: int
    rule_size: int
    sees_sigma: bool
    sees_rules: bool
    statistic: str = "aoh"
    constant_input: bool = False

    @property
    def n_histories(self) -> int:
        return self.history_table.shape[0]

    @property
    def history_width(self) -> int:
        return self.history_table.shape[1]

    @property
    def sigma_columns(self) -> slice:
        start = self.history_width
        return slice(start, start + self.sigma_size)

    @property
    def rule_columns(self) -> slice:
        start = self.history_width + self.sigma_size
        return slice(start, start + self.rule_size)

    @property
    def context_size(self) -> int:
        """Length of the part shared by all histories: sigma and the earlier rules."""
        return self.sigma_size + self.rule_size

    @property
    def input_size(self) -> int:
        return self.history_width + self.context_size

    def context(self, sigma: np.ndarray | None, rules: np.ndarray | None) -> np.ndarray:
        """The shared part, float32 ``[context_size]``, from flattened sigma_t and the flattened
        rules of agents 0..n-2 (only the first :attr:`rule_size` entries are used)."""
        parts = [np.zeros(0, np.float32)]
        if self.sigma_size:
            parts.append(sigma)
        if self.rule_size:
            parts.append(rules[: self.rule_size])
        return np.concatenate(parts, dtype=np.float32)

    def encode(
        self,
        histories: np.ndarray,
        sigmas: np.ndarray | None = None,
        rules: np.ndarray | None = None,
    ) -> np.ndarray:
        """Dense inputs of a batch, float32 ``[batch, input_size]``.

        :param histories: AOH index of agent i at t per row, ``int [batch]``.
        :param sigmas: flattened sigma_t per row, ``[batch, sigma_size]`` (sigma learners).
        :param rules: flattened rules of agents 0..n-2 per row (sigma-delta-DQN).
        """
        out = np.zeros((len(histories), self.input_size), dtype=np.float32)
        out[:, : self.history_width] = self.history_table[histories]
        if self.sigma_size:
            out[:, self.sigma_columns] = sigmas
        if self.rule_size:
            out[:, self.rule_columns] = rules[:, : self.rule_size]
        return out


def sigma_size(problem: DecPOMDP, t: int, statistic: str) -> int:
    """Entries of sigma_t: ``|S| x prod_i |AOH^i_t|`` (``aoh``) or ``|S| x prod_i |OH^i_t|``."""
    if statistic == "oh":
        return problem.n_states * n_joint_oh(problem.n_observations, t)
    return problem.n_states * n_joint_aoh(problem.n_actions, problem.n_observations, t)


def history_width(problem: DecPOMDP, agent: int, t: int) -> int:
    """Width of the one-hot AOH of ``agent`` at t: ``t (A + O)``."""
    return t * (problem.n_actions[agent] + problem.n_observations[agent])


def input_size(
    problem: DecPOMDP,
    agent: int,
    t: int,
    sees_sigma: bool = False,
    sees_rules: bool = False,
    statistic: str = "aoh",
) -> int:
    """Length of learner (agent, t)'s input, from the sizes alone (exact for any horizon):
    :attr:`InputLayout.input_size` without building the layout."""
    size = history_width(problem, agent, t)
    if sees_sigma:
        size += sigma_size(problem, t, statistic)
    if sees_rules:
        size += rules_size(problem, t, agent)
    return max(size, 1)  # an empty input is one constant


def rules_size(problem: DecPOMDP, t: int, agent: int) -> int:
    """Length of the flattened rules of agents 0..agent-1 at step t."""
    return sum(
        n_aoh(problem.n_actions[j], problem.n_observations[j], t) * problem.n_actions[j]
        for j in range(agent)
    )


def flat_rules(joint_rule: Sequence[np.ndarray], n_agents: int) -> np.ndarray:
    """The rules of agents 0..n-2 flattened into one float32 row, ``[rules_size(n-1)]``."""
    parts = [np.asarray(joint_rule[j], dtype=np.float32).ravel() for j in range(n_agents - 1)]
    return np.concatenate([np.zeros(0, np.float32), *parts])


def input_layout(
    problem: DecPOMDP,
    agent: int,
    t: int,
    sees_sigma: bool = False,
    sees_rules: bool = False,
    statistic: str = "aoh",
    empty_history_input: str = "one",
) -> InputLayout:
    """The layout of learner (agent, t)'s input.

    :param statistic: ``"aoh"``: sigma over (state, joint AOH) (Eq. 3.1.15); ``"oh"``: over
        (state, joint observation history) (Eq. 3.1.17).
    :param empty_history_input: the constant an empty input is replaced by, one of
        :data:`EMPTY_HISTORY_INPUTS` (``zero``: 0, else 1).
    """
    if empty_history_input not in EMPTY_HISTORY_INPUTS:
        raise ValueError(
            f"empty_history_input must be one of {', '.join(EMPTY_HISTORY_INPUTS)}, "
            f"got {empty_history_input!r}"
        )
    table = aoh_encoding(problem.n_actions[agent], problem.n_observations[agent], t)
    sigma = sigma_size(problem, t, statistic) if sees_sigma else 0
    rules = rules_size(problem, t, agent) if sees_rules else 0
    constant = table.shape[1] + sigma + rules == 0
    if constant:
        table = np.full((1, 1), 0.0 if empty_history_input == "zero" else 1.0, dtype=np.float32)
    return InputLayout(agent, t, table, sigma, rules, sees_sigma, sees_rules, statistic, constant)
