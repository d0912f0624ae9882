"""The committed thesis-settings results (experiments/results/): the report regenerates them."""

from pathlib import Path

import pytest

from sb3_sigma.experiments.report import write_report

RESULTS = Path(__file__).resolve().parents[1] / "experiments" / "results"
TABLES = sorted(path.parent.name for path in RESULTS.glob("*/sweep.json"))


@pytest.mark.parametrize("table", TABLES)
def test_the_report_regenerates_the_committed_tables_exactly(table, tmp_path):
    folder = RESULTS / table
    written = write_report(folder, tmp_path)
    for path in written:
        if path.suffix in (".md", ".csv"):
            assert path.read_text() == (folder / "report" / path.name).read_text(), path.name


def test_committed_results_stay_small():
    files = [path for path in RESULTS.rglob("*") if path.is_file()]
    assert TABLES and sum(path.stat().st_size for path in files) < 30e6
    assert not [path for path in files if path.suffix in (".pt", ".zip")]
    assert not [path for path in files if "tfevents" in path.name]
