"""The study's report: ``report.md`` (the best trials, the counts by state, the wall time) and
its figures, ``optimization_history.png`` and ``param_importances.png``."""

from __future__ import annotations

import shlex
import statistics
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...console import duration_text
from ...learning.config import seeds_label
from .objective import optimal_text
from .preset import write_tuned_preset
from .setup import TuneSetup, problems_text
from .study import recorded_storage, tuned_trials

if TYPE_CHECKING:
    import optuna

REPORT_FILE = "report.md"
HISTORY_PLOT = "optimization_history.png"
IMPORTANCE_PLOT = "param_importances.png"
#: How many trials ``report.md`` lists.
REPORT_TRIALS = 10


def _format_value(value: Any) -> str:
    if isinstance(value, float) and not isinstance(value, bool):
        return f"{value:.4g}"
    return str(value)


def _first_optimal_text(score: dict) -> str:
    reached = [i for i in score.get("first_optimal", []) if i is not None]
    if not reached:
        return "-"
    return f"{statistics.median(reached):g} ({len(reached)} seeds)"


def _seconds(trial: Any) -> float:
    if trial.datetime_start is None or trial.datetime_complete is None:
        return 0.0
    return (trial.datetime_complete - trial.datetime_start).total_seconds()


def report_lines(study: optuna.Study, setup: TuneSetup, notes: Sequence[str]) -> list[str]:
    """``report.md``: the best trials, the counts by state and the wall time."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    counts = {state: sum(t.state == state for t in trials) for state in TrialState}
    ranked = tuned_trials(study)
    pruned = [t for t in trials if t.state == TrialState.PRUNED and t.value is not None]
    ranked += sorted(pruned, key=lambda t: (-t.value, t.number))
    finished = [t for t in trials if t.datetime_complete is not None]
    span = 0.0
    if finished:
        start = min(t.datetime_start for t in finished if t.datetime_start is not None)
        span = (max(t.datetime_complete for t in finished) - start).total_seconds()
    base, K, P = setup.base, len(setup.seeds), len(setup.problems)
    optima = ", ".join(f"{problem.optimum:g}" for problem in setup.problems)
    lines = [
        f"# sb3-sigma tune: {setup.study_name}",
        "",
        f"- command: `{shlex.join(setup.command)}`",
        f"- problem{'s' * (P > 1)} {problems_text(setup)}, horizon {base['horizon']}, learner "
        f"{base['learner']}, exploration {base['exploration']}, statistic {base['statistic']}",
        f"- seeds {seeds_label(setup.seeds)} (K = {K}) per trial"
        + (" on each problem in turn" if P > 1 else "")
        + f", {setup.iterations} iterations, an evaluation every {base['eval_interval']}; "
        f"optim{'a' if P > 1 else 'um'} {optima}",
        f"- searched: {', '.join(setup.space) or 'nothing'}"
        + (f"; fixed by --set: {', '.join(setup.fixed)}" if setup.fixed else ""),
        "- objective: F + (S + T + C) / (6K): F the fraction of seeds optimal at the end, S "
        "stable (optimal at the last 3 evaluations and the end), T speed, C closeness of the "
        "value (see `sb3_sigma.experiments.tune.score_trial`)"
        + (
            f"; the {P} problems' seeds pooled as P K = {P * K} seeds (`pool_scores`)"
            if P > 1
            else ""
        ),  # fmt: skip
        f"- trials: {counts[TrialState.COMPLETE]} complete, {counts[TrialState.PRUNED]} pruned, "
        f"{counts[TrialState.FAIL]} failed, {counts[TrialState.RUNNING]} running, "
        f"{counts[TrialState.WAITING]} waiting (--trials {setup.trials})",
        f"- wall time: {duration_text(sum(_seconds(t) for t in trials))} of trials, "
        f"{duration_text(span)} from the first start to the last end",
        f"- storage `{recorded_storage(setup.storage)}`, study `{setup.study_name}`",
        "",
    ]
    if ranked and ranked[0].state == TrialState.COMPLETE:
        best = ranked[0]
        lines += [f"Best trial: {best.number} (objective {best.value:.4f}); preset "
                  f"`{setup.preset_name}.toml`.", ""]  # fmt: skip
    lines += [
        f"## The best {min(REPORT_TRIALS, len(ranked))} trials (complete first, then pruned "
        "at their last evaluation)",
        "",
        "| trial | state | objective | optimal | median first optimal | params |",
        "|---:|---|---:|---:|---:|---|",
    ]
    for t in ranked[:REPORT_TRIALS]:
        score = t.user_attrs.get("score", {})
        params = ", ".join(f"{k}={_format_value(v)}" for k, v in t.params.items())
        if "enqueued" in t.user_attrs:
            params = f"preset {t.user_attrs['enqueued']} (enqueued): {params}"
        lines.append(
            f"| {t.number} | {t.state.name.lower()} | {t.value:.4f} | "
            f"{optimal_text(score, setup)} | {_first_optimal_text(score)} | {params} |"
        )
    lines += ["", "## Figures", "", *notes, ""]
    return lines


def plot_figures(study: optuna.Study, setup: TuneSetup) -> list[str]:
    """``optimization_history.png`` and ``param_importances.png``; the lines report.md says
    about them (why one was not drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization.matplotlib import (
        plot_optimization_history,
        plot_param_importances,
    )

    out, notes = Path(setup.out), []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        axes = plot_optimization_history(study)
        axes.figure.savefig(out / HISTORY_PLOT, dpi=100, bbox_inches="tight")
        plt.close(axes.figure)
        notes.append(f"![optimization history]({HISTORY_PLOT})")
        why = _no_importances(study)
        if why is None:
            try:
                axes = plot_param_importances(study, evaluator=_importance_evaluator())
                axes.figure.savefig(out / IMPORTANCE_PLOT, dpi=100, bbox_inches="tight")
                plt.close(axes.figure)
                notes.append(f"![parameter importances]({IMPORTANCE_PLOT})")
            except Exception as error:  # an evaluator that cannot fit these few trials
                why = f"Optuna could not compute them ({' '.join(str(error).split())})"
        if why is not None:
            (out / IMPORTANCE_PLOT).unlink(missing_ok=True)
            notes.append(f"{IMPORTANCE_PLOT} not drawn: {why}.")
    return notes


def _no_importances(study: optuna.Study) -> str | None:
    """Why the parameter importances cannot be computed, or ``None``."""
    trials = tuned_trials(study)
    if len(trials) < 2:
        return f"importances need at least 2 complete trials, the study has {len(trials)}"
    names = {name for t in trials for name in t.params}
    if not any(len({repr(t.params.get(name)) for t in trials}) > 1 for name in names):
        return "no parameter varies among the complete trials"
    return None


def _importance_evaluator() -> Any:
    """fANOVA (Optuna's default) where scikit-learn is installed, else PED-ANOVA."""
    import optuna

    try:
        import sklearn  # noqa: F401
    except ImportError:
        return optuna.importance.PedAnovaImportanceEvaluator()
    return optuna.importance.FanovaImportanceEvaluator(seed=0)


def write_outputs(study: optuna.Study, setup: TuneSetup) -> Path | None:
    """The preset, ``report.md`` and the figures, once a trial is complete.

    :return: the preset's path (``None``: no complete trial yet, nothing written).
    """
    ranked = tuned_trials(study)
    if not ranked:
        return None
    path = write_tuned_preset(study, setup, ranked[0])
    notes = plot_figures(study, setup)
    report = Path(setup.out) / REPORT_FILE
    report.write_text("\n".join(report_lines(study, setup, notes)), encoding="utf-8")
    return path
