"""``sb3-sigma sweep --hours-per-process``: measured costs, and the seeds per process by them."""

import json
from pathlib import Path

import pytest

from sb3_sigma.cli import main as cli_main
from sb3_sigma.errors import ConfigError
from sb3_sigma.experiments.experiment import load_experiment
from sb3_sigma.experiments.sweep import costs, plan_batches, plan_sweep
from sb3_sigma.experiments.sweep.costs import (
    KEYS,
    Costs,
    costs_text,
    interpolate,
    key_of,
    load_costs,
)
from sb3_sigma.learning.config import RunConfig

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"
SIGMA_DELTA = {"learner": "sigma-delta", "horizon": 3, "exploration": "sequenced", "net": "small"}
#: 1, 10 and 50 seeds of 10^6 iterations: 0.3 h, 1 h and 4 h.
FIGURES = {1: 1.08, 10: 3.6, 50: 14.4}


def sigma_delta(**changes) -> RunConfig:
    return RunConfig(**{**SIGMA_DELTA, **changes})


def measured(figures=FIGURES) -> Costs:
    return Costs("2026-01-02", "a test machine", {key_of(sigma_delta()): dict(figures)})


def test_interpolation_is_linear_between_measured_seeds_and_along_the_last_two_beyond():
    assert interpolate(FIGURES, 1) == 1.08
    assert interpolate(FIGURES, 4) == pytest.approx(1.08 + 2.52 * 3 / 9)
    assert interpolate(FIGURES, 10) == 3.6
    assert interpolate(FIGURES, 30) == pytest.approx(3.6 + 10.8 * 20 / 40)
    assert interpolate(FIGURES, 100) == pytest.approx(14.4 + 10.8 * 50 / 40)
    assert interpolate({10: 5.0}, 20) == 10.0 and interpolate({10: 5.0}, 3) == 5.0
    assert interpolate({1: 5.0, 10: 3.0}, 20) == 3.0  # never cheaper than the largest measured


def test_seeds_within_picks_the_most_seeds_that_end_in_time():
    config = sigma_delta()
    assert measured().seeds_within(config, 1.0, 50) == (10, pytest.approx(1.0))  # up to H itself
    k, hours = measured().seeds_within(config, 0.99, 50)
    assert k == 9 and hours == pytest.approx((1.08 + 2.52 * 8 / 9) / 3.6) and hours <= 0.99
    assert measured().seeds_within(config, 4.0, 50) == (50, pytest.approx(4.0))
    assert measured().seeds_within(config, 100.0, 12)[0] == 12  # no more than there are seeds
    # restarts train side by side: 2 restarts of 5 seeds cost what 10 seeds do
    assert measured().seeds_within(sigma_delta(restarts=2), 1.0, 50)[0] == 5
    # half the iterations, twice the hours' worth
    assert measured().seeds_within(sigma_delta(iterations=500_000), 2.01, 50)[0] == 50
    with pytest.raises(ConfigError, match=r"one seed takes about 0\.3 h .* more than "
                       r"--hours-per-process 0\.1"):  # fmt: skip
        measured().seeds_within(config, 0.1, 50)


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"learner": "sigma"}, "learner=sigma, exploration=sequenced"),
        ({"batch_size": 32}, "batch_size=32"),
        ({"buffer_size": 5000}, "buffer_size=5000"),
        ({"engine": "torch"}, "engine=torch"),
    ],
)
def test_settings_never_measured_have_no_cost(changes, fragment):
    with pytest.raises(ConfigError, match="pass --seeds-per-process K instead") as error:
        measured().milliseconds(sigma_delta(**changes), 10)
    assert fragment in str(error.value)


def test_a_written_costs_file_reads_back(tmp_path):
    rows = [
        {**SIGMA_DELTA, "seeds": k, "engine": "numba", "ms_per_iteration": ms}
        for k, ms in FIGURES.items()
    ]
    rows.append({**SIGMA_DELTA, "seeds": 5, "engine": "numba", "error": "killed"})
    path = tmp_path / "costs.toml"
    path.write_text(costs_text(rows, "2026-01-02", "a test machine"))
    read = load_costs(path)
    assert read == measured()
    assert list(read.table) == [key_of(sigma_delta(engine="numba"))]
    assert len(KEYS) == len(next(iter(read.table)))


