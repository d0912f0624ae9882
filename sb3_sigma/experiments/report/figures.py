"""The figures of a report, one per row, like thesis Figs. 6.1 to 9.4: the fraction of runs whose
greedy policy is exactly optimal against iterations, then the evaluation reward and the exact
value of the greedy policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .curves import aligned
from .records import RunRecord, Sweep
from .statistics import OptimalFraction, bootstrap_mean_band
from .tables import Row, row_budget_label

#: The reward panels' tags, a panel each under the fraction of optimal runs.
TAGS = ("eval/mean_reward", "eval/exact_value")
TAG_TITLES = {
    "eval/mean_reward": "evaluation reward\n(greedy episodes)",
    "eval/exact_value": "exact value of\nthe greedy policy",
}
#: The panel of the fraction of runs whose greedy policy is optimal (the key of its y-range).
OPTIMAL_PANEL = "optimal"
#: The reward panels' converged range: the values after this fraction of the iterations (after
#: learning starts) ...
SKIPPED_START = 0.05
#: ... from this percentile of them ...
LOW_PERCENTILE = 1.0
#: ... up to the optimum, and this fraction of that range beyond either end ...
HEADROOM = 0.05
#: ... a range at least this fraction of the optimum's size (of 1 where it is smaller).
MIN_SPAN = 0.1
RUN_COLOUR, MEAN_COLOUR, OPTIMAL_COLOUR, THESIS_COLOUR = "#9a9a9a", "#1f4e99", "#1b7a3a", "#c0392b"


def converged_range(
    steps: np.ndarray, values: np.ndarray, optimum: float | None, learning_starts: int = 0
) -> tuple[float, float] | None:
    """The y-range of a reward panel that shows where the runs converge: from the 1st percentile
    of the values after the first 5% of the iterations up to the optimum (or the mean over runs
    where that is higher: an evaluation reward is an estimate), and 5% of that range beyond either
    end (so that lines at either end stay in sight); at least a tenth of the optimum's size.

    The 5% are of the iterations after learning starts: the evaluations before it are of the
    untrained networks (a tenth of a short preset's iterations or more). Runs whose learning
    starts only after their last evaluation are taken from their first.

    :param steps: the iterations of the evaluations, [steps].
    :param values: the runs' values there, [runs, steps], ``nan`` where a run has none.
    :param optimum: the optimal value; ``None`` when unknown (then up to the largest value).
    :param learning_starts: the iteration at which learning starts.
    :return: (bottom, top); ``None`` when no value lies after the first 5% of the iterations.
    """
    if steps.size == 0:
        return None
    start = learning_starts if learning_starts < steps.max() else 0  # else it never learned
    late = values[:, steps > start + SKIPPED_START * (steps.max() - start)]
    known = late[~np.isnan(late)]
    if known.size == 0:
        return None
    bottom = float(np.percentile(known, LOW_PERCENTILE))
    if optimum is None:
        top = float(known.max())
    else:
        evaluated = ~np.isnan(late).all(axis=0)
        top = max(optimum, float(np.nanmean(late[:, evaluated], axis=0).max()))
    span = max(top - bottom, MIN_SPAN * max(abs(top), 1.0))  # runs all at one value: not a sliver
    bottom = min(bottom, top - span)
    return bottom - HEADROOM * span, top + HEADROOM * span


def figure_note(full_range: bool) -> str:
    """What the report's figures show, for its Markdown.

    :param full_range: whether the reward panels show every value (``--full-range``).
    """
    shown = (
        "every value"
        if full_range
        else "the converged region, from the 1st percentile of the values after the first 5% of "
        "the iterations after learning starts to just above the optimum (`sb3-sigma report "
        "--full-range`: every value)"
    )
    return (
        "Each figure: the fraction of runs whose greedy policy is exactly optimal at each "
        "evaluation, with a 95% Wilson band, beside the thesis's final fraction where it has one "
        "(dashed); then the evaluation reward and the exact value of the greedy policy, a line per "
        f"run, their mean and its bootstrap 95% band. The reward panels show {shown}."
    )


def plot_curves(
    title: str,
    runs: list[RunRecord],
    path: Path,
    optimum: float | None,
    rng: np.random.Generator,
    thesis: dict | None = None,
    full_range: bool = False,
) -> dict[str, tuple[float, float]]:
    """One figure: the fraction of runs that are optimal with its Wilson band (and the thesis's
    final fraction), then a panel per tag of :data:`TAGS`: a line per run, the mean and its
    bootstrap 95% band.

    :param thesis: the row's thesis numbers (``optimal`` of ``runs``, ``source``), if any.
    :param full_range: the reward panels show every value, not their :func:`converged_range`
        (after the runs' ``learning_starts``).
    :return: each panel's y-range, by tag (:data:`OPTIMAL_PANEL` for the fraction); ``{}`` when no
        figure was written (no run has evaluation events yet).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import StrMethodFormatter

    per_run = [run.curves for run in runs if run.curves]
    if not per_run:
        return {}
    figure, axes = plt.subplots(
        1 + len(TAGS), 1, figsize=(10, 9.5), sharex=True, layout="constrained",
        gridspec_kw={"height_ratios": [1.0, 1.2, 1.2]},
    )  # fmt: skip
    flags = [run.optimal_flags() for run in runs if run.curves]
    learning_starts = min(int((run.config or {}).get("learning_starts") or 0) for run in runs)
    _plot_optimal_fraction(axes[0], [f for f in flags if f is not None], thesis)
    for axis, tag in zip(axes[1:], TAGS, strict=True):
        tag_curves = [curves[tag] for curves in per_run if tag in curves]
        _plot_tag(axis, tag_curves, optimum, rng, None if full_range else learning_starts)
        axis.set_ylabel(TAG_TITLES[tag])
    for axis in axes:
        axis.grid(alpha=0.3)
        axis.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    axes[-1].set_xlabel("iterations (episodes)")
    axes[-1].set_xlim(left=0)
    axes[-1].xaxis.set_major_formatter(StrMethodFormatter("{x:,.0f}"))
    figure.suptitle(title, fontsize=10)
    figure.savefig(path, dpi=110)
    limits = {OPTIMAL_PANEL: axes[0].get_ylim()} | {
        tag: axis.get_ylim() for axis, tag in zip(axes[1:], TAGS, strict=True)
    }
    plt.close(figure)
    return {panel: (float(low), float(high)) for panel, (low, high) in limits.items()}


def _plot_optimal_fraction(axis, flags: list, thesis: dict | None) -> None:
    """The fraction of runs optimal at each evaluation, its Wilson band, the thesis's final one."""
    if flags:
        fraction = OptimalFraction.of(flags)
        axis.fill_between(fraction.steps, fraction.low, fraction.high, color=OPTIMAL_COLOUR,
                          alpha=0.2, linewidth=0, label="95% Wilson band")  # fmt: skip
        runs = int(fraction.runs.max())
        axis.plot(fraction.steps, fraction.fraction, color=OPTIMAL_COLOUR, linewidth=2.0,
                  label=f"fraction optimal\n(of {runs} runs)")  # fmt: skip
    else:
        axis.text(0.5, 0.5, "optimum unknown: not told", transform=axis.transAxes, ha="center")
    if thesis:
        share = thesis["optimal"] / thesis["runs"]
        source = f"thesis {thesis['source']}" if thesis.get("source") else "thesis"
        axis.axhline(share, color=THESIS_COLOUR, linestyle=(0, (4, 3)), linewidth=1.6, zorder=4,
                     label=f"{source}:\n{thesis['optimal']} / {thesis['runs']} at the end\n"
                     "(1,000,000 iterations)")  # fmt: skip
    axis.set_ylim(-0.03, 1.03)
    axis.set_ylabel("fraction of runs\nexactly optimal")


def _plot_tag(
    axis,
    curves: list[tuple[np.ndarray, np.ndarray]],
    optimum: float | None,
    rng: np.random.Generator,
    learning_starts: int | None,
) -> None:
    """A reward panel: a line per run, the mean, its bootstrap band and the optimum.

    :param learning_starts: where learning starts, for its :func:`converged_range`; ``None``:
        every value (``--full-range``).
    """
    faint = float(np.clip(4 / max(len(curves), 1), 0.06, 0.35))  # many runs: fainter lines
    for steps, values in curves:
        axis.plot(steps, values, color=RUN_COLOUR, linewidth=0.6, alpha=faint)
    steps, values = aligned(curves)
    if steps.size:
        mean, low, high = bootstrap_mean_band(values, rng)
        axis.fill_between(steps, low, high, color=MEAN_COLOUR, alpha=0.3, linewidth=0,
                          label="bootstrap 95%\nband of the mean")  # fmt: skip
        axis.plot(steps, mean, color=MEAN_COLOUR, linewidth=2.0,
                  label=f"mean of {len(curves)} runs")  # fmt: skip
        axis.plot([], [], color=RUN_COLOUR, linewidth=0.8, label="one run")
    if optimum is not None:
        axis.axhline(optimum, color="black", linestyle="--", linewidth=1,
                     label=f"optimum {optimum:.4g}")  # fmt: skip
    if learning_starts is None:
        return
    shown = converged_range(steps, values, optimum, learning_starts)
    if shown is not None:
        axis.set_ylim(*shown)


def figure_title(sweep: Sweep, row: Row) -> str:
    """The experiment's title, the row and its budget (:func:`~.tables.row_budget_label`)."""
    manifest = sweep.manifest
    head = f"{manifest.get('title', sweep.name)}\n{row.name} ({len(row.finished)} finished runs)"
    return f"{head}\n{row_budget_label(manifest, row)}"


def row_optimum(runs: list[RunRecord]) -> float | None:
    """The optimum of the first run that knows it."""
    for run in runs:
        if run.optimum is not None:
            return run.optimum
    return None
