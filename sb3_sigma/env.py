"""The Dec-POMDP as a PettingZoo parallel environment, and a vectorised episode simulator.

:class:`DecPOMDPEnv` plays one episode at a time through the PettingZoo ``ParallelEnv`` API (for
inspection, debugging and any PettingZoo tooling). :func:`simulate_returns` samples many episodes
of a joint policy at once with numpy (for evaluation). Both follow the model of SPEC section 1: the
hidden state starts from ``b0``; at each step the joint action is executed, ``s' ~ T[s, ja, :]``,
``jo ~ O[ja, s', :]``, every agent receives its own component of ``jo`` and the team reward
``R[s, ja]``.

This is the one core module that imports PettingZoo (and through it Gymnasium, for the
``Discrete`` spaces); the rest of the numpy core does not depend on it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.spaces import Discrete
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from .problem import DecPOMDP


def agent_names(n_agents: int) -> list[str]:
    """The PettingZoo agent ids ``"agent_0" .. "agent_{n-1}"``, in the model's agent order."""
    return [f"agent_{i}" for i in range(n_agents)]


def sample_rows(probabilities: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one index from every row of a batch of categorical distributions.

    Inverse-CDF sampling with one uniform per row; rows are renormalised by their sum, so a
    row that sums to 1 only up to round-off can never yield a zero-probability index.

    :param probabilities: ``[N, K]`` non-negative rows.
    :param rng: the generator to draw from.
    :return: int64 ``[N]`` indices in ``0..K-1``.
    """
    cdf = np.cumsum(probabilities, axis=1)
    threshold = rng.random(len(cdf)) * cdf[:, -1]
    return (cdf <= threshold[:, None]).sum(axis=1).astype(np.int64)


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
        problem, rng, s = self.problem, self.np_random, self.state_index
        reward = float(problem.R[s, joint_action])
        next_state = int(sample_rows(problem.T[s, joint_action][None, :], rng)[0])
        joint_observation = int(sample_rows(problem.O[joint_action, next_state][None, :], rng)[0])
        self.state_index, self.t = next_state, self.t + 1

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


def simulate_returns(
    problem: DecPOMDP,
    joint_policy: Sequence[Sequence[np.ndarray]],
    n_episodes: int,
    rng: np.random.Generator | int | None = None,
) -> np.ndarray:
    """Sample ``n_episodes`` episodes of a joint policy at once and return their returns.

    The return of an episode is the discounted sum ``sum_t problem.discount**t * r_t`` over the
    ``h = len(joint_policy)`` steps (the plain sum when the discount is 1, as in every experiment),
    so its expectation is what :func:`sb3_sigma.policy.evaluate` computes exactly.

    Episodes run in parallel as numpy arrays; the only Python loops are over timesteps and agents.
    Each agent's AOH index is kept as in :mod:`sb3_sigma.histories`:
    ``idx_{t+1} = idx_t * (A * O) + a * O + o``.

    :param problem: the Dec-POMDP.
    :param joint_policy: a list over t of joint decision rules; ``joint_policy[t][i]`` is agent
        ``i``'s rule at ``t``, either a float array ``[n_aoh_t, A^i]`` of action distributions
        (actions are sampled from it) or an int array ``[n_aoh_t]`` of deterministic actions.
    :param n_episodes: how many episodes to simulate.
    :param rng: a numpy ``Generator``, or a seed for a fresh one.
    :raises ValueError: when a rule's shape does not fit the problem and timestep.
    :return: float64 ``[n_episodes]``, the return of each episode.
    """
    rng = np.random.default_rng(rng)
    n_actions, n_observations = problem.n_actions, problem.n_observations
    states = sample_rows(np.broadcast_to(problem.b0, (n_episodes, problem.n_states)), rng)
    aoh_indices = [np.zeros(n_episodes, dtype=np.int64) for _ in range(problem.n_agents)]
    returns = np.zeros(n_episodes)
    for t, joint_rule in enumerate(joint_policy):
        actions = [
            _sample_actions(_checked_rule(joint_rule, i, t, problem), aoh_indices[i], rng)
            for i in range(problem.n_agents)
        ]
        joint_actions = np.ravel_multi_index(actions, n_actions)
        returns += problem.discount**t * problem.R[states, joint_actions]
        states = sample_rows(problem.T[states, joint_actions], rng)
        joint_observations = sample_rows(problem.O[joint_actions, states], rng)
        observations = np.unravel_index(joint_observations, n_observations)
        for i, (A, O) in enumerate(zip(n_actions, n_observations, strict=True)):
            aoh_indices[i] = aoh_indices[i] * (A * O) + actions[i] * O + observations[i]
    return returns


def _sample_actions(
    rule: np.ndarray, aoh_indices: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    if rule.ndim == 1:
        return rule[aoh_indices].astype(np.int64)
    return sample_rows(rule[aoh_indices], rng)


def _checked_rule(joint_rule: Sequence[np.ndarray], agent: int, t: int, problem: DecPOMDP):
    if len(joint_rule) != problem.n_agents:
        raise ValueError(
            f"joint rule at t={t} has {len(joint_rule)} agents' rules, expected {problem.n_agents}"
        )
    rule = np.asarray(joint_rule[agent])
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    n_aoh = (A * O) ** t
    expected = (n_aoh,) if rule.ndim == 1 else (n_aoh, A)
    if rule.shape != expected:
        raise ValueError(
            f"rule of agent {agent} at t={t} has shape {rule.shape}, expected {expected} "
            f"(or [{n_aoh}] of actions)"
        )
    return rule
