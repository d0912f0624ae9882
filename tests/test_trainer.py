"""The lockstep trainer: exact plans, one episode per iteration, lockstep updates, seeding."""

import resource

import numpy as np
import pytest
import torch as th

from sb3_sigma.core.forcing import parse_forced_policy, reachable_follows
from sb3_sigma.core.problems import dectiger
from sb3_sigma.core.statistic import sigma_sequence
from sb3_sigma.errors import ConfigError
from sb3_sigma.learning.allocator import keep_freed_memory
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.dqn import NextStepDQN
from sb3_sigma.learning.trainer import Trainer, progress_fields

THREE_AGENTS = """agents: 3
discount: 1
values: reward
states: a b
start:
uniform
actions:
x y
x y
x y
observations:
p q
p q
p q
T: * :
uniform
T: x x x :
identity
O: * :
uniform
R: x x x : a : * : * : 1
R: y y y : b : * : * : 3
"""


def small(**overrides) -> RunConfig:
    settings = dict(
        horizon=3, iterations=40, buffer_size=100, learning_starts=20, batch_size=8,
        target_update_interval=15, eval_interval=20, eval_episodes=20, final_eval_episodes=50,
        progress=False,
    )  # fmt: skip
    settings.update(overrides)
    return RunConfig(**settings)


@pytest.mark.parametrize(
    "learner, exploration",
    [("sigma", "individual-actions"), ("sigma", "joint-rules"), ("sigma-delta", "sequenced")],
)
def test_plan_sigma_is_the_exact_statistic_of_the_planned_rules(tmp_path, learner, exploration):
    trainer = Trainer(small(learner=learner, exploration=exploration, epsilon=0.5), tmp_path)
    from sb3_sigma.learning.planning import plan_episode

    for _ in range(5):
        plan = plan_episode(
            trainer.problem, trainer.layouts, trainer.learners, trainer.exploration, trainer.rngs
        )
        rules = plan.seed_rules(0)
        exact = sigma_sequence(trainer.problem, rules)
        for t, rows in enumerate(plan.sigmas):
            np.testing.assert_allclose(rows[0], exact[t].ravel(), atol=1e-7)
        if plan.rule_rows is not None:
            for t, rows in enumerate(plan.rule_rows):
                np.testing.assert_array_equal(rows[0], rules[t][0].ravel())


