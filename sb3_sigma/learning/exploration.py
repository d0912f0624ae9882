"""The four exploration strategies (thesis chapters 6 to 9): how greedy actions become decision
rules.

A strategy acts in two stages, both at the start of a trajectory (the thesis's assumption 4, which
is exact for every strategy here, since nothing a plan depends on changes during an episode):

1. :meth:`Exploration.draw` decides which (timestep, agent) pairs explore;
2. :meth:`Exploration.rules` turns the greedy actions of one agent at one timestep (one per
   action-observation history) into its decision rule, an array ``[n_aoh, n_actions]``, for
   K seeds at once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from ..core.draws import bit_generator_interfaces, fill_integers_below, integers_below

STRATEGIES = ("individual-actions", "individual-rules", "joint-rules", "sequenced")


def epsilon_soft_rule(greedy: np.ndarray, n_actions: int, epsilon: float) -> np.ndarray:
    """Epsilon-greedy as a stochastic rule (thesis Alg. 5, Eq. 6.4.1): ``[..., n_aoh, A]`` for
    greedy actions ``[..., n_aoh]``."""
    greedy = np.asarray(greedy, dtype=np.int64)
    rows = np.ascontiguousarray(greedy.reshape(-1, greedy.shape[-1]))
    epsilons, explore = np.full(len(rows), float(epsilon)), np.zeros(len(rows), dtype=np.bool_)
    rule = np.empty((*rows.shape, n_actions))
    _rules(rows, True, epsilons, explore, _NOTHING_DRAWN[0], _NOTHING_DRAWN[2], rule)
    return rule.reshape(*greedy.shape, n_actions)


class Exploration:
    """One exploration strategy and its current epsilon.

    :param strategy: one of :data:`STRATEGIES`.
    :param epsilon: exploration probability: one for every seed, or one per seed (``[K]``, a
        batch of forced starts whose forcing phases end at different iterations).
    """

    def __init__(self, strategy: str, epsilon: float | np.ndarray) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown exploration {strategy!r}; choose one of {STRATEGIES}")
        self.strategy = strategy
        self.epsilon = epsilon

    def seed_epsilons(self, n_seeds: int) -> np.ndarray:
        """Each seed's epsilon, ``float64 [K]``."""
        return np.broadcast_to(np.asarray(self.epsilon, dtype=np.float64), (n_seeds,))

    def draw(
        self, horizon: int, n_agents: int, rng: np.random.Generator, epsilon: float | None = None
    ) -> np.ndarray:
        """Which agents follow a random rule at each timestep, ``bool [horizon, n_agents]``.

        Individual and sequenced strategies flip one coin per agent and step (Alg. 6), the joint
        strategy one coin per step for all agents (chapter 8); individual actions never replace the
        rule (their randomness lives in the stochastic rule itself).

        :param epsilon: this seed's epsilon (default: :attr:`epsilon`, a single one).
        """
        epsilon = self.epsilon if epsilon is None else epsilon
        if self.strategy == "individual-actions" or epsilon == 0.0:
            return np.zeros((horizon, n_agents), dtype=bool)
        if self.strategy == "joint-rules":
            coins = rng.random(horizon) < epsilon
            return np.repeat(coins[:, None], n_agents, axis=1)
        return rng.random((horizon, n_agents)) < epsilon

    def rules(
        self,
        greedy: np.ndarray,
        n_actions: int,
        explore: np.ndarray,
        rngs: Sequence[np.random.Generator],
    ) -> np.ndarray:
        """The decision rules of one agent at one step, for K seeds at once.

        :param greedy: greedy action per history of every seed, ``int [K, n_aoh]``.
        :param n_actions: the agent's number of actions.
        :param explore: whether :meth:`draw` chose a random rule for this (step, agent), per
            seed, ``bool [K]``.
        :param rngs: one generator per seed; an exploring seed draws its random rule from its
            own generator (one ``integers`` draw of ``n_aoh`` actions), no other seed draws.
        :return: ``float64 [K, n_aoh, n_actions]``.
        """
        greedy = np.ascontiguousarray(greedy, dtype=np.int64)
        explore = np.ascontiguousarray(explore, dtype=np.bool_)
        K = greedy.shape[0]
        soft = self.strategy == "individual-actions"
        epsilons = np.ascontiguousarray(self.seed_epsilons(K)) if soft else np.zeros(K)
        exploring = np.flatnonzero(explore)
        interfaces = bit_generator_interfaces(rngs) if len(exploring) else None
        if len(exploring) and interfaces is None:  # generators of mixed kinds: numpy's draws
            greedy = greedy.copy()
            highs = np.full(len(exploring), n_actions)
            greedy[exploring] = integers_below([rngs[k] for k in exploring], highs, greedy.shape[1])
            explore = np.zeros_like(explore)
        next_uint32, _, states = interfaces or _NOTHING_DRAWN
        rule = np.empty((*greedy.shape, n_actions))
        _rules(greedy, soft, epsilons, explore, next_uint32, states, rule)
        return rule


#: A generator, and its interfaces, that :func:`_rules` is given where it draws nothing.
_NO_GENERATOR = np.random.default_rng(0)
_NOTHING_DRAWN = bit_generator_interfaces([_NO_GENERATOR])


@njit(cache=True)
def _rules(greedy, soft, epsilons, explore, next_uint32, states, out):
    """:meth:`Exploration.rules` into ``out [K, n_aoh, A]``: an exploring seed's random rule
    drawn from its generator (``states[k]``), every other seed's greedy one, epsilon-soft under
    individual actions (Eq. 6.4.1, numpy's arithmetic)."""
    K, n_aoh, A = out.shape
    drawn = np.empty((1, n_aoh), dtype=np.int64)
    highs = np.full(1, A, dtype=np.int64)
    for k in range(K):
        actions = greedy[k]
        if explore[k]:
            fill_integers_below(next_uint32, states[k : k + 1], highs, drawn)
            actions = drawn[0]
        for h in range(n_aoh):
            for a in range(A):
                out[k, h, a] = 0.0
            out[k, h, actions[h]] = 1.0
        if soft:
            for h in range(n_aoh):
                for a in range(A):
                    out[k, h, a] = epsilons[k] / A + (1.0 - epsilons[k]) * out[k, h, a]
