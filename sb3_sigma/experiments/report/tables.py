"""The tables of a report: a row per configuration or group, as Markdown and CSV beside the
thesis's numbers (thesis Tables 6.1 to 9.3), every run's CSV record, and the summary table of
several sweeps' rows."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ConfigError
from ..experiment import budget_text, budget_words, load_experiment
from ..sweep.plan import NOT_THESIS_NOTE
from .records import RunRecord, Sweep
from .statistics import (
    AGREES,
    CLASSES,
    DIFFERS,
    UNKNOWN_OPTIMUM,
    classify,
    fisher_p_value,
    verdict,
    wilson_interval,
)

#: Settings shown as "the budget actually used".
BUDGET_COLUMNS = (
    "iterations", "learning_rate", "reward_scale", "learning_starts", "target_update_interval",
    "buffer_size", "final_eval_episodes",
)  # fmt: skip


@dataclass
class Row:
    """One row of the thesis-style table: a configuration or a group of them."""

    name: str
    kind: str  # "configuration" or "group"
    runs: list[RunRecord]
    thesis: dict | None
    preset: str | None = None  # the preset the configuration starts from

    @property
    def finished(self) -> list[RunRecord]:
        return [r for r in self.runs if r.finished]

    @property
    def rewards(self) -> np.ndarray:
        return np.array([r.results["mean_reward"] for r in self.finished], dtype=float)

    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys((*CLASSES, UNKNOWN_OPTIMUM), 0)
        for run in self.finished:
            counts[classify(run.results)] += 1
        return counts

    @property
    def n_optimal(self) -> int:
        return self.counts()["optimal"]

    @property
    def unfinished(self) -> int:
        return len(self.runs) - len(self.finished)

    def first_optimal(self) -> tuple[list[float], int]:
        """When the finished runs first reached the optimum.

        :return: the iterations of the runs that did, and how many finished runs could be told
            (they have a curve and a known optimum).
        """
        firsts = [run.first_optimal() for run in self.finished]
        told = [first for first in firsts if first is not None]
        return [first for first in told if not math.isinf(first)], len(told)

    def core_seconds(self) -> float:
        """The mean core time of a finished run: its ``wall_seconds`` shared by the trainings in
        its process (``seeds_in_process``; a batch's wall time is the batch's), times its
        restarts (``train.py --restarts``: each one such a training)."""
        shares = [
            r.results.get("wall_seconds", math.nan)
            / r.results.get("seeds_in_process", 1)
            * len(r.results.get("restarts", {}).get("seeds", [None]))
            for r in self.finished
        ]
        return float(np.mean(shares)) if shares else math.nan

    def budget(self) -> dict[str, str]:
        """Each budget setting's value(s) over the finished runs (a range where they differ)."""
        used = {}
        for key in BUDGET_COLUMNS:
            if key == "iterations":
                values = [r.results.get("iterations") for r in self.finished]
            else:
                values = [(r.config or {}).get(key) for r in self.finished]
            values = [v for v in values if v is not None]
            used[key] = _range(values)
        return used


def _range(values: list) -> str:
    if not values:
        return "-"
    low, high = min(values), max(values)
    return _number(low) if low == high else f"{_number(low)}-{_number(high)}"


def _number(value) -> str:
    if isinstance(value, float) and not value.is_integer():
        return f"{value:g}"
    return f"{int(value):,}" if isinstance(value, (int, float)) else str(value)


def table_rows(sweep: Sweep) -> list[Row]:
    """A row per configuration, then a row per group of configurations."""
    rows = []
    for entry in sweep.configurations:
        runs = [r for r in sweep.runs if r.configuration == entry["name"]]
        if runs:
            rows.append(
                Row(entry["name"], "configuration", runs, entry.get("thesis"), entry.get("preset"))
            )
    for group, thesis in sweep.manifest.get("groups", {}).items():
        runs = [r for r in sweep.runs if r.group == group]
        if runs:
            rows.append(Row(group, "group", runs, thesis))
    return rows


def _mean_std(rewards: np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1) of the runs' final rewards."""
    if rewards.size == 0:
        return math.nan, math.nan
    std = float(rewards.std(ddof=1)) if rewards.size > 1 else math.nan
    return float(rewards.mean()), std


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _interval_text(low: float, high: float) -> str:
    return "-" if math.isnan(low) else f"[{low:.2f}, {high:.2f}]"


