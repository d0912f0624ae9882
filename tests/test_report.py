"""``sb3-sigma report`` on a sweep folder whose runs are known: tables, counts, intervals, PNGs."""

import csv
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from sb3_sigma.cli import main as cli_main
from sb3_sigma.experiments.experiment import load_experiment
from sb3_sigma.experiments.report import (
    bootstrap_mean_band,
    classify,
    wilson_interval,
    write_report,
)
from sb3_sigma.experiments.sweep import Manifest, plan_sweep
from sb3_sigma.learning.config import RunConfig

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


def write_curves(run_dir: Path, values: list[float]) -> None:
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir / "tb"))
    for k, value in enumerate(values):
        writer.add_scalar("eval/mean_reward", value, (k + 1) * 1000)
        writer.add_scalar("eval/exact_value", value - 0.1, (k + 1) * 1000)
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
        write_curves(run_dir, [-6.0, -6.0 + spec.seed, reward, reward])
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


def test_markdown_table_has_counts_intervals_thesis_and_budget(known_sweep):
    out, files = known_sweep
    text = (out / "report" / "known.md").read_text()
    assert "QUICK BUDGET" in text and "NOT the thesis budget" in text
    rewards_a = [o[2] for o in OUTCOMES["a"]]
    low, high = independent_wilson(3, 5)
    mean_std = f"{np.mean(rewards_a):.2f} ({np.std(rewards_a, ddof=1):.2f})"
    row_a = (
        f"| a | 5 | {mean_std} | 3 / 5 | [{low:.2f}, {high:.2f}] | 4.57 (2.59) | 46 / 50 | "
        "[0.81, 0.97] | quick (not thesis): 4,000 it, lr 0.01, reward x0.1 |"
    )
    assert row_a in text
    low, high = independent_wilson(2, 4)
    assert "| b | 4 (+1 unfinished) |" in text and f"| 2 / 4 | [{low:.2f}, {high:.2f}] |" in text
    low, high = independent_wilson(5, 9)
    t_low, t_high = independent_wilson(45, 50)
    assert (
        f"| 5 / 9 | [{low:.2f}, {high:.2f}] | 4.36 (3.15) | 45 / 50 | [{t_low:.2f}, {t_high:.2f}]"
        in text
    )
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
    assert rows["b"]["unfinished"] == "1" and rows["g"]["kind"] == "group"
    assert rows["g"]["runs"] == "9" and rows["g"]["thesis_optimal"] == "45"
    runs = read_runs_csv(out / "report" / "known-runs.csv")
    assert runs["a-s3"]["class"] == "sub-optimal equilibrium"
    assert runs["a-s4"]["class"] == "not an equilibrium"
    assert runs["b-s0"]["class"] == "optimal"
    assert runs["b-s4"]["status"] == "failed" and "it broke here" in runs["b-s4"]["error"]
    assert {row["thesis_budget"] for row in runs.values()} == {"False"}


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


def test_thesis_budget_is_labelled_as_such(tmp_path):
    (tmp_path / "known.toml").write_text(EXPERIMENT)
    plan = plan_sweep(load_experiment(tmp_path / "known.toml"), tmp_path / "sweep", seeds=1)
    assert plan.thesis_budget
    plan.out_dir.mkdir()
    Manifest(plan, "local").save()
    run_dir = Path(plan.runs[0].run_dir)
    run_dir.mkdir()
    RunConfig().save(run_dir / "config.json")
    results = {"mean_reward": 5.1, "optimal": True, "equilibrium": True, "iterations": 10**6}
    (run_dir / "results.json").write_text(json.dumps(results))
    text = write_report(plan.out_dir)[0].read_text()
    assert "NOT the thesis budget" not in text and "| thesis: 1,000,000 it" in text
