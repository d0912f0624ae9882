"""The per-(agent, timestep) views: layout of the input, and the Gymnasium/SB3 env checks."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_sigma.core.histories import aoh_encoding
from sb3_sigma.core.inputs import flat_rules
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.statistic import initial_sigma, update_sigma
from wrappers.views import AgentTimestepView, uniform_policy


@pytest.mark.parametrize(
    "sigma, rules, t, agent, size",
    [
        (False, False, 0, 0, 1),  # i-DQN at t=0: one constant input
        (False, False, 2, 1, 10),  # two (action, observation) one-hots
        (True, False, 0, 0, 2),  # sigma_0 = b0
        (True, False, 2, 0, 10 + 2 * 36 * 36),
        (True, True, 2, 0, 10 + 2 * 36 * 36),  # agent 0 sees no rules
        (True, True, 2, 1, 10 + 2 * 36 * 36 + 36 * 3),  # agent 1 sees agent 0's rule
    ],
)
def test_input_size(sigma, rules, t, agent, size):
    view = AgentTimestepView(dectiger(), 3, agent, t, sees_sigma=sigma, sees_rules=rules)
    assert view.observation_space.shape == (size,)
    assert view.action_space.n == 3


def test_features_concatenate_history_sigma_and_earlier_rules():
    problem = dectiger()
    view = AgentTimestepView(problem, 3, 1, 1, sees_sigma=True, sees_rules=True)
    policy = uniform_policy(problem, 3)
    sigma = update_sigma(problem, initial_sigma(problem), policy[0]).reshape(1, -1)
    rules = flat_rules(policy[1], 2)[None, :]
    x = view.layout.encode(np.array([5]), sigma, rules)
    np.testing.assert_array_equal(x[0, :5], aoh_encoding(3, 2, 1)[5])
    np.testing.assert_allclose(x[0, 5 : 5 + 72], sigma[0], rtol=1e-6)
    np.testing.assert_allclose(x[0, 77:], 1 / 3, rtol=1e-6)
    assert x.dtype == np.float32


@pytest.mark.parametrize("sigma, rules", [(False, False), (True, False), (True, True)])
@pytest.mark.parametrize("t", [0, 2])
def test_views_pass_env_checkers(sigma, rules, t):
    view = AgentTimestepView(dectiger(), 3, 1, t, sees_sigma=sigma, sees_rules=rules)
    gym_check_env(view, skip_render_check=True)
    sb3_check_env(view, warn=False)


def test_view_episode_is_one_decision_with_successor_input():
    view = AgentTimestepView(dectiger(), 3, 0, 1, sees_sigma=True)
    obs, _ = view.reset(seed=3)
    assert view.observation_space.contains(obs)
    _, reward, terminated, truncated, info = view.step(0)
    assert terminated and not truncated
    successor = AgentTimestepView(dectiger(), 3, 0, 2, sees_sigma=True)
    assert successor.observation_space.contains(info["successor_observation"])
    assert reward in (-2.0, -101.0, 9.0)  # agent 0 listens; agent 1 listens or opens

    last = AgentTimestepView(dectiger(), 3, 0, 2)
    last.reset(seed=0)
    *_, terminated, truncated, info = last.step(1)
    assert terminated and not truncated and info["successor_observation"] is None


def test_view_reset_is_seeded():
    view = AgentTimestepView(dectiger(), 3, 1, 2, sees_sigma=True)
    first = [view.reset(seed=11)[0] for _ in range(2)]
    np.testing.assert_array_equal(first[0], first[1])
    draws = {tuple(view.reset(seed=s)[0][:10]) for s in range(20)}
    assert len(draws) > 1


def test_oh_statistic_view_is_smaller_and_passes_env_checkers():
    view = AgentTimestepView(dectiger(), 4, 1, 3, sees_sigma=True, sees_rules=True, statistic="oh")
    assert view.layout.sigma_size == 2 * 8 * 8  # instead of 2 * 216 * 216
    gym_check_env(view, skip_render_check=True)
    sb3_check_env(view, warn=False)
