"""The seed-batched core: every ``*_batch`` function against a loop of its single-seed
function over K seeds, each seed with its own random rules and its own generator.

The AOH statistic and everything simulated must be bitwise equal (the batch only adds a batch axis
to the same operations); exact values are one einsum over all seeds and agree to float64
rounding.
"""

import numpy as np
import pytest
from random_models import random_policy, random_problem

import sb3_sigma.core.statistic as statistic
from sb3_sigma.core.evaluation import evaluate_policies_batch, evaluate_policy
from sb3_sigma.core.histories import extend_aoh
from sb3_sigma.core.policy import (
    best_response,
    best_response_batch,
    constant_policy,
    deterministic_rule,
    deviation_gains,
    deviation_gains_batch,
    evaluate,
    evaluate_batch,
    expected_reward,
    expected_reward_batch,
    is_equilibrium,
    is_equilibrium_batch,
    stack_joint_policies,
)
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.simulate import (
    episodes_batch,
    sample_rows,
    sample_rows_batch,
    simulate_returns,
    simulate_returns_batch,
    transition,
)
from sb3_sigma.core.solve import solve
from sb3_sigma.core.statistic import (
    BatchedSigmaTracker,
    SigmaTracker,
    sigma_sequence,
    update_sigma,
    update_sigma_batch,
    update_sigma_oh,
    update_sigma_oh_batch,
)

#: Exact values: one einsum over K seeds sums in another order than K einsums.
ROUNDING = {"rtol": 1e-12, "atol": 1e-12}

PROBLEMS = {"dectiger": dectiger(), "random3": random_problem(0)}


def deterministic(policy):
    """The policy taking each rule's most likely action (one-hot rows)."""
    return [
        [deterministic_rule(rule.argmax(axis=1), rule.shape[1]) for rule in jr] for jr in policy
    ]


def seed_policies(problem, horizon, n_seeds, kind, seed=0):
    rng = np.random.default_rng([seed, horizon, n_seeds])
    policies = [random_policy(problem, horizon, rng) for _ in range(n_seeds)]
    return [deterministic(p) for p in policies] if kind == "deterministic" else policies


CASES = [
    ("dectiger", h, K, kind)
    for h in (3, 4)
    for K in (1, 3, 8)
    for kind in ("stochastic", "deterministic")
] + [("random3", 3, K, kind) for K in (1, 3, 8) for kind in ("stochastic", "deterministic")]


@pytest.mark.parametrize(("name", "horizon", "n_seeds", "kind"), CASES)
def test_update_sigma_batch_is_the_loop_bitwise(name, horizon, n_seeds, kind):
    problem = PROBLEMS[name]
    policies = seed_policies(problem, horizon, n_seeds, kind)
    sequences = [sigma_sequence(problem, policy[:-1]) for policy in policies]
    stacked = stack_joint_policies(policies)
    tracker = BatchedSigmaTracker(problem, n_seeds)
    np.testing.assert_array_equal(tracker.sigma, np.stack([seq[0] for seq in sequences]))
    for t in range(horizon - 1):
        sigmas = np.stack([seq[t] for seq in sequences])
        want = np.stack([seq[t + 1] for seq in sequences])
        got = update_sigma_batch(problem, sigmas, stacked[t])
        assert got.shape == want.shape and got.dtype == np.float64
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(tracker.step(stacked[t]), want)


@pytest.mark.parametrize("name", ["dectiger", "random3"])
def test_update_sigma_batch_chunked_and_unblocked_paths(name, monkeypatch):
    """Seeds split into chunks, and the path batched over all joint actions (no block-diagonal
    transition), give the same numbers as the loop."""
    problem = PROBLEMS[name]
    policies = seed_policies(problem, 3, 5, "stochastic", seed=1)
    stacked = stack_joint_policies(policies)
    sigmas = np.stack([sigma_sequence(problem, p[:1])[1] for p in policies])

    def loop():
        return np.stack([update_sigma(problem, sigmas[k], p[1]) for k, p in enumerate(policies)])

    monkeypatch.setattr(statistic, "SEED_CHUNK_ENTRIES", sigmas[0].size * 2)  # 1 seed a chunk
    np.testing.assert_array_equal(update_sigma_batch(problem, sigmas, stacked[1]), loop())
    monkeypatch.setattr(statistic, "_last_agent_block_transition", lambda problem: None)
    np.testing.assert_array_equal(update_sigma_batch(problem, sigmas, stacked[1]), loop())
    monkeypatch.setattr(statistic, "SEED_CHUNK_ENTRIES", 1 << 30)
    np.testing.assert_array_equal(update_sigma_batch(problem, sigmas, stacked[1]), loop())


