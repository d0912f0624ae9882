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
from numba import njit

from ..core.inputs import InputLayout
from ..core.policy import deterministic_rule
from ..core.problem import DecPOMDP
from ..core.statistic import BatchedSigmaTracker
from ..errors import DivergedError
from .dqn import NextStepDQN
from .exploration import Exploration


@dataclass
class Plan:
    """One episode's decision rules and contexts, for each of K seeds.

    :param rules: ``rules[t][i]`` is agent i's rule at t of every seed, ``[K, n_aoh, A^i]``.
    :param sigmas: flattened float32 sigma_t of every seed per step, ``[K, size]`` (``None``
        unless the learners see sigma).
    :param rule_rows: flattened float32 rules of agents 0..n-2 of every seed per step,
        ``[K, size]`` (``None`` unless sigma-delta-DQN).
    :param diverged: per seed, which network first gave a non-finite Q-value (``""``: none);
        only a plan made with ``strict=False`` can have any.
    :param agent_rewards: ``agent_rewards[t][i]``, agent i's expected reward at t after each of
        its AOHs and actions under the plan, ``[K, n_aoh, A^i]``
        (:meth:`~sb3_sigma.core.statistic.BatchedSigmaTracker.agent_rewards`; ``None`` unless
        asked for).
    """

    rules: list[list[np.ndarray]]
    sigmas: list[np.ndarray] | None
    rule_rows: list[np.ndarray] | None
    diverged: np.ndarray
    agent_rewards: list[list[np.ndarray]] | None = None

    def seed_rules(self, k: int) -> list[list[np.ndarray]]:
        """Seed k's joint policy, ``rules[t][i]`` of ``[n_aoh, A^i]``."""
        return [[rule[k] for rule in joint] for joint in self.rules]


def plan_episode(
    problem: DecPOMDP,
    layouts: Sequence[Sequence[InputLayout]],
    learners: Sequence[Sequence[NextStepDQN]],
    exploration: Exploration | None,
    rngs: Sequence[np.random.Generator] | None,
    strict: bool = True,
    agent_rewards: bool = False,
) -> Plan:
    """Reconstruct every step's joint rule of every seed from the networks and roll sigma
    forward.

    Each seed draws from its own generator, in the order a lone run draws: which (t, i) explore
    first, then one random rule per exploring (t, i).

    :param layouts: ``layouts[i][t]``, the input layout of learner (i, t).
    :param learners: ``learners[i][t]``, each holding the K seeds' networks.
    :param exploration: shapes the rules; ``None`` gives the greedy plan (and draws nothing).
    :param rngs: one generator per seed (``None`` for the greedy plan).
    :param strict: a non-finite Q-value raises; otherwise the plan goes on and
        :attr:`Plan.diverged` names each seed's first non-finite network.
    :param agent_rewards: also give :attr:`Plan.agent_rewards` (sigma is then rolled forward
        even for learners that do not see it).
    :raises DivergedError: (``strict``) a network gives a non-finite Q-value.
    """
    n, horizon = len(layouts), len(layouts[0])
    n_seeds = learners[0][0].n_seeds
    first = layouts[0][0]
    sees_sigma, sees_rules = first.sees_sigma, first.sees_rules
    explore = None
    diverged = np.full(n_seeds, "", dtype=object)
    if exploration is not None:
        epsilons = exploration.seed_epsilons(n_seeds)
        draws = zip(rngs, epsilons, strict=True)
        explore = np.stack([exploration.draw(horizon, n, rng, eps) for rng, eps in draws])
    tracks = sees_sigma or agent_rewards
    tracker = BatchedSigmaTracker(problem, n_seeds, first.statistic) if tracks else None
    rules, sigmas, rule_rows = [], [] if sees_sigma else None, [] if sees_rules else None
    rewards = [] if agent_rewards else None
    empty = np.zeros((n_seeds, 0), dtype=np.float32)
    for t in range(horizon):
        sigma_rows = tracker.sigma.reshape(n_seeds, -1).astype(np.float32) if sees_sigma else None
        joint, earlier = [], []
        for i in range(n):
            layout = layouts[i][t]
            parts = [empty]
            if layout.sigma_size:
                parts.append(sigma_rows)
            if layout.rule_size:
                parts.append(np.concatenate(earlier, axis=1)[:, : layout.rule_size])
            learner = learners[i][t]
            context = np.concatenate(parts, axis=1)
            greedy = learner.certain_greedy_actions(layout.history_table, context)
            if greedy is not None:
                finite = np.ones(n_seeds, dtype=bool)
            else:
                q = learner.history_q_values(
                    th.from_numpy(layout.history_table).to(learner.device),
                    th.from_numpy(context).to(learner.device),
                )
                greedy, finite = greedy_actions(q.cpu().numpy())
            if not finite.all():
                if strict:
                    k = int(np.argmin(finite))
                    seed = f"seed {learner.seeds[k]}, " * (n_seeds > 1)
                    raise DivergedError(f"{seed}agent {i} at t={t} has non-finite Q-values")
                for k in np.flatnonzero(~finite & (diverged == "")):
                    diverged[k] = f"agent {i} at t={t} has non-finite Q-values"
            n_actions = problem.n_actions[i]
            if exploration is None:
                rule = deterministic_rule(greedy, n_actions)
            else:
                rule = exploration.rules(greedy, n_actions, explore[:, t, i], rngs)
            joint.append(rule)
            if sees_rules and i < n - 1:
                earlier.append(rule.reshape(n_seeds, -1).astype(np.float32))
        rules.append(joint)
        if agent_rewards:
            rewards.append(tracker.agent_rewards(joint))
        if sees_sigma:
            sigmas.append(sigma_rows)
        if tracks and t + 1 < horizon:
            tracker.step(joint)
        if sees_rules:
            rule_rows.append(np.concatenate([empty, *earlier], axis=1))
    return Plan(rules, sigmas, rule_rows, diverged, rewards)


def greedy_actions(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each history's greedy action of every seed, ``int64 [K, n_aoh]``, as torch's ``argmax``
    over the actions of ``q`` (``[K, n_aoh, A]``) gives it (the first largest; a NaN counts as
    the largest), and whether each seed's Q-values are all finite, ``bool [K]``."""
    greedy = np.empty(q.shape[:2], dtype=np.int64)
    finite = np.empty(q.shape[0], dtype=np.bool_)
    _greedy_actions(q, greedy, finite)
    return greedy, finite


@njit(cache=True)
def _greedy_actions(q, greedy, finite):
    K, n_aoh, A = q.shape
    for k in range(K):
        finite[k] = True
        for h in range(n_aoh):
            best = 0
            for a in range(A):
                x = q[k, h, a]
                if not np.isfinite(x):
                    finite[k] = False
                if a and not np.isnan(q[k, h, best]) and (np.isnan(x) or x > q[k, h, best]):
                    best = a
            greedy[k, h] = best


def greedy_policies(
    problem: DecPOMDP,
    layouts: Sequence[Sequence[InputLayout]],
    learners: Sequence[Sequence[NextStepDQN]],
) -> Plan:
    """The greedy joint policies of the networks (no exploration), every seed's."""
    return plan_episode(problem, layouts, learners, None, None)


def greedy_policy(
    problem: DecPOMDP,
    layouts: Sequence[Sequence[InputLayout]],
    learners: Sequence[Sequence[NextStepDQN]],
) -> list[list[np.ndarray]]:
    """The greedy joint policy of a lone run's networks (K = 1), ``rules[t][i]``."""
    return greedy_policies(problem, layouts, learners).seed_rules(0)
