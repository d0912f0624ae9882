"""Each agent's expected reward given its own history and action (``--expected-rewards``)."""

import numpy as np
import pytest
from random_models import random_policy, random_problem

from sb3_sigma.core.histories import n_aoh
from sb3_sigma.core.policy import deterministic_rule
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.rewards import agent_expected_rewards
from sb3_sigma.core.statistic import BatchedSigmaTracker
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.exploration import epsilon_soft_rule
from sb3_sigma.learning.planning import plan_episode
from sb3_sigma.learning.trainer import Trainer


def test_dectiger_first_step_beside_a_listening_partner():
    """At t = 0 (b0 uniform) beside an agent that listens: listening costs 2, opening a door
    alone gives -101 or +9 with equal chance, -46."""
    problem = dectiger()
    sigma = np.full((1, 2, 1), 0.5)
    listen = np.array([[[1.0, 0.0, 0.0]]])
    tables = agent_expected_rewards(problem, sigma, [listen, listen])
    for table in tables:
        np.testing.assert_allclose(table, [[[-2.0, -46.0, -46.0]]])


def test_weighted_by_the_agent_s_own_rule_they_give_the_expected_reward_of_the_joint_rule():
    """Sum over agent i's histories and actions of P(theta^i) delta^i(a^i | theta^i) r^i equals
    R(sigma_t, delta_t) (Eq. 3.1.2) for every agent: three agents, stochastic rules, two seeds."""
    problem = random_problem(seed=4)
    policies = [random_policy(problem, 3, seed) for seed in (1, 2)]
    tracker = BatchedSigmaTracker(problem, 2, "aoh")
    R = problem.R.reshape(problem.n_states, *problem.n_actions)
    for t in range(3):
        joint = [np.stack([policy[t][i] for policy in policies]) for i in range(3)]
        tables = tracker.agent_rewards(joint)
        sigma = tracker.sigma.reshape(2, problem.n_states, *(rule.shape[1] for rule in joint))
        value = np.einsum("kspqr,kpa,kqb,krc,sabc->k", sigma, *joint, R)
        for i, table in enumerate(tables):
            weights = sigma.sum(axis=tuple(a for a in range(1, 5) if a != 2 + i))[:, :, None]
            np.testing.assert_allclose((weights * joint[i] * table).sum(axis=(1, 2)), value)
        tracker.step(joint)


def test_the_oh_statistic_gives_the_aoh_statistic_s_rewards():
    """With deterministic rules the OH tracker's tables (put back on AOHs) are the AOH tracker's
    at every AOH the rules can reach, and 0 elsewhere."""
    problem = random_problem(seed=6, n_actions=(2, 3), n_observations=(3, 2))
    rng = np.random.default_rng(0)
    trackers = {variant: BatchedSigmaTracker(problem, 3, variant) for variant in ("aoh", "oh")}
    for t in range(3):
        joint = [
            deterministic_rule(rng.integers(0, A, size=(3, n_aoh(A, O, t))), A)
            for A, O in zip(problem.n_actions, problem.n_observations, strict=True)
        ]
        by_aoh, by_oh = (trackers[v].agent_rewards(joint) for v in ("aoh", "oh"))
        for i in range(2):
            reached = np.zeros(by_aoh[i].shape[:2], dtype=bool)
            np.put_along_axis(reached, trackers["oh"].oh_aoh[i], True, axis=1)
            np.testing.assert_allclose(by_oh[i], np.where(reached[..., None], by_aoh[i], 0.0))
            assert np.abs(by_aoh[i][reached]).sum() > 0
        for tracker in trackers.values():
            tracker.step(joint)


@pytest.mark.parametrize("expected_rewards", [False, True])
def test_the_trainer_stores_each_agent_s_expected_reward(tmp_path, expected_rewards):
    """i-DQN (which sees no sigma) with individual actions: before learning starts the rules
    stay epsilon-soft greedy, so agent i's stored reward at t = 0 is
    sum_s b0(s) sum_a^-i delta^-i(a^-i) R(s, a) for the action it took; without
    ``--expected-rewards`` every agent stores the sampled reward."""
    config = RunConfig(
        horizon=2, learner="idqn", exploration="individual-actions", epsilon=0.5, iterations=30,
        buffer_size=30, learning_starts=30, batch_size=8, reward_scale=0.1, progress=False,
        expected_rewards=expected_rewards,
    )  # fmt: skip
    trainer = Trainer(config, tmp_path / "run")
    for _ in range(20):
        trainer.run_iteration()
    problem, memory = trainer.problem, trainer.memory
    rewards, actions = memory.rewards[0, :20], memory.actions[0, :20]
    if not expected_rewards:
        np.testing.assert_array_equal(rewards[:, 0], rewards[:, 1])
        assert set(np.round(rewards[:, 0, 0] / 0.1, 4)) <= set(np.round(problem.R.ravel(), 4))
        return
    greedy = trainer.greedy_plan().rules[0]
    rules = [epsilon_soft_rule(rule[0].argmax(axis=1), 3, 0.5)[0] for rule in greedy]
    R = problem.R.reshape(2, 3, 3)
    expected = [
        np.einsum("s,b,sab->a", problem.b0, rules[1], R),
        np.einsum("s,a,sab->b", problem.b0, rules[0], R),
    ]
    for i in range(2):
        np.testing.assert_allclose(rewards[:, i, 0], 0.1 * expected[i][actions[:, i, 0]], rtol=1e-6)
    assert not np.array_equal(rewards[:, 0], rewards[:, 1])


def test_plans_give_rewards_only_when_asked(tmp_path):
    trainer = Trainer(RunConfig(horizon=2, iterations=5, progress=False), tmp_path / "run")
    args = (trainer.problem, trainer.layouts, trainer.learners, trainer.exploration, trainer.rngs)
    assert plan_episode(*args).agent_rewards is None
    plan = plan_episode(*args, agent_rewards=True)
    assert [[table.shape for table in step] for step in plan.agent_rewards] == [
        [(1, 1, 3), (1, 1, 3)],
        [(1, 6, 3), (1, 6, 3)],
    ]
    assert plan.agent_rewards[0][0][0, 0, 0] == pytest.approx(
        np.einsum("s,b,sb->", trainer.problem.b0, plan.rules[0][1][0, 0],
                  trainer.problem.R.reshape(2, 3, 3)[:, 0])
    )  # fmt: skip
