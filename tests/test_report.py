"""``sb3-sigma report`` on a sweep folder whose runs are known: tables, counts, intervals, PNGs."""

import csv
import json
import math
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from sb3_sigma.cli import main as cli_main
from sb3_sigma.core.evaluation import OPTIMAL_TOLERANCE
from sb3_sigma.experiments.experiment import load_experiment
from sb3_sigma.experiments.report import (
    AGREES,
    CURVE_FILE,
    DIFFERS,
    Row,
    RunRecord,
    bootstrap_mean_band,
    budget_label,
    classify,
    fisher_p_value,
    read_curves,
    row_budget_label,
    verdict,
    wilson_interval,
    write_report,
)
from sb3_sigma.experiments.report.curves import aligned
from sb3_sigma.experiments.report.figures import converged_range, plot_curves
from sb3_sigma.experiments.report.records import load_sweep
from sb3_sigma.experiments.report.statistics import OptimalFraction
from sb3_sigma.experiments.report.tables import table_rows
from sb3_sigma.experiments.sweep import Manifest, plan_sweep
from sb3_sigma.learning.config import RunConfig
from sb3_sigma.learning.presets import load_preset

Z = 1.959963984540054
EXPERIMENT = """
experiment = "known"
title = "Known test sweep"
seeds = 5

[settings]
horizon = 3
learner = "sigma-delta"
exploration = "sequenced"

[budget.quick]
iterations = 4000
learning-rate = 0.01
reward-scale = 0.1

[[group]]
name = "g"
thesis = { mean = 4.36, std = 3.15, optimal = 45, runs = 50, source = "Table 9.3" }

[[configuration]]
name = "a"
group = "g"
net = "small"
thesis = { mean = 4.57, std = 2.59, optimal = 46, runs = 50, source = "Table 9.1" }

[[configuration]]
name = "b"
group = "g"
net = "large"
"""
OPTIMUM = 5.190812
#: (optimal, equilibrium, final mean reward) per seed; None = the run failed.
OUTCOMES = {
    "a": [(True, True, 5.2), (True, True, 5.0), (True, True, 5.3), (False, True, -6.0),
          (False, False, -20.0)],
    "b": [(True, True, 5.1), (True, True, 4.9), (False, False, -2.0), (False, False, -3.0), None],
}  # fmt: skip


def independent_wilson(k: int, n: int) -> tuple[float, float]:
    """The Wilson interval as the roots of (p_hat - p)^2 = z^2 p (1 - p) / n."""
    p_hat, c = k / n, Z * Z / n
    roots = np.roots([1 + c, -(2 * p_hat + c), p_hat * p_hat])
    return float(min(roots.real)), float(max(roots.real))


def first_optimal_step(configuration: str, seed: int) -> int | None:
    """When a run of the fixture first reaches the optimum: optimal runs at 2,000 to 4,000."""
    outcome = OUTCOMES[configuration][seed]
    return 1000 * (2 + seed % 3) if outcome and outcome[0] else None