def _seeds_text(row: Row) -> str:
    """``50 seeds``; for a group, ``10 seeds x 5 configurations`` (or ``N runs``)."""
    per_configuration: dict[str, int] = {}
    for run in row.runs:
        per_configuration[run.configuration] = per_configuration.get(run.configuration, 0) + 1
    counts = set(per_configuration.values())
    if len(counts) != 1:
        return f"{len(row.runs)} runs"
    seeds = counts.pop()
    text = f"{seeds:,} seed" + "s" * (seeds != 1)
    if len(per_configuration) > 1:
        text += f" x {len(per_configuration)} configurations"
    return text


def row_budget_label(manifest: dict, row: Row) -> str:
    """The budget of a row's runs, in words that cannot be misread.

    Runs whose budget settings (:func:`~sb3_sigma.learning.config.is_thesis_budget`) are the
    thesis's, but perhaps for the number of iterations, have "thesis settings, 1,000,000
    iterations, 50 seeds" or "thesis settings, 300,000 of the thesis's 1,000,000 iterations, 8
    seeds"; any other budget says that it is NOT the thesis budget.

    :param manifest: the sweep's manifest (budget name and flag, for runs without a config).
    :param row: the row; its runs' ``config.json`` are read.
    """
    seeds, budget = _seeds_text(row), manifest.get("budget", "?")
    configs = [run.run_config for run in row.runs if run.run_config is not None]
    presets = [row.preset] if row.preset else []
    if not configs:
        return f"{budget_text(budget, bool(manifest.get('thesis_budget')), presets)}, {seeds}"
    return budget_words(budget, configs, seeds, presets)


def budget_label(manifest: dict, presets: bool = False) -> str:
    """``thesis budget``, or the budget's name in capitals and that it is not the thesis's (the
    budget named ``thesis`` whose runs change a setting: ``THESIS BUDGET WITH CHANGED
    SETTINGS``; ``PRESETS' OWN SETTINGS`` when every run starts from a preset).

    :param manifest: the sweep's manifest.
    :param presets: whether every configuration starts from a preset.
    """
    if manifest.get("thesis_budget"):
        return "thesis budget"
    budget = manifest.get("budget", "?")
    if presets:
        label = "PRESETS' OWN SETTINGS" + (
            "" if budget == "thesis" else f", {budget.upper()} BUDGET"
        )
    else:
        label = f"{budget.upper()} BUDGET" + (
            " WITH CHANGED SETTINGS" if budget == "thesis" else ""
        )
    overrides = manifest.get("overrides") or {}
    if overrides:
        label += " with " + ", ".join(f"{key}={value}" for key, value in overrides.items())
    return f"{label}: {NOT_THESIS_NOTE}"


def _header_label(manifest: dict, rows: list[Row], labels: list[str]) -> str:
    """The report's budget line: the rows' labels when all have the thesis's settings."""
    if labels and all(label.startswith("thesis settings") for label in labels):
        return "; ".join(dict.fromkeys(labels))
    return budget_label(manifest, presets=bool(rows) and all(row.preset for row in rows))


def _p_text(p_value: float) -> str:
    return "-" if math.isnan(p_value) else f"{p_value:.3g}"


def _first_optimal_text(row: Row) -> str:
    """``median 123,000 (7 of 8 reached it)``, ``never (0 of 8 reached it)``, or ``-``."""
    reached, told = row.first_optimal()
    if not told:
        return "-"
    median = f"median {_number(float(np.median(reached)))}" if reached else "never"
    return f"{median} ({len(reached)} of {told} reached it)"


@dataclass(frozen=True)
class Comparison:
    """A row's numbers beside the thesis's, as the tables show them."""

    n: int
    mean: float
    std: float
    low: float
    high: float
    thesis_low: float
    thesis_high: float
    p_value: float

    @classmethod
    def of(cls, row: Row) -> Comparison:
        """:param row: the row; its finished runs against its thesis numbers (if any)."""
        mean, std = _mean_std(row.rewards)
        n, thesis = len(row.finished), row.thesis or {}
        low, high = wilson_interval(row.n_optimal, n)
        if thesis:
            t_low, t_high = wilson_interval(thesis["optimal"], thesis["runs"])
            p_value = fisher_p_value(row.n_optimal, n, thesis["optimal"], thesis["runs"])
        else:
            t_low = t_high = p_value = math.nan
        return cls(n, mean, std, low, high, t_low, t_high, p_value)


