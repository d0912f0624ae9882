"""Reports of a sweep folder: thesis-style tables (Markdown, CSV) and learning-curve figures.

``sb3-sigma report SWEEP_DIR`` reads the manifest ``sweep.json`` written by ``sb3-sigma sweep``,
each run's ``results.json`` and ``config.json``, and its evaluation curve (the TensorBoard events
in ``tb/``, tags ``eval/mean_reward``, ``eval/exact_value`` and ``eval/optimal``, or where a run has
no ``tb/``, the ``eval.csv.gz`` of an export), and writes into ``SWEEP_DIR/report/``:

- ``<experiment>.md`` and ``<experiment>.csv``: per configuration (and per group, Table 9.3) its
  budget, runs that found the optimum / N with a 95% Wilson interval beside the thesis's, a
  two-sided Fisher exact test of the two proportions and its verdict, the mean final reward (std
  over runs) beside the thesis's (SPEC section 6), the median iteration at which runs first
  reached the optimum, the final policies' classes and the budget actually used;
- ``<experiment>-runs.csv``: every run's final policy classified as optimal, sub-optimal
  equilibrium or not an equilibrium (the exact flags of ``results.json``, computed by the core),
  and the iteration at which it first reached the optimum;
- ``curves-<configuration>.png`` (and ``curves-group-<group>.png``): like thesis Figs. 6.1 to 9.4,
  one line per run of the evaluation reward and of the exact value against iterations, and their
  mean with a bootstrap 95% confidence band.

Every table row, CSV row and figure title states its budget (:func:`row_budget_label`): "thesis
settings, 1,000,000 iterations, 50 seeds", "thesis settings, 300,000 of the thesis's 1,000,000
iterations, 8 seeds", or that it is NOT the thesis budget.

``sb3-sigma report SWEEP_DIR --export DIR`` (:func:`export_results`) first copies what the report
needs into a small folder meant to be committed (``experiments/results/<table>/``): the manifest,
the experiment file's copy and per run its ``results.json``, ``config.json`` and ``eval.csv.gz``,
and writes the report there; ``sb3-sigma report DIR`` regenerates the same tables from it alone.

``sb3-sigma report DIR DIR ... --out OUT`` (:func:`write_summary`) puts the rows of several sweep
or export folders into one table, ``OUT/summary.md`` and ``OUT/summary.csv``: every row ours
beside the thesis's, at the budget it states (the README's table of every committed row).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import logging
import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..core.evaluation import OPTIMAL_TOLERANCE
from ..errors import ConfigError, ReportError
from ..learning.config import RunConfig
from ..learning.runs import RunFolder
from .experiment import budget_text, budget_words, load_experiment
from .sweep import CURVE_FILE, MANIFEST, NOT_THESIS_NOTE

#: z of a two-sided 95% interval.
Z_95 = 1.959963984540054
#: The tags plotted, a panel each.
TAGS = ("eval/mean_reward", "eval/exact_value")
#: The tags of a run's evaluation curve the report reads, and their columns in ``eval.csv.gz``.
CURVE_COLUMNS = {
    "eval/mean_reward": "mean_reward",
    "eval/exact_value": "exact_value",
    "eval/optimal": "optimal",
}
#: Manifest entries of a run an export leaves out: how it was started, with this machine's paths
#: (its ``config.json`` holds every setting).
UNEXPORTED_RUN_KEYS = ("arguments", "command")
#: The verdict of the Fisher exact test at this level.
SIGNIFICANCE = 0.05
AGREES = "agrees (p >= 0.05)"
DIFFERS = "differs (p < 0.05)"
TAG_TITLES = {
    "eval/mean_reward": "evaluation reward (greedy episodes)",
    "eval/exact_value": "exact value of the greedy policy",
}
CLASSES = ("optimal", "sub-optimal equilibrium", "not an equilibrium")
UNKNOWN_OPTIMUM = "equilibrium (optimum unknown)"
BOOTSTRAP_SAMPLES = 2000
#: Settings shown as "the budget actually used".
BUDGET_COLUMNS = (
    "iterations", "learning_rate", "reward_scale", "learning_starts", "target_update_interval",
    "buffer_size", "final_eval_episodes",
)  # fmt: skip


# --- statistics -------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% by default).

    :return: (low, high) as proportions; ``(nan, nan)`` when ``n`` is 0.
    """
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_p_value(successes: int, n: int, other_successes: int, other_n: int) -> float:
    """Two-sided Fisher exact test that two binomial proportions are equal (``scipy``).

    :param successes: our optimal runs, of ``n``.
    :param other_successes: the thesis's optimal runs, of ``other_n``.
    :return: the p-value; ``nan`` when either ``n`` is 0.
    """
    if n == 0 or other_n == 0:
        return math.nan
    from scipy.stats import fisher_exact

    table = [[successes, n - successes], [other_successes, other_n - other_successes]]
    _, p_value = fisher_exact(table, alternative="two-sided")
    return float(p_value)