def write_curves(run_dir: Path, values: list[float], first_optimal: int | None, flag: bool) -> None:
    """Four evaluations; the exact value is within the optimality tolerance from
    ``first_optimal`` on, just outside it before; ``flag``: log ``eval/optimal`` as the trainer
    does (else the report falls back on the exact value)."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir / "tb"))
    for k, value in enumerate(values):
        step = (k + 1) * 1000
        optimal = first_optimal is not None and step >= first_optimal
        exact = OPTIMUM - (0.5 if optimal else 2) * OPTIMAL_TOLERANCE
        writer.add_scalar("eval/mean_reward", value, step)
        writer.add_scalar("eval/exact_value", exact, step)
        if flag:
            writer.add_scalar("eval/optimal", float(optimal), step)
    writer.close()


@pytest.fixture(scope="module")
def known_sweep(tmp_path_factory):
    folder = tmp_path_factory.mktemp("known")
    (folder / "known.toml").write_text(EXPERIMENT)
    plan = plan_sweep(load_experiment(folder / "known.toml"), folder / "sweep", "quick")
    plan.out_dir.mkdir()
    manifest = Manifest(plan, "local")
    for spec in plan.runs:
        outcome = OUTCOMES[spec.configuration][spec.seed]
        run_dir = Path(spec.run_dir)
        run_dir.mkdir()
        config = plan.configs[spec.name]
        config.save(run_dir / "config.json")
        if outcome is None:
            manifest.set(spec.name, status="failed", error="Traceback\nRunError: it broke here")
            continue
        optimal, equilibrium, reward = outcome
        results = {
            "run": spec.name, "iterations": 4000, "final_episodes": 10_000,
            "mean_reward": reward, "std_reward": 1.0, "exact_value": reward,
            "optimal": optimal, "equilibrium": equilibrium, "optimum": OPTIMUM,
            "wall_seconds": 60.0 + spec.seed, "force_phase_iterations": None,
            "thesis_budget": False,
        }  # fmt: skip
        (run_dir / "results.json").write_text(json.dumps(results))
        first = first_optimal_step(spec.configuration, spec.seed)
        write_curves(run_dir, [-6.0, -6.0 + spec.seed, reward, reward], first,
                     flag=spec.configuration == "a")  # fmt: skip
        manifest.set(spec.name, status="finished")
    manifest.save()
    files = write_report(plan.out_dir)
    return plan.out_dir, files


def read_runs_csv(path: Path) -> dict[str, dict]:
    with open(path, newline="") as handle:
        return {row["run"]: row for row in csv.DictReader(handle)}


def test_wilson_interval_matches_an_independent_computation():
    for k, n in ((3, 5), (46, 50), (0, 4), (4, 4), (7, 10)):
        assert wilson_interval(k, n) == pytest.approx(independent_wilson(k, n), abs=1e-12)
    assert wilson_interval(46, 50) == pytest.approx((0.8116, 0.9685), abs=1e-4)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_classes_come_from_the_exact_flags():
    assert classify({"optimal": True, "equilibrium": True}) == "optimal"
    assert classify({"optimal": False, "equilibrium": True}) == "sub-optimal equilibrium"
    assert classify({"optimal": False, "equilibrium": False}) == "not an equilibrium"
    assert classify({"optimal": None, "equilibrium": True}).startswith("equilibrium")


def test_bootstrap_band_brackets_the_mean():
    rng = np.random.default_rng(1)
    values = np.array([[1.0, 2.0, 5.0], [1.0, 4.0, np.nan], [1.0, 6.0, np.nan]])
    mean, low, high = bootstrap_mean_band(values, rng, samples=500)
    assert mean == pytest.approx([1.0, 4.0, 5.0])
    assert low[0] == high[0] == 1.0  # identical runs: no spread
    assert 2.0 <= low[1] < 4.0 < high[1] <= 6.0
    assert math.isnan(low[2]) and math.isnan(high[2])  # a single run has no band


def test_the_thesis_budget_with_changed_settings_is_not_called_the_thesis_budget():
    changed = budget_label({"budget": "thesis", "thesis_budget": False})
    assert changed.startswith("THESIS BUDGET WITH CHANGED SETTINGS: NOT the thesis budget")
    assert budget_label({"budget": "quick", "thesis_budget": False}).startswith("QUICK BUDGET: NOT")
    assert budget_label({"budget": "thesis", "thesis_budget": True}) == "thesis budget"
    presets = budget_label({"budget": "thesis", "thesis_budget": False}, presets=True)
    assert presets.startswith("PRESETS' OWN SETTINGS: NOT the thesis budget")


def test_markdown_table_has_counts_intervals_thesis_and_budget(known_sweep):
    out, files = known_sweep
    text = (out / "report" / "known.md").read_text()
    assert "QUICK BUDGET" in text and "NOT the thesis budget" in text
    rewards_a = [o[2] for o in OUTCOMES["a"]]
    low, high = independent_wilson(3, 5)
    mean_std = f"{np.mean(rewards_a):.2f} ({np.std(rewards_a, ddof=1):.2f})"
    p_a = independent_fisher(3, 5, 46, 50)
    row_a = (
        f"| a | 5 | 3 / 5 | [{low:.2f}, {high:.2f}] | 46 / 50 | [0.81, 0.97] | {p_a:.3g} | "
        f"{verdict(p_a)} | {mean_std} | 4.57 (2.59) | median 3,000 (3 of 5 reached it) | "
        "quick budget: NOT the thesis budget (4,000 iterations, 5 seeds) |"
    )
    assert row_a in text
    low, high = independent_wilson(2, 4)
    assert f"| b | 4 (+1 unfinished) | 2 / 4 | [{low:.2f}, {high:.2f}] | - | - | - | - |" in text
    assert (
        "| - | median 2,500 (2 of 4 reached it) | quick budget: NOT the thesis budget (4,000 "
        "iterations, 5 seeds) |" in text
    )
    low, high = independent_wilson(5, 9)
    t_low, t_high = independent_wilson(45, 50)
    p_g = independent_fisher(5, 9, 45, 50)
    assert (
        f"| **g** (all) | 9 (+1 unfinished) | 5 / 9 | [{low:.2f}, {high:.2f}] | 45 / 50 | "
        f"[{t_low:.2f}, {t_high:.2f}] | {p_g:.3g} | {DIFFERS} |" in text
    )
    assert (
        "median 3,000 (5 of 9 reached it) | quick budget: NOT the thesis budget (4,000 "
        "iterations, 5 seeds x 2 configurations) |" in text
    )
    assert "report written" not in text  # nothing depends on when or where it was written
    assert "| a | 3 | 1 | 1 | 0 |" in text  # optimal, sub-optimal eq., not eq., unfinished
    assert "| b | 2 | 0 | 2 | 1 |" in text
    assert "| g | 5 | 1 | 3 | 1 |" in text
    assert "`b-s4`: RunError: it broke here" in text
    assert "![a](curves-a.png)" in text and "![g](curves-group-g.png)" in text


def test_csv_tables_hold_the_same_numbers(known_sweep):
    out, _ = known_sweep
    with open(out / "report" / "known.csv", newline="") as handle:
        rows = {row["row"]: row for row in csv.DictReader(handle)}
    a = rows["a"]
    assert (a["runs"], a["optimal"], a["sub_optimal_equilibrium"], a["not_equilibrium"]) == (
        "5", "3", "1", "1",
    )  # fmt: skip
    assert float(a["wilson_low"]) == pytest.approx(independent_wilson(3, 5)[0], abs=1e-5)
    assert float(a["wilson_high"]) == pytest.approx(independent_wilson(3, 5)[1], abs=1e-5)
    rewards_a = [o[2] for o in OUTCOMES["a"]]
    assert float(a["mean_reward"]) == pytest.approx(np.mean(rewards_a), rel=1e-5)
    assert float(a["std_reward"]) == pytest.approx(np.std(rewards_a, ddof=1), rel=1e-5)
    assert float(a["thesis_mean"]) == 4.57 and a["thesis_optimal"] == "46"
    assert a["iterations"] == "4000" and a["learning_rate"] == "0.01"
    assert a["reward_scale"] == "0.1" and a["budget"] == "quick"
    assert a["thesis_budget"] == "False" and "NOT the thesis budget" in a["note"]
    assert a["budget_label"] == "quick budget: NOT the thesis budget (4,000 iterations, 5 seeds)"
    assert float(a["fisher_p"]) == pytest.approx(independent_fisher(3, 5, 46, 50), rel=1e-5)
    assert a["verdict"] == verdict(float(a["fisher_p"]))
    assert (a["first_optimal_median"], a["first_optimal_reached"], a["first_optimal_runs"]) == (
        "3000", "3", "5",
    )  # fmt: skip
    assert rows["b"]["verdict"] == "" and rows["b"]["first_optimal_median"] == "2500"
    assert rows["g"]["verdict"] == DIFFERS
    assert rows["b"]["unfinished"] == "1" and rows["g"]["kind"] == "group"
    assert rows["g"]["runs"] == "9" and rows["g"]["thesis_optimal"] == "45"
    runs = read_runs_csv(out / "report" / "known-runs.csv")
    assert runs["a-s3"]["class"] == "sub-optimal equilibrium"
    assert runs["a-s4"]["class"] == "not an equilibrium"
    assert runs["b-s0"]["class"] == "optimal"
    assert runs["b-s4"]["status"] == "failed" and "it broke here" in runs["b-s4"]["error"]
    assert {row["thesis_budget"] for row in runs.values()} == {"False"}
    assert runs["a-s2"]["first_optimal_iteration"] == "4000"
    assert runs["b-s1"]["first_optimal_iteration"] == "3000"  # from the exact value: no flag
    assert runs["a-s3"]["first_optimal_iteration"] == "never"
    assert runs["b-s4"]["first_optimal_iteration"] == ""  # failed: no curve
    assert {runs[f"a-s{seed}"]["budget_label"] for seed in range(5)} == {a["budget_label"]}


def test_learning_curve_pngs(known_sweep):
    out, files = known_sweep
    for name in ("curves-a.png", "curves-b.png", "curves-group-g.png"):
        data = (out / "report" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
        width, height = struct.unpack(">II", data[16:24])
        assert width >= 600 and height >= 500
        assert 20_000 < len(data) < 2_000_000
        assert out / "report" / name in files


def test_report_rejects_a_missing_or_foreign_folder(tmp_path, capsys):
    for folder, fragment in ((tmp_path / "nope", "no sweep folder"), (tmp_path, "no sweep.json")):
        with pytest.raises(SystemExit) as exit_info:
            cli_main(["report", str(folder)])
        assert exit_info.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0]
    (tmp_path / "sweep.json").write_text("{not json")
    with pytest.raises(SystemExit):
        cli_main(["report", str(tmp_path)])
    assert "not valid JSON" in capsys.readouterr().err


def one_thesis_run(tmp_path: Path, experiment: str = EXPERIMENT) -> Path:
    """A thesis-budget sweep of ``experiment`` with one seed whose first run ended optimal
    after 1,000,000 iterations (the others never started)."""
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "experiment.toml").write_text(experiment)
    plan = plan_sweep(load_experiment(tmp_path / "experiment.toml"), tmp_path / "sweep", seeds=1)
    assert plan.thesis_budget
    plan.out_dir.mkdir()
    manifest = Manifest(plan, "local")
    run_dir = Path(plan.runs[0].run_dir)
    run_dir.mkdir()
    RunConfig().save(run_dir / "config.json")
    results = {"mean_reward": 5.1, "optimal": True, "equilibrium": True, "iterations": 10**6}
    (run_dir / "results.json").write_text(json.dumps(results))
    manifest.set(plan.runs[0].name, status="finished")
    manifest.save()
    return plan.out_dir


def test_thesis_budget_is_labelled_as_such(tmp_path):
    text = write_report(one_thesis_run(tmp_path))[0].read_text()
    assert "NOT the thesis budget" not in text
    assert "| thesis settings, 1,000,000 iterations, 1 seed |" in text


def independent_fisher(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided Fisher exact p by hand: the hypergeometric probabilities of every table with the
    same margins that is no more likely than the observed one."""
    total, successes = n1 + n2, k1 + k2

    def probability(k: int) -> float:
        return math.comb(n1, k) * math.comb(n2, successes - k) / math.comb(total, successes)

    observed = probability(k1)
    tables = range(max(0, successes - n2), min(n1, successes) + 1)
    return sum(p for p in map(probability, tables) if p <= observed * (1 + 1e-7))


