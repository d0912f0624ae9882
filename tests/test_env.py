"""Tests of the PettingZoo environment and the vectorised episode simulator."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from random_models import random_policy, random_problem

from sb3_sigma.core.env import DecPOMDPEnv
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.simulate import sample_rows, simulate_returns


def random3():
    """The shared random 3-agent problem, named "random3" and discounted by 0.9."""
    return random_problem(discount=0.9, name="random3")


def always_listen(horizon: int):
    return [[np.zeros(6**t, dtype=np.int64)] * 2 for t in range(horizon)]


def trajectory(env: DecPOMDPEnv, seed: int, action_seed: int = 7) -> list:
    """Run one episode with random actions and record everything the env returned."""
    action_rng = np.random.default_rng(action_seed)
    record = [env.reset(seed=seed)]
    while env.agents:
        actions = {a: int(action_rng.integers(env.action_space(a).n)) for a in env.agents}
        record.append(env.step(actions))
    return record


@pytest.mark.parametrize("problem", [dectiger(), random3()], ids=["dectiger", "random3"])
def test_parallel_api(problem):
    parallel_api_test(DecPOMDPEnv(problem, horizon=3), num_cycles=20)


def test_spaces_and_agents():
    problem = random3()
    env = DecPOMDPEnv(problem, horizon=2)
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2"]
    for i, agent in enumerate(env.possible_agents):
        assert env.action_space(agent).n == problem.n_actions[i]
        assert env.observation_space(agent).n == problem.n_observations[i] + 1
    observations, infos = env.reset(seed=3)
    assert observations == {a: env.no_observation(a) for a in env.possible_agents}
    assert all(info["t"] == 0 for info in infos.values())


def test_episode_lasts_horizon_steps_and_terminates():
    env = DecPOMDPEnv(dectiger(), horizon=3)
    record = trajectory(env, seed=0)
    assert len(record) == 4
    for t, (observations, _, terminations, truncations, infos) in enumerate(record[1:], 1):
        assert all(infos[a]["t"] == t for a in infos)
        assert all(terminations[a] == (t == 3) for a in terminations)
        assert not any(truncations.values())
        assert all(0 <= o < 2 for o in observations.values())
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({"agent_0": 0, "agent_1": 0})


def test_same_seed_same_trajectory():
    env = DecPOMDPEnv(random3(), horizon=5)
    first, second = trajectory(env, seed=42), trajectory(env, seed=42)
    assert first == second
    other = [trajectory(env, seed=s) for s in range(10)]  # one may coincide, not all ten
    assert any(t != first for t in other)


def test_team_reward_identical_and_from_R():
    problem = random3()
    env = DecPOMDPEnv(problem, horizon=4)
    action_rng = np.random.default_rng(0)
    _, infos = env.reset(seed=5)
    while env.agents:
        actions = {a: int(action_rng.integers(env.action_space(a).n)) for a in env.agents}
        joint_action = problem.joint_action([actions[a] for a in env.possible_agents])
        expected = problem.R[infos["agent_0"]["state"], joint_action]
        _, rewards, _, _, infos = env.step(actions)
        assert list(rewards.values()) == [expected] * problem.n_agents


def test_reset_state_marginal_matches_b0():
    problem = replace(dectiger(), b0=np.array([0.8, 0.2]))
    env = DecPOMDPEnv(problem, horizon=1)
    env.reset(seed=0)
    n = 4000
    states = np.array([env.reset()[1]["agent_0"]["state"] for _ in range(n)])
    frequency = np.bincount(states, minlength=2) / n
    standard_error = np.sqrt(0.8 * 0.2 / n)
    assert abs(frequency[0] - 0.8) < 5 * standard_error


def test_listen_keeps_state_and_hears_correctly_most_of_the_time():
    env = DecPOMDPEnv(dectiger(), horizon=1)
    env.reset(seed=0)
    correct = 0
    n = 2000
    for _ in range(n):
        _, infos = env.reset()
        observations, rewards, _, _, next_infos = env.step({"agent_0": 0, "agent_1": 0})
        assert next_infos["agent_0"]["state"] == infos["agent_0"]["state"]
        assert rewards["agent_0"] == -2.0
        correct += observations["agent_0"] == infos["agent_0"]["state"]
    assert abs(correct / n - 0.85) < 5 * np.sqrt(0.85 * 0.15 / n)


def test_step_rejects_bad_actions():
    env = DecPOMDPEnv(dectiger(), horizon=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action"):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError, match="not in"):
        env.step({"agent_0": 0, "agent_1": 3})


def test_sample_rows_never_picks_zero_probability():
    rng = np.random.default_rng(0)
    probabilities = np.tile([0.0, 0.3, 0.0, 0.7, 0.0], (20000, 1))
    drawn = sample_rows(probabilities, rng)
    assert set(np.unique(drawn)) == {1, 3}
    assert abs((drawn == 3).mean() - 0.7) < 0.02


@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
def test_always_listen_returns_exactly_minus_two_per_step(horizon):
    returns = simulate_returns(dectiger(), always_listen(horizon), 500, rng=0)
    np.testing.assert_array_equal(returns, -2.0 * horizon)
    one_hot = [[np.eye(3)[rule] for rule in joint] for joint in always_listen(horizon)]
    np.testing.assert_array_equal(simulate_returns(dectiger(), one_hot, 500, 0), -2.0 * horizon)


def test_simulate_returns_uses_the_discount():
    returns = simulate_returns(dectiger(discount=0.5), always_listen(3), 10, rng=0)
    np.testing.assert_allclose(returns, -2.0 * (1 + 0.5 + 0.25))


def test_simulate_returns_is_reproducible():
    policy = random_policy(dectiger(), 3, 1)
    first = simulate_returns(dectiger(), policy, 1000, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(first, simulate_returns(dectiger(), policy, 1000, rng=3))


def test_simulate_returns_is_fast():
    policy = random_policy(dectiger(), 3, 1)
    simulate_returns(dectiger(), policy, 100, rng=0)
    start = time.perf_counter()
    returns = simulate_returns(dectiger(), policy, 10_000, rng=0)
    assert time.perf_counter() - start < 0.5
    assert returns.shape == (10_000,)


def test_simulate_returns_rejects_wrong_rule_shape():
    policy = always_listen(2)
    policy[1] = [np.zeros(5, dtype=np.int64)] * 2
    with pytest.raises(ValueError, match="t=1"):
        simulate_returns(dectiger(), policy, 10, rng=0)


@pytest.mark.parametrize(
    ("problem", "horizon"),
    [(dectiger(), 3), (dectiger(discount=0.9), 2), (random3(), 3)],
    ids=["dectiger-h3", "dectiger-discounted-h2", "random3-h3"],
)
def test_simulate_returns_mean_matches_exact_value(problem, horizon):
    policy_module = pytest.importorskip("sb3_sigma.core.policy")
    joint_policy = random_policy(problem, horizon, 1)
    exact = policy_module.evaluate(problem, joint_policy)
    returns = simulate_returns(problem, joint_policy, 20_000, rng=11)
    standard_error = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - exact) < 5 * standard_error


def test_simulate_returns_of_the_optimal_dectiger_policy():
    solve_module = pytest.importorskip("sb3_sigma.core.solve")
    solution = solve_module.solve(dectiger(), 3)
    returns = simulate_returns(dectiger(), solution.joint_policy, 20_000, rng=5)
    standard_error = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - 5.190812) < 5 * standard_error


def test_transition_steps_k_episodes_with_the_draws_of_the_pettingzoo_env():
    """One transition function: K seeds stepped together draw, per seed, what DecPOMDPEnv
    draws stepping that seed's episode alone."""
    from sb3_sigma.core.simulate import transition

    problem = dectiger()
    seeds = [3, 8, 1]
    envs = [DecPOMDPEnv(problem, 3) for _ in seeds]
    for env, seed in zip(envs, seeds, strict=True):
        env.reset(seed=seed)
    rngs = [np.random.default_rng(seed) for seed in seeds]
    states = np.array([env.state_index for env in envs])
    for rng in rngs:  # reset's start-state draw
        sample_rows(problem.b0[None], rng)
    for joint_action in (0, 4, 0):
        actions = problem.individual_actions(joint_action)
        steps = [env.step({"agent_0": actions[0], "agent_1": actions[1]}) for env in envs]
        rewards, states, observations = transition(
            problem, states, np.full(len(seeds), joint_action), rngs
        )
        for k, (obs, reward, *_) in enumerate(steps):
            assert states[k] == envs[k].state_index and reward["agent_0"] == rewards[k]
            assert problem.individual_observations(int(observations[k])) == (
                obs["agent_0"], obs["agent_1"],
            )  # fmt: skip
