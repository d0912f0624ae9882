import itertools

import numpy as np
import pytest
from random_models import random_policy, random_problem

from sb3_sigma.core.histories import aoh_to_oh, n_aoh
from sb3_sigma.core.policy import (
    aoh_rules_to_oh_policy,
    argmax_lowest,
    best_response,
    constant_policy,
    deterministic_rule,
    deviation_gains,
    evaluate,
    expected_reward,
    is_equilibrium,
    oh_policy_to_joint_policy,
    with_agent_rules,
)
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.statistic import initial_sigma

LI, OL, OR = 0, 1, 2
OPTIMUM_H3 = 5.1908125


def spec_optimal_oh_policy():
    """Thesis section 5.2: listen, listen, then open the door opposite to where the tiger was heard
    twice, otherwise listen. OHs at t=2: (hl,hl), (hl,hr), (hr,hl), (hr,hr)."""
    return [np.array([LI]), np.array([LI, LI]), np.array([OR, LI, LI, OL])]


def spec_optimal_policy(problem):
    return oh_policy_to_joint_policy(problem, [spec_optimal_oh_policy()] * 2)


def test_deterministic_rule_is_one_hot():
    rule = deterministic_rule(np.array([2, 0, 1]), 3)
    np.testing.assert_array_equal(rule, [[0, 0, 1], [1, 0, 0], [0, 1, 0]])


def test_oh_policy_to_joint_policy_gives_each_aoh_its_oh_action():
    problem = dectiger()
    joint = spec_optimal_policy(problem)
    assert [rule.shape for rule in joint[2]] == [(36, 3), (36, 3)]
    mapping = aoh_to_oh(3, 2, 2)
    for aoh in range(36):
        assert joint[2][0][aoh].argmax() == spec_optimal_oh_policy()[2][mapping[aoh]]


def test_aoh_rules_to_oh_policy_round_trips():
    problem = dectiger()
    oh_policy = spec_optimal_oh_policy()
    joint = oh_policy_to_joint_policy(problem, [oh_policy, oh_policy])
    rules = [rule[0].argmax(axis=1) for rule in joint]
    back = aoh_rules_to_oh_policy(rules, 3, 2)
    for t in range(3):
        np.testing.assert_array_equal(back[t], oh_policy[t])


def test_expected_reward_at_t0():
    problem = dectiger()
    sigma = initial_sigma(problem)
    listen = constant_policy(problem, [LI])[0]
    assert expected_reward(problem, sigma, listen) == pytest.approx(-2.0)
    open_left = constant_policy(problem, [(OL, OL)])[0]
    assert expected_reward(problem, sigma, open_left) == pytest.approx(-15.0)
    mixed = constant_policy(problem, [(LI, OR)])[0]
    assert expected_reward(problem, sigma, mixed) == pytest.approx(-46.0)


def test_spec_optimal_policy_value():
    problem = dectiger()
    assert evaluate(problem, spec_optimal_policy(problem)) == pytest.approx(OPTIMUM_H3, abs=1e-4)


@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
def test_always_listen(horizon):
    problem = dectiger()
    assert evaluate(problem, constant_policy(problem, [LI] * horizon)) == pytest.approx(
        -2.0 * horizon, abs=1e-12
    )


def test_discount_is_applied():
    problem = dectiger(discount=0.9)
    assert evaluate(problem, constant_policy(problem, [LI] * 3)) == pytest.approx(
        -2.0 * (1 + 0.9 + 0.81)
    )


def test_optimum_is_an_equilibrium_and_best_responses_keep_its_value():
    problem = dectiger()
    policy = spec_optimal_policy(problem)
    for agent in (0, 1):
        response = best_response(problem, policy, agent)
        assert response.value == pytest.approx(OPTIMUM_H3, abs=1e-9)
        assert [rules.shape for rules in response.rules] == [(1,), (6,), (36,)]
        own = aoh_rules_to_oh_policy(response.rules, 3, 2)
        for t in range(3):
            np.testing.assert_array_equal(own[t], spec_optimal_oh_policy()[t])
    assert is_equilibrium(problem, policy)
    assert max(abs(g) for g in deviation_gains(problem, policy)) < 1e-9