def test_fisher_exact_p_value_and_verdict():
    assert fisher_p_value(3, 5, 46, 50) == pytest.approx(0.08641611194330392, rel=1e-12)
    for k1, n1, k2, n2 in ((3, 5, 46, 50), (0, 5, 44, 50), (8, 8, 46, 50), (1, 3, 2, 9)):
        assert fisher_p_value(k1, n1, k2, n2) == pytest.approx(
            independent_fisher(k1, n1, k2, n2), rel=1e-9
        )
    assert fisher_p_value(46, 50, 46, 50) == pytest.approx(1.0)
    assert math.isnan(fisher_p_value(0, 0, 46, 50))
    assert verdict(fisher_p_value(3, 5, 46, 50)) == AGREES == "agrees (p >= 0.05)"
    assert verdict(fisher_p_value(0, 5, 44, 50)) == DIFFERS == "differs (p < 0.05)"
    assert verdict(0.05) == AGREES and verdict(math.nan) == "-"


def label(manifest: dict, seeds: int, preset: str | None = None, **settings) -> str:
    config = RunConfig(**settings).to_dict()
    runs = [
        RunRecord(f"a-s{seed}", "a", None, seed, Path("."), "finished", None, config)
        for seed in range(seeds)
    ]
    return row_budget_label(manifest, Row("a", "configuration", runs, None, preset))


