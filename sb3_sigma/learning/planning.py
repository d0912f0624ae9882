"""Planning an episode: every step's decision rules reconstructed from the networks (thesis
Alg. 2), shaped by the exploration strategy, and sigma rolled forward (Eq. 3.1.15).

Planning the whole episode before it is simulated is exact: Q^i_t is only trained after step t
and every target network only changes every C iterations, so nothing the plan depends on changes
during the episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch as th

from ..core.inputs import InputLayout
from ..core.policy import deterministic_rule
from ..core.problem import DecPOMDP
from ..core.statistic import SigmaTracker
from ..errors import DivergedError
from .dqn import NextStepDQN
from .exploration import Exploration

_EMPTY = np.zeros(0, dtype=np.float32)


@dataclass
class Plan:
    """One episode's decision rules and contexts.

    :param rules: ``rules[t][i]`` is agent i's rule at t, ``[n_aoh, A^i]``.
    :param sigmas: flattened float32 sigma_t per step (``None`` unless the learners see sigma).
    :param rule_rows: flattened float32 rules of agents 0..n-2 per step (``None`` unless
        sigma-delta-DQN).
    """

    rules: list[list[np.ndarray]]
    sigmas: list[np.ndarray] | None
    rule_rows: list[np.ndarray] | None


def plan_episode(
    problem: DecPOMDP,
    layouts: Sequence[Sequence[InputLayout]],
    learners: Sequence[Sequence[NextStepDQN]],
    exploration: Exploration | None,
    rng: np.random.Generator | None,
) -> Plan:
    """Reconstruct every step's joint rule from the networks and roll sigma forward.

    :param layouts: ``layouts[i][t]``, the input layout of learner (i, t).
    :param exploration: shapes the rules; ``None`` gives the greedy plan (and draws nothing).
    :raises DivergedError: a network gives a non-finite Q-value.
    """
    n, horizon = len(layouts), len(layouts[0])
    first = layouts[0][0]
    sees_sigma, sees_rules = first.sees_sigma, first.sees_rules
    explore = exploration.draw(horizon, n, rng) if exploration is not None else None
    tracker = SigmaTracker(problem, first.statistic) if sees_sigma else None
    rules, sigmas, rule_rows = [], [] if sees_sigma else None, [] if sees_rules else None
    for t in range(horizon):
        sigma_row = tracker.sigma.ravel().astype(np.float32) if sees_sigma else None
        joint, earlier = [], []
        for i in range(n):
            layout = layouts[i][t]
            context = layout.context(sigma_row, np.concatenate([_EMPTY, *earlier]))
            q = learners[i][t].history_q_values(
                th.from_numpy(layout.history_table), th.from_numpy(context)
            )
            if not bool(th.isfinite(q).all()):
                raise DivergedError(f"agent {i} at t={t} has non-finite Q-values")
            greedy = q.argmax(dim=1).numpy()
            n_actions = q.shape[1]
            if exploration is None:
                rule = deterministic_rule(greedy, n_actions)
            else:
                rule = exploration.rule(greedy, n_actions, bool(explore[t, i]), rng)
            joint.append(rule)
            if sees_rules and i < n - 1:
                earlier.append(rule.ravel().astype(np.float32))
        rules.append(joint)
        if sees_sigma:
            sigmas.append(sigma_row)
            if t + 1 < horizon:
                tracker.step(joint)
        if sees_rules:
            rule_rows.append(np.concatenate([_EMPTY, *earlier]))
    return Plan(rules, sigmas, rule_rows)


def greedy_policy(
    problem: DecPOMDP,
    layouts: Sequence[Sequence[InputLayout]],
    learners: Sequence[Sequence[NextStepDQN]],
) -> list[list[np.ndarray]]:
    """The greedy joint policy of the networks (no exploration), ``rules[t][i]``."""
    return plan_episode(problem, layouts, learners, None, None).rules