def test_lockstep_one_episode_and_one_gradient_step_per_learner(tmp_path):
    trainer = Trainer(small(learner="idqn", exploration="individual-rules"), tmp_path)
    for _ in range(30):
        trainer.run_iteration()
    assert trainer.memory.size == 30
    for chain in trainer.learners:
        for learner in chain:
            assert learner._n_updates == 30 - 20 + 1
    # AOH indices grow as idx * 6 + a * 2 + o
    histories, actions = trainer.memory.histories[0, :30], trainer.memory.actions[0, :30]
    assert (histories[:, :, 0] == 0).all()
    np.testing.assert_array_equal(histories[:, :, 1] // 2, actions[:, :, 0])


def test_target_networks_are_copied_every_interval(tmp_path):
    trainer = Trainer(small(learner="sigma", exploration="individual-rules"), tmp_path)
    learner = trainer.learners[0][1]
    for _ in range(29):
        trainer.run_iteration()
        if trainer.iteration == 15:
            for a, b in zip(
                learner.q_net.parameters(), learner.q_net_target.parameters(), strict=True
            ):
                th.testing.assert_close(a, b)
    differs = any(
        not th.equal(a, b)
        for a, b in zip(learner.q_net.parameters(), learner.q_net_target.parameters(), strict=True)
    )
    assert differs


def test_same_seed_same_numbers(tmp_path):
    runs = []
    for k in range(2):
        trainer = Trainer(small(seed=5), tmp_path / str(k))
        for _ in range(30):
            trainer.run_iteration()
        runs.append(trainer)
    np.testing.assert_array_equal(runs[0].memory.actions, runs[1].memory.actions)
    for a, b in zip(
        runs[0].learners[1][2].q_net.parameters(),
        runs[1].learners[1][2].q_net.parameters(),
        strict=True,
    ):
        assert th.equal(a, b)
    other = Trainer(small(seed=6), tmp_path / "other")
    for _ in range(30):
        other.run_iteration()
    assert not np.array_equal(other.memory.actions, runs[0].memory.actions)


def test_a_trainer_keeps_freed_memory_for_the_next_step(tmp_path):
    """After a trainer starts, a 64 MB block freed and allocated again (a step's temporaries)
    comes back without page faults; under glibc's defaults it is mapped anew every time, 16,384
    faults each."""
    if not keep_freed_memory():
        pytest.skip("the C library is not glibc: its allocator is left as it is")
    Trainer(small(seed=5), tmp_path)

    def faults_of_a_block() -> int:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        th.ones(2**24)  # 64 MB, every page written, then freed
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    faults = [faults_of_a_block() for _ in range(6)]
    assert max(faults[2:]) < 1_000, faults  # the first blocks grow the heap to hold one


def test_three_agents_any_problem_file(tmp_path):
    path = tmp_path / "three.dpomdp"
    path.write_text(THREE_AGENTS)
    trainer = Trainer(
        small(problem=str(path), horizon=2, learner="sigma-delta", exploration="sequenced"),
        tmp_path / "run",
    )
    assert [layout.rule_size for layout in trainer.layouts[2]] == [
        2 + 2,
        8 + 8,
    ]  # agent 2 sees agents 0, 1
    (results,) = trainer.train()
    assert results["optimal"] is not None and np.isfinite(results["exact_value"])


def test_forced_policy_names_and_abbreviations():
    problem = dectiger()
    joint = parse_forced_policy(problem, ["OL", "Li", "open-right"])
    assert joint == [problem.joint_action((1, 1)), 0, problem.joint_action((2, 2))]
    with pytest.raises(ConfigError, match="names no single action"):
        parse_forced_policy(problem, ["OL", "fly", "Li"])


@pytest.mark.slow
def test_forcing_phase_reaches_the_forced_policy_then_learns(tmp_path):
    config = small(
        learner="sigma-delta", exploration="sequenced", net="small",
        force_policy=["OL", "Li", "Li"],
        iterations=20, learning_starts=50, buffer_size=200, eval_interval=50,
        force_max_iterations=3_000, learning_rate=0.01, seed=2,
    )  # fmt: skip
    trainer = Trainer(config, tmp_path)
    (results,) = trainer.train()
    assert trainer.force_reached == [True]
    (ended,) = trainer.force_ended_at
    assert results["force_phase_iterations"] == ended < 3_000
    assert results["iterations"] == ended + 20
    assert trainer.memory.size == 20  # the memory restarted with the true reward
    # no evaluation after the forcing phase but the final one: the forced policy is never best
    assert results["best"]["iteration"] == ended + 20
    assert results["best"]["exact_value"] == results["exact_value"]
    assert trainer.runs[0].model(1, 2, best=True).is_file()


def test_reachable_follows_checks_only_reached_histories():
    from sb3_sigma.core.policy import constant_policy

    problem = dectiger()
    policy = constant_policy(problem, [1, 0, 0])
    forced = parse_forced_policy(problem, ["OL", "Li", "Li"])
    assert reachable_follows(problem, policy, forced)
    assert not reachable_follows(problem, constant_policy(problem, [0, 0, 0]), forced)


def test_impossible_combination_names_the_valid_ones():
    with pytest.raises(ConfigError, match="valid combinations are idqn: individual-actions"):
        RunConfig(learner="idqn", exploration="sequenced").validate()


def test_oh_statistic_plans_match_the_oh_tracker(tmp_path):
    from sb3_sigma.core.statistic import SigmaTracker
    from sb3_sigma.learning.planning import plan_episode

    config = small(learner="sigma-delta", exploration="sequenced", statistic="oh", epsilon=0.5)
    trainer = Trainer(config, tmp_path)
    assert [layout.sigma_size for layout in trainer.layouts[0]] == [2, 2 * 4, 2 * 16]
    plan = plan_episode(
        trainer.problem, trainer.layouts, trainer.learners, trainer.exploration, trainer.rngs
    )
    tracker = SigmaTracker(trainer.problem, "oh")
    for t, rows in enumerate(plan.sigmas):
        np.testing.assert_allclose(rows[0], tracker.sigma.ravel(), atol=1e-7)
        tracker.step(plan.seed_rules(0)[t])
    (results,) = trainer.train()
    assert np.isfinite(results["exact_value"])


def test_oh_statistic_needs_deterministic_rules():
    with pytest.raises(ConfigError, match="--statistic oh needs deterministic"):
        RunConfig(learner="sigma", exploration="individual-actions", statistic="oh").validate()


@pytest.mark.parametrize(
    "learner, exploration, statistic",
    [("sigma", "individual-actions", "aoh"), ("sigma-delta", "sequenced", "aoh"),
     ("sigma-delta", "sequenced", "oh"), ("idqn", "joint-rules", "aoh")],
)  # fmt: skip
def test_planning_k_seeds_at_once_is_planning_each_alone(learner, exploration, statistic):
    """Seeds [4, 1, 9] planned together: each seed's rules, sigma and rule rows are bitwise those
    it plans alone, from its own networks and its own generator."""
    from sb3_sigma.learning.exploration import Exploration
    from sb3_sigma.learning.learners import build_views, layouts_of
    from sb3_sigma.learning.planning import plan_episode

    config = small(learner=learner, exploration=exploration, statistic=statistic, epsilon=0.5)
    problem, h = dectiger(), config.horizon
    views = build_views(problem, config)
    layouts = layouts_of(views)

    def learners(seeds):
        return [
            [NextStepDQN("MlpPolicy", view, seeds=[s * 1000 + i * h + t for s in seeds],
                         policy_kwargs={"net_arch": [4]}) for t, view in enumerate(chain)]
            for i, chain in enumerate(views)
        ]  # fmt: skip

    seeds = [4, 1, 9]
    exploration_ = Exploration(exploration, config.epsilon)
    together = plan_episode(
        problem, layouts, learners(seeds), exploration_, [np.random.default_rng(s) for s in seeds]
    )
    for k, seed in enumerate(seeds):
        alone = plan_episode(
            problem, layouts, learners([seed]), exploration_, [np.random.default_rng(seed)]
        )
        for t in range(h):
            for i in range(2):
                np.testing.assert_array_equal(together.rules[t][i][k], alone.rules[t][i][0])
            for rows in ("sigmas", "rule_rows"):
                if getattr(alone, rows) is not None:
                    np.testing.assert_array_equal(
                        getattr(together, rows)[t][k], getattr(alone, rows)[t][0]
                    )


def test_epsilon_schedule_is_sb3s_linear_schedule():
    from stable_baselines3.common.utils import LinearSchedule

    config = small(iterations=100, exploration_initial_eps=1.0, epsilon=0.1,
                   exploration_fraction=0.5)  # fmt: skip
    schedule = LinearSchedule(1.0, 0.1, 0.5)
    assert [config.epsilon_at(i) for i in range(100)] == [
        schedule(1.0 - i / 100) for i in range(100)
    ]
    assert (config.epsilon_at(0), config.epsilon_at(25), config.epsilon_at(60)) == (1.0, 0.55, 0.1)
    assert {small(epsilon=0.2).epsilon_at(i) for i in range(40)} == {0.2}  # the thesis: constant


def test_epsilon_schedule_gradient_steps_and_adam_reach_the_learners(tmp_path):
    config = small(exploration_initial_eps=0.9, exploration_fraction=0.5, gradient_steps=3,
                   optimizer="adam")  # fmt: skip
    trainer = Trainer(config, tmp_path)
    seen = []
    for _ in range(30):
        trainer.run_iteration()
        seen.append(trainer.exploration.epsilon)
    assert seen == [config.epsilon_at(i) for i in range(30)] and seen[0] == 0.9
    assert seen[-1] == config.epsilon  # 30 iterations of 40 are past the fraction 0.5
    trained = 30 - config.learning_starts + 1  # the memory holds 20 episodes at iteration 20
    learner = trainer.learners[1][2]
    assert learner._n_updates == 3 * trained
    assert type(learner.policy.optimizer) is th.optim.Adam


@pytest.mark.parametrize("sparse_inputs", ["off", "on"])  # closed-form step; LazyRMSprop
def test_a_falling_step_size_is_sb3s_linear_schedule_in_every_learner(tmp_path, sparse_inputs):
    from stable_baselines3.common.utils import LinearSchedule

    config = small(learning_rate=0.01, learning_rate_final=0.001, sparse_inputs=sparse_inputs)
    schedule = LinearSchedule(0.01, 0.001, 1.0)
    trainer = Trainer(config, tmp_path / "falling")
    constant = Trainer(small(learning_rate=0.01, sparse_inputs=sparse_inputs), tmp_path / "c")
    for i in range(config.iterations):
        trainer.run_iteration()
        constant.run_iteration()
        groups = [
            group for chain in trainer.learners for learner in chain
            for group in learner.policy.optimizer.param_groups
        ]  # fmt: skip
        if i + 1 >= config.learning_starts:  # stepped at this iteration
            assert {group["lr"] for group in groups} == {schedule(1.0 - i / config.iterations)}
    assert groups[0]["lr"] == pytest.approx(0.001 + 0.009 / config.iterations)
    learners = zip(trainer.learners[0], constant.learners[0], strict=True)
    assert all(  # the same draws and the same first step, then other steps
        not th.equal(a.q_net.layers[0].weight, b.q_net.layers[0].weight) for a, b in learners
    )
    with pytest.raises(ConfigError, match="--learning-rate-final cannot be used with --force"):
        small(learning_rate_final=0.0, force_policy=["OL", "Li", "Li"]).validate()


def test_rmsprop_alpha_reaches_every_optimizer(tmp_path):
    """--rmsprop-alpha is the smoothing constant of every network's RMSprop, the lazy sparse
    one included; the default is torch's 0.99."""
    assert RunConfig().rmsprop_alpha == th.optim.RMSprop([th.zeros(1)]).defaults["alpha"]
    runs = {}
    for alpha in (0.99, 0.9):
        trainer = Trainer(small(rmsprop_alpha=alpha, sparse_inputs="on"), tmp_path / str(alpha))
        optimizers = [learner.policy.optimizer for chain in trainer.learners for learner in chain]
        assert {group["alpha"] for o in optimizers for group in o.param_groups} == {alpha}
        for _ in range(30):
            trainer.run_iteration()
        runs[alpha] = th.cat(
            [p.detach().flatten() for p in trainer.learners[0][2].q_net.parameters()]
        )
    assert not th.equal(runs[0.99], runs[0.9])


@pytest.mark.slow
def test_new_options_resume_bit_for_bit(tmp_path):
    """A run with every option of the tuner, checkpointed halfway and restored into a new
    trainer, ends with the networks of the run that never stopped."""
    options = dict(optimizer="adam", tau=0.3, target_update_interval=4, gradient_steps=2,
                   double_dqn=True, exploration_initial_eps=1.0, loss="huber",
                   weight_init="glorot", learning_rate_final=0.0)  # fmt: skip
    whole = Trainer(small(**options), tmp_path / "whole")
    for _ in range(40):
        whole.run_iteration()
    half = Trainer(small(**options), tmp_path / "half")
    for _ in range(25):
        half.run_iteration()
    state = half.state_dict()
    resumed = Trainer(small(**options), tmp_path / "resumed")
    resumed.load_state_dict(state)
    for _ in range(15):
        resumed.run_iteration()
    for chain_a, chain_b in zip(whole.learners, resumed.learners, strict=True):
        for a, b in zip(chain_a, chain_b, strict=True):
            for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
                assert th.equal(x, y)


def test_training_reports_its_progress_at_every_evaluation(tmp_path):
    """``progress.json`` in the folder that trains (a batch's folder for a batch): the iteration
    reached, the iterations in all and the recent speed, which a sweep's ETA reads."""
    seen = []
    trainer = Trainer.create(small(log_dir=str(tmp_path), name="b"), ["t"], seeds=[0, 1])
    trainer.train(on_evaluation=lambda t, _: seen.append(t.folder.read_progress()))
    assert [record["iteration"] for record in seen] == [20, 40]
    assert {record["total"] for record in seen} == {40}
    assert all(record["iterations_per_second"] > 0 for record in seen)
    assert trainer.folder.path.name == "b-seeds0-1"
    assert not (tmp_path / "b-s0" / "progress.json").exists()  # the batch's folder has it
    assert trainer.folder.read_progress() is None  # and a finished run none


def test_a_batch_progress_bar_tells_finished_seeds_from_diverged_ones():
    """Of 5 seeds, 2 still training (one optimal), 2 finished their budget, 1 diverged."""
    running = [
        {"exact_value": 5.19, "optimal": True},
        {"exact_value": -6.0, "optimal": False},
    ]
    assert progress_fields(running, 5, finished=2) == {
        "optimal": "1/2", "best": "5.1900", "worst": "-6.0000", "finished": "2", "diverged": "1",
    }  # fmt: skip
    assert "diverged" not in progress_fields(running, 4, finished=2)
