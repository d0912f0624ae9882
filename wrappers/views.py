"""The decision of one agent at one timestep as a single-agent Gymnasium environment.

The observation of view (i, t) is learner Q^i_t's input (:mod:`sb3_sigma.core.inputs`)

    [ one-hot AOH of agent i at t | sigma_t flattened (sigma learners) | rules of agents 0..i-1 ]

as a float32 ``Box`` in [0, 1]; the action space is agent i's ``Discrete`` actions.

As an environment, a view is one decision: ``reset`` simulates the Dec-POMDP up to step t with
every agent following a fixed joint policy, and ``step`` takes agent i's action at t, the others
acting by their rules, and ends the view's episode (``terminated``: this view's one decision is
made). Before the last step the trajectory goes on in the view of (i, t+1), whose input is
``info["successor_observation"]``, in that view's own space; the value of that continuation is
what :class:`~sb3_sigma.learning.dqn.NextStepDQN` bootstraps from, through its successor learner,
never from this view.

The trainer does not step views: SB3 reads their spaces, and the planner and the replay memory
build whole batches from :attr:`AgentTimestepView.layout`.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_sigma.core.env import DecPOMDPEnv
from sb3_sigma.core.histories import extend_aoh, n_aoh
from sb3_sigma.core.inputs import InputLayout, flat_rules, input_layout
from sb3_sigma.core.problem import DecPOMDP
from sb3_sigma.core.statistic import SigmaTracker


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
    :param empty_history_input: the constant that an empty input (i-DQN at t = 0) is replaced
        by, see :data:`~sb3_sigma.core.inputs.EMPTY_HISTORY_INPUTS`.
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
        empty_history_input: str = "one",
    ) -> None:
        if not 0 <= t < horizon or not 0 <= agent < problem.n_agents:
            raise ValueError(f"no view for agent {agent} at t={t} with horizon {horizon}")
        self.problem, self.horizon, self.agent, self.t = problem, horizon, agent, t
        self.sees_sigma, self.sees_rules, self.statistic = sees_sigma, sees_rules, statistic
        self.empty_history_input = empty_history_input
        self.layout: InputLayout = input_layout(
            problem, agent, t, sees_sigma, sees_rules, statistic, empty_history_input
        )
        shape = (self.layout.input_size,)
        self.observation_space = spaces.Box(0.0, 1.0, shape=shape, dtype=np.float32)
        self.action_space = spaces.Discrete(problem.n_actions[agent])
        self.joint_policy = uniform_policy(problem, horizon, deterministic=statistic == "oh")
        self._sim = DecPOMDPEnv(problem, horizon)
        self._successor_view: AgentTimestepView | None = None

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
                self.sees_sigma, self.sees_rules, self.statistic, self.empty_history_input,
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
        layout = (self if step == self.t else self._successor()).layout
        rules = flat_rules(self.joint_policy[step], self.problem.n_agents)
        return layout.encode(histories[[self.agent]], sigma.reshape(1, -1), rules[None, :])[0]


def uniform_policy(
    problem: DecPOMDP, horizon: int, deterministic: bool = False
) -> list[list[np.ndarray]]:
    """Every agent picks uniformly at random after every history, or, ``deterministic``, always
    its first action (the OH statistic needs deterministic rules)."""
    policy = []
    for t in range(horizon):
        joint = []
        for i, A in enumerate(problem.n_actions):
            n = n_aoh(A, problem.n_observations[i], t)
            joint.append(np.eye(A)[np.zeros(n, int)] if deterministic else np.full((n, A), 1 / A))
        policy.append(joint)
    return policy
