"""The one schema of run settings: train.py's flags, experiment keys and --set all come from it."""

import dataclasses
import math

import pytest

from sb3_sigma.errors import ConfigError
from sb3_sigma.experiments.experiment import parse_assignments
from sb3_sigma.learning.config import (
    BUDGET_KEYS,
    MANAGED_KEYS,
    SETTINGS,
    RunConfig,
    coerce,
    field_name,
    flag,
    from_namespace,
    is_thesis_budget,
    thesis_reading,
    to_arguments,
)
from sb3_sigma.train import build_parser


def test_every_field_is_a_train_py_flag_with_its_default():
    parser = build_parser()
    actions = {a.dest: a for a in parser._actions}
    for f in dataclasses.fields(RunConfig):
        assert f.name in actions, f.name
        assert flag(f.name) in actions[f.name].option_strings
        assert actions[f.name].default == f.default
    assert from_namespace(parser.parse_args([])) == RunConfig()


def test_flags_round_trip_through_to_arguments():
    settings = {
        "horizon": 2, "learning_rate": 0.01, "hidden_sizes": [0, 7], "force_policy": ["OL", "Li"],
        "discount": 0.9, "max_grad_norm": None, "progress": False, "name": "x",
    }  # fmt: skip
    arguments = to_arguments(settings)
    assert arguments[:2] == ["--horizon", "2"] and "--no-progress" in arguments
    config = from_namespace(build_parser().parse_args(arguments))
    assert config == RunConfig(**settings)


def test_keys_are_any_spelling_of_a_flag():
    assert field_name("learning-rate") == field_name("--learning_rate") == "learning_rate"
    assert field_name("memory-size") == "buffer_size"  # an alias
    assert field_name("learning-rat") is None
    assert parse_assignments(["memory-size=300", "max-grad-norm=none"]) == {
        "buffer_size": 300,
        "max_grad_norm": None,
    }


@pytest.mark.parametrize(
    "name, value, fragment",
    [
        ("reward_scale", math.nan, "--reward-scale must be a finite number"),
        ("reward_scale", "nan", "--reward-scale must be a finite number"),
        ("learning_rate", -1.0, "--learning-rate must be greater than 0"),
        ("epsilon", 2, "--epsilon must be at least 0 and at most 1"),
        ("iterations", 0.5, "--iterations expects an integer"),
        ("iterations", True, "--iterations expects an integer"),
        ("hidden_sizes", [0, -1], "--hidden-sizes must be at least 0"),
        ("hidden_sizes", [], "--hidden-sizes expects comma-separated integers"),
        ("net", "huge", "--net 'huge' is not one of small, large"),
        ("progress", "maybe", "--no-progress expects true or false"),
    ],
)
def test_bad_values_are_rejected_naming_the_flag(name, value, fragment):
    with pytest.raises(ConfigError) as error:
        coerce(name, value)
    assert fragment in str(error.value) and "\n" not in str(error.value)
    with pytest.raises(ConfigError):
        RunConfig(**{name: value}).validate()


def test_experiment_values_are_coerced_like_flags():
    assert coerce("learning_rate", 1) == 1.0 and isinstance(coerce("learning_rate", 1), float)
    assert coerce("hidden_sizes", "0,10,100") == [0, 10, 100]
    assert coerce("force_policy", ["OL", "Li", "Li"]) == ["OL", "Li", "Li"]
    with pytest.raises(ConfigError, match="--set: --learning-rate must be a finite number"):
        parse_assignments(["learning-rate=inf"])


def test_the_readings_of_what_the_thesis_leaves_open_keep_its_budget():
    assert is_thesis_budget(RunConfig(weight_init="glorot", empty_history_input="zero"))
    assert is_thesis_budget(RunConfig(empty_history_input="one-tied"))
    assert thesis_reading(RunConfig(weight_init="glorot")) == {"weight_init": "glorot"}
    assert thesis_reading(RunConfig()) == {}
    assert not is_thesis_budget(RunConfig(rmsprop_alpha=0.9))  # not among the readings
    assert not is_thesis_budget(RunConfig(weight_init="glorot", eval_interval=500))


def test_budget_and_managed_settings_come_from_the_schema():
    assert set(BUDGET_KEYS) == {
        "iterations", "learning_rate", "batch_size", "buffer_size", "learning_starts",
        "target_update_interval", "epsilon", "gamma", "loss", "max_grad_norm", "reward_scale",
        "eval_interval", "eval_episodes", "final_eval_episodes", "exploration_initial_eps",
        "exploration_fraction", "optimizer", "rmsprop_alpha", "rmsprop_eps", "weight_init",
        "empty_history_input", "gradient_steps",
        "tau", "double_dqn", "learning_rate_final", "expected_rewards", "restarts",
    }  # fmt: skip
    assert set(MANAGED_KEYS) == {"seed", "log_dir", "name", "torch_threads", "progress"}
    assert all(setting.help for setting in SETTINGS.values())
