"""``--empty-history-input``: how the t = 0 i-DQN learner, whose history is empty, is fed, and
``--rmsprop-eps``."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_sigma.core.inputs import EMPTY_HISTORY_INPUTS, input_layout
from sb3_sigma.core.problems import load_problem
from sb3_sigma.errors import ConfigError
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]


def first_q_values(trainer: Trainer, agent: int) -> np.ndarray:
    """Q^agent_0(a) of every seed, ``[K, A]``, from the t = 0 learner's online network."""
    learner = trainer.learners[agent][0]
    layout = trainer.views[agent][0].layout
    inputs = th.from_numpy(layout.history_table).expand(learner.n_seeds, 1, 1)
    with th.no_grad():
        return learner.policy.q_net(inputs).numpy()[:, 0]


def trainer_of(tmp_path, **settings) -> Trainer:
    config = RunConfig(
        learner="idqn", net="small", exploration="individual-actions", iterations=60,
        learning_starts=20, batch_size=10, eval_interval=1000, final_eval_episodes=10,
        log_dir=str(tmp_path), progress=False, **settings,
    )  # fmt: skip
    return Trainer.create(config.validate(), ["test"], seeds=[0, 1, 2, 3])


@pytest.mark.parametrize("choice, value", [("one", 1.0), ("zero", 0.0), ("one-tied", 1.0)])
def test_an_empty_input_is_one_constant(choice, value):
    layout = input_layout(load_problem("dectiger"), 0, 0, empty_history_input=choice)
    assert layout.constant_input and layout.input_size == 1
    np.testing.assert_array_equal(layout.history_table, [[value]])


@pytest.mark.parametrize("sees_sigma, sees_rules, t", [(True, False, 0), (True, True, 0),
                                                       (False, False, 1)])  # fmt: skip
def test_inputs_that_are_not_empty_do_not_depend_on_the_choice(sees_sigma, sees_rules, t):
    problem = load_problem("dectiger")
    layouts = [
        input_layout(problem, 1, t, sees_sigma, sees_rules, empty_history_input=choice)
        for choice in EMPTY_HISTORY_INPUTS
    ]
    assert not any(layout.constant_input for layout in layouts)
    for layout in layouts[1:]:
        np.testing.assert_array_equal(layout.history_table, layouts[0].history_table)
        assert layout.input_size == layouts[0].input_size


@pytest.mark.parametrize("choice", ["zero", "one-tied"])
def test_with_glorot_every_first_action_starts_tied(choice, tmp_path):
    trainer = trainer_of(tmp_path, empty_history_input=choice, weight_init="glorot")
    for agent in (0, 1):
        np.testing.assert_array_equal(first_q_values(trainer, agent), 0.0)
        # the later learners are drawn as ever: not tied
        assert np.ptp(trainer.learners[agent][1].policy.q_net.layers[0].weight.detach().numpy()) > 0


def test_one_keeps_the_two_drawn_parameters_per_action(tmp_path):
    trainer = trainer_of(tmp_path)
    layer = trainer.learners[0][0].policy.q_net.layers[0]
    expected = layer.weight.detach().numpy()[:, :, 0] + layer.bias.detach().numpy()
    np.testing.assert_allclose(first_q_values(trainer, 0), expected, rtol=1e-6)
    assert np.ptp(first_q_values(trainer, 0), axis=1).min() > 0  # random, untied actions
    # zero feeds the same draws a 0: the bias alone, still untied under torch's initialisation
    zero = trainer_of(tmp_path / "zero", empty_history_input="zero")
    np.testing.assert_array_equal(first_q_values(zero, 0), layer.bias.detach().numpy())


def test_a_zero_input_learns_through_its_bias_alone(tmp_path):
    trainer = trainer_of(tmp_path, empty_history_input="zero", weight_init="glorot")
    layer = trainer.learners[0][0].policy.q_net.layers[0]
    weight = layer.weight.detach().clone()
    trainer.train()
    np.testing.assert_array_equal(layer.weight.detach().numpy(), weight.numpy())
    assert np.abs(layer.bias.detach().numpy()).max() > 0  # it learned Q_0(a)
    assert not np.all(first_q_values(trainer, 0) == 0)


def test_the_choice_changes_nothing_for_sigma_learners(tmp_path):
    values = []
    for choice in EMPTY_HISTORY_INPUTS:
        config = RunConfig(
            learner="sigma", net="small", exploration="individual-actions", iterations=40,
            learning_starts=20, batch_size=10, eval_interval=1000, final_eval_episodes=10,
            log_dir=str(tmp_path / choice), progress=False, empty_history_input=choice,
        )  # fmt: skip
        trainer = Trainer.create(config.validate(), ["test"], seeds=[0])
        trainer.train()
        values.append([p.detach().clone() for p in trainer.learners[0][0].policy.parameters()])
    for other in values[1:]:
        for a, b in zip(values[0], other, strict=True):
            assert th.equal(a, b)


def test_rmsprop_eps_reaches_every_optimizer(tmp_path):
    trainer = trainer_of(tmp_path, rmsprop_alpha=0.9, rmsprop_eps=1e-7)
    for chain in trainer.learners:
        for learner in chain:
            group = learner.policy.optimizer.param_groups[0]
            assert (group["alpha"], group["eps"]) == (0.9, 1e-7)
    default = trainer_of(tmp_path / "default").learners[0][0].policy.optimizer
    assert default.param_groups[0]["eps"] == 1e-8


def test_rmsprop_eps_needs_rmsprop():
    with pytest.raises(ConfigError, match="--rmsprop-eps only applies to --optimizer rmsprop"):
        RunConfig(optimizer="adam", rmsprop_eps=1e-7).validate()


@pytest.mark.slow
def test_train_and_evaluate_record_and_use_the_choice(tmp_path):
    common = [
        "--learner", "idqn", "--net", "small", "--exploration", "individual-actions",
        "--iterations", "300", "--learning-starts", "100", "--batch-size", "20",
        "--eval-interval", "100", "--final-eval-episodes", "200", "--log-dir", str(tmp_path),
        "--no-progress",
    ]  # fmt: skip
    run = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *common, "--empty-history-input", "zero",
         "--weight-init", "glorot", "--name", "zero"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    config = json.loads((tmp_path / "zero" / "config.json").read_text())
    assert config["empty_history_input"] == "zero"
    evaluated = subprocess.run(
        [sys.executable, str(ROOT / "evaluate.py"), str(tmp_path / "zero"), "--episodes", "100"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert evaluated.returncode == 0, evaluated.stderr
    bad = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *common, "--empty-history-input", "two"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert bad.returncode == 2 and "--empty-history-input" in bad.stderr
    assert "Traceback" not in bad.stderr