@pytest.mark.parametrize(
    "text, fragment",
    [
        (None, "No such file"),
        ("measured = \n", "Invalid"),
        ('measured = "x"\nmachine = "y"\n', "'cost'"),
        ('measured = "x"\nmachine = "y"\n[[cost]]\nproblem = "dectiger"\n', "'horizon'"),
    ],
)
def test_a_missing_or_malformed_costs_file_is_one_error_naming_the_fix(tmp_path, text, fragment):
    path = tmp_path / "costs.toml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_costs(path)
    message = str(error.value)
    assert "cannot read the measured costs" in message and fragment in message
    assert "--write-costs" in message and "\n" not in message


def test_the_shipped_costs_cover_every_thesis_table_at_the_thesis_budget(tmp_path):
    shipped = load_costs()
    assert shipped.measured and shipped.machine
    assert all(set(figures) >= {1, 10, 50} for figures in shipped.table.values())
    for path in sorted(EXPERIMENTS.glob("table*.toml")):
        plan = plan_sweep(load_experiment(path), tmp_path / path.stem, hours_per_process=2.5)
        assert set(plan.process_hours) == {c.name for c in plan.experiment.configurations}
        for name, (seeds, hours) in plan.process_hours.items():
            assert 1 <= seeds <= 50 and 0 < hours <= 2.5, (path.name, name)
            batches = [b for b in plan_batches(plan) if b.name.startswith(f"{name}-")]
            assert max(len(b.runs) for b in batches) <= seeds


def test_the_plan_takes_its_seeds_per_process_from_the_hours(tmp_path, monkeypatch):
    path = tmp_path / "costs.toml"
    path.write_text(costs_text(
        [{**SIGMA_DELTA, "seeds": k, "engine": "numba", "ms_per_iteration": ms}
         for k, ms in FIGURES.items()], "2026-01-02", "a test machine",
    ))  # fmt: skip
    monkeypatch.setattr(costs, "COSTS_FILE", path)
    experiment = load_experiment(EXPERIMENTS / "table9.1.toml")
    plan = plan_sweep(experiment, tmp_path / "out", only=["small-sigma-delta"], hours_per_process=1)
    assert plan.process_hours == {"small-sigma-delta": (10, pytest.approx(1.0))}
    assert [len(b.runs) for b in plan_batches(plan)] == [10] * 5
    with pytest.raises(ConfigError, match="configuration large-sigma-delta: --hours-per-process "
                       "has no measured cost for .*net=large"):  # fmt: skip
        plan_sweep(experiment, tmp_path / "out", hours_per_process=1)
    with pytest.raises(ConfigError, match="give one of them"):
        plan_sweep(experiment, tmp_path / "out", seeds_per_process=5, hours_per_process=1)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--hours-per-process", "0"], "must be above 0"),
        (["--hours-per-process", "soon"], "must be a number"),
        (["--hours-per-process", "1", "--seeds-per-process", "3"], "give one of them"),
        (["--hours-per-process", "1", "--budget", "quick"], "buffer_size=5000"),
    ],
)
def test_bad_hours_per_process_give_one_line(tmp_path, capsys, args, fragment):
    with pytest.raises(SystemExit) as exit_info:
        cli_main(["sweep", str(EXPERIMENTS / "table9.1.toml"), *args,
                  "--out", str(tmp_path / "out")])  # fmt: skip
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], lines
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_sweep_by_hours_prints_and_records_its_process_sizes(tmp_path, capsys):
    experiment = tmp_path / "tiny.toml"
    experiment.write_text(
        'experiment = "tiny"\ntitle = "Tiny"\nseeds = 3\n\n[settings]\nhorizon = 3\n'
        'learner = "sigma-delta"\nexploration = "sequenced"\niterations = 100\n'
        "learning-starts = 50\neval-interval = 50\neval-episodes = 10\n"
        'final-eval-episodes = 20\n\n[[configuration]]\nname = "a"\n'
    )
    out = tmp_path / "out"
    code = cli_main(["sweep", str(experiment), "--hours-per-process", "0.5", "--jobs", "1",
                     "--out", str(out)])  # fmt: skip
    assert code == 0
    stdout = capsys.readouterr().out
    shipped = load_costs()
    assert (f"a: 3 seeds per process, about 0.0 h each (costs measured {shipped.measured} on "
            f"{shipped.machine})") in stdout  # fmt: skip
    record = json.loads((out / "sweep.json").read_text())
    assert record["hours_per_process"] == 0.5
    assert record["process_hours"]["a"]["seeds"] == 3
    assert (out / "a-seeds0-2" / "batch.json").is_file()
