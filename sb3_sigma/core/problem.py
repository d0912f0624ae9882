"""The tabular Dec-POMDP model and its validation.

Index conventions used everywhere in the package (the MADP convention): a joint action (or joint
observation) index is the row-major ravel of the individual indices with agent 0 the most
significant digit, ``ja = np.ravel_multi_index((a_0, ..., a_{n-1}), n_actions)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ProblemError

PROBABILITY_TOLERANCE = 1e-6


@dataclass(frozen=True, eq=False)
class DecPOMDP:
    """A finite tabular Dec-POMDP.

    :param name: a short name (the built-in name or the file stem).
    :param state_names: one name per state.
    :param action_names: per agent, one name per individual action.
    :param observation_names: per agent, one name per individual observation.
    :param b0: start distribution over states, shape ``[S]``.
    :param T: transition probabilities ``T[s, ja, s']``.
    :param O: observation probabilities ``O[ja, s', jo]``.
    :param R: expected immediate reward ``R[s, ja]``.
    :param discount: the discount factor gamma.
    """

    name: str
    state_names: list[str]
    action_names: list[list[str]]
    observation_names: list[list[str]]
    b0: np.ndarray
    T: np.ndarray
    O: np.ndarray
    R: np.ndarray
    discount: float = 1.0
    source: str = field(default="built-in")

    @property
    def n_agents(self) -> int:
        return len(self.action_names)

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> tuple[int, ...]:
        return tuple(len(a) for a in self.action_names)

    @property
    def n_observations(self) -> tuple[int, ...]:
        return tuple(len(o) for o in self.observation_names)

    @property
    def n_joint_actions(self) -> int:
        return int(np.prod(self.n_actions))

    @property
    def n_joint_observations(self) -> int:
        return int(np.prod(self.n_observations))

    def joint_action(self, actions: tuple[int, ...] | list[int]) -> int:
        """Index of the joint action made of one individual action per agent."""
        return int(np.ravel_multi_index(tuple(actions), self.n_actions))

    def individual_actions(self, joint_action: int) -> tuple[int, ...]:
        """Individual action indices of a joint action index."""
        return tuple(int(a) for a in np.unravel_index(joint_action, self.n_actions))

    def joint_observation(self, observations: tuple[int, ...] | list[int]) -> int:
        """Index of the joint observation made of one individual observation per agent."""
        return int(np.ravel_multi_index(tuple(observations), self.n_observations))

    def individual_observations(self, joint_observation: int) -> tuple[int, ...]:
        """Individual observation indices of a joint observation index."""
        return tuple(int(o) for o in np.unravel_index(joint_observation, self.n_observations))

    def with_discount(self, discount: float | None) -> DecPOMDP:
        """This problem with another discount (``None`` keeps the current one)."""
        if discount is None:
            return self
        if not 0.0 < discount <= 1.0:
            raise ProblemError(f"discount must be in (0, 1], got {discount}")
        return replace(self, discount=float(discount))

    def validate(self) -> DecPOMDP:
        """Check shapes and that b0, every T[s, ja, :] and every O[ja, s', :] sum to 1.

        :raises ProblemError: naming the first offending distribution.
        :return: the problem itself, for chaining.
        """
        S, JA, JO = self.n_states, self.n_joint_actions, self.n_joint_observations
        if self.n_agents < 2:
            raise ProblemError(f"a Dec-POMDP needs at least 2 agents, got {self.n_agents}")
        if len(self.observation_names) != self.n_agents:
            raise ProblemError("action and observation lists must have one entry per agent")
        for what, array, shape in (
            ("b0", self.b0, (S,)),
            ("T", self.T, (S, JA, S)),
            ("O", self.O, (JA, S, JO)),
            ("R", self.R, (S, JA)),
        ):
            if array.shape != shape:
                raise ProblemError(f"{what} has shape {array.shape}, expected {shape}")
        if abs(self.b0.sum() - 1.0) > PROBABILITY_TOLERANCE or (self.b0 < 0).any():
            raise ProblemError(f"start distribution sums to {self.b0.sum():.6g}, expected 1")
        for what, array, label in (("T", self.T, "state"), ("O", self.O, "end state")):
            sums = array.sum(axis=-1)
            bad = np.argwhere((np.abs(sums - 1.0) > PROBABILITY_TOLERANCE) | (array < 0).any(-1))
            if len(bad):
                i, j = bad[0]
                ja, s = (j, i) if what == "T" else (i, j)
                raise ProblemError(
                    f"{what} probabilities for joint action {self._ja_name(ja)} and {label} "
                    f"{self.state_names[s]} sum to {sums[i, j]:.6g}, expected 1"
                )
        return self

    def _ja_name(self, ja: int) -> str:
        acts = self.individual_actions(int(ja))
        return "(" + ", ".join(self.action_names[i][a] for i, a in enumerate(acts)) + ")"