def test_budget_labels_cannot_be_misread():
    thesis = {"budget": "thesis", "thesis_budget": True}
    shortened = {"budget": "thesis", "thesis_budget": False}
    assert label(thesis, 50) == "thesis settings, 1,000,000 iterations, 50 seeds"
    assert label(thesis, 8) == "thesis settings, 1,000,000 iterations, 8 seeds"
    assert label(shortened, 8, iterations=300_000) == (
        "thesis settings, 300,000 of the thesis's 1,000,000 iterations, 8 seeds"
    )
    assert label(shortened, 8, iterations=300_000, eval_interval=500) == (  # names the change
        "thesis settings with eval_interval=500: NOT the thesis budget (300,000 iterations, 8 "
        "seeds)"
    )
    # a reading of what the thesis leaves open keeps the thesis budget, and is named; the
    # thesis preset is such a reading
    read = "thesis settings read with weight_init=glorot, empty_history_input=zero"
    reading = dict(weight_init="glorot", empty_history_input="zero")
    assert label(thesis, 50, **reading) == f"{read}, 1,000,000 iterations, 50 seeds"
    assert label(thesis, 50, "thesis", **load_preset("thesis").settings) == (
        f"{read}, 1,000,000 iterations, 50 seeds"
    )
    assert label(shortened, 8, iterations=300_000, **reading) == (
        f"{read}, 300,000 of the thesis's 1,000,000 iterations, 8 seeds"
    )
    assert label(shortened, 8, iterations=300_000, epsilon=0.2, **reading) == (
        "thesis settings with epsilon=0.2, weight_init=glorot, empty_history_input=zero: NOT "
        "the thesis budget (300,000 iterations, 8 seeds)"
    )
    quick = {"budget": "quick", "thesis_budget": False}
    assert label(quick, 4, iterations=8000, learning_rate=0.01, reward_scale=0.1) == (
        "quick budget: NOT the thesis budget (8,000 iterations, 4 seeds)"
    )
    assert label(quick, 4, iterations=8000, restarts=16) == (
        "quick budget: NOT the thesis budget (8,000 iterations, best of 16 restarts, 4 seeds)"
    )
    # a preset's own settings are named as the preset's, not as a changed thesis budget, with
    # the budget settings the runs change (but the iterations, said anyway); runs recorded under
    # a retired preset's name ("fast", as in the committed presets results) still name what
    # changed
    fast = load_preset("fast", former=True).settings
    assert label(shortened, 50, "fast", **fast) == (
        "preset fast: NOT the thesis budget (6,000 iterations, 50 seeds)"
    )
    assert label(quick, 5, "fast", **{**fast, "iterations": 8000, "expected_rewards": True}) == (
        "preset fast, quick budget with expected_rewards=True: NOT the thesis budget (8,000 "
        "iterations, 5 seeds)"
    )
    idqn = {**load_preset("idqn").settings, "expected_rewards": True}
    assert label(shortened, 50, "fast-idqn", **idqn) == (  # idqn's name when it ran
        "preset fast-idqn with expected_rewards=True: NOT the thesis budget (6,000 iterations, 50 "
        "seeds)"
    )
    assert label(thesis, 50, "thesis") == "thesis settings, 1,000,000 iterations, 50 seeds"


