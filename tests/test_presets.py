"""Presets: the shipped files, ``train.py --preset``, flags over presets, and bad presets."""

import json

import pytest
from test_scripts import TINY, assert_one_line_error, run

from sb3_sigma.errors import ConfigError
from sb3_sigma.learning.config import BUDGET_KEYS, DEFAULTS, RunConfig
from sb3_sigma.learning.presets import Preset, available, load_preset, write_preset


def test_the_thesis_preset_is_the_defaults():
    preset = load_preset("thesis")
    expected = {key: getattr(DEFAULTS, key) for key in BUDGET_KEYS}
    assert preset.settings == {k: v for k, v in expected.items() if v is not None}
    assert RunConfig(**preset.settings) == DEFAULTS


@pytest.mark.parametrize("name", available())
def test_every_shipped_preset_is_valid_and_says_how_it_was_found(name):
    preset = load_preset(name)
    RunConfig(**preset.settings).validate()
    assert preset.name == name and preset.description
    assert preset.found.get("date")
    if name != "thesis":  # the tuned ones record their study
        assert {"command", "trials", "seeds"} <= set(preset.found)


def test_the_quick_start_preset_is_the_first_half_of_fast_oh_expected():
    """``fast-oh-expected-5k`` stops ``fast-oh-expected`` at iteration 5,000: every setting but
    the three that set the schedules' ends is the same, and its step size and epsilon at every
    iteration are those of the 10,000-iteration run, to float rounding."""
    from sb3_sigma.learning.learners import learning_rate

    half = RunConfig(**load_preset("fast-oh-expected-5k").settings)
    full = RunConfig(**load_preset("fast-oh-expected").settings)
    ends = {"iterations", "learning_rate_final", "exploration_fraction"}
    differ = {key for key in BUDGET_KEYS if getattr(half, key) != getattr(full, key)}
    assert differ == ends and (half.iterations, full.iterations) == (5_000, 10_000)
    half_rate, full_rate = learning_rate(half), learning_rate(full)
    for iteration in range(half.iterations):
        assert half.epsilon_at(iteration) == pytest.approx(full.epsilon_at(iteration), rel=1e-12)
        rates = [rate(c.progress_remaining(iteration)) for rate, c in
                 ((half_rate, half), (full_rate, full))]  # fmt: skip
        assert rates[0] == pytest.approx(rates[1], rel=1e-12)
    assert half.epsilon_at(999) > half.epsilon == half.epsilon_at(1_001)  # falls over 1,000


def test_write_preset_reads_back(tmp_path):
    settings = {"learning_rate": 0.003, "hidden_sizes": [0, 16, 16], "double_dqn": True,
                "loss": "huber", "exploration_initial_eps": 1.0, "batch_size": 32}  # fmt: skip
    found = {"command": 'sb3-sigma tune --set "x=1"', "trials": 3, "date": "2026-12-14"}
    write_preset(tmp_path / "mine.toml", Preset("mine", "a test", settings, found))
    preset = load_preset(str(tmp_path / "mine.toml"))
    assert (preset.name, preset.description, preset.found) == ("mine", "a test", found)
    assert preset.settings == settings


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[settings]\nlearning_rat = 0.1\n", "unknown setting 'learning_rat'"),
        ("[settings]\nseed = 3\n", "cannot set --seed"),
        ("[settings]\nlearning_rate = -1.0\n", "--learning-rate must be greater than 0"),
        ("[settings\n", "is not a TOML preset file"),
    ],
)
def test_bad_preset_files_are_refused_naming_the_file(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="bad.toml") as error:
        load_preset(str(path))
    assert fragment in str(error.value) and "\n" not in str(error.value)


def test_flags_given_override_the_preset(tmp_path):
    settings = {"learning_rate": 0.003, "batch_size": 16, "double_dqn": True, "tau": 0.5,
                "learner": "sigma", "exploration": "individual-actions"}  # fmt: skip
    write_preset(tmp_path / "p.toml", Preset("p", "test", settings, {"date": "2026-12-14"}))
    run("train.py", *TINY, "--preset", tmp_path / "p.toml", "--learning-rate", "0.02",
        "--name", "over", cwd=tmp_path)  # fmt: skip
    config = json.loads((tmp_path / "runs" / "over" / "config.json").read_text())
    assert config["learning_rate"] == 0.02  # the flag
    assert (config["batch_size"], config["double_dqn"], config["tau"]) == (16, True, 0.5)
    assert (config["learner"], config["exploration"]) == ("sigma", "individual-actions")
    assert config["iterations"] == 300  # TINY's flag over the default
    assert "--preset" in (tmp_path / "runs" / "over" / "command.txt").read_text()


def test_an_unknown_preset_is_one_line_naming_the_presets(tmp_path):
    result = run("train.py", "--preset", "fastest", cwd=tmp_path, check=False)
    assert_one_line_error(result, "'fastest' is not a preset", "thesis")
    assert not (tmp_path / "runs").exists()


def test_rmsprop_alpha_over_an_adam_preset_is_refused_in_one_line(tmp_path):
    result = run("train.py", "--preset", "fast-idqn", "--rmsprop-alpha", "0.9", cwd=tmp_path,
                 check=False)  # fmt: skip
    assert_one_line_error(result, "--rmsprop-alpha only applies to --optimizer rmsprop, not adam")
    assert not (tmp_path / "runs").exists()
    # the default alpha is what every Adam run records, so an Adam run is still valid
    RunConfig(optimizer="adam").validate()
    RunConfig(optimizer="adam", rmsprop_alpha=0.99).validate()
    with pytest.raises(ConfigError, match="drop it or use --optimizer rmsprop"):
        RunConfig(optimizer="adam", rmsprop_alpha=0.9).validate()
