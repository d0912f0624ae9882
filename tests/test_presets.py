"""Presets: the shipped files, the retired ones, ``train.py --preset``, flags over presets, and
bad presets."""

import csv
import dataclasses
import json

import pytest
from test_scripts import ROOT, TINY, assert_one_line_error, run

from sb3_sigma.errors import ConfigError
from sb3_sigma.experiments.experiment import load_experiment
from sb3_sigma.learning.config import BUDGET_KEYS, DEFAULTS, RunConfig
from sb3_sigma.learning.presets import (
    RETIRED_DIR,
    Preset,
    available,
    load_preset,
    renamed,
    write_preset,
)

#: The shipped presets, each with the name it had before (``None``: it kept its name).
SHIPPED = {
    "quick": None,
    "sigma-delta": "fast-oh-expected",
    "idqn": "fast-idqn",
    "sigma": "fast-sigma",
    "sigma-delta-restarts": "fast-oh-restarts",
    "thesis": None,
}
#: The presets retired to ``experiments/presets/``.
RETIRED = ["fast", "fast-oh", "fast-oh-10k", "fast-oh-10k-tuned", "fast-oh-3problems",
           "fast-oh-expected-5k"]  # fmt: skip


def test_six_presets_ship_and_the_retired_ones_are_files_of_the_repository():
    assert available() == sorted(SHIPPED) and len(available()) <= 6
    assert renamed() == {old: new for new, old in SHIPPED.items() if old}
    assert sorted(path.stem for path in RETIRED_DIR.glob("*.toml")) == sorted(RETIRED)
    assert RETIRED_DIR == ROOT / "experiments" / "presets"
    for name in RETIRED:  # each keeps its name and its record of how it was found
        preset = load_preset(str(RETIRED_DIR / f"{name}.toml"))
        assert preset.name == name and {"command", "trials", "seeds", "date"} <= set(preset.found)


def test_a_retired_preset_by_its_file_has_exactly_its_old_settings():
    """``--preset experiments/presets/fast-oh-expected-5k.toml``: the settings it shipped with."""
    preset = load_preset(str(RETIRED_DIR / "fast-oh-expected-5k.toml"))
    assert preset.settings == {
        "learner": "sigma-delta", "exploration": "sequenced", "hidden_sizes": [64, 64, 64],
        "statistic": "oh", "iterations": 5000, "learning_rate": 0.0004434258620924079,
        "learning_rate_final": 0.00022171293104620394, "batch_size": 32, "buffer_size": 500,
        "learning_starts": 250, "target_update_interval": 1, "epsilon": 0.05,
        "exploration_initial_eps": 0.5, "exploration_fraction": 0.2, "optimizer": "adam",
        "double_dqn": True, "reward_scale": 0.01, "expected_rewards": True, "eval_interval": 500,
        "final_eval_episodes": 1000,
    }  # fmt: skip
    assert load_preset(str(RETIRED_DIR / "fast.toml")).settings == {
        "learner": "sigma-delta", "exploration": "sequenced", "hidden_sizes": [16, 16, 16],
        "statistic": "aoh", "iterations": 6000, "learning_rate": 0.007020266691317098,
        "batch_size": 32, "buffer_size": 1000, "learning_starts": 1000,
        "target_update_interval": 50, "gradient_steps": 2, "tau": 0.5, "reward_scale": 0.1,
        "eval_interval": 500, "final_eval_episodes": 1000,
    }  # fmt: skip


@pytest.mark.slow
def test_a_retired_preset_by_its_file_trains_its_settings(tmp_path):
    """``train.py --preset experiments/presets/fast.toml``, from the repository's root: its
    settings reach the run's ``config.json`` (the flags given override them)."""
    run("train.py", *TINY, "--preset", "experiments/presets/fast.toml", "--log-dir", tmp_path,
        "--name", "retired", cwd=ROOT)  # fmt: skip
    config = json.loads((tmp_path / "retired" / "config.json").read_text())
    settings = load_preset(str(RETIRED_DIR / "fast.toml")).settings
    flags = {"iterations", "learning_starts", "buffer_size", "target_update_interval",
             "eval_interval", "final_eval_episodes"}  # fmt: skip
    assert {k: config[k] for k in settings if k not in flags} == {
        k: v for k, v in settings.items() if k not in flags
    }
    assert (config["hidden_sizes"], config["learning_rate"]) == ([16, 16, 16], 0.007020266691317098)
    assert (config["iterations"], config["buffer_size"]) == (300, 500)  # TINY's flags


def test_a_former_name_on_the_command_line_names_the_preset_to_use(tmp_path):
    result = run("train.py", "--preset", "fast-oh-expected", cwd=tmp_path, check=False)
    assert_one_line_error(
        result,
        "--preset 'fast-oh-expected' is the former name of preset 'sigma-delta'; use --preset "
        "sigma-delta (see sb3-sigma presets)",
    )
    result = run("train.py", "--preset", "fast-oh", cwd=ROOT, check=False)
    assert_one_line_error(
        result,
        "--preset 'fast-oh' is a retired preset; give its file, --preset "
        "experiments/presets/fast-oh.toml (see sb3-sigma presets)",
    )
    assert not (tmp_path / "runs").exists()