@pytest.mark.slow
def test_export_then_regenerate_gives_the_same_tables(known_sweep, tmp_path, capsys):
    out, _ = known_sweep
    export = tmp_path / "results" / "known"
    assert cli_main(["report", str(out), "--export", str(export)]) == 0
    assert "exported" in capsys.readouterr().out
    files = {p.relative_to(export).as_posix() for p in export.rglob("*") if p.is_file()}
    assert "sweep.json" in files and "a-s0/results.json" in files and "a-s0/config.json" in files
    assert f"a-s0/{CURVE_FILE}" in files and "report/known.md" in files
    assert "report/curves-group-g.png" in files
    assert not any("tb" in Path(f).parts or f.endswith(".pt") for f in files)
    assert "b-s4/results.json" not in files  # the failed run has no results
    manifest = json.loads((export / "sweep.json").read_text())
    assert "arguments" not in manifest["runs"]["a-s0"]
    # no path of the machine that ran it: the names of the experiment file and the sweep folder
    assert (manifest["config_file"], manifest["exported_from"]) == ("known.toml", "sweep")
    assert json.loads((export / "a-s0" / "config.json").read_text())["log_dir"] == "sweep"
    assert not [f for f in files if str(tmp_path) in (export / f).read_text(errors="replace")]
    assert manifest["runs"]["b-s4"]["status"] == "failed"
    curves = read_curves(export / "a-s1")
    for tag, (steps, values) in read_curves(out / "a-s1").items():
        assert np.array_equal(curves[tag][0], steps) and np.array_equal(curves[tag][1], values)
    again = tmp_path / "again"
    write_report(export, again)  # from the export alone
    for name in ("known.md", "known.csv", "known-runs.csv"):
        sweep_text = (out / "report" / name).read_text()
        assert (export / "report" / name).read_text() == sweep_text
        assert (again / name).read_text() == sweep_text
    before = {f: (export / f).read_bytes() for f in files if not f.startswith("report/")}
    cli_main(["report", str(export / ".." / "known"), "--export", str(tmp_path / "second")])
    for f, data in before.items():  # an export of an export holds the same files
        if f != "sweep.json":
            assert (tmp_path / "second" / f).read_bytes() == data
    second = json.loads((tmp_path / "second" / "sweep.json").read_text())
    assert second["exported_from"] == "sweep"  # the sweep it came from, not the first export


