"""Per-(agent, timestep) single-agent views of a Dec-POMDP (the input of learner Q^i_t).

The observation of view (i, t) is the concatenation (SPEC section 2, thesis chapters 4 and 9)

    [ one-hot AOH of agent i at t | sigma_t flattened (sigma learners) | rules of agents 0..i-1 ]

as a float32 ``Box`` in [0, 1]; the action space is agent i's ``Discrete`` actions. When the vector
would be empty (i-DQN at t = 0, where the history is empty) it is one constant 1, so that the
t = 0 learner still learns Q^i_0(a) through its bias.

As an environment, a view is one decision: ``reset`` simulates the Dec-POMDP up to step t with
every agent following a fixed joint policy, and ``step`` takes agent i's action at t, the others
acting by their rules, and ends the view's episode (``terminated``: this view's one decision is
made). Before the last step the trajectory goes on in the view of (i, t+1), whose input is
``info["successor_observation"]``, in that view's own space; the value of that continuation is
what :class:`~sb3_sigma.dqn.NextStepDQN` bootstraps from, through its successor learner, never
from this view.

The trainer does not step views; it uses :meth:`features` on whole batches.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_sigma.env import DecPOMDPEnv
from sb3_sigma.histories import aoh_encoding, extend_aoh, n_joint_aoh, n_joint_oh
from sb3_sigma.problem import DecPOMDP
from sb3_sigma.statistic import SigmaTracker

#: Writes a batch of context rows into the zeroed float32 array slice it is given.
Fill = Callable[[np.ndarray], None]


class AgentTimestepView(gym.Env):
    """The decision of agent ``agent`` at timestep ``t`` as a single-agent environment.

    As an environment it simulates with uniformly random rules, or, for the OH statistic (which
    needs deterministic rules), with every agent always taking its first action, unless
    :meth:`set_joint_policy` says otherwise.

    :param problem: the Dec-POMDP.
    :param horizon: the planning horizon h.
    :param agent: agent index i (0-based).
    :param t: timestep (0-based, below ``horizon``).
    :param sees_sigma: the input includes sigma_t (sigma-DQN, sigma-delta-DQN).
    :param sees_rules: the input includes the current rules of agents 0..i-1 (sigma-delta-DQN).
    :param statistic: ``"aoh"``: sigma over (state, joint AOH) (Eq. 3.1.15); ``"oh"``: over
        (state, joint observation history) (Eq. 3.1.17), for deterministic rules only.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        problem: DecPOMDP,
        horizon: int,
        agent: int,
        t: int,
        sees_sigma: bool = False,
        sees_rules: bool = False,
        statistic: str = "aoh",
    ) -> None:
        if not 0 <= t < horizon or not 0 <= agent < problem.n_agents:
            raise ValueError(f"no view for agent {agent} at t={t} with horizon {horizon}")
        self.problem, self.horizon, self.agent, self.t = problem, horizon, agent, t
        self.sees_sigma, self.sees_rules, self.statistic = sees_sigma, sees_rules, statistic
        A, O = problem.n_actions[agent], problem.n_observations[agent]
        self.history_table = aoh_encoding(A, O, t)
        self.sigma_size = problem.n_states * (
            n_joint_oh(problem.n_observations, t)
            if statistic == "oh"
            else n_joint_aoh(problem.n_actions, problem.n_observations, t)
        )
        self.rule_size = rules_size(problem, t, agent) if sees_rules else 0
        context = (self.sigma_size if sees_sigma else 0) + self.rule_size
        if self.history_table.shape[1] + context == 0:
            self.history_table = np.ones((1, 1), dtype=np.float32)
        self.context_size = context
        self.input_size = self.history_table.shape[1] + context
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.input_size,), dtype=np.float32)
        self.action_space = spaces.Discrete(A)
        self.joint_policy = uniform_policy(problem, horizon, deterministic=statistic == "oh")
        self._sim = DecPOMDPEnv(problem, horizon)
        self._successor_view: AgentTimestepView | None = None

    @property
    def n_histories(self) -> int:
        return self.history_table.shape[0]

    def features(
        self,
        histories: np.ndarray,
        sigma: np.ndarray | Fill | None = None,
        rules: np.ndarray | Fill | None = None,
    ) -> np.ndarray:
        """Inputs for a batch: ``float32 [batch, input_size]``.

        :param histories: AOH index of agent i at t, ``int [batch]``.
        :param sigma: flattened sigma_t per row, ``[batch, sigma_size]`` (sigma views), or a
            function writing those rows into the slice of the batch it is given (so that a replay
            memory gathers straight into the batch, with no intermediate copy).
        :param rules: flattened rules of agents 0..n-2 per row, or such a function (only the first
            ``rule_size`` columns, those of agents 0..i-1, are used).
        """
        out = np.zeros((len(histories), self.input_size), dtype=np.float32)
        width = self.history_table.shape[1]
        out[:, :width] = self.history_table[histories]
        if self.sees_sigma:
            _fill(out[:, width : width + self.sigma_size], sigma)
            width += self.sigma_size
        if self.sees_rules:
            _fill(out[:, width:], rules)
        return out

    def context(self, sigma: np.ndarray | None, rules: np.ndarray | None) -> np.ndarray:
        """The part of the input shared by all histories, ``float32 [context_size]``."""
        parts = []
        if self.sees_sigma:
            parts.append(sigma)
        if self.sees_rules:
            parts.append(rules[: self.rule_size])
        return np.concatenate(parts, dtype=np.float32) if parts else np.zeros(0, np.float32)

    def set_joint_policy(self, joint_policy: Sequence[Sequence[np.ndarray]]) -> None:
        """Fix the rules every agent follows when the view simulates (list over t of rules)."""
        self.joint_policy = [list(rules) for rules in joint_policy]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._sim.reset(seed=int(self.np_random.integers(2**31)))
        self._histories = np.zeros(self.problem.n_agents, dtype=np.int64)
        self._tracker = SigmaTracker(self.problem, self.statistic)
        for step in range(self.t):
            self._tracker.step(self.joint_policy[step])
            self._advance(step, self._sample_actions(step))
        self._sigma = self._tracker.sigma
        return self._observation(self.t, self._histories, self._sigma), {}

    def step(self, action):
        actions = self._sample_actions(self.t)
        actions[self.agent] = int(action)
        reward = self._advance(self.t, actions)
        last = self.t == self.horizon - 1
        info = {"successor_observation": None}
        if not last:
            sigma = self._tracker.step(self.joint_policy[self.t])
            info["successor_observation"] = self._observation(self.t + 1, self._histories, sigma)
        obs = self._observation(self.t, self._previous, self._sigma)
        return obs, reward, True, False, info

    def _successor(self) -> AgentTimestepView:
        """The view of (i, t+1), whose input ``step`` reports as ``successor_observation``."""
        if self._successor_view is None:
            self._successor_view = AgentTimestepView(
                self.problem, self.horizon, self.agent, self.t + 1,
                self.sees_sigma, self.sees_rules, self.statistic,
            )  # fmt: skip
        return self._successor_view

    def _sample_actions(self, step: int) -> np.ndarray:
        rules = self.joint_policy[step]
        return np.array(
            [
                self.np_random.choice(len(rules[i][h]), p=rules[i][h])
                for i, h in enumerate(self._histories)
            ]
        )

    def _advance(self, step: int, actions: np.ndarray) -> float:
        names = self._sim.possible_agents
        obs, rewards, *_ = self._sim.step({n: int(a) for n, a in zip(names, actions, strict=True)})
        self._previous = self._histories.copy()
        for i, name in enumerate(names):
            A, O = self.problem.n_actions[i], self.problem.n_observations[i]
            self._histories[i] = extend_aoh(self._histories[i], actions[i], obs[name], A, O)
        return float(rewards[names[0]])

    def _observation(self, step: int, histories: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        view = self if step == self.t else self._successor()
        rules = (
            flat_rules(self.joint_policy[step], view.problem.n_agents) if view.sees_rules else None
        )
        return view.features(histories[[self.agent]], sigma.reshape(1, -1), rules)[0]


def _fill(target: np.ndarray, source: np.ndarray | Fill) -> None:
    if callable(source):
        source(target)
    else:
        target[...] = source[:, : target.shape[1]]


def rules_size(problem: DecPOMDP, t: int, agent: int) -> int:
    """Length of the flattened rules of agents 0..agent-1 at step t."""
    return sum(
        n_joint_aoh([problem.n_actions[j]], [problem.n_observations[j]], t) * problem.n_actions[j]
        for j in range(agent)
    )


def flat_rules(joint_rule: Sequence[np.ndarray], n_agents: int) -> np.ndarray:
    """The rules of agents 0..n-2 flattened into one row, ``[1, rules_size(n-1)]``."""
    parts = [np.asarray(joint_rule[j], dtype=np.float32).ravel() for j in range(n_agents - 1)]
    return np.concatenate(parts)[None, :]


def uniform_policy(
    problem: DecPOMDP, horizon: int, deterministic: bool = False
) -> list[list[np.ndarray]]:
    """Every agent picks uniformly at random after every history, or, ``deterministic``, always
    its first action (the OH statistic needs deterministic rules)."""
    policy = []
    for t in range(horizon):
        joint = []
        for i, A in enumerate(problem.n_actions):
            n = n_joint_aoh([A], [problem.n_observations[i]], t)
            joint.append(np.eye(A)[np.zeros(n, int)] if deterministic else np.full((n, A), 1 / A))
        policy.append(joint)
    return policy
