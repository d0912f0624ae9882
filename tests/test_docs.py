"""The documentation: the MkDocs site builds strictly, its generated parts are complete, and the
README keeps the quick start's commands."""

import csv
import html
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_sigma.learning import config

ROOT = Path(__file__).resolve().parents[1]
QUICK_START = "pip install -e . && python train.py --preset quick --seeds 0-7 --name quickstart"
TEST_COMMAND = 'pip install -e ".[test]" && python -m pytest -q'


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    for module in ("mkdocs", "material", "mkdocstrings_handlers.python"):
        pytest.importorskip(module)
    out = tmp_path_factory.mktemp("site")
    build = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert build.returncode == 0, build.stdout + build.stderr
    return out


def _text(path: Path) -> str:
    """A built page's text, without its tags."""
    return html.unescape(re.sub(r"<[^>]+>", "", path.read_text()))


def test_the_site_builds_strictly_with_every_page(site):
    for page in ("getting-started", "training", "problems", "seeds", "presets", "sweeps",
                 "how-it-works", "results", "performance", "changelog", "reference/core",
                 "reference/learning", "reference/wrappers"):  # fmt: skip
        assert (site / page / "index.html").is_file(), page


def test_the_flags_table_holds_every_setting_of_run_config(site):
    text = _text(site / "training" / "index.html")
    assert "<!-- generated" not in (site / "training" / "index.html").read_text()
    for name, setting in config.SETTINGS.items():
        for flag in (config.flag(name), *setting.aliases):
            assert re.search(rf"{re.escape(flag)}(?![\w-])", text), flag
    for flag in ("--seeds", "--preset", "--resume"):
        assert flag in text


def test_the_results_page_shows_the_summary_and_every_figure(site):
    page = site / "results" / "index.html"
    text = _text(page)
    with (ROOT / "experiments" / "results" / "summary" / "summary.csv").open(newline="") as f:
        header, *rows = list(csv.reader(f))
    assert all(column in text for column in header)
    assert all(row[1] in text for row in rows if row)
    figures = sorted((ROOT / "experiments" / "results").glob("*/report/*.png"))
    assert figures
    for figure in figures:
        uri = f"figures/{figure.parents[1].name}/{figure.name}"
        assert (site / uri).read_bytes() == figure.read_bytes()
        assert uri in page.read_text()
    assert "data-date" not in page.read_text()
    assert re.search(r"data of \d{4}-\d{2}-\d{2}", text)


def test_the_performance_page_shows_the_benchmark_results(site):
    text = _text(site / "performance" / "index.html")
    for path in (ROOT / "benchmarks" / "results").glob("*.json"):
        kind = path.stem[11:] if re.match(r"\d{4}-\d{2}-\d{2}-", path.name) else path.stem
        assert "Data of " in text and kind in text


def test_the_performance_page_shows_the_costs_a_sweep_plans_with(site):
    from sb3_sigma.experiments.sweep.costs import load_costs

    costs = load_costs()
    text = _text(site / "performance" / "index.html")
    assert f"Measured on {costs.measured} on {costs.machine}" in text
    assert "seeds per process within 2.5 h" in text
    assert text.count("sigma-delta") >= 2 and text.count("individual-actions") >= 4


def test_the_api_reference_renders_the_docstrings(site):
    text = _text(site / "reference" / "learning" / "index.html")
    assert "RunConfig" in text and "NextStepDQN" in text
    assert "AgentTimestepView" in _text(site / "reference" / "wrappers" / "index.html")


def test_the_readme_is_a_short_guide_with_the_quick_start_verbatim():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    assert QUICK_START in readme and TEST_COMMAND in readme
    assert "`.ci/run`" in readme
    assert TEST_COMMAND in (ROOT / ".ci" / "run").read_text().splitlines()
    for link in re.findall(r"\]\(((?:docs/|CHANGELOG)[^)#]+)", readme):
        assert (ROOT / link).is_file(), link
