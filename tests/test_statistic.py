import itertools

import numpy as np
import pytest
from random_models import random_policy, random_problem

from sb3_sigma.core.histories import aoh_to_oh, extend_aoh, n_aoh, n_oh
from sb3_sigma.core.policy import deterministic_rule, oh_policy_to_joint_policy
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.statistic import (
    SigmaTracker,
    _update_batched_over_joint_actions,
    initial_sigma,
    initial_sigma_oh,
    sigma_oh_sequence,
    sigma_sequence,
    state_marginal,
    update_sigma,
    update_sigma_oh,
)


def brute_force_sigmas(problem, joint_policy):
    """sigma_t as dicts {(s, aoh_0, ..., aoh_{n-1}): prob}, by plain Python enumeration."""
    A, O = problem.n_actions, problem.n_observations
    layer = {(s, *([0] * problem.n_agents)): float(problem.b0[s]) for s in range(problem.n_states)}
    layers = [layer]
    for joint_rule in joint_policy:
        nxt = {}
        for (s, *aohs), prob in layer.items():
            for actions in itertools.product(*[range(a) for a in A]):
                p_actions = prob
                for i, a in enumerate(actions):
                    p_actions *= joint_rule[i][aohs[i], a]
                ja = problem.joint_action(actions)
                for s2 in range(problem.n_states):
                    for observations in itertools.product(*[range(o) for o in O]):
                        jo = problem.joint_observation(observations)
                        p = p_actions * problem.T[s, ja, s2] * problem.O[ja, s2, jo]
                        key = (s2,) + tuple(
                            extend_aoh(aohs[i], actions[i], observations[i], A[i], O[i])
                            for i in range(problem.n_agents)
                        )
                        nxt[key] = nxt.get(key, 0.0) + p
        layer = nxt
        layers.append(layer)
    return layers


def as_array(problem, layer, t):
    counts = [
        n_aoh(A, O, t) for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
    ]
    sigma = np.zeros((problem.n_states, *counts))
    for key, prob in layer.items():
        sigma[key] = prob
    return sigma.reshape(problem.n_states, -1)


def aggregate_to_oh(problem, sigma, t):
    """Sum sigma over (state, joint AOH) into (state, joint OH)."""
    maps = [
        aoh_to_oh(A, O, t) for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
    ]
    oh_counts = tuple(n_oh(O, t) for O in problem.n_observations)
    joint_oh = np.ravel_multi_index(np.meshgrid(*maps, indexing="ij"), oh_counts).reshape(-1)
    out = np.zeros((problem.n_states, int(np.prod(oh_counts))))
    for s in range(problem.n_states):
        out[s] = np.bincount(joint_oh, weights=sigma[s], minlength=out.shape[1])
    return out


def sample_trajectories(problem, joint_policy, n_samples, rng):
    """Monte-Carlo: per t the sampled states and per-agent AOH indices."""
    A, O = problem.n_actions, problem.n_observations
    states = rng.choice(problem.n_states, size=n_samples, p=problem.b0)
    aohs = np.zeros((problem.n_agents, n_samples), dtype=np.int64)
    samples = [(states, aohs.copy())]
    for joint_rule in joint_policy:
        actions = np.stack(
            [_sample_rows(joint_rule[i][aohs[i]], rng) for i in range(problem.n_agents)]
        )
        ja = np.ravel_multi_index(tuple(actions), A)
        states = _sample_rows(problem.T[states, ja], rng)
        jo = _sample_rows(problem.O[ja, states], rng)
        observations = np.stack(np.unravel_index(jo, O))
        aohs = np.stack(
            [aohs[i] * (A[i] * O[i]) + actions[i] * O[i] + observations[i] for i in range(len(A))]
        )
        samples.append((states, aohs.copy()))
    return samples


def _sample_rows(probabilities, rng):
    cumulative = probabilities.cumsum(axis=1)
    u = rng.random(len(probabilities))[:, None] * cumulative[:, -1:]
    return (u > cumulative).sum(axis=1)


def test_initial_sigma_is_b0():
    problem = dectiger()
    np.testing.assert_array_equal(initial_sigma(problem), [[0.5], [0.5]])
    np.testing.assert_array_equal(initial_sigma_oh(problem), [[0.5], [0.5]])


@pytest.mark.parametrize("seed", [0, 1])
def test_sigma_sums_to_one_for_random_stochastic_rules(seed):
    problem = dectiger()
    rng = np.random.default_rng(seed)
    sigmas = sigma_sequence(problem, random_policy(problem, 4, rng))
    assert [s.shape for s in sigmas] == [(2, 6 ** (2 * t)) for t in range(5)]
    for sigma in sigmas:
        assert sigma.sum() == pytest.approx(1.0, abs=1e-12)
        assert (sigma >= 0).all()


def test_sigma_matches_brute_force_on_dectiger_h3():
    problem = dectiger()
    policy = random_policy(problem, 3, np.random.default_rng(2))
    exact = brute_force_sigmas(problem, policy)
    for t, sigma in enumerate(sigma_sequence(problem, policy)):
        np.testing.assert_allclose(sigma, as_array(problem, exact[t], t), rtol=0, atol=1e-9)


