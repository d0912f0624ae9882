"""MkDocs hooks: the parts of the documentation generated from the repository at build time.

A page asks for a generated part with an HTML comment on a line of its own:

- ``<!-- generated: train-flags -->``: every ``train.py`` flag, from the settings schema
  (:data:`sb3_sigma.learning.config.SETTINGS`) and ``train.py``'s parser;
- ``<!-- generated: presets -->``: the shipped presets (``sb3_sigma/presets/*.toml``);
- ``<!-- generated: results-summary -->``: ``experiments/results/summary/summary.csv``, every
  row and every column, whatever the columns are;
- ``<!-- generated: results-figures -->``: every figure under ``experiments/results/*/report/``;
- ``<!-- generated: benchmarks -->``: the latest ``benchmarks/results/*.json`` of each kind;
- ``<!-- generated: sweep-costs -->``: the measured costs ``sb3-sigma sweep --hours-per-process``
  plans with (``sb3_sigma/experiments/sweep/costs.toml``), and what a thesis row costs by them;
- ``<!-- generated: changelog -->``: ``CHANGELOG.md``;
- ``<!-- generated: empty-history-arms -->`` and ``empty-history-starts``: the two tables of
  ``experiments/results/empty-history/arms.md`` (``experiments/empty_history_arms.py``);
- ``<!-- data-date: EXPORT CONFIGURATION -->``: the date of a committed row's data (the last
  run of that configuration in ``experiments/results/EXPORT/sweep.json``; ``*``: of any);
- ``<!-- figures: EXPORT CONFIGURATION -->``: the figures of that export whose names end with
  the configuration's name (``curves-CONFIGURATION.png`` and any others).

The figures are copied into the site at build time (``figures/EXPORT/NAME.png``), not committed
under ``docs/``.
"""

from __future__ import annotations

import csv
import json
import re
import sys
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
BENCHMARKS = ROOT / "benchmarks" / "results"
MARKER = re.compile(r"^<!-- generated: ([a-z-]+) -->$", re.MULTILINE)
DATE_MARKER = re.compile(r"<!-- data-date: (\S+) (\S+) -->")
FIGURE_MARKER = re.compile(r"^<!-- figures: (\S+) (\S+) -->$", re.MULTILINE)

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _cell(value: object) -> str:
    """Text fit for one cell of a Markdown table."""
    return str(value).replace("|", "\\|").replace("\n", " ")


def _table(header: list[str], rows: list[list[object]]) -> str:
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |"]
    lines.append("|" + "---|" * len(header))
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# --- train.py's flags -------------------------------------------------------------------------


def _code(text: str) -> str:
    return f"`{text}`"


def train_flags() -> str:
    """One row per ``train.py`` flag: the schema's settings, then the parser's other flags."""
    from sb3_sigma.learning import config
    from sb3_sigma.train import build_parser

    rows = []
    for name, s in config.SETTINGS.items():
        default = getattr(config.DEFAULTS, name)
        flags = ", ".join(_code(f) for f in (config.flag(name), *s.aliases))
        if s.kind == "switch":
            value, shown = "(switch)", "on" if default else "off"
        else:
            value = _code(", ".join(s.choices) if s.choices else name.upper())
            shown = "none" if default is None else _code(config.value_text(name, default))
        bounds = config._range_text(s) if s.kind in ("int", "float", "ints") else ""
        kind = config._kind_text(s)
        notes = []
        if s.budget:
            notes.append("budget")
        if s.managed:
            notes.append("set by a sweep")
        rows.append([flags, value, kind, shown, bounds, s.help, ", ".join(notes)])
    parser = build_parser()
    for action in parser._actions:
        if action.dest in config.SETTINGS or not action.option_strings:
            continue
        if action.dest == "help":
            continue
        value = _code(action.metavar) if action.metavar else "(switch)"
        rows.append([", ".join(_code(f) for f in action.option_strings), value, "text",
                     "none", "", action.help, ""])  # fmt: skip
    header = ["flag", "value", "kind", "default", "range", "meaning", "notes"]
    return _table(header, rows)


