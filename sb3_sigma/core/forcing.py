"""Forced starts (thesis chapter 9.3): the open-loop joint policy a run is first pushed into, given
by action names, and the check that the greedy rules follow it."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import ConfigError
from .problem import DecPOMDP
from .statistic import sigma_sequence


def parse_forced_policy(problem: DecPOMDP, names: Sequence[str]) -> list[int]:
    """Joint action per step of the open-loop policy in which every agent takes ``names[t]``.

    An action is given by its name, a unique prefix, or the initials of its hyphenated parts
    (``OL`` for ``open-left``, ``Li`` for ``listen``), case-insensitively.

    :raises ConfigError: a name that matches no single action.
    """
    joint = []
    for t, name in enumerate(names):
        actions = [
            _resolve_action(problem.action_names[i], name, t) for i in range(problem.n_agents)
        ]
        joint.append(problem.joint_action(actions))
    return joint


def _resolve_action(action_names: Sequence[str], given: str, t: int) -> int:
    key = given.strip().lower()
    lowered = [a.lower() for a in action_names]
    if key in lowered:
        return lowered.index(key)
    initials = [
        "".join(part[0] for part in a.replace("_", "-").split("-") if part) for a in lowered
    ]
    matches = [k for k, a in enumerate(initials) if a == key]
    if len(matches) != 1:
        matches = [k for k, a in enumerate(lowered) if a.startswith(key)]
    if len(matches) != 1:
        raise ConfigError(
            f"step {t}: {given!r} names no single action; actions are {', '.join(action_names)}"
        )
    return matches[0]


def reachable_follows(
    problem: DecPOMDP, rules: Sequence[Sequence[np.ndarray]], joint: Sequence[int]
) -> bool:
    """Whether, on every history the greedy rules reach, every agent takes the forced action."""
    sigmas = sigma_sequence(problem, rules)
    for t, joint_rule in enumerate(rules):
        forced = problem.individual_actions(joint[t])
        n_aoh = [len(rule) for rule in joint_rule]
        weights = sigmas[t].reshape(problem.n_states, *n_aoh)
        for i, rule in enumerate(joint_rule):
            others = tuple(k for k in range(weights.ndim) if k != i + 1)
            reached = weights.sum(axis=others) > 0
            if not np.all(rule[reached, forced[i]] == 1.0):
                return False
    return True