def test_update_sigma_batch_refuses_mismatched_shapes():
    problem = dectiger()
    sigmas = np.repeat(statistic.initial_sigma(problem)[None], 3, axis=0)
    rules = [np.full((3, 1, 3), 1 / 3), np.full((2, 1, 3), 1 / 3)]
    with pytest.raises(ValueError, match="one rule per seed"):
        update_sigma_batch(problem, sigmas, rules)
    with pytest.raises(ValueError, match="expected"):
        update_sigma_batch(problem, sigmas[0], [rule[0] for rule in rules])


@pytest.mark.parametrize(
    ("name", "horizon", "n_seeds"),
    [("dectiger", 3, 1), ("dectiger", 4, 3), ("dectiger", 4, 8), ("random3", 3, 3)],
)
def test_oh_statistic_batch_is_the_loop(name, horizon, n_seeds):
    problem = PROBLEMS[name]
    policies = seed_policies(problem, horizon, n_seeds, "deterministic")
    stacked = stack_joint_policies(policies)
    lone = [SigmaTracker(problem, "oh") for _ in range(n_seeds)]
    batch = BatchedSigmaTracker(problem, n_seeds, "oh")
    for t in range(horizon - 1):
        for tracker, policy in zip(lone, policies, strict=True):
            tracker.step(policy[t])
        got = batch.step(stacked[t])
        # Bitwise where BLAS computes each row of a product on its own (OpenBLAS does).
        np.testing.assert_allclose(got, np.stack([tr.sigma for tr in lone]), rtol=1e-13, atol=1e-16)
        for i in range(problem.n_agents):
            np.testing.assert_array_equal(batch.oh_aoh[i], np.stack([tr.oh_aoh[i] for tr in lone]))


@pytest.mark.parametrize(("name", "t", "n_seeds"), [("dectiger", 0, 3), ("dectiger", 2, 8)])
def test_update_sigma_oh_batch_is_the_loop(name, t, n_seeds):
    """Any sigma_t and any actions after each OH (many seeds share a joint action, some not)."""
    problem = PROBLEMS[name]
    rng = np.random.default_rng([t, n_seeds])
    counts = [O**t for O in problem.n_observations]
    sigmas = rng.dirichlet(np.ones(problem.n_states * int(np.prod(counts))), size=n_seeds)
    sigmas = sigmas.reshape(n_seeds, problem.n_states, -1)
    actions = [
        rng.integers(0, A, size=(n_seeds, count))
        for A, count in zip(problem.n_actions, counts, strict=True)
    ]
    want = [update_sigma_oh(problem, sigmas[k], [a[k] for a in actions]) for k in range(n_seeds)]
    got = update_sigma_oh_batch(problem, sigmas, actions)
    np.testing.assert_allclose(got, np.stack(want), rtol=1e-13, atol=1e-16)
    with pytest.raises(ValueError, match="does not match"):
        update_sigma_oh_batch(problem, sigmas[:1], actions)


def test_oh_batch_tracker_refuses_stochastic_rules():
    problem = dectiger()
    tracker = BatchedSigmaTracker(problem, 2, "oh")
    stacked = stack_joint_policies(seed_policies(problem, 2, 2, "stochastic"))
    with pytest.raises(ValueError, match="deterministic"):
        tracker.step(stacked[0])
    with pytest.raises(ValueError, match="at least one seed"):
        BatchedSigmaTracker(problem, 0)


