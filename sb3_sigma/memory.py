"""Replay memories: one shared ring of episodes, and a per-learner SB3 buffer that reads from it.

SB3's ``ReplayBuffer`` keeps ``obs`` and ``next_obs`` in one space, but the next input of learner
(i, t) is the input of learner (i, t+1), which has another size. And every learner stores exactly
one transition per iteration, so the FIFO memories of all 2h learners of a run are projections of
the same ring of episodes. Hence the design:

- :class:`EpisodeMemory` stores each episode once: every agent's history index and action per
  step, the rewards, and the shared context of each step (sigma_t and the step's decision rules),
  which is the same for all agents and so is never copied per learner;
- :class:`LearnerReplayBuffer` is the SB3 buffer of learner (i, t): it samples its own minibatch
  of episodes and builds ``observations`` with the view of (i, t) and ``next_observations`` with
  the view of (i, t+1), each in its own space.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

#: Builds network inputs from (history indices, sigma rows, rule rows) of a batch of episodes.
FeatureFn = Callable[[np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray]


class EpisodeMemory:
    """A FIFO ring of the last ``capacity`` training episodes.

    :param capacity: episodes kept (the thesis's memory size, 20,000).
    :param n_agents: number of agents.
    :param horizon: steps per episode.
    :param sigma_sizes: length of the flattened sigma_t per step, or ``None`` to store no sigma.
    :param rule_sizes: length of the flattened decision rules stored per step (the rules of agents
        0..n-2, which later agents see), or ``None`` to store none.
    """

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        horizon: int,
        sigma_sizes: Sequence[int] | None = None,
        rule_sizes: Sequence[int] | None = None,
    ) -> None:
        self.capacity = capacity
        self.horizon = horizon
        self.histories = np.zeros((capacity, n_agents, horizon), dtype=np.int64)
        self.actions = np.zeros((capacity, n_agents, horizon), dtype=np.int64)
        self.rewards = np.zeros((capacity, horizon), dtype=np.float32)
        self.sigmas = (
            None
            if sigma_sizes is None
            else [np.zeros((capacity, k), np.float32) for k in sigma_sizes]
        )
        self.rules = (
            None
            if rule_sizes is None
            else [np.zeros((capacity, k), np.float32) for k in rule_sizes]
        )
        self.pos = 0
        self.size = 0

    def add(
        self,
        histories: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        sigmas: Sequence[np.ndarray] | None = None,
        rules: Sequence[np.ndarray] | None = None,
    ) -> None:
        """Store one episode, overwriting the oldest once full.

        :param histories: AOH index of each agent at each step, ``[n_agents, horizon]``.
        :param actions: action of each agent at each step, ``[n_agents, horizon]``.
        :param rewards: reward of each step, ``[horizon]``.
        :param sigmas: flattened sigma_t per step (when the memory stores sigma).
        :param rules: flattened rules of agents 0..n-2 per step (when the memory stores rules).
        """
        k = self.pos
        self.histories[k] = histories
        self.actions[k] = actions
        self.rewards[k] = rewards
        for column, values in ((self.sigmas, sigmas), (self.rules, rules)):
            if column is not None:
                for t in range(self.horizon):
                    column[t][k] = values[t]
        self.pos = (k + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def clear(self) -> None:
        """Forget every episode (used when a forcing phase ends)."""
        self.pos = 0
        self.size = 0

    def step_context(
        self, t: int, slots: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The sigma rows and rule rows of step ``t`` of the episodes in ``slots``."""
        sigma = None if self.sigmas is None else self.sigmas[t][slots]
        rules = None if self.rules is None else self.rules[t][slots]
        return sigma, rules

    def state_dict(self) -> dict:
        state = {
            "pos": self.pos,
            "size": self.size,
            "histories": self.histories,
            "actions": self.actions,
            "rewards": self.rewards,
        }
        if self.sigmas is not None:
            state["sigmas"] = self.sigmas
        if self.rules is not None:
            state["rules"] = self.rules
        return state

    def load_state_dict(self, state: dict) -> None:
        self.pos, self.size = int(state["pos"]), int(state["size"])
        self.histories[...] = state["histories"]
        self.actions[...] = state["actions"]
        self.rewards[...] = state["rewards"]
        for name in ("sigmas", "rules"):
            column = getattr(self, name)
            if column is not None:
                for t, values in enumerate(state[name]):
                    column[t][...] = values


class LearnerReplayBuffer(BaseBuffer):
    """The replay memory of learner (agent, t), a view onto an :class:`EpisodeMemory`.

    Constructed by SB3 with the usual buffer arguments (it allocates nothing); the trainer then
    calls :meth:`bind`. Transitions are written once per episode through the episode memory, so
    :meth:`add` is not used.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
    ) -> None:
        super().__init__(buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.memory: EpisodeMemory | None = None
        self.rng = np.random.default_rng()

    def bind(
        self,
        memory: EpisodeMemory,
        agent: int,
        t: int,
        features: FeatureFn,
        next_features: FeatureFn | None,
        seed: int,
    ) -> None:
        """Attach the shared memory and the feature builders of (agent, t) and (agent, t+1).

        :param next_features: ``None`` for the last step, whose target has no successor.
        :param seed: seeds this learner's minibatch sampling.
        """
        self.memory, self.agent, self.t = memory, agent, t
        self.features, self.next_features = features, next_features
        self.rng = np.random.default_rng(seed)

    def size(self) -> int:
        return 0 if self.memory is None else self.memory.size

    def add(self, *args, **kwargs) -> None:
        raise NotImplementedError("transitions are written once per episode via EpisodeMemory.add")

    def sample(self, batch_size: int, env=None) -> ReplayBufferSamples:
        slots = self.rng.integers(0, self.size(), size=batch_size)
        return self._get_samples(slots)

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> ReplayBufferSamples:
        memory, i, t = self.memory, self.agent, self.t
        obs = self.features(memory.histories[batch_inds, i, t], *memory.step_context(t, batch_inds))
        if self.next_features is None:
            next_obs = np.zeros((len(batch_inds), 1), dtype=np.float32)
            dones = np.ones((len(batch_inds), 1), dtype=np.float32)
        else:
            next_hist = memory.histories[batch_inds, i, t + 1]
            next_obs = self.next_features(next_hist, *memory.step_context(t + 1, batch_inds))
            dones = np.zeros((len(batch_inds), 1), dtype=np.float32)
        return ReplayBufferSamples(
            observations=self.to_torch(obs),
            actions=self.to_torch(memory.actions[batch_inds, i, t][:, None]),
            next_observations=self.to_torch(next_obs),
            dones=self.to_torch(dones),
            rewards=self.to_torch(memory.rewards[batch_inds, t][:, None]),
            discounts=None,
        )
