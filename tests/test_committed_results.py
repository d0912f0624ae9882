"""The committed thesis-settings results (experiments/results/): the report regenerates them."""

import importlib.util
import json
from pathlib import Path

import pytest

from sb3_sigma.experiments.report import write_report, write_summary

RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"
TABLES = sorted(path.parent.name for path in RESULTS.glob("*/sweep.json"))
#: the thesis tables' exports, which ``experiments/results/summary`` puts in one table
THESIS_TABLES = [table for table in TABLES if table.startswith("table")]


@pytest.mark.parametrize("table", TABLES)
@pytest.mark.slow
def test_the_report_regenerates_the_committed_tables_exactly(table, tmp_path):
    folder = RESULTS / table
    written = write_report(folder, tmp_path)
    for path in written:
        if path.suffix in (".md", ".csv"):
            assert path.read_text() == (folder / "report" / path.name).read_text(), path.name


@pytest.mark.slow
def test_the_summary_of_every_thesis_table_regenerates_exactly(tmp_path):
    """``sb3-sigma report experiments/results/table* --out experiments/results/summary``."""
    written = write_summary([RESULTS / table for table in THESIS_TABLES], tmp_path)
    assert len(THESIS_TABLES) >= 5
    for path in written:
        assert path.read_text() == (RESULTS / "summary" / path.name).read_text(), path.name
    readme = (RESULTS.parents[1] / "README.md").read_text()
    table = [line for line in written[0].read_text().splitlines() if line.startswith("|")]
    assert "\n".join(table) in readme  # the README shows the summary as it is


def test_committed_results_stay_small():
    files = [path for path in RESULTS.rglob("*") if path.is_file()]
    assert TABLES and sum(path.stat().st_size for path in files) < 30e6
    assert not [path for path in files if path.suffix in (".pt", ".zip")]
    assert not [path for path in files if "tfevents" in path.name]


def test_committed_results_name_no_path_of_the_machine_that_ran_them():
    """Exports cut paths (the problem file to ``problems/NAME.dpomdp``, folders to their names),
    and a tune's study names its trials folder from the tune folder."""
    import sqlite3

    for path in RESULTS.rglob("*.json"):
        record = json.loads(path.read_text())
        for entry in [record, *record.get("runs", {}).values()]:
            paths = [v for v in entry.values() if isinstance(v, str) and v.startswith("/")]
            assert not paths, (path, paths)
    for study in RESULTS.glob("tunes/*/study.db"):
        with sqlite3.connect(study) as db:
            rows = db.execute("select value_json from trial_user_attributes where key = 'config'")
            assert {json.loads(value)["log_dir"] for (value,) in rows} == {"trials"}, study


@pytest.mark.slow
def test_the_empty_history_arms_table_regenerates_exactly():
    """``python experiments/empty_history_arms.py > experiments/results/empty-history/arms.md``:
    the arms' ends after 50,000 iterations and the committed row split by its t = 0 start."""
    spec = importlib.util.spec_from_file_location(
        "empty_history_arms", RESULTS.parent / "empty_history_arms.py"
    )
    arms = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(arms)
    table = arms.markdown(arms.arms()) + "\n\n" + arms.start_table() + "\n"
    assert table == (RESULTS / "empty-history" / "arms.md").read_text()
    # each arm's evaluation at 50,000 iterations is its final policy, the one results.json holds
    for run in (RESULTS / "empty-history").glob("*-s*"):
        results = json.loads((run / "results.json").read_text())
        assert results["iterations"] == arms.ITERATION
        assert arms.value_at(run) == pytest.approx(results["exact_value"], abs=1e-9)