def verdict(p_value: float) -> str:
    """:data:`AGREES` when ``p_value >= 0.05``, :data:`DIFFERS` below, ``-`` for ``nan``."""
    if math.isnan(p_value):
        return "-"
    return AGREES if p_value >= SIGNIFICANCE else DIFFERS


def first_optimal_iteration(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], optimum: float | None
) -> float | None:
    """The first evaluation at which the run's greedy policy was optimal.

    Optimal as in ``results.json``: the trainer's ``eval/optimal`` flag, or for a curve without
    it, an exact value within :data:`~sb3_sigma.core.evaluation.OPTIMAL_TOLERANCE` of the optimum.

    :param curves: the run's curves (:func:`read_curves`).
    :param optimum: the optimal value, ``None`` when unknown.
    :return: the iteration; ``math.inf`` when no evaluation was optimal; ``None`` when it cannot
        be told (no curve, or the optimum is unknown).
    """
    if "eval/optimal" in curves:
        steps, flags = curves["eval/optimal"]
        reached = flags > 0.5
    elif optimum is not None and "eval/exact_value" in curves:
        steps, values = curves["eval/exact_value"]
        reached = values >= optimum - OPTIMAL_TOLERANCE
    else:
        return None
    hits = np.flatnonzero(reached)
    return float(steps[hits[0]]) if hits.size else math.inf