def test_sigma_matches_brute_force_on_random_three_agent_problem():
    problem = random_problem(3)
    policy = random_policy(problem, 2, np.random.default_rng(3))
    exact = brute_force_sigmas(problem, policy)
    sigmas = sigma_sequence(problem, policy)
    for t, sigma in enumerate(sigmas):
        assert sigma.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(sigma, as_array(problem, exact[t], t), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("problem", "horizon"), [(dectiger(), 3), (random_problem(4), 2)], ids=["dectiger", "random3"]
)
def test_both_update_paths_agree(problem, horizon):
    rng = np.random.default_rng(5)
    sigma = initial_sigma(problem)
    for joint_rule in random_policy(problem, horizon, rng):
        counts = tuple(rule.shape[0] for rule in joint_rule)
        batched = _update_batched_over_joint_actions(problem, sigma, joint_rule, counts)
        sigma = update_sigma(problem, sigma, joint_rule)
        np.testing.assert_allclose(sigma, batched, rtol=0, atol=1e-15)


def _check_within_binomial_error(exact, counts, n_samples):
    frequency = counts / n_samples
    std = np.sqrt(exact * (1 - exact) / n_samples)
    assert (np.abs(frequency - exact) <= 5 * std + 1e-12).all(), (frequency, exact)


def test_state_marginal_matches_monte_carlo():
    problem = random_problem(6)
    policy = random_policy(problem, 3, np.random.default_rng(6))
    n_samples = 100_000
    samples = sample_trajectories(problem, policy, n_samples, np.random.default_rng(7))
    for sigma, (states, _) in zip(sigma_sequence(problem, policy), samples, strict=True):
        counts = np.bincount(states, minlength=problem.n_states)
        _check_within_binomial_error(state_marginal(sigma), counts, n_samples)


def test_state_and_own_history_marginal_matches_monte_carlo_on_dectiger():
    problem = dectiger()
    policy = random_policy(problem, 2, np.random.default_rng(8))
    n_samples = 100_000
    states, aohs = sample_trajectories(problem, policy, n_samples, np.random.default_rng(9))[2]
    sigma = sigma_sequence(problem, policy)[2].reshape(2, 36, 36)
    exact = sigma.sum(axis=2).reshape(-1)  # P(s_2, aoh of agent 0)
    counts = np.bincount(states * 36 + aohs[0], minlength=72)
    _check_within_binomial_error(exact, counts, n_samples)


@pytest.mark.parametrize("problem", [dectiger(), random_problem(10)], ids=["dectiger", "random3"])
def test_oh_statistic_is_aoh_statistic_summed_over_actions(problem):
    rng = np.random.default_rng(11)
    horizon = 3
    oh_policies = [
        [rng.integers(A, size=n_oh(O, t)) for t in range(horizon)]
        for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
    ]
    sigmas_oh = sigma_oh_sequence(problem, oh_policies)
    sigmas = sigma_sequence(problem, oh_policy_to_joint_policy(problem, oh_policies))
    for t, (sigma_oh, sigma) in enumerate(zip(sigmas_oh, sigmas, strict=True)):
        assert sigma_oh.shape == (problem.n_states, int(np.prod(problem.n_observations)) ** t)
        np.testing.assert_allclose(sigma_oh, aggregate_to_oh(problem, sigma, t), atol=1e-14)


def test_update_rejects_mismatched_shapes():
    problem = dectiger()
    rule = deterministic_rule(np.zeros(1, dtype=int), 3)
    with pytest.raises(ValueError, match="2 rules"):
        update_sigma(problem, initial_sigma(problem), [rule])
    with pytest.raises(ValueError, match="does not match"):
        update_sigma(problem, np.ones((2, 36)) / 72, [rule, rule])
    with pytest.raises(ValueError, match="expected"):
        update_sigma(problem, initial_sigma(problem), [rule, np.ones((1, 2))])
    with pytest.raises(ValueError, match="does not match"):
        update_sigma_oh(problem, np.ones((2, 4)) / 8, [np.zeros(1, int), np.zeros(1, int)])


def test_tracker_oh_statistic_is_the_aoh_statistic_summed_over_actions():
    problem = dectiger()
    rng = np.random.default_rng(4)
    aoh, oh = SigmaTracker(problem, "aoh"), SigmaTracker(problem, "oh")
    for t in range(3):
        joint = [deterministic_rule(rng.integers(0, 3, size=6**t), 3) for _ in range(2)]
        aoh.step(joint)
        oh.step(joint)
        n = 6 ** (t + 1)
        to_oh = aoh_to_oh(3, 2, t + 1)
        summed = np.zeros((2, 2 ** (t + 1), 2 ** (t + 1)))
        weights = aoh.sigma.reshape(2, n, n)
        np.add.at(summed, (slice(None), to_oh[:, None], to_oh[None, :]), weights)
        np.testing.assert_allclose(oh.sigma.reshape(summed.shape), summed, atol=1e-12)


def test_tracker_oh_statistic_rejects_stochastic_rules():
    problem = dectiger()
    with pytest.raises(ValueError, match="deterministic"):
        SigmaTracker(problem, "oh").step([np.full((1, 3), 1 / 3)] * 2)
