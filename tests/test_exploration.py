"""The four exploration strategies (thesis chapters 6 to 9)."""

import numpy as np
import pytest

from sb3_sigma.core.policy import deterministic_rule
from sb3_sigma.learning.exploration import Exploration, epsilon_soft_rule


def test_epsilon_soft_rule_is_alg5():
    rule = epsilon_soft_rule(np.array([2, 0]), 3, 0.1)
    np.testing.assert_allclose(
        rule, [[0.1 / 3, 0.1 / 3, 0.9 + 0.1 / 3], [0.9 + 0.1 / 3, 0.1 / 3, 0.1 / 3]]
    )
    np.testing.assert_allclose(rule.sum(axis=1), 1.0)


def test_individual_actions_never_replace_the_rule():
    exploration = Exploration("individual-actions", 0.5)
    rng = np.random.default_rng(0)
    assert not exploration.draw(3, 2, rng).any()
    rule = exploration.rules(np.array([[1, 1, 0]]), 3, np.array([False]), [rng])[0]
    assert rule.min() == pytest.approx(0.5 / 3)


@pytest.mark.parametrize("strategy", ["individual-rules", "sequenced"])
def test_individual_rule_coins_are_per_agent_and_step(strategy):
    mask = Exploration(strategy, 0.3).draw(3, 2, np.random.default_rng(1))
    many = np.stack(
        [Exploration(strategy, 0.3).draw(3, 2, np.random.default_rng(s)) for s in range(2000)]
    )
    assert mask.shape == (3, 2)
    assert many.mean() == pytest.approx(0.3, abs=0.02)
    assert (many[:, :, 0] != many[:, :, 1]).any()  # agents explore independently


def test_joint_rules_flip_one_coin_per_step_for_all_agents():
    many = np.stack(
        [Exploration("joint-rules", 0.3).draw(3, 4, np.random.default_rng(s)) for s in range(2000)]
    )
    assert (many == many[:, :, :1]).all()
    assert many[:, :, 0].mean() == pytest.approx(0.3, abs=0.02)


def test_random_rules_are_deterministic_and_cover_actions():
    exploration = Exploration("individual-rules", 1.0)
    rng = np.random.default_rng(2)
    greedy = np.zeros(216, dtype=np.int64)
    rule = exploration.rules(greedy[None], 3, np.array([True]), [rng])[0]
    assert set(np.unique(rule)) == {0.0, 1.0}
    np.testing.assert_array_equal(rule.sum(axis=1), 1.0)
    assert set(rule.argmax(axis=1)) == {0, 1, 2}
    np.testing.assert_array_equal(
        exploration.rules(greedy[None], 3, np.array([False]), [rng])[0],
        deterministic_rule(greedy, 3),
    )


def test_zero_epsilon_is_greedy():
    exploration = Exploration("joint-rules", 0.0)
    assert not exploration.draw(3, 2, np.random.default_rng(0)).any()


@pytest.mark.parametrize("strategy", ["individual-actions", "individual-rules", "sequenced"])
def test_rules_of_a_batch_are_each_seeds_own(strategy):
    """Seed k's rule and draws in a batch are exactly those it makes alone."""
    exploration = Exploration(strategy, 0.5)
    greedy = np.random.default_rng(3).integers(0, 3, size=(4, 36))
    explore = np.array([True, False, True, True])
    together = exploration.rules(greedy, 3, explore, [np.random.default_rng(s) for s in range(4)])
    for k in range(4):
        rng = np.random.default_rng(k)
        alone = exploration.rules(greedy[k : k + 1], 3, explore[k : k + 1], [rng])
        np.testing.assert_array_equal(together[k], alone[0])
        if strategy != "individual-actions":
            assert (together[k].argmax(axis=1) == greedy[k]).all() != explore[k]


@pytest.mark.parametrize("strategy", ["individual-actions", "individual-rules", "sequenced"])
def test_rules_of_a_batch_are_numpys_rules_and_draws(strategy):
    """The compiled rules: an exploring seed's rule is ``integers(0, A, n_aoh)`` of its own
    generator, the others greedy, epsilon-soft under individual actions with numpy's arithmetic,
    and the generators are left where numpy's draws leave them."""
    K, n_aoh, A = 6, 27, 3
    greedy = np.random.default_rng(9).integers(0, A, size=(K, n_aoh))
    explore = np.array([True, False, True, True, False, False])
    if strategy == "individual-actions":
        explore[:] = False
    epsilon = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 1.0])
    rngs, reference = ([np.random.default_rng(s) for s in range(K)] for _ in range(2))
    rule = Exploration(strategy, epsilon).rules(greedy, A, explore, rngs)
    for k in range(K):
        actions = reference[k].integers(0, A, size=n_aoh) if explore[k] else greedy[k]
        expected = deterministic_rule(actions, A)
        if strategy == "individual-actions":
            expected = epsilon[k] / A + (1.0 - epsilon[k]) * expected
        np.testing.assert_array_equal(rule[k], expected)
        assert rngs[k].random() == reference[k].random()


def test_greedy_actions_are_torchs_argmax():
    import torch as th

    from sb3_sigma.learning.planning import greedy_actions

    q = np.random.default_rng(3).integers(-2, 3, size=(5, 40, 4)).astype(np.float32)  # ties
    greedy, finite = greedy_actions(q)
    np.testing.assert_array_equal(greedy, th.from_numpy(q).argmax(dim=2).numpy())
    assert finite.all()
    q[1, 3, 2], q[1, 4, 0], q[1, 4, 3], q[2, 0, 1] = np.nan, np.nan, np.nan, np.inf
    q[3, 5] = -np.inf
    greedy, finite = greedy_actions(q)
    np.testing.assert_array_equal(greedy, th.from_numpy(q).argmax(dim=2).numpy())
    assert list(finite) == [True, False, False, False, True]