# --- presets ----------------------------------------------------------------------------------


def presets_table() -> str:
    """The shipped presets: name, learner, budget and description, from their files."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    rows = []
    for path in sorted((ROOT / "sb3_sigma" / "presets").glob("*.toml")):
        data = tomllib.loads(path.read_text())
        settings = data.get("settings", {})
        learner = settings.get("learner", "(the default, sigma-delta)")
        exploration = settings.get("exploration", "")
        iterations = settings.get("iterations", 1_000_000)
        found = data.get("found", {})
        measured = next((found[k] for k in ("measured", "evaluated") if k in found), "")
        rows.append([
            _code(data.get("name", path.stem)), f"{learner} {exploration}".strip(),
            f"{iterations:,}", data.get("description", ""), measured,
        ])  # fmt: skip
    return _table(["preset", "learner", "iterations", "what it is", "measured"], rows)


# --- results ----------------------------------------------------------------------------------


def results_summary() -> str:
    """``summary.csv`` as a table: every row, every column, in the file's order."""
    path = RESULTS / "summary" / "summary.csv"
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        rows = [row for row in reader if row]
    return _table(header, rows)


def _figures() -> list[Path]:
    return sorted(RESULTS.glob("*/report/*.png"))


def _figure_uri(path: Path) -> str:
    return f"figures/{path.parents[1].name}/{path.name}"


def results_figures() -> str:
    """Every committed figure, grouped by its export folder."""
    parts = []
    current = None
    for path in _figures():
        export = path.parents[1].name
        if export != current:
            parts.append(f"\n### `{export}`\n")
            current = export
        title = path.stem.removeprefix("curves-")
        parts.append(f"![{export}: {title}]({_figure_uri(path)}){{ loading=lazy }}\n")
    return "\n".join(parts)


def row_figures(export: str, configuration: str) -> str:
    """The figures of one committed row (none is no error: the report decides what it draws)."""
    paths = [
        path for path in _figures()
        if path.parents[1].name == export and path.stem.endswith(configuration)
    ]  # fmt: skip
    return "\n\n".join(
        f"![{export}: {path.stem}]({_figure_uri(path)}){{ loading=lazy }}" for path in paths
    )


def data_date(export: str, configuration: str) -> str:
    """The day of the last finished run of a configuration in a committed export."""
    manifest = json.loads((RESULTS / export / "sweep.json").read_text())
    days = [
        run.get("updated", "")[:10]
        for run in manifest.get("runs", {}).values()
        if configuration in ("*", run.get("configuration")) and run.get("status") == "finished"
    ]
    days = [day for day in days if day]
    if not days:
        raise ValueError(f"no finished run of {configuration} in experiments/results/{export}")
    return max(days)


# --- benchmarks -------------------------------------------------------------------------------


def _number(key: str, value: object) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if "share" in key:
        return f"{100 * value:.0f}%"
    if isinstance(value, int):
        return f"{value:,}"
    return f"{value:.3g}" if abs(value) < 1000 else f"{value:,.0f}"


def _flatten(row: dict) -> dict:
    flat = {}
    for key, value in row.items():
        if isinstance(value, dict):
            for inner, item in value.items():
                flat[f"{inner} share"] = item
        else:
            flat[key] = value
    return flat


def _machines() -> dict[str, str]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    path = BENCHMARKS / "machines.toml"
    return tomllib.loads(path.read_text()).get("machines", {}) if path.exists() else {}


