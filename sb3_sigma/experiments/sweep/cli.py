"""``sb3-sigma sweep``: its flags and what it prints."""

from __future__ import annotations

import argparse
from pathlib import Path

from ...console import duration_text, positive_float, positive_int
from ...errors import ConfigError
from ..experiment import load_experiment, parse_assignments
from .executors import ENGINES
from .export import exported_seeds
from .manifest import MANIFEST
from .plan import DEFAULT_SEEDS_PER_PROCESS, SweepPlan, plan_sweep
from .run import run_sweep


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma sweep`` flags."""
    add = parser.add_argument
    add("config", metavar="CONFIG", help="an experiment file, experiments/*.toml")
    add("--seeds", type=positive_int, default=None, metavar="N",
        help="seeds per configuration (default: the file's; the thesis ran 50)")  # fmt: skip
    add("--jobs", "-j", type=positive_int, default=None, metavar="J",
        help="train.py processes at once (default: the usable cores)")  # fmt: skip
    add("--seeds-per-process", type=positive_int, default=None, metavar="K",
        help="train up to K seeds of a configuration in one process, in lockstep (default: "
        f"{DEFAULT_SEEDS_PER_PROCESS}; forced configurations with Adam always 1); a restart skips "
        "finished seeds and resumes a checkpointed batch as it is")  # fmt: skip
    add("--hours-per-process", type=positive_float, default=None, metavar="H",
        help="instead of --seeds-per-process, as many seeds per process as end within H hours "
        "by the measured costs of the thesis configurations (docs: Sweeps)")  # fmt: skip
    add("--out", default=None, metavar="DIR",
        help="sweep folder (default: sweeps/<experiment>-<budget>)")  # fmt: skip
    add("--from-export", default=None, metavar="EXPORT",
        help="first copy in the finished runs of an export (sb3-sigma report --export), e.g. "
        "the committed experiments/results/<table>; a fresh clone's sweep skips them")  # fmt: skip
    add("--budget", default="thesis", metavar="NAME",
        help="a budget of the file: thesis (default) or quick")  # fmt: skip
    add("--only", default=None, metavar="NAMES",
        help="comma-separated configuration names (default: all)")  # fmt: skip
    add("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
        help="override a train.py flag for every run (repeatable)")  # fmt: skip
    add("--engine", choices=ENGINES, default="local",
        help="local subprocesses (default) or Dask distributed tasks")  # fmt: skip
    add("--scheduler", default=None, metavar="ADDRESS",
        help="Dask scheduler, e.g. tcp://10.0.0.1:8786 (default: a local cluster)")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    """``sb3-sigma sweep``: 0 when every run finished, 1 when some failed, 130 if stopped."""
    if args.scheduler is not None and args.engine != "dask":
        raise ConfigError("--scheduler needs --engine dask")
    experiment = load_experiment(args.config)
    only = [n for n in args.only.split(",") if n] if args.only else None
    out = args.out or str(Path("sweeps") / f"{experiment.name}-{args.budget}")
    overrides = parse_assignments(args.assignments)

    def planned(names: list[str] | None, seeds: int | None) -> SweepPlan:
        return plan_sweep(
            experiment, out, args.budget, seeds, overrides, names, args.seeds_per_process,
            args.hours_per_process,
        )  # fmt: skip

    plan = planned(only, args.seeds)
    for name, (seeds, hours) in plan.process_hours.items():
        print(f"{name}: {seeds} seeds per process, about {hours:.1f} h each ({plan.costs_source})")
    # --from-export copies every run the export holds, of every configuration (with --only too)
    # and every seed (with fewer --seeds too), so that the next export loses none of them
    everything = None
    if args.from_export is not None:
        held = exported_seeds(args.from_export, experiment)
        everything = planned(
            None, held if held > (args.seeds or len(experiment.seeds)) else args.seeds
        )
    summary = run_sweep(
        plan, args.engine, args.jobs, args.scheduler, from_export=args.from_export,
        export_plan=everything,
    )  # fmt: skip
    imported = f" ({summary.imported} copied from {args.from_export})" if summary.imported else ""
    print(
        f"{experiment.name} ({plan.budget_words}): {summary.finished} finished now, "
        f"{summary.skipped} already finished{imported}, {summary.failed} failed, of "
        f"{len(plan.runs)} runs in {duration_text(summary.wall_seconds)}; manifest "
        f"{plan.out_dir / MANIFEST}"
    )
    for name, error in summary.failures.items():
        log = plan.out_dir / "logs" / f"{summary.logs.get(name, name)}.err"
        print(f"  failed {name}: {error} (see {log})")
    if summary.busy:
        print(f"  {summary.busy} run(s) are executing in another process; rerun later")
    if summary.interrupted:
        print("stopped; run the same command again to continue where it stopped")
        return 130
    if summary.failed or summary.busy:
        return 1
    print(f"report: sb3-sigma report {plan.out_dir}")
    return 0
