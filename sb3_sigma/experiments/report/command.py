"""``sb3-sigma report``: the report of a sweep folder (its tables and figures), the summary of
several, and the command's arguments."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ...errors import ReportError
from .export import export_results
from .figures import figure_note, figure_title, plot_curves, row_optimum
from .records import load_sweep
from .tables import (
    CSV_COLUMNS,
    RUN_COLUMNS,
    SUMMARY,
    csv_rows,
    markdown_table,
    run_rows,
    summary_markdown,
    summary_rows,
    table_rows,
    write_csv,
)


def write_report(
    sweep_dir: str | Path, out_dir: str | Path | None = None, full_range: bool = False
) -> list[Path]:
    """Write the tables and figures of a sweep folder.

    :param out_dir: where (default ``SWEEP_DIR/report``).
    :param full_range: the figures' reward panels show every value, not only the converged
        region (:func:`~.figures.converged_range`).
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
        title, optimum = figure_title(sweep, row), row_optimum(row.runs)
        if plot_curves(title, row.runs, path, optimum, rng, row.thesis, full_range):
            figures[row.name] = path.name
            written.append(path)
    markdown = out / f"{sweep.name}.md"
    markdown.write_text(markdown_table(sweep, rows, figures, figure_note(full_range)))
    table_csv = out / f"{sweep.name}.csv"
    write_csv(table_csv, CSV_COLUMNS, csv_rows(sweep, rows))
    runs_csv = out / f"{sweep.name}-runs.csv"
    write_csv(runs_csv, RUN_COLUMNS, run_rows(sweep, rows))
    return [markdown, table_csv, runs_csv, *written]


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
    parser.add_argument(
        "--full-range", action="store_true",
        help="the figures' reward panels show every value (default: the converged region, from "
        "the 1st percentile of the values after the first 5%% of the iterations to just above "
        "the optimum)",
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
    files = write_report(args.export or sweep_dir, args.out, args.full_range)
    print(files[0].read_text().split("\n## ")[0].rstrip())
    print()
    if exported:
        size = sum(path.stat().st_size for path in exported)
        print(f"exported {len(exported)} files ({size / 1e6:.2f} MB) into {args.export}")
    for path in files:
        print(f"wrote {path}")
    return 0