def bootstrap_mean_band(
    values: np.ndarray, rng: np.random.Generator, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs and a percentile-bootstrap 95% band, at every evaluation step.

    :param values: [runs, steps], ``nan`` where a run has no value at that step.
    :return: (mean, low, high), each [steps]; the band is ``nan`` where fewer than 2 runs have
        a value.
    """
    steps = values.shape[1]
    mean, low, high = (np.full(steps, np.nan) for _ in range(3))
    for k in range(steps):
        column = values[:, k][~np.isnan(values[:, k])]
        if column.size == 0:
            continue
        mean[k] = column.mean()
        if column.size >= 2:
            resampled = rng.choice(column, size=(samples, column.size), replace=True).mean(axis=1)
            low[k], high[k] = np.percentile(resampled, [2.5, 97.5])
    return mean, low, high


def classify(results: dict) -> str:
    """The final policy's class from the exact flags of ``results.json``."""
    if not results.get("equilibrium"):
        return "not an equilibrium"
    if results.get("optimal") is None:
        return UNKNOWN_OPTIMUM
    return "optimal" if results["optimal"] else "sub-optimal equilibrium"


# --- reading a sweep folder -------------------------------------------------------------------


@dataclass
class RunRecord:
    """One run of the sweep as found on disk."""

    name: str
    configuration: str
    group: str | None
    seed: int
    run_dir: Path
    status: str
    results: dict | None = None
    config: dict | None = None
    error: str | None = None

    @property
    def finished(self) -> bool:
        """It ended with a final evaluation (not unfinished, failed or diverged)."""
        return self.results is not None and self.results.get("status", "finished") == "finished"

    def __post_init__(self) -> None:
        if self.results is not None and self.results.get("status") == "diverged":
            self.status, self.error = "diverged", self.results.get("error")

    @cached_property
    def curves(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The run's evaluation curves (:func:`read_curves`), read once."""
        return read_curves(self.run_dir)

    @cached_property
    def run_config(self) -> RunConfig | None:
        """Its ``config.json`` as a :class:`RunConfig`; ``None`` when missing or not readable."""
        try:
            return None if self.config is None else RunConfig.from_dict(self.config)
        except (ConfigError, TypeError):
            return None

    def first_optimal(self) -> float | None:
        """:func:`first_optimal_iteration` of its curves."""
        optimum = (self.results or {}).get("optimum")
        return first_optimal_iteration(self.curves, None if optimum is None else float(optimum))


@dataclass
class Sweep:
    """A sweep folder: its manifest and runs."""

    path: Path
    manifest: dict
    runs: list[RunRecord] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.manifest.get("experiment", self.path.name)

    @property
    def configurations(self) -> list[dict]:
        return self.manifest.get("configurations", [])


def load_sweep(path: str | Path) -> Sweep:
    """Read ``sweep.json`` and every run's ``results.json`` and ``config.json``.

    :raises ReportError: no such folder, or no readable manifest in it.
    """
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"no sweep folder {path}; give the --out folder of sb3-sigma sweep")
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise ReportError(f"{path} has no {MANIFEST}; it is not a sb3-sigma sweep folder") from None
    except json.JSONDecodeError as error:
        raise ReportError(f"{path / MANIFEST} is not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("runs"), dict):
        raise ReportError(f"{path / MANIFEST} has no runs; it is not a sb3-sigma sweep manifest")
    sweep = Sweep(path, manifest)
    for name, entry in manifest["runs"].items():
        run_dir = path / entry.get("run_dir", name)
        sweep.runs.append(
            RunRecord(
                name=name,
                configuration=entry.get("configuration", name),
                group=entry.get("group"),
                seed=int(entry.get("seed", 0)),
                run_dir=run_dir,
                status=entry.get("status", "unknown"),
                results=_read_json(RunFolder(run_dir).results),
                config=_read_json(RunFolder(run_dir).config),
                error=entry.get("error"),
            )
        )
    sweep.runs.sort(key=lambda r: (_order(sweep, r.configuration), r.seed))
    return sweep


def _order(sweep: Sweep, configuration: str) -> int:
    names = [c["name"] for c in sweep.configurations]
    return names.index(configuration) if configuration in names else len(names)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


# --- the table --------------------------------------------------------------------------------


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


def markdown_table(sweep: Sweep, rows: list[Row], figures: dict[str, str]) -> str:
    """The whole Markdown report (nothing in it depends on where or when it is written)."""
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
        lines += ["", "## Learning curves", ""]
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


# --- learning curves --------------------------------------------------------------------------


def read_curves(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The run's evaluation curves (the tags of :data:`CURVE_COLUMNS` it has) as (iterations,
    values): from its TensorBoard events, or where it has no ``tb/``, from its
    :data:`CURVE_FILE` (:func:`read_curve_csv`); ``{}`` when it has neither."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = RunFolder(run_dir).tensorboard
    if not tb.is_dir():
        csv_file = Path(run_dir) / CURVE_FILE
        return read_curve_csv(csv_file) if csv_file.is_file() else {}
    events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    # A resumed run's writer purges what it logged after its checkpoint (``purge_step``), which
    # TensorBoard announces with one warning per run: expected here, so not shown.
    tb_logger = logging.getLogger("tensorboard")
    level = tb_logger.level
    tb_logger.setLevel(logging.ERROR)
    try:
        events.Reload()
    finally:
        tb_logger.setLevel(level)
    available = set(events.Tags().get("scalars", []))
    curves = {}
    for tag in CURVE_COLUMNS:
        if tag in available:
            scalars = events.Scalars(tag)
            steps = np.array([s.step for s in scalars], dtype=np.int64)
            values = np.array([s.value for s in scalars], dtype=float)
            # A resumed run may repeat steps logged after its last checkpoint: keep the last.
            last = {int(step): value for step, value in zip(steps, values, strict=True)}
            order = sorted(last)
            curves[tag] = (np.array(order), np.array([last[s] for s in order]))
    return curves


def _value_text(value: float) -> str:
    """A TensorBoard value (a float32) in the fewest digits that give it back."""
    return np.format_float_positional(np.float32(value), unique=True, trim="-")


def write_curve_csv(path: Path, curves: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write curves as a gzipped CSV: ``iteration`` and a column per tag (:data:`CURVE_COLUMNS`),
    empty where a tag has no value at that iteration; the same bytes for the same curves."""
    tags = [tag for tag in CURVE_COLUMNS if tag in curves]
    steps, values = _aligned([curves[tag] for tag in tags])
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["iteration", *(CURVE_COLUMNS[tag] for tag in tags)])
    for k, step in enumerate(steps):
        cells = ["" if math.isnan(v) else _value_text(v) for v in values[:, k]]
        writer.writerow([int(step), *cells])
    path.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))


def read_curve_csv(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Curves written by :func:`write_curve_csv`, the same numbers as from the events (float32)."""
    with gzip.open(path, "rt", newline="") as handle:
        records = list(csv.DictReader(handle))
    curves = {}
    for tag, column in CURVE_COLUMNS.items():
        if not records or column not in records[0]:
            continue
        pairs = [(int(r["iteration"]), float(r[column])) for r in records if r[column] != ""]
        steps = np.array([step for step, _ in pairs], dtype=np.int64)
        values = np.array([value for _, value in pairs], dtype=np.float32).astype(float)
        curves[tag] = (steps, values)
    return curves


def _aligned(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Runs' curves on the union of their steps, ``nan`` where a run has no value."""
    steps = np.unique(np.concatenate([s for s, _ in curves])) if curves else np.zeros(0)
    values = np.full((len(curves), steps.size), np.nan)
    for k, (s, v) in enumerate(curves):
        values[k, np.searchsorted(steps, s)] = v
    return steps, values


def plot_curves(
    title: str,
    runs: list[RunRecord],
    path: Path,
    optimum: float | None,
    rng: np.random.Generator,
) -> bool:
    """One figure, a panel per tag: a line per run, the mean and its bootstrap 95% band.

    :return: whether a figure was written (False: no run has evaluation events yet).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_run = [(run, run.curves) for run in runs]
    per_run = [(run, curves) for run, curves in per_run if curves]
    if not per_run:
        return False
    figure, axes = plt.subplots(len(TAGS), 1, figsize=(8, 7), sharex=True)
    colours = plt.get_cmap("tab10")
    for axis, tag in zip(axes, TAGS, strict=True):
        curves = [curves[tag] for _, curves in per_run if tag in curves]
        for k, (steps, values) in enumerate(curves):
            axis.plot(steps, values, color=colours(k % 10), linewidth=0.8, alpha=0.55)
        steps, values = _aligned(curves)
        if steps.size:
            mean, low, high = bootstrap_mean_band(values, rng)
            axis.fill_between(steps, low, high, color="black", alpha=0.18, linewidth=0,
                              label="bootstrap 95% band of the mean")  # fmt: skip
            label = f"mean of {len(curves)} runs"
            axis.plot(steps, mean, color="black", linewidth=2.0, label=label)
        if optimum is not None:
            axis.axhline(optimum, color="grey", linestyle="--", linewidth=1,
                         label=f"optimum {optimum:.4g}")  # fmt: skip
        axis.set_ylabel(TAG_TITLES[tag])
        axis.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("iterations (episodes)")
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return True


def _figure_title(sweep: Sweep, row: Row) -> str:
    manifest = sweep.manifest
    head = f"{manifest.get('title', sweep.name)}\n{row.name} ({len(row.finished)} finished runs)"
    return f"{head}\n{row_budget_label(manifest, row)}"


def _optimum(runs: list[RunRecord]) -> float | None:
    for run in runs:
        if run.results and run.results.get("optimum") is not None:
            return float(run.results["optimum"])
    return None


# --- the command ------------------------------------------------------------------------------


def write_report(sweep_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the tables and figures of a sweep folder.

    :param out_dir: where (default ``SWEEP_DIR/report``).
    :return: the files written.
    :raises ReportError: not a sweep folder.
    """
    sweep = load_sweep(sweep_dir)
    out = Path(out_dir) if out_dir is not None else sweep.path / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = table_rows(sweep)
    rng = np.random.default_rng(0)
    figures, written = {}, []
    for row in rows:
        stem = f"curves-{row.name}" if row.kind == "configuration" else f"curves-group-{row.name}"
        path = out / f"{stem}.png"
        if plot_curves(_figure_title(sweep, row), row.runs, path, _optimum(row.runs), rng):
            figures[row.name] = path.name
            written.append(path)
    markdown = out / f"{sweep.name}.md"
    markdown.write_text(markdown_table(sweep, rows, figures))
    table_csv = out / f"{sweep.name}.csv"
    write_csv(table_csv, CSV_COLUMNS, csv_rows(sweep, rows))
    runs_csv = out / f"{sweep.name}-runs.csv"
    write_csv(runs_csv, RUN_COLUMNS, run_rows(sweep, rows))
    return [markdown, table_csv, runs_csv, *written]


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


def write_summary(sweep_dirs: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """Write the rows of several sweep or export folders as one table: ``summary.md`` and
    ``summary.csv`` (the columns of each report's CSV) in ``out_dir``.

    :return: the files written.
    :raises ReportError: a folder that is not a sweep folder, or one given twice.
    """
    resolved = [Path(d).resolve() for d in sweep_dirs]
    twice = [str(d) for d, r in zip(sweep_dirs, resolved, strict=True) if resolved.count(r) > 1]
    if twice:
        raise ReportError(f"{twice[0]} is given twice; give each sweep folder once")
    entries = summary_rows([load_sweep(d) for d in sweep_dirs])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    markdown, table_csv = out / f"{SUMMARY}.md", out / f"{SUMMARY}.csv"
    markdown.write_text(summary_markdown(entries))
    write_csv(table_csv, CSV_COLUMNS, [csv_rows(sweep, [row])[0] for sweep, row in entries])
    return [markdown, table_csv]


def export_results(sweep_dir: str | Path, export_dir: str | Path) -> list[Path]:
    """Copy what the report needs of a sweep into a small folder to commit.

    ``export_dir`` gets the manifest (without each run's :data:`UNEXPORTED_RUN_KEYS`, with
    ``exported_from``), the sweep's copy of the experiment file and per run folder its
    ``results.json``, ``config.json`` and evaluation curve as :data:`CURVE_FILE`: no models,
    checkpoints or TensorBoard events. Files of a run that the sweep no longer has are removed,
    but a finished run is never lost (:func:`dropped_runs`), and exporting the same runs again
    writes the same bytes (the manifest's runs in the file's order of configurations, then by
    seed, however the sweep folder came by them). ``sb3-sigma report export_dir`` regenerates
    the sweep's tables from it alone.

    :param sweep_dir: the sweep folder (or an earlier export).
    :param export_dir: the folder, e.g. ``experiments/results/table9.1``.
    :return: the files written.
    :raises ReportError: not a sweep folder, the export folder is the sweep folder, or
        exporting would lose finished runs of an earlier export there.
    """
    sweep = load_sweep(sweep_dir)
    out = Path(export_dir)
    if out.resolve() == sweep.path.resolve():
        raise ReportError(f"--export {out} is the sweep folder itself; give another folder")
    dropped = dropped_runs(sweep, out)
    if dropped:
        more = f" (+{len(dropped) - 3} more)" if len(dropped) > 3 else ""
        names = ", ".join(dropped[:3]) + more
        raise ReportError(
            f"{out} holds finished runs that {sweep.path} has not ({names}); "
            f"continue the sweep with --from-export {out} first, or give another --export folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    manifest = dict(sweep.manifest, exported_from=str(sweep.path))
    rank = {entry["name"]: i for i, entry in enumerate(sweep.manifest.get("configurations", []))}

    def place(item: tuple[str, dict]) -> tuple:  # by configuration, then seed: the same bytes
        name, entry = item  # however the sweep came by its runs
        configuration = entry.get("configuration")
        return rank.get(configuration, len(rank)), str(configuration), entry.get("seed", 0), name

    manifest["runs"] = {
        name: {key: value for key, value in entry.items() if key not in UNEXPORTED_RUN_KEYS}
        for name, entry in sorted(sweep.manifest["runs"].items(), key=place)
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    written = [out / MANIFEST]
    copy = sweep.manifest.get("config_copy")
    if copy and (sweep.path / copy).is_file():
        shutil.copyfile(sweep.path / copy, out / copy)
        written.append(out / copy)
    for run in sweep.runs:
        target = out / run.run_dir.relative_to(sweep.path)
        folder = RunFolder(run.run_dir)
        for source, name in ((folder.results, "results.json"), (folder.config, "config.json")):
            if source.is_file():
                target.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source, target / name)
                written.append(target / name)
            else:
                (target / name).unlink(missing_ok=True)
        if run.curves:
            target.mkdir(parents=True, exist_ok=True)
            write_curve_csv(target / CURVE_FILE, run.curves)
            written.append(target / CURVE_FILE)
        else:
            (target / CURVE_FILE).unlink(missing_ok=True)
    return written


def dropped_runs(sweep: Sweep, export_dir: Path) -> list[str]:
    """The finished runs of an earlier export in ``export_dir`` that exporting ``sweep`` there
    would lose: those the sweep has not finished (a sweep on a fresh clone, not continued from
    the export with ``sb3-sigma sweep --from-export``)."""
    if not (export_dir / MANIFEST).is_file():
        return []
    have = {run.name for run in sweep.runs if run.results is not None}
    earlier = load_sweep(export_dir)
    return [run.name for run in earlier.runs if run.results is not None and run.name not in have]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma report`` arguments."""
    parser.add_argument(
        "sweep_dir", metavar="SWEEP_DIR", nargs="+",
        help="the --out folder of a sweep, or an --export folder; several (with --out): one "
        "summary table of all their rows, OUT/summary.md and OUT/summary.csv",
    )  # fmt: skip
    parser.add_argument(
        "--out", default=None, metavar="DIR",
        help="where to write the report (default: SWEEP_DIR/report, with --export EXPORT/report)",
    )  # fmt: skip
    parser.add_argument(
        "--export", default=None, metavar="EXPORT",
        help="first copy the sweep's results into EXPORT to commit (e.g. "
        "experiments/results/table9.1): the manifest, the experiment file, per run results.json, "
        "config.json and its evaluation curve as eval.csv.gz (no models, checkpoints or "
        "TensorBoard events), then write the report from EXPORT alone; 'sb3-sigma report "
        "EXPORT' regenerates the same tables",
    )  # fmt: skip


def main(args: argparse.Namespace) -> int:
    """``sb3-sigma report``: export (``--export``), print the table and the files written; of
    several folders, their summary table (:func:`write_summary`)."""
    if len(args.sweep_dir) > 1:
        if args.export:
            raise ReportError(
                "--export takes one SWEEP_DIR; export each sweep on its own, then report the "
                "exports together"
            )
        if args.out is None:
            raise ReportError("several SWEEP_DIRs make one summary table; say where with --out DIR")
        files = write_summary(args.sweep_dir, args.out)
        print(files[0].read_text().rstrip())
        print()
        for path in files:
            print(f"wrote {path}")
        return 0
    (sweep_dir,) = args.sweep_dir
    exported = export_results(sweep_dir, args.export) if args.export else []
    files = write_report(args.export or sweep_dir, args.out)
    print(files[0].read_text().split("\n## ")[0].rstrip())
    print()
    if exported:
        size = sum(path.stat().st_size for path in exported)
        print(f"exported {len(exported)} files ({size / 1e6:.2f} MB) into {args.export}")
    for path in files:
        print(f"wrote {path}")
    return 0