@pytest.mark.parametrize("n_seeds", [1, 3, 8])
@pytest.mark.parametrize("rows", [None, 0, 1, 5])
def test_sample_rows_batch_draws_what_each_seed_draws_alone(n_seeds, rows):
    rng = np.random.default_rng([7, n_seeds])
    shape = (n_seeds, 4) if rows is None else (n_seeds, rows, 4)
    probabilities = rng.dirichlet(np.ones(4), size=shape[:-1])
    probabilities[..., 1] = 0.0  # a zero-probability index must never be drawn
    generators = [np.random.default_rng([k, 1]) for k in range(n_seeds)]
    alone = [np.random.default_rng([k, 1]) for k in range(n_seeds)]
    got = sample_rows_batch(probabilities, generators)
    if rows is None:
        want = np.array([sample_rows(probabilities[k][None], g)[0] for k, g in enumerate(alone)])
    else:
        want = np.stack([sample_rows(probabilities[k], g) for k, g in enumerate(alone)])
    assert got.dtype == np.int64 and got.shape == shape[:-1]
    np.testing.assert_array_equal(got, want)
    assert not np.any(got == 1)
    # Every generator has drawn exactly as many uniforms as alone.
    assert [g.random() for g in generators] == [g.random() for g in alone]


def test_sample_rows_batch_seed_does_not_depend_on_its_batch():
    probabilities = np.random.default_rng(3).dirichlet(np.ones(3), size=(8, 6))
    batch = sample_rows_batch(probabilities, [np.random.default_rng(k) for k in range(8)])
    part = sample_rows_batch(probabilities[[5, 2]], [np.random.default_rng(k) for k in (5, 2)])
    np.testing.assert_array_equal(part, batch[[5, 2]])
    with pytest.raises(ValueError, match="generators"):
        sample_rows_batch(probabilities, [np.random.default_rng(0)])


@pytest.mark.parametrize(("name", "horizon", "n_seeds"), [("dectiger", 4, 3), ("random3", 3, 8)])
def test_simulate_returns_batch_is_the_loop_bitwise(name, horizon, n_seeds):
    problem = PROBLEMS[name]
    policies = seed_policies(problem, horizon, n_seeds, "stochastic")
    for policy in policies:  # deterministic actions given as ints for one agent and step
        policy[1][0] = policy[1][0].argmax(axis=1)
    stacked = stack_joint_policies(policies)
    generators = [np.random.default_rng([k, 9]) for k in range(n_seeds)]
    got = simulate_returns_batch(problem, stacked, 50, generators)
    want = [
        simulate_returns(problem, policy, 50, np.random.default_rng([k, 9]))
        for k, policy in enumerate(policies)
    ]
    np.testing.assert_array_equal(got, np.stack(want))


@pytest.mark.parametrize(("name", "horizon", "n_seeds"), [("dectiger", 4, 3), ("random3", 3, 8)])
def test_compiled_episodes_are_the_step_by_step_episodes(name, horizon, n_seeds):
    """One compiled call for K episodes draws what sampling step by step draws: the same
    histories, actions, rewards and joint actions, and the generators left in the same state."""
    problem = PROBLEMS[name]
    rules = stack_joint_policies(seed_policies(problem, horizon, n_seeds, "stochastic"))
    env, agents = ([np.random.default_rng([k, s]) for k in range(n_seeds)] for s in (1, 2))
    got = episodes_batch(problem, rules, env, agents)
    env, agents = ([np.random.default_rng([k, s]) for k in range(n_seeds)] for s in (1, 2))
    n, K, seeds = problem.n_agents, n_seeds, np.arange(n_seeds)
    state = sample_rows_batch(np.broadcast_to(problem.b0, (K, problem.n_states)), env)
    current = np.zeros((K, n), dtype=np.int64)
    histories, actions = np.zeros((K, n, horizon), np.int64), np.zeros((K, n, horizon), np.int64)
    rewards, joint_actions = np.zeros((K, horizon)), np.zeros((K, horizon), np.int64)
    for t in range(horizon):
        histories[:, :, t] = current
        for i in range(n):
            actions[:, i, t] = sample_rows_batch(rules[t][i][seeds, current[:, i]], agents)
        joint_actions[:, t] = np.ravel_multi_index(tuple(actions[:, :, t].T), problem.n_actions)
        rewards[:, t], state, joint_observation = transition(
            problem, state, joint_actions[:, t], env
        )
        observations = np.unravel_index(joint_observation, problem.n_observations)
        for i, (A, O) in enumerate(zip(problem.n_actions, problem.n_observations, strict=True)):
            current[:, i] = extend_aoh(current[:, i], actions[:, i, t], observations[i], A, O)
    for got_array, want in zip(got, (histories, actions, rewards, joint_actions), strict=True):
        np.testing.assert_array_equal(got_array, want)
    assert actions.std() > 0 and len(np.unique(histories[:, :, -1])) > 1  # episodes differ
    env_after, agents_after = ([np.random.default_rng([k, s]) for k in range(K)] for s in (1, 2))
    episodes_batch(problem, rules, env_after, agents_after)
    for a, b in zip([*env, *agents], [*env_after, *agents_after], strict=True):
        assert a.random() == b.random()