def test_experiment_files_and_reports_still_resolve_former_names():
    """The copy of ``experiments/presets.toml`` kept with its committed results names the
    presets as they were called when they ran; it plans the settings the file plans now."""
    committed = load_experiment(ROOT / "experiments" / "results" / "presets" / "experiment.toml")
    now = load_experiment(ROOT / "experiments" / "presets.toml")
    assert [c.name for c in committed.configurations] == [c.name for c in now.configurations]
    for old, new in zip(committed.configurations, now.configurations, strict=True):
        assert old.settings == new.settings, old.name
        assert load_preset(old.preset, former=True).name == load_preset(new.preset).name
    presets = {c.name: c.preset for c in now.configurations}
    assert presets["fast-oh-expected-dectiger"] == "sigma-delta"
    assert presets["fast-dectiger"] == "experiments/presets/fast.toml"
    assert load_preset("fast-idqn", former=True).name == "idqn"


def test_each_measured_rate_is_its_row_of_the_committed_presets_report():
    """``evaluated_by``, ``evaluated_seeds`` and ``evaluated_optimal`` of a shipped preset are its
    configuration of ``experiments/presets.toml`` (the preset unchanged on Dec-Tiger h=3) and that
    row's optimal / N in ``experiments/results/presets/report/presets.csv``."""
    report = ROOT / "experiments" / "results" / "presets" / "report" / "presets.csv"
    with report.open() as handle:
        rows = {row["row"]: row for row in csv.DictReader(handle)}
    experiment = load_experiment(ROOT / "experiments" / "presets.toml")
    configurations = {c.name: c for c in experiment.configurations}
    assert experiment.settings == {"horizon": 3}
    measured = {}
    for name in available():
        found = load_preset(name).found
        if "evaluated_by" not in found:
            continue
        row, configuration = rows[found["evaluated_by"]], configurations[found["evaluated_by"]]
        assert configuration.preset == name  # the preset unchanged on Dec-Tiger
        assert configuration.settings == {**load_preset(name).settings, "problem": "dectiger"}
        expected = (found["evaluated_optimal"], found["evaluated_seeds"])
        assert (int(row["optimal"]), int(row["runs"])) == expected
        measured[name] = (found["evaluated_optimal"], found["evaluated_seeds"])
    assert measured == {"quick": (45, 50), "sigma-delta": (50, 50), "idqn": (29, 50),
                        "sigma": (20, 50), "sigma-delta-restarts": (50, 50)}  # fmt: skip


def test_the_thesis_preset_is_the_defaults_but_for_the_t0_learners_reading():
    """Every budget setting of the thesis's, and the reading of its t = 0 i-DQN learner that the
    committed arms support (a zero input, Keras's initialisation); the train.py defaults keep
    the reading every committed row ran with."""
    preset = load_preset("thesis")
    reading = {"empty_history_input": "zero", "weight_init": "glorot"}
    expected = {key: getattr(DEFAULTS, key) for key in BUDGET_KEYS} | reading
    assert preset.settings == {k: v for k, v in expected.items() if v is not None}
    assert RunConfig(**preset.settings) == dataclasses.replace(DEFAULTS, **reading)
    assert (DEFAULTS.empty_history_input, DEFAULTS.weight_init) == ("one", "torch")


@pytest.mark.parametrize("name", available())
def test_every_shipped_preset_is_valid_and_says_how_it_was_found(name):
    preset = load_preset(name)
    RunConfig(**preset.settings).validate()
    assert preset.name == name and preset.description
    assert preset.found.get("date")
    if name != "thesis":  # the tuned ones record their study
        assert {"command", "trials", "seeds"} <= set(preset.found)


def test_the_former_quick_start_preset_is_the_first_half_of_sigma_delta():
    """``fast-oh-expected-5k`` (retired) stops ``sigma-delta`` at iteration 5,000: every setting
    but the three that set the schedules' ends is the same, and its step size and epsilon at every
    iteration are those of the 10,000-iteration run, to float rounding."""
    from sb3_sigma.learning.learners import learning_rate

    half = RunConfig(**load_preset(str(RETIRED_DIR / "fast-oh-expected-5k.toml")).settings)
    full = RunConfig(**load_preset("sigma-delta").settings)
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


@pytest.mark.slow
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
    assert_one_line_error(result, "train.py: error: --preset 'fastest' is not a preset; choose one "
                          "of idqn, quick, sigma, sigma-delta, sigma-delta-restarts, thesis (see "
                          "sb3-sigma presets), or give a .toml file")  # fmt: skip
    assert not (tmp_path / "runs").exists()


def test_rmsprop_alpha_over_an_adam_preset_is_refused_in_one_line(tmp_path):
    result = run("train.py", "--preset", "idqn", "--rmsprop-alpha", "0.9", cwd=tmp_path,
                 check=False)  # fmt: skip
    assert_one_line_error(result, "--rmsprop-alpha only applies to --optimizer rmsprop, not adam")
    assert not (tmp_path / "runs").exists()
    # the default alpha is what every Adam run records, so an Adam run is still valid
    RunConfig(optimizer="adam").validate()
    RunConfig(optimizer="adam", rmsprop_alpha=0.99).validate()
    with pytest.raises(ConfigError, match="drop it or use --optimizer rmsprop"):
        RunConfig(optimizer="adam", rmsprop_alpha=0.9).validate()