def test_open_left_then_listen_is_a_suboptimal_equilibrium():
    problem = dectiger()
    policy = constant_policy(problem, [OL, LI, LI])
    assert evaluate(problem, policy) == pytest.approx(-19.0)
    assert is_equilibrium(problem, policy)


def test_always_listen_is_not_an_equilibrium():
    problem = dectiger()
    policy = constant_policy(problem, [LI, LI, LI])
    assert not is_equilibrium(problem, policy)
    assert min(deviation_gains(problem, policy)) > 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_best_response_beats_random_policies_and_is_attained(seed):
    problem = dectiger()
    policy = random_policy(problem, 3, np.random.default_rng(seed))
    value = evaluate(problem, policy)
    for agent in (0, 1):
        response = best_response(problem, policy, agent)
        assert response.value >= value - 1e-12
        replaced = with_agent_rules(problem, policy, agent, response.rules)
        assert evaluate(problem, replaced) == pytest.approx(response.value, abs=1e-10)


def _brute_force_best_value(problem, policy, agent):
    A, O = problem.n_actions[agent], problem.n_observations[agent]
    sizes = [n_aoh(A, O, t) for t in range(len(policy))]
    best = -np.inf
    for flat in itertools.product(range(A), repeat=sum(sizes)):
        rules = np.split(np.array(flat), np.cumsum(sizes)[:-1])
        best = max(best, evaluate(problem, with_agent_rules(problem, policy, agent, rules)))
    return best


def test_best_response_matches_brute_force_on_dectiger_h2():
    problem = dectiger()
    policy = random_policy(problem, 2, np.random.default_rng(3))
    expected = _brute_force_best_value(problem, policy, 1)  # 3^(1+6) = 2187 rules
    assert best_response(problem, policy, 1).value == pytest.approx(expected, abs=1e-10)


def test_best_response_matches_brute_force_on_three_agents():
    problem = random_problem(5, n_actions=(2, 2, 2), n_observations=(2, 2, 2))
    policy = random_policy(problem, 2, np.random.default_rng(5))
    value = evaluate(problem, policy)
    for agent in range(3):
        expected = _brute_force_best_value(problem, policy, agent)  # 2^(1+4) rules
        response = best_response(problem, policy, agent)
        assert response.value == pytest.approx(expected, abs=1e-10)
        assert response.value >= value - 1e-12
    assert len(deviation_gains(problem, policy)) == 3


def test_constant_policy_with_tuples():
    problem = dectiger()
    policy = constant_policy(problem, [(LI, OL), (OR, LI)])
    assert [rule.shape for rule in policy[1]] == [(6, 3), (6, 3)]
    np.testing.assert_array_equal(policy[0][1], [[0, 1, 0]])
    assert (policy[1][0].argmax(axis=1) == OR).all()
    with pytest.raises(ValueError, match="actions for 2 agents"):
        constant_policy(problem, [(LI,)])


def test_ties_go_to_the_lowest_action():
    values = np.array([[1.0, 1.0, 0.5], [0.0, 2.0, 2.0 + 1e-15], [3.0, 2.0, 1.0]])
    np.testing.assert_array_equal(argmax_lowest(values), [0, 1, 0])


def test_best_response_basins_script_ends_every_start_at_an_equilibrium():
    import importlib.util
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "best_response_basins.py"
    spec = importlib.util.spec_from_file_location("best_response_basins", script)
    basins = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(basins)
    problem, rng = dectiger(), np.random.default_rng(0)
    for _ in range(10):
        value, policy = basins.settle(problem, basins.random_policy(problem, 2, rng))
        assert is_equilibrium(problem, policy)
        assert value == pytest.approx(evaluate(problem, policy))
        assert value <= -4.0 + 1e-9  # the optimum of Dec-Tiger at h = 2
    result = subprocess.run(
        [sys.executable, str(script), "dectiger", "--horizon", "2", "--starts", "30"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    lines = result.stdout.splitlines()
    assert lines[0] == "dectiger h=2: 30 starts, seed 0"
    counts = [int(line.split()[1]) for line in lines[1:]]
    assert sum(counts) == 30 and counts == sorted(counts, reverse=True)