def test_an_export_names_a_problem_file_where_experiment_files_name_it():
    from sb3_sigma.experiments.report.export import shareable

    record = {"problem": "/home/me/madp/problems/2generals.dpomdp", "log_dir": "/scratch/s1",
              "seed": 3}  # fmt: skip
    assert shareable(record) == {"problem": "problems/2generals.dpomdp", "log_dir": "s1", "seed": 3}
    assert shareable({"problem": "dectiger"}) == {"problem": "dectiger"}


def test_a_resumed_runs_curves_keep_what_it_logged_after_resuming_quietly(tmp_path, caplog):
    from torch.utils.tensorboard import SummaryWriter

    # as the trainer does: a run logs to 4,000, is killed, resumes from its 2,000 checkpoint
    # with purge_step=2001 and logs 3,000 and 4,000 again, differently
    first = SummaryWriter(str(tmp_path / "tb"))
    for step in (1000, 2000, 3000, 4000):
        first.add_scalar("eval/exact_value", -float(step), step)
    first.close()
    time.sleep(1.1)  # a later process: its event file is named, so read, after the first
    resumed = SummaryWriter(str(tmp_path / "tb"), purge_step=2001)
    for step in (3000, 4000):
        resumed.add_scalar("eval/exact_value", float(step), step)
    resumed.close()
    with caplog.at_level("WARNING"):
        steps, values = read_curves(tmp_path)["eval/exact_value"]
    assert steps.tolist() == [1000, 2000, 3000, 4000]
    assert values.tolist() == [-1000.0, -2000.0, 3000.0, 4000.0]
    assert not caplog.records  # TensorBoard's purge warning is expected, so not shown


ANOTHER = """
experiment = "another"
seeds = 1

[[configuration]]
name = "z-first-in-file"
thesis = { mean = 2.77, std = 7.18, optimal = 44, runs = 50, source = "Table 6.1" }

[[configuration]]
name = "a-second-in-file"
"""


