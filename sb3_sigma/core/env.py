"""The Dec-POMDP as a PettingZoo parallel environment.

:class:`DecPOMDPEnv` plays one episode at a time through the PettingZoo ``ParallelEnv`` API (for
inspection, debugging and any PettingZoo tooling); it follows the Dec-POMDP model of thesis
section 2.2.3: the hidden state starts from ``b0``; at each step the joint action is executed,
``s' ~ T[s, ja, :]``, ``jo ~ O[ja, s', :]``, every agent receives its own component of ``jo``
and the team reward ``R[s, ja]``. Many episodes at once are
:func:`sb3_sigma.core.simulate.simulate_returns`'s job.

This is the one core module that imports PettingZoo (and through it Gymnasium, for the
``Discrete`` spaces); the rest of the numpy core does not depend on it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.spaces import Discrete
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from .problem import DecPOMDP
from .simulate import sample_rows, transition


def agent_names(n_agents: int) -> list[str]:
    """The PettingZoo agent ids ``"agent_0" .. "agent_{n-1}"``, in the model's agent order."""
    return [f"agent_{i}" for i in range(n_agents)]


class DecPOMDPEnv(ParallelEnv):
    """A finite-horizon Dec-POMDP as a PettingZoo parallel environment.

    - Agents: ``"agent_0" .. "agent_{n-1}"``, all alive for exactly ``horizon`` steps.
    - ``action_space(agent)``: ``Discrete(n_actions of that agent)``.
    - ``observation_space(agent)``: ``Discrete(O + 1)`` where ``O`` is that agent's number of
      observations. Indices ``0..O-1`` are the model's observations; index ``O``
      (:meth:`no_observation`) means "no observation yet" and is what :meth:`reset` returns, since
      no observation precedes the first action.
    - ``step`` gives every agent the same team reward ``R[s, ja]`` (the model's expected reward).
    - After ``horizon`` steps every agent is *terminated* (the finite-horizon problem ends there:
      there is no value beyond it to bootstrap, so it is not a truncation), truncations stay
      ``False``, and ``agents`` is emptied as PettingZoo requires.
    - ``infos[agent]`` holds ``"state"`` (the hidden state index, for debugging and tests only: an
      agent must not act on it) and ``"t"`` (the number of steps taken so far).

    :param problem: the Dec-POMDP.
    :param horizon: the number of steps of an episode, at least 1.
    """

    metadata = {"name": "decpomdp_v0", "render_modes": []}

    def __init__(self, problem: DecPOMDP, horizon: int):
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        self.problem = problem
        self.horizon = int(horizon)
        self.possible_agents = agent_names(problem.n_agents)
        self.agents: list[str] = []
        self.np_random: np.random.Generator | None = None
        self.np_random_seed: int | None = None
        self.state_index = -1
        self.t = 0
        # PettingZoo wants the very same space object on every call.
        self._observation_spaces = [Discrete(o + 1) for o in problem.n_observations]
        self._action_spaces = [Discrete(a) for a in problem.n_actions]

    def observation_space(self, agent: str) -> Discrete:
        return self._observation_spaces[self._agent_index(agent)]

    def action_space(self, agent: str) -> Discrete:
        return self._action_spaces[self._agent_index(agent)]

    def no_observation(self, agent: str) -> int:
        """The observation index meaning "no observation yet" (returned by :meth:`reset`)."""
        return self.problem.n_observations[self._agent_index(agent)]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, int], dict[str, dict[str, Any]]]:
        """Start an episode: draw the hidden state from ``b0``.

        :param seed: reseeds the environment's generator when given; otherwise the current
            generator goes on (a fresh, randomly seeded one on the first reset).
        :param options: accepted for API compatibility and ignored.
        :return: observations (all "no observation yet") and infos.
        """
        if seed is not None or self.np_random is None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        self.state_index = int(sample_rows(self.problem.b0[None, :], self.np_random)[0])
        observations = {agent: self.no_observation(agent) for agent in self.agents}
        return observations, self._infos()

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Execute one joint action.

        :param actions: one action index per live agent.
        :raises RuntimeError: when the episode is over (call :meth:`reset`).
        :raises ValueError: when an agent's action is missing or outside its action space.
        :return: observations, rewards, terminations, truncations, infos, keyed by agent.
        """
        if not self.agents:
            raise RuntimeError("the episode is over: call reset() before step()")
        individual_actions = [self._checked_action(agent, actions) for agent in self.agents]
        joint_action = self.problem.joint_action(individual_actions)
        problem = self.problem
        reward, next_state, joint_observation = (
            x[0]
            for x in transition(
                problem, np.array([self.state_index]), np.array([joint_action]), [self.np_random]
            )
        )
        reward, joint_observation = float(reward), int(joint_observation)
        self.state_index, self.t = int(next_state), self.t + 1

        agents = self.agents
        individual = problem.individual_observations(joint_observation)
        observations = {agent: individual[i] for i, agent in enumerate(agents)}
        rewards = dict.fromkeys(agents, reward)
        done = self.t >= self.horizon
        terminations = dict.fromkeys(agents, done)
        truncations = dict.fromkeys(agents, False)
        infos = self._infos()
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state_dict(self) -> dict:
        """The generator's state, so that a restored environment draws what this one would."""
        return {"rng": self.np_random.bit_generator.state, "seed": self.np_random_seed}

    def load_state_dict(self, state: dict) -> None:
        if self.np_random is None:
            self.np_random, _ = seeding.np_random(state["seed"])
        self.np_random.bit_generator.state = state["rng"]
        self.np_random_seed = state["seed"]

    def _checked_action(self, agent: str, actions: dict[str, int]) -> int:
        if agent not in actions:
            raise ValueError(f"no action given for {agent}")
        action = actions[agent]
        if not self.action_space(agent).contains(np.int64(action)):
            raise ValueError(f"action {action!r} of {agent} is not in {self.action_space(agent)}")
        return int(action)

    def _infos(self) -> dict[str, dict[str, Any]]:
        return {agent: {"state": self.state_index, "t": self.t} for agent in self.agents}

    def _agent_index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}") from None
