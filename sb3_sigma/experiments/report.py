"""Reports of a sweep folder: thesis-style tables (Markdown, CSV) and learning-curve figures.

``sb3-sigma report SWEEP_DIR`` reads the manifest ``sweep.json`` written by ``sb3-sigma sweep``,
each run's ``results.json`` and ``config.json``, and its TensorBoard events (``tb/``, tags
``eval/mean_reward`` and ``eval/exact_value``), and writes into ``SWEEP_DIR/report/``:

- ``<experiment>.md`` and ``<experiment>.csv``: per configuration (and per group, Table 9.3) the
  mean final reward (std over runs), runs that found the optimum / N with a 95% Wilson interval,
  the thesis's numbers beside them (SPEC section 6) and the budget actually used;
- ``<experiment>-runs.csv``: every run's final policy classified as optimal, sub-optimal
  equilibrium or not an equilibrium (the exact flags of ``results.json``, computed by the core);
- ``curves-<configuration>.png`` (and ``curves-group-<group>.png``): like thesis Figs. 6.1 to 9.4,
  one line per run of the evaluation reward and of the exact value against iterations, and their
  mean with a bootstrap 95% confidence band.

Runs of a budget other than the thesis's say so in every table, CSV row and figure title.
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ReportError
from ..learning.runs import RunFolder
from .sweep import MANIFEST, NOT_THESIS_NOTE

#: z of a two-sided 95% interval.
Z_95 = 1.959963984540054
TAGS = ("eval/mean_reward", "eval/exact_value")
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
            rows.append(Row(entry["name"], "configuration", runs, entry.get("thesis")))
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


def budget_label(manifest: dict) -> str:
    """``thesis budget``, or the budget's name in capitals and that it is not the thesis's."""
    if manifest.get("thesis_budget"):
        return "thesis budget"
    label = f"{manifest.get('budget', '?').upper()} BUDGET"
    overrides = manifest.get("overrides") or {}
    if overrides:
        label += " with " + ", ".join(f"{key}={value}" for key, value in overrides.items())
    return f"{label}: {NOT_THESIS_NOTE}"


def markdown_table(sweep: Sweep, rows: list[Row], figures: dict[str, str]) -> str:
    """The whole Markdown report."""
    manifest = sweep.manifest
    lines = [
        f"# {manifest.get('title', sweep.name)}: reproduction",
        "",
        f"**{budget_label(manifest)}.**" if not manifest.get("thesis_budget") else "",
        "",
        f"Sweep `{sweep.path}` (experiment `{sweep.name}`, budget `{manifest.get('budget')}`, "
        f"engine `{manifest.get('engine')}`), report written "
        f"{_dt.datetime.now().astimezone().isoformat(timespec='seconds')}. Mean final reward = "
        "mean over runs of each run's final evaluation (greedy episodes), std over runs (ddof 1); "
        "optimal = the exact value of the final greedy policy equals the optimum. Thesis: 50 runs "
        "of 1,000,000 iterations each.",
        "",
        "| configuration | runs | mean final reward (std) | optimal / N | 95% Wilson | "
        "thesis mean (std) | thesis optimal / N | thesis 95% Wilson | budget |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        mean, std = _mean_std(row.rewards)
        n = len(row.finished)
        low, high = wilson_interval(row.n_optimal, n)
        thesis = row.thesis
        if thesis:
            t_low, t_high = wilson_interval(thesis["optimal"], thesis["runs"])
            thesis_cells = [
                f"{thesis['mean']:.2f} ({thesis['std']:.2f})",
                f"{thesis['optimal']} / {thesis['runs']}",
                _interval_text(t_low, t_high),
            ]
        else:
            thesis_cells = ["-", "-", "-"]
        name = row.name if row.kind == "configuration" else f"**{row.name}** (all)"
        unfinished = f" (+{row.unfinished} unfinished)" if row.unfinished else ""
        lines.append(
            "| "
            + " | ".join(
                [
                    name,
                    f"{n}{unfinished}",
                    f"{_fmt(mean)} ({_fmt(std)})",
                    f"{row.n_optimal} / {n}",
                    _interval_text(low, high),
                    *thesis_cells,
                    _budget_cell(manifest, row),
                ]
            )
            + " |"
        )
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
        "| configuration | " + " | ".join(BUDGET_COLUMNS) + " | mean wall s per run |",
        "|---|" + "---|" * (len(BUDGET_COLUMNS) + 1),
    ]
    for row in rows:
        budget = row.budget()
        walls = [r.results.get("wall_seconds", math.nan) for r in row.finished]
        wall = _fmt(float(np.mean(walls)) if walls else math.nan, 1)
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


def _budget_cell(manifest: dict, row: Row) -> str:
    budget = row.budget()
    label = "thesis" if manifest.get("thesis_budget") else f"{manifest.get('budget')} (not thesis)"
    return (
        f"{label}: {budget['iterations']} it, lr {budget['learning_rate']}, "
        f"reward x{budget['reward_scale']}"
    )


CSV_COLUMNS = (
    "experiment", "row", "kind", "budget", "thesis_budget", "runs", "unfinished", "mean_reward",
    "std_reward", "optimal", "wilson_low", "wilson_high", "sub_optimal_equilibrium",
    "not_equilibrium", "equilibrium_optimum_unknown", "thesis_mean", "thesis_std",
    "thesis_optimal", "thesis_runs", "thesis_wilson_low", "thesis_wilson_high",
    *BUDGET_COLUMNS, "mean_wall_seconds", "note",
)  # fmt: skip


def csv_rows(sweep: Sweep, rows: list[Row]) -> list[dict]:
    manifest, records = sweep.manifest, []
    for row in rows:
        mean, std = _mean_std(row.rewards)
        n = len(row.finished)
        low, high = wilson_interval(row.n_optimal, n)
        counts = row.counts()
        thesis = row.thesis or {}
        t_low, t_high = (
            wilson_interval(thesis["optimal"], thesis["runs"]) if thesis else (math.nan,) * 2
        )
        walls = [r.results.get("wall_seconds", math.nan) for r in row.finished]
        records.append(
            {
                "experiment": sweep.name,
                "row": row.name,
                "kind": row.kind,
                "budget": manifest.get("budget"),
                "thesis_budget": bool(manifest.get("thesis_budget")),
                "runs": n,
                "unfinished": row.unfinished,
                "mean_reward": _csv(mean),
                "std_reward": _csv(std),
                "optimal": counts["optimal"],
                "wilson_low": _csv(low),
                "wilson_high": _csv(high),
                "sub_optimal_equilibrium": counts["sub-optimal equilibrium"],
                "not_equilibrium": counts["not an equilibrium"],
                "equilibrium_optimum_unknown": counts[UNKNOWN_OPTIMUM],
                "thesis_mean": thesis.get("mean", ""),
                "thesis_std": thesis.get("std", ""),
                "thesis_optimal": thesis.get("optimal", ""),
                "thesis_runs": thesis.get("runs", ""),
                "thesis_wilson_low": _csv(t_low),
                "thesis_wilson_high": _csv(t_high),
                **{k: v.replace(",", "") if v != "-" else "" for k, v in row.budget().items()},
                "mean_wall_seconds": _csv(float(np.mean(walls)) if walls else math.nan),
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
    "wall_seconds", "budget", "thesis_budget", "error",
)  # fmt: skip


def run_rows(sweep: Sweep) -> list[dict]:
    records = []
    for run in sweep.runs:
        results = run.results or {}
        records.append(
            {
                "run": run.name,
                "configuration": run.configuration,
                "group": run.group or "",
                "seed": run.seed,
                "status": "finished" if run.finished else run.status,
                "class": classify(results) if run.finished else "",
                **{key: results.get(key, "") for key in RESULT_COLUMNS},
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
    """The run's ``eval/mean_reward`` and ``eval/exact_value`` as (iterations, values)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = RunFolder(run_dir).tensorboard
    if not tb.is_dir():
        return {}
    events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    events.Reload()
    available = set(events.Tags().get("scalars", []))
    curves = {}
    for tag in TAGS:
        if tag in available:
            scalars = events.Scalars(tag)
            steps = np.array([s.step for s in scalars], dtype=np.int64)
            values = np.array([s.value for s in scalars], dtype=float)
            # A resumed run may repeat steps logged after its last checkpoint: keep the last.
            last = {int(step): value for step, value in zip(steps, values, strict=True)}
            order = sorted(last)
            curves[tag] = (np.array(order), np.array([last[s] for s in order]))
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

    per_run = [(run, read_curves(run.run_dir)) for run in runs]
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
    if manifest.get("thesis_budget"):
        return f"{head}, thesis budget"
    return f"{head}, {manifest.get('budget', '?').upper()} BUDGET: not the thesis budget"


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
    write_csv(runs_csv, RUN_COLUMNS, run_rows(sweep))
    return [markdown, table_csv, runs_csv, *written]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma report`` arguments."""
    parser.add_argument("sweep_dir", metavar="SWEEP_DIR", help="the --out folder of a sweep")
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="where to write (default: SWEEP_DIR/report)"
    )


def main(args: argparse.Namespace) -> int:
    """``sb3-sigma report``: print the table and the files written."""
    files = write_report(args.sweep_dir, args.out)
    print(files[0].read_text().split("\n## ")[0].rstrip())
    print()
    for path in files:
        print(f"wrote {path}")
    return 0
