"""Reports of a sweep folder: thesis-style tables (Markdown, CSV) and learning-curve figures.

``sb3-sigma report SWEEP_DIR`` reads the manifest ``sweep.json`` written by ``sb3-sigma sweep``,
each run's ``results.json`` and ``config.json``, and its evaluation curve (the TensorBoard events
in ``tb/``, tags ``eval/mean_reward``, ``eval/exact_value`` and ``eval/optimal``, or where a run has
no ``tb/``, the ``eval.csv.gz`` of an export), and writes into ``SWEEP_DIR/report/``:

- ``<experiment>.md`` and ``<experiment>.csv``: per configuration (and per group, Table 9.3) its
  budget, runs that found the optimum / N with a 95% Wilson interval beside the thesis's, a
  two-sided Fisher exact test of the two proportions and its verdict, the mean final reward (std
  over runs) beside the thesis's (thesis Tables 6.1 to 9.3), the median iteration at which runs
  first reached the optimum, the final policies' classes and the budget actually used;
- ``<experiment>-runs.csv``: every run's final policy classified as optimal, sub-optimal
  equilibrium or not an equilibrium (the exact flags of ``results.json``, computed by the core),
  and the iteration at which it first reached the optimum;
- ``curves-<configuration>.png`` (and ``curves-group-<group>.png``): the fraction of runs whose
  greedy policy is exactly optimal against iterations with a 95% Wilson band and the thesis's
  final fraction, then, like thesis Figs. 6.1 to 9.4, one line per run of the evaluation reward
  and of the exact value, and their mean with a bootstrap 95% confidence band, in the converged
  region unless ``--full-range``.

Every table row, CSV row and figure title states its budget (``row_budget_label``): "thesis
settings, 1,000,000 iterations, 50 seeds", "thesis settings, 300,000 of the thesis's 1,000,000
iterations, 8 seeds", or that it is NOT the thesis budget.

``sb3-sigma report SWEEP_DIR --export DIR`` (``export_results``) first copies what the report
needs into a small folder meant to be committed (``experiments/results/<table>/``): the manifest,
the experiment file's copy and per run its ``results.json``, ``config.json`` and ``eval.csv.gz``,
and writes the report there; ``sb3-sigma report DIR`` regenerates the same tables from it alone.

``sb3-sigma report DIR DIR ... --out OUT`` (``write_summary``) puts the rows of several sweep
or export folders into one table, ``OUT/summary.md`` and ``OUT/summary.csv``: every row ours
beside the thesis's, at the budget it states (the README's table of every committed row).

The modules: :mod:`.statistics` (Wilson, Fisher, bootstrap, optimal flags), :mod:`.curves` (a
run's evaluation curves on disk), :mod:`.records` (a sweep folder as found on disk),
:mod:`.tables` (the rows, their Markdown and CSV, the summary), :mod:`.figures`, :mod:`.export`
and :mod:`.command` (the ``sb3-sigma report`` command).
"""

from ..sweep import CURVE_FILE
from .command import add_arguments, main, write_report, write_summary
from .curves import read_curves
from .records import RunRecord
from .statistics import (
    AGREES,
    DIFFERS,
    bootstrap_mean_band,
    classify,
    fisher_p_value,
    verdict,
    wilson_interval,
)
from .tables import Row, budget_label, row_budget_label

__all__ = [
    "AGREES",
    "CURVE_FILE",
    "DIFFERS",
    "Row",
    "RunRecord",
    "add_arguments",
    "bootstrap_mean_band",
    "budget_label",
    "classify",
    "fisher_p_value",
    "main",
    "read_curves",
    "row_budget_label",
    "verdict",
    "wilson_interval",
    "write_report",
    "write_summary",
]