@pytest.mark.parametrize(("name", "horizon", "n_seeds", "kind"), CASES)
def test_exact_values_and_equilibria_batch(name, horizon, n_seeds, kind):
    problem = PROBLEMS[name]
    policies = seed_policies(problem, horizon, n_seeds, kind)
    stacked = stack_joint_policies(policies)
    values = evaluate_batch(problem, stacked)
    assert values.shape == (n_seeds,) and values.dtype == np.float64
    np.testing.assert_allclose(values, [evaluate(problem, p) for p in policies], **ROUNDING)
    sigmas = np.stack([sigma_sequence(problem, p[:1])[1] for p in policies])
    np.testing.assert_allclose(
        expected_reward_batch(problem, sigmas, stacked[1]),
        [expected_reward(problem, sigmas[k], p[1]) for k, p in enumerate(policies)],
        **ROUNDING,
    )
    if horizon == 4 and n_seeds == 8:
        return  # the best responses of the largest case add nothing but time
    gains = deviation_gains_batch(problem, stacked)
    assert gains.shape == (n_seeds, problem.n_agents)
    np.testing.assert_allclose(gains, [deviation_gains(problem, p) for p in policies], **ROUNDING)
    assert is_equilibrium_batch(problem, stacked).tolist() == [
        is_equilibrium(problem, p) for p in policies
    ]
    responses = best_response_batch(problem, stacked, problem.n_agents - 1)
    for response, policy in zip(responses, policies, strict=True):
        alone = best_response(problem, policy, problem.n_agents - 1)
        assert response.value == pytest.approx(alone.value, rel=1e-12, abs=1e-12)
        for got, want in zip(response.rules, alone.rules, strict=True):
            np.testing.assert_array_equal(got, want)


def test_equilibrium_batch_of_known_policies():
    """The optimal h = 3 Dec-Tiger policy is an equilibrium, always listening is not."""
    problem = dectiger()
    optimal = solve(problem, 3).joint_policy
    listen = constant_policy(problem, [0, 0, 0])
    stacked = stack_joint_policies([optimal, listen, optimal])
    assert is_equilibrium_batch(problem, stacked).tolist() == [True, False, True]
    np.testing.assert_allclose(evaluate_batch(problem, stacked), [5.190812, -6.0, 5.190812], 1e-6)


@pytest.mark.parametrize("n_seeds", [1, 3])
def test_evaluate_policies_batch_is_the_loop(n_seeds):
    problem = dectiger()
    policies = seed_policies(problem, 3, n_seeds, "deterministic", seed=4)
    results = evaluate_policies_batch(
        problem,
        stack_joint_policies(policies),
        episodes=40,
        optimum=5.1908,
        rngs=[np.random.default_rng([k, 100]) for k in range(n_seeds)],
    )
    assert len(results) == n_seeds
    for k, (got, policy) in enumerate(zip(results, policies, strict=True)):
        want = evaluate_policy(problem, policy, 40, 5.1908, np.random.default_rng([k, 100]))
        assert got.keys() == want.keys()
        assert got["mean_reward"] == want["mean_reward"]
        assert got["std_reward"] == want["std_reward"]
        assert got["exact_value"] == pytest.approx(want["exact_value"], rel=1e-12, abs=1e-12)
        assert (got["optimal"], got["equilibrium"]) == (want["optimal"], want["equilibrium"])
        assert all(type(got[key]) is type(want[key]) for key in got)
