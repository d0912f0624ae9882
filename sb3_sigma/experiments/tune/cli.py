"""``sb3-sigma tune``: its flags, the study run to ``--trials`` and the summary it prints."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from ...console import duration_text, non_negative_int, positive_int, unit_fraction
from ...learning.config import DEFAULTS, LEARNERS, STATISTICS
from ...learning.exploration import STRATEGIES
from .objective import optimal_text
from .report import REPORT_FILE, write_outputs
from .setup import TuneSetup, prepare
from .study import (
    counted_trials,
    enqueue_interrupted,
    enqueue_presets,
    open_study,
    quiet_optuna,
    tuned_trials,
)
from .workers import INTERRUPTED_STATUS, PROG, _say, ignored_interrupts, run_trials, run_workers

if TYPE_CHECKING:
    import optuna

INTERRUPTED_MESSAGE = "interrupted; rerun the same command to resume"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma tune`` flags."""
    add = parser.add_argument
    add("--learner", choices=LEARNERS, required=True)
    add("--exploration", choices=STRATEGIES, default=None,
        help="default: sequenced for sigma-delta, individual-actions otherwise")  # fmt: skip
    add("--problem", action="append", default=None, metavar="PROBLEM",
        help=f"a built-in name or a .dpomdp file (default {DEFAULTS.problem}); repeat it to "
        "tune one preset on several problems: each trial trains its seeds on every problem in "
        "turn, and the objective pools them")  # fmt: skip
    add("--horizon", type=positive_int, default=DEFAULTS.horizon, metavar="H",
        help=f"default {DEFAULTS.horizon}")  # fmt: skip
    add("--statistic", choices=STATISTICS, default=DEFAULTS.statistic)
    add("--trials", type=positive_int, required=True, metavar="N",
        help="complete and pruned trials the study should hold (a rerun continues it)")  # fmt: skip
    add("--seeds-per-trial", type=positive_int, required=True, metavar="K",
        help="seeds trained at once in each trial")  # fmt: skip
    add(
        "--first-seed",
        type=non_negative_int,
        default=1000,
        metavar="S",
        help="the trials' seeds are S .. S+K-1 (default 1000, apart from sweeps' 0-49)",
    )  # noqa: E501 fmt: skip
    add("--iterations", type=positive_int, required=True, metavar="N",
        help="training iterations of every trial")  # fmt: skip
    add("--evaluations", type=positive_int, default=20, metavar="N",
        help="periodic evaluations per trial: where it reports and may be pruned "
        "(default 20)")  # fmt: skip
    add("--jobs", "-j", type=positive_int, default=1, metavar="J",
        help="worker processes sharing the study (default 1: in this process)")  # fmt: skip
    add("--out", default=None, metavar="DIR",
        help="tune folder (default tunes/<problem>-h<H>-<learner>-<exploration>)")  # fmt: skip
    add("--storage", default=None, metavar="URL",
        help="an Optuna RDB URL (sqlite:///..., postgresql://..., mysql://...) several machines "
        "can share (default: sqlite OUT/study.db)")  # fmt: skip
    add("--study-name", default=None, metavar="NAME", help="default: the name of OUT")
    add("--sampler", choices=("tpe", "random"), default="tpe")
    add("--sampler-seed", type=non_negative_int, default=0, metavar="SEED")
    add("--pruner", choices=("median", "none"), default="median")
    add("--startup-trials", type=non_negative_int, default=5, metavar="N",
        help="random trials before TPE, and complete trials before the pruner prunes "
        "(default 5)")  # fmt: skip
    add("--warmup-fraction", type=unit_fraction, default=0.5, metavar="F",
        help="no pruning in the first F of the iterations (default 0.5: earlier, before any "
        "seed is optimal, the objective is its closeness tie-break alone)")  # fmt: skip
    add("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
        help="fix a train.py setting for every trial and take it out of the search "
        "(repeatable)")  # fmt: skip
    add("--enqueue", action="append", default=[], metavar="PRESET",
        help="start the search from a preset (a name or a .toml file): its settings are the "
        "first trial, once per study (repeatable)")  # fmt: skip
    add("--preset-name", default="tuned", metavar="NAME",
        help="the preset written as OUT/NAME.toml (default tuned)")  # fmt: skip


def run_study(study: optuna.Study, setup: TuneSetup) -> int:
    """Run the study to ``--trials`` (in this process, or in ``--jobs`` workers).

    :return: 0, or 1 when a worker process failed.
    """
    done = counted_trials(study)
    if done >= setup.trials:
        _say(f"study {setup.study_name} already has {done} trials (--trials {setup.trials})")
        return 0
    again = enqueue_interrupted(study)
    if again:
        _say(f"retrying interrupted trial(s) {', '.join(map(str, again))}")
    for name in enqueue_presets(study, setup):
        _say(f"enqueued preset {name}: the next trial trains its settings")
    if setup.jobs == 1:
        run_trials(setup, study=study)
        return 0
    codes = run_workers(setup)
    failed = [worker for worker, code in enumerate(codes) if code != 0]
    if failed:
        print(f"{PROG}: worker(s) {', '.join(map(str, failed))} failed (see above)",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def main(args: argparse.Namespace) -> int:
    """``sb3-sigma tune``: 0 when ``--trials`` trials count, 130 when stopped by Ctrl-C."""
    setup = prepare(args)
    started = time.time()
    try:
        quiet_optuna()
        study = open_study(setup)  # refuses a study made with other settings: nothing written
        try:
            status = run_study(study, setup)
        finally:
            with ignored_interrupts():
                summary = _finish(study, setup, time.time() - started)
    except KeyboardInterrupt:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return INTERRUPTED_STATUS
    _say(summary)
    return status


def _finish(study: optuna.Study, setup: TuneSetup, seconds: float) -> str:
    """Write the outputs; the summary line."""
    preset = write_outputs(study, setup)
    done = counted_trials(study)
    if preset is None:
        return f"{setup.study_name}: {done} trials, none complete yet ({duration_text(seconds)})"
    best = tuned_trials(study)[0]
    score = best.user_attrs.get("score", {})
    return (
        f"{setup.study_name}: {done} of --trials {setup.trials} trials in "
        f"{duration_text(seconds)}; "
        f"best trial {best.number}, objective {best.value:.4f}, {optimal_text(score, setup)} "
        f"optimal; wrote {preset} and {Path(setup.out) / REPORT_FILE}"
    )