#: What both tables' thesis columns, test and first-optimal column mean.
THESIS_COLUMNS_NOTE = (
    "Thesis: 50 runs of 1,000,000 iterations each. Fisher p = two-sided Fisher exact test of our "
    f"optimal / N against the thesis's; verdict {AGREES} or {DIFFERS}. First optimal = the median, "
    "over the runs that reached it, of the first evaluation at which the greedy policy was optimal."
)


def _row_name(row: Row) -> str:
    """A row's name in a table: a group's in bold, marked ``(all)``."""
    return row.name if row.kind == "configuration" else f"**{row.name}** (all)"


def _thesis_texts(thesis: dict | None) -> tuple[str, str]:
    """The thesis's ``optimal / runs`` and ``mean (std)`` as the tables show them (``-``
    without thesis numbers)."""
    if not thesis:
        return "-", "-"
    return f"{thesis['optimal']} / {thesis['runs']}", f"{thesis['mean']:.2f} ({thesis['std']:.2f})"


def markdown_table(
    sweep: Sweep, rows: list[Row], figures: dict[str, str], figure_note: str = ""
) -> str:
    """The whole Markdown report (nothing in it depends on where or when it is written).

    :param figures: the figure's file of each row that has one.
    :param figure_note: what the figures show, said before them.
    """
    manifest = sweep.manifest
    labels = [row_budget_label(manifest, row) for row in rows]
    against_thesis = ": reproduction" if any(row.thesis for row in rows) else ""
    lines = [
        f"# {manifest.get('title', sweep.name)}{against_thesis}",
        "",
        f"**{_header_label(manifest, rows, labels)}.**",
        "",
        f"Experiment `{sweep.name}`, budget `{manifest.get('budget')}`, engine "
        f"`{manifest.get('engine')}`. Mean final reward = mean over runs of each run's final "
        "evaluation (greedy episodes), std over runs (ddof 1); optimal = the exact value of the "
        f"final greedy policy equals the optimum. {THESIS_COLUMNS_NOTE}",
        "",
        "| configuration | runs | optimal / N | 95% Wilson | thesis optimal / N | "
        "thesis 95% Wilson | Fisher p | verdict | mean final reward (std) | thesis mean (std) | "
        "first optimal | budget |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row, label in zip(rows, labels, strict=True):
        c = Comparison.of(row)
        thesis_optimal, thesis_mean = _thesis_texts(row.thesis)
        unfinished = f" (+{row.unfinished} unfinished)" if row.unfinished else ""
        cells = [
            _row_name(row),
            f"{c.n}{unfinished}",
            f"{row.n_optimal} / {c.n}",
            _interval_text(c.low, c.high),
            thesis_optimal,
            _interval_text(c.thesis_low, c.thesis_high),
            _p_text(c.p_value),
            verdict(c.p_value),
            f"{_fmt(c.mean)} ({_fmt(c.std)})",
            thesis_mean,
            _first_optimal_text(row),
            label,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Final policies (exact, from the core)",
        "",
        "| configuration | optimal | sub-optimal equilibrium | not an equilibrium | "
        "unfinished, failed or diverged |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        counts = row.counts()
        extra = f" (+{counts[UNKNOWN_OPTIMUM]} equilibria, optimum unknown)" * bool(
            counts[UNKNOWN_OPTIMUM]
        )
        lines.append(
            f"| {row.name} | {counts['optimal']} | {counts['sub-optimal equilibrium']}{extra} | "
            f"{counts['not an equilibrium']} | {row.unfinished} |"
        )
    lines += ["", "## Budget actually used", ""]
    lines += [
        "| configuration | " + " | ".join(BUDGET_COLUMNS) + " | core-seconds per run |",
        "|---|" + "---|" * (len(BUDGET_COLUMNS) + 1),
    ]
    for row in rows:
        budget = row.budget()
        wall = _fmt(row.core_seconds(), 1)
        lines.append(
            f"| {row.name} | " + " | ".join(budget[k] for k in BUDGET_COLUMNS) + f" | {wall} |"
        )
    failed = [r for r in sweep.runs if not r.finished and r.status == "failed"]
    if failed:
        lines += ["", "## Failed runs", ""]
        for run in failed:
            lines.append(f"- `{run.name}`: {_last_line(run.error) or 'no error recorded'}")
    if figures:
        lines += ["", "## Learning curves", "", *([figure_note, ""] if figure_note else [])]
        for name, file in figures.items():
            lines += [f"### {name}", "", f"![{name}]({file})", ""]
    return "\n".join(lines).replace("\n\n\n", "\n\n") + "\n"


CSV_COLUMNS = (
    "experiment", "row", "kind", "budget_label", "budget", "thesis_budget", "runs", "unfinished",
    "mean_reward", "std_reward", "optimal", "wilson_low", "wilson_high", "sub_optimal_equilibrium",
    "not_equilibrium", "equilibrium_optimum_unknown", "thesis_mean", "thesis_std",
    "thesis_optimal", "thesis_runs", "thesis_wilson_low", "thesis_wilson_high", "fisher_p",
    "verdict", "first_optimal_median", "first_optimal_reached", "first_optimal_runs",
    *BUDGET_COLUMNS, "core_seconds_per_run", "note",
)  # fmt: skip


def csv_rows(sweep: Sweep, rows: list[Row]) -> list[dict]:
    """The table's rows as :data:`CSV_COLUMNS`, the same numbers as the Markdown."""
    manifest, records = sweep.manifest, []
    for row in rows:
        c, counts, thesis = Comparison.of(row), row.counts(), row.thesis or {}
        reached, told = row.first_optimal()
        records.append(
            {
                "experiment": sweep.name,
                "row": row.name,
                "kind": row.kind,
                "budget_label": row_budget_label(manifest, row),
                "budget": manifest.get("budget"),
                "thesis_budget": bool(manifest.get("thesis_budget")),
                "runs": c.n,
                "unfinished": row.unfinished,
                "mean_reward": _csv(c.mean),
                "std_reward": _csv(c.std),
                "optimal": counts["optimal"],
                "wilson_low": _csv(c.low),
                "wilson_high": _csv(c.high),
                "sub_optimal_equilibrium": counts["sub-optimal equilibrium"],
                "not_equilibrium": counts["not an equilibrium"],
                "equilibrium_optimum_unknown": counts[UNKNOWN_OPTIMUM],
                "thesis_mean": thesis.get("mean", ""),
                "thesis_std": thesis.get("std", ""),
                "thesis_optimal": thesis.get("optimal", ""),
                "thesis_runs": thesis.get("runs", ""),
                "thesis_wilson_low": _csv(c.thesis_low),
                "thesis_wilson_high": _csv(c.thesis_high),
                "fisher_p": _csv(c.p_value),
                "verdict": "" if math.isnan(c.p_value) else verdict(c.p_value),
                "first_optimal_median": _number(float(np.median(reached))).replace(",", "")
                if reached
                else "",
                "first_optimal_reached": len(reached) if told else "",
                "first_optimal_runs": told or "",
                **{k: v.replace(",", "") if v != "-" else "" for k, v in row.budget().items()},
                "core_seconds_per_run": _csv(row.core_seconds()),
                "note": "thesis budget" if manifest.get("thesis_budget") else NOT_THESIS_NOTE,
            }
        )
    return records


def _csv(value: float) -> str:
    return "" if value is None or math.isnan(value) else f"{value:.6g}"


RESULT_COLUMNS = (
    "mean_reward", "std_reward", "exact_value", "optimal", "equilibrium", "iterations",
    "force_phase_iterations", "wall_seconds",
)  # fmt: skip
RUN_COLUMNS = (
    "run", "configuration", "group", "seed", "status", "class", "mean_reward", "std_reward",
    "exact_value", "optimal", "equilibrium", "iterations", "force_phase_iterations",
    "first_optimal_iteration", "wall_seconds", "budget_label", "budget", "thesis_budget", "error",
)  # fmt: skip


def run_rows(sweep: Sweep, rows: list[Row]) -> list[dict]:
    """One record per run (:data:`RUN_COLUMNS`); its budget label is its configuration row's."""
    labels = {
        row.name: row_budget_label(sweep.manifest, row)
        for row in rows
        if row.kind == "configuration"
    }
    records = []
    for run in sweep.runs:
        results = run.results or {}
        first = run.first_optimal()
        records.append(
            {
                "run": run.name,
                "configuration": run.configuration,
                "group": run.group or "",
                "seed": run.seed,
                "status": "finished" if run.finished else run.status,
                "class": classify(results) if run.finished else "",
                **{key: results.get(key, "") for key in RESULT_COLUMNS},
                "first_optimal_iteration": (
                    "" if first is None else "never" if math.isinf(first) else int(first)
                ),
                "budget_label": labels.get(run.configuration, ""),
                "budget": sweep.manifest.get("budget"),
                "thesis_budget": bool(sweep.manifest.get("thesis_budget")),
                "error": "" if run.finished else _last_line(run.error),
            }
        )
    return records


def _last_line(text: str | None) -> str:
    lines = (text or "").strip().splitlines()
    return lines[-1] if lines else ""


def write_csv(path: Path, columns: Sequence[str], records: list[dict]) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        for record in records:
            writer.writerow({key: record.get(key, "") for key in columns})


SUMMARY = "summary"


def summary_rows(sweeps: Sequence[Sweep]) -> list[tuple[Sweep, Row]]:
    """Every row of ``sweeps``, by experiment, then in its experiment file's order (groups after
    configurations), then by iterations: the rows of one table stay together whichever folders
    hold them."""
    keyed = []
    for sweep in sweeps:
        names = _file_order(sweep)
        for row in table_rows(sweep):
            position = names.index(row.name) if row.name in names else len(names)
            iterations = max((r.results.get("iterations", 0) for r in row.finished), default=0)
            key = (sweep.name, row.kind != "configuration", position, iterations)
            keyed.append((key, sweep, row))
    keyed.sort(key=lambda entry: entry[0])
    return [(sweep, row) for _, sweep, row in keyed]


def _file_order(sweep: Sweep) -> list[str]:
    """The configurations of the sweep's experiment file in its order (a sweep of some of them,
    ``--only``, lists only those in its manifest); the manifest's where the copy is unreadable."""
    copy = sweep.path / str(sweep.manifest.get("config_copy", ""))
    try:
        return [configuration.name for configuration in load_experiment(copy).configurations]
    except (ConfigError, OSError):
        return [c["name"] for c in sweep.configurations]


def summary_markdown(entries: Sequence[tuple[Sweep, Row]]) -> str:
    """The table of :func:`write_summary` (nothing in it depends on where or when it is
    written)."""
    tables = ", ".join(dict.fromkeys(f"`{sweep.name}`" for sweep, _ in entries))
    lines = [
        "# Every reported row beside the thesis",
        "",
        f"The rows of {tables}, each at the budget it states. Optimal = the exact value of the "
        "final greedy policy equals the optimum; final policies: optimal / sub-optimal "
        f"equilibrium / not an equilibrium (exact, from the core). {THESIS_COLUMNS_NOTE}",
        "",
        "| table | configuration | budget | optimal / N [95% Wilson] | thesis | Fisher p | "
        "verdict | mean final reward (std) | thesis mean (std) | final policies | first optimal |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sweep, row in entries:
        c, counts = Comparison.of(row), row.counts()
        ours = f"{row.n_optimal} / {c.n} {_interval_text(c.low, c.high)}"
        thesis_optimal, thesis_mean = _thesis_texts(row.thesis)
        theirs = thesis_optimal
        if row.thesis:
            theirs += f" {_interval_text(c.thesis_low, c.thesis_high)}"
        classes = " / ".join(str(counts[kind]) for kind in CLASSES)
        unfinished = f" (+{row.unfinished} unfinished)" if row.unfinished else ""
        cells = [
            sweep.name,
            _row_name(row),
            row_budget_label(sweep.manifest, row),
            ours + unfinished,
            theirs,
            _p_text(c.p_value),
            verdict(c.p_value),
            f"{_fmt(c.mean)} ({_fmt(c.std)})",
            thesis_mean,
            classes,
            _first_optimal_text(row),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