@pytest.mark.slow
def test_a_summary_puts_the_rows_of_several_folders_in_one_table(known_sweep, tmp_path, capsys):
    out, _ = known_sweep
    another = one_thesis_run(tmp_path / "another", ANOTHER)
    summary = tmp_path / "summary"
    assert cli_main(["report", str(out), str(another), "--out", str(summary)]) == 0
    printed = capsys.readouterr().out
    text = (summary / "summary.md").read_text()
    assert text in printed.replace(f"\nwrote {summary / 'summary.md'}", "")
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line]
    # by experiment, then in the experiment file's order, groups last
    assert [row.split(" | ")[:2] for row in rows[1:]] == [
        ["| another", "z-first-in-file"], ["| another", "a-second-in-file"], ["| known", "a"],
        ["| known", "b"], ["| known", "**g** (all)"],
    ]  # fmt: skip
    assert rows[2] == (
        "| another | a-second-in-file | thesis budget, 1 seed | 0 / 0 - (+1 unfinished) | - | - | "
        "- | - (-) | - | 0 / 0 / 0 | - |"
    )
    low, high = independent_wilson(1, 1)
    p_z = independent_fisher(1, 1, 44, 50)
    assert rows[1] == (
        "| another | z-first-in-file | thesis settings, 1,000,000 iterations, 1 seed | "
        f"1 / 1 [{low:.2f}, {high:.2f}] | 44 / 50 [0.76, 0.94] | {p_z:.3g} | {verdict(p_z)} | "
        "5.10 (-) | 2.77 (7.18) | 1 / 0 / 0 | - |"
    )
    rewards_a = [o[2] for o in OUTCOMES["a"]]
    low, high = independent_wilson(3, 5)
    p_a = independent_fisher(3, 5, 46, 50)
    assert rows[3] == (
        "| known | a | quick budget: NOT the thesis budget (4,000 iterations, 5 seeds) | "
        f"3 / 5 [{low:.2f}, {high:.2f}] | 46 / 50 [0.81, 0.97] | {p_a:.3g} | {verdict(p_a)} | "
        f"{np.mean(rewards_a):.2f} ({np.std(rewards_a, ddof=1):.2f}) | 4.57 (2.59) | 3 / 1 / 1 | "
        "median 3,000 (3 of 5 reached it) |"
    )
    assert "| 2 / 4 [" in rows[4] and "(+1 unfinished) | - | - | - |" in rows[4]
    assert "| 5 / 9 [" in rows[5] and f"| {DIFFERS} |" in rows[5] and "| 5 / 1 / 3 |" in rows[5]
    # the CSV holds each report's CSV rows, unchanged
    with open(summary / "summary.csv", newline="") as handle:
        combined = list(csv.DictReader(handle))
    own = []
    for folder, name in ((another, "another"), (out, "known")):
        write_report(folder, tmp_path / f"report-{name}")
        with open(tmp_path / f"report-{name}" / f"{name}.csv", newline="") as handle:
            own += list(csv.DictReader(handle))
    assert combined == own