def benchmarks() -> str:
    """The latest result file of each kind (``DATE-KIND.json``), as tables, with its machine."""
    latest: dict[str, Path] = {}
    for path in sorted(BENCHMARKS.glob("*.json")):
        match = re.match(r"(\d{4}-\d{2}-\d{2})-(.+)\.json$", path.name)
        kind = match.group(2) if match else path.stem
        latest[kind] = path  # sorted by date, so the last one wins
    machines = _machines()
    parts = []
    for kind, path in sorted(latest.items()):
        rows = [_flatten(row) for row in json.loads(path.read_text())]
        header: list[str] = []
        for row in rows:
            header += [key for key in row if key not in header]
        date = path.name[:10] if re.match(r"\d{4}-\d{2}-\d{2}", path.name) else "undated"
        machine = rows[0].get("machine") if rows and "machine" in rows[0] else None
        machine = machine or machines.get(path.name, "not recorded")
        parts.append(f"### {kind}\n")
        parts.append(f"Data of {date}, `benchmarks/results/{path.name}`. Machine: {machine}.\n")
        table_rows = [[_number(key, row.get(key, "")) for key in header] for row in rows]
        parts.append(_table(header, table_rows) + "\n")
    return "\n".join(parts)


def sweep_costs() -> str:
    """Per configuration of the thesis tables: ms per iteration at each measured K, the hours
    of one 50-seed row of 10^6 iterations in one process, and the seeds per process that end
    within 2.5 hours (what ``--hours-per-process 2.5`` plans)."""
    from sb3_sigma.errors import ConfigError
    from sb3_sigma.experiments.sweep.costs import KEYS, load_costs
    from sb3_sigma.learning.config import RunConfig

    costs = load_costs()
    ks = sorted({k for figures in costs.table.values() for k in figures})
    header = ["learner", "exploration", "net", *[f"ms / iteration, K = {k}" for k in ks],
              "50 seeds × 10^6 in one process", "seeds per process within 2.5 h"]  # fmt: skip
    rows = []
    for key, figures in sorted(costs.table.items()):
        config = RunConfig(**dict(zip(KEYS, key, strict=True)))
        one_process = costs.milliseconds(config, 50) * config.iterations / 3.6e6
        try:
            seeds, hours = costs.seeds_within(config, 2.5, 50)
            fits = f"{seeds} ({hours:.1f} h)"
        except ConfigError:
            fits = "none"
        rows.append([config.learner, config.exploration, config.net,
                     *[f"{figures[k]:.2f}" if k in figures else "" for k in ks],
                     f"{one_process:.1f} h", fits])  # fmt: skip
    where = (f"Measured on {costs.measured} on {costs.machine} (Dec-Tiger h = 3, thesis "
             "settings).\n")  # fmt: skip
    return where + "\n" + _table(header, rows) + "\n"


# --- the changelog ----------------------------------------------------------------------------


def changelog() -> str:
    text = (ROOT / "CHANGELOG.md").read_text()
    return re.sub(r"^# .*\n", "", text, count=1)


def empty_history_tables() -> list[str]:
    """The tables of ``experiments/results/empty-history/arms.md``: the arms, the t = 0 starts."""
    return (RESULTS / "empty-history" / "arms.md").read_text().strip().split("\n\n")


GENERATORS = {
    "train-flags": train_flags,
    "presets": presets_table,
    "results-summary": results_summary,
    "results-figures": results_figures,
    "benchmarks": benchmarks,
    "sweep-costs": sweep_costs,
    "changelog": changelog,
    "empty-history-arms": lambda: empty_history_tables()[0],
    "empty-history-starts": lambda: empty_history_tables()[1],
}


# --- the hooks --------------------------------------------------------------------------------


def on_files(files, config):
    """Copy every committed figure into the site as ``figures/EXPORT/NAME.png``."""
    for path in _figures():
        files.append(File.generated(config, _figure_uri(path), abs_src_path=str(path)))
    return files


def on_page_markdown(markdown, page, config, files):
    """Replace each marker by its generated part (an unknown marker fails the build)."""

    def generate(match: re.Match) -> str:
        name = match.group(1)
        if name not in GENERATORS:
            raise ValueError(f"{page.file.src_uri}: unknown generated part {name!r}")
        return GENERATORS[name]()

    markdown = MARKER.sub(generate, markdown)
    markdown = FIGURE_MARKER.sub(lambda m: row_figures(m.group(1), m.group(2)), markdown)
    return DATE_MARKER.sub(lambda m: data_date(m.group(1), m.group(2)), markdown)