def test_a_summary_refuses_what_it_cannot_write_in_one_line(known_sweep, tmp_path, capsys):
    out, _ = known_sweep
    for args, fragment in (
        ([str(out), str(out), "--out", str(tmp_path / "s")], "is given twice"),
        ([str(out), str(tmp_path)], "say where with --out DIR"),
        ([str(out), str(out / "."), "--export", str(tmp_path / "e")], "--export takes one"),
        ([str(out), str(tmp_path / "nope"), "--out", str(tmp_path / "s")], "no sweep folder"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            cli_main(["report", *args])
        assert exit_info.value.code == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], lines
    assert not (tmp_path / "s").exists() and not (tmp_path / "e").exists()


def test_the_fraction_of_optimal_runs_at_each_evaluation(known_sweep):
    out, _ = known_sweep
    rows = {row.name: row for row in table_rows(load_sweep(out))}
    # a: the trainer's flags; b: the exact values (no flag); b-s4 failed, so has no curve
    for name, optimal, runs in (("a", [0, 1, 2, 3], 5), ("b", [0, 1, 2, 2], 4),
                                ("g", [0, 2, 4, 5], 9)):  # fmt: skip
        flags = [run.optimal_flags() for run in rows[name].runs if run.curves]
        fraction = OptimalFraction.of(flags)
        assert fraction.steps.tolist() == [1000, 2000, 3000, 4000]
        assert fraction.optimal.tolist() == optimal and fraction.runs.tolist() == [runs] * 4
        assert fraction.fraction == pytest.approx([k / runs for k in optimal])
        for k, low, high in zip(optimal, fraction.low, fraction.high, strict=True):
            assert (low, high) == pytest.approx(independent_wilson(k, runs), abs=1e-12)
    # runs evaluated at different iterations: each counts where it was evaluated
    fraction = OptimalFraction.of([
        (np.array([10, 20]), np.array([False, True])),
        (np.array([20, 30]), np.array([True, True])),
    ])  # fmt: skip
    assert fraction.steps.tolist() == [10, 20, 30]
    assert fraction.optimal.tolist() == [0, 2, 1] and fraction.runs.tolist() == [1, 2, 1]


def test_the_reward_panels_range_is_the_converged_region():
    # 101 runs: one evaluation in the first 5% of the iterations, far below (left out), and one
    # at the end, -100, -99, ..., 0: the 1st percentile of those is the second lowest, -99
    steps = np.array([40, 1000])
    values = np.stack([np.full(101, -1000.0), np.arange(101) - 100.0], axis=1)
    # from there to the optimum (the largest value when unknown), and 5% of that beyond each end
    assert converged_range(steps, values, optimum=5.0) == pytest.approx((-104.2, 10.2))
    assert converged_range(steps, values, optimum=None) == pytest.approx((-103.95, 4.95))
    at_50 = np.array([50, 1000])  # 50 is 5% of the iterations: still left out
    assert converged_range(at_50, values, optimum=0.0) == pytest.approx((-103.95, 4.95))
    unevaluated = np.vstack([values, [[-1000.0, np.nan]]])  # a run without the last evaluation
    assert converged_range(steps, unevaluated, optimum=0.0) == pytest.approx((-103.95, 4.95))
    # the 5% are of the iterations after learning starts: before, the networks are untrained
    before = np.array([400, 1000])
    assert converged_range(before, values, 0.0)[0] == pytest.approx(-1000 - 0.05 * 1000)
    assert converged_range(before, values, 0.0, learning_starts=500) == pytest.approx(
        (-103.95, 4.95)
    )
    assert converged_range(before, values, 0.0, learning_starts=1000)[0] < -1000  # never learned
    # a mean over runs above the optimum (noisy evaluation rewards) stays in sight
    noisy = np.array([[0.0, 4.0], [0.0, 8.0], [-20.0, -4.0]])  # at 1000: mean 8 / 3
    bottom = -4.0 + 0.02 * 8  # the 1st percentile of -4, 4 and 8
    assert converged_range(steps, noisy, 2.0) == pytest.approx(
        (bottom - 0.05 * (8 / 3 - bottom), 8 / 3 + 0.05 * (8 / 3 - bottom))
    )
    # every run at the optimum, or just below it: a range of a tenth of the optimum's size
    assert converged_range(steps, np.full((3, 2), 5.0), 5.0) == pytest.approx((4.475, 5.025))
    assert converged_range(steps, np.full((3, 2), -3.0), -2.9) == pytest.approx((-3.2045, -2.8855))
    assert converged_range(steps, np.full((2, 2), np.nan), 2.0) is None  # no values: autoscale


def test_figures_show_the_converged_region_unless_full_range(known_sweep, tmp_path, capsys):
    out, _ = known_sweep
    row = next(row for row in table_rows(load_sweep(out)) if row.name == "a")
    steps, values = aligned([run.curves["eval/mean_reward"] for run in row.runs if run.curves])
    assert {run.config["learning_starts"] for run in row.runs} == {5000}  # after 4,000 iterations
    shown = plot_curves("a", row.runs, tmp_path / "a.png", OPTIMUM, np.random.default_rng(0))
    assert shown["eval/mean_reward"] == pytest.approx(converged_range(steps, values, OPTIMUM))
    assert shown["optimal"] == pytest.approx((-0.03, 1.03))
    full = plot_curves("a", row.runs, tmp_path / "b.png", OPTIMUM, np.random.default_rng(0),
                       full_range=True)  # fmt: skip
    low, high = full["eval/mean_reward"]
    assert low < np.nanmin(values) and high > max(np.nanmax(values), OPTIMUM)
    assert full["eval/mean_reward"] != pytest.approx(shown["eval/mean_reward"])
    # the flag of sb3-sigma report: the same tables, other figures
    pngs = ("curves-a.png", "curves-b.png", "curves-group-g.png")
    for flag, folder in (([], tmp_path / "converged"), (["--full-range"], tmp_path / "full")):
        assert cli_main(["report", str(out), "--out", str(folder), *flag]) == 0
        printed = capsys.readouterr().out
        for name in pngs:
            assert f"wrote {folder / name}" in printed
            assert (folder / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    converged, full_md = ((tmp_path / f / "known.md").read_text() for f in ("converged", "full"))
    assert "The reward panels show the converged region" in converged
    assert "The reward panels show every value." in full_md
    assert converged.split("## Learning curves")[0] == full_md.split("## Learning curves")[0]
    own = (out / "report" / "known.csv").read_text()
    assert (tmp_path / "converged" / "known.csv").read_text() == own
    for name in pngs:
        assert (tmp_path / "converged" / name).read_bytes() == (out / "report" / name).read_bytes()
        assert (tmp_path / "full" / name).read_bytes() != (out / "report" / name).read_bytes()
