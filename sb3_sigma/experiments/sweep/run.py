"""One sweep, from its plan to the manifest's last save: :func:`run_sweep`.

:func:`run_sweep` takes the sweep folder's lock, checks the folder, copies in an export's
finished runs, writes the manifest and groups the runs not finished yet into processes; then
one loop (:func:`_execute`) polls the executor (:mod:`.executors`) for the processes that began
and ended, records every outcome in the manifest and redraws the progress line, and on Ctrl-C or
SIGTERM ends the running processes and records where each run stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import shutil
import signal
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ...console import signal_handlers
from ...errors import ConfigError, SweepError
from ...learning.runs import RunFolder
from .batch import RunOutcome, _write_run_record
from .executors import ENGINES, DaskExecutor, Executor, LocalExecutor, usable_cores
from .export import import_finished
from .manifest import Manifest, _disk_status
from .plan import BatchSpec, RunSpec, SweepPlan, check_consistent, check_sweep_size, plan_batches
from .progress import Progress, _progress_counts


class Interrupted(Exception):
    """Ctrl-C or SIGTERM reached the sweep."""


def _uninterruptible() -> contextlib.AbstractContextManager[None]:
    """Ignore further Ctrl-C and SIGTERM while the stopped runs end (at most a few seconds)."""
    return signal_handlers({signal.SIGINT: signal.SIG_IGN, signal.SIGTERM: signal.SIG_IGN})


def _interruptible() -> contextlib.AbstractContextManager[None]:
    """SIGTERM raises :class:`Interrupted` in the main thread, as Ctrl-C raises
    KeyboardInterrupt."""

    def handler(signum, frame):
        raise Interrupted(signal.Signals(signum).name)

    return signal_handlers({signal.SIGTERM: handler})


@dataclass
class SweepSummary:
    """What a sweep did: counts by status, and whether it was interrupted."""

    finished: int = 0
    skipped: int = 0
    #: of the skipped, those copied from ``--from-export``
    imported: int = 0
    failed: int = 0
    interrupted: bool = False
    busy: int = 0
    wall_seconds: float = 0.0
    failures: dict[str, str] = field(default_factory=dict)
    #: per failed run, the process whose logs (``OUT/logs/<process>.err``) say why
    logs: dict[str, str] = field(default_factory=dict)


def run_sweep(
    plan: SweepPlan,
    engine: str = "local",
    jobs: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    stream: TextIO | None = None,
    from_export: str | Path | None = None,
    export_plan: SweepPlan | None = None,
) -> SweepSummary:
    """Execute every run of the plan not finished yet, in processes of up to
    ``plan.seeds_per_process`` seeds (:func:`~.plan.plan_batches`); record outcomes in the manifest.

    :param engine: ``local`` (subprocesses on this machine) or ``dask`` (a task per process).
    :param jobs: local processes at once (default: the usable cores); for ``dask`` without a
        scheduler, the workers of the local cluster started for the sweep.
    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``).
    :param client: an existing ``distributed.Client`` (e.g. on a dask-jobqueue cluster).
    :param from_export: first copy the finished runs of this export in
        (:func:`~.export.import_finished`).
    :param export_plan: the runs to copy from the export (default: the plan's): with ``--only``,
        the plan of every configuration of the file, so that the next export of the sweep
        folder keeps the export's other configurations.
    :raises SweepError: the sweep folder is in use or holds runs of other settings.
    """
    if engine not in ENGINES:
        raise ConfigError(f"unknown engine {engine!r}; choose {' or '.join(ENGINES)}")
    jobs = jobs or usable_cores()
    check_sweep_size(plan, jobs if engine == "local" else 1)
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    with _sweep_lock(plan.out_dir):
        check_consistent(plan)
        imported = {}
        if from_export is not None:
            imported = import_finished(export_plan or plan, from_export)
        shutil.copyfile(plan.experiment.path, plan.out_dir / "experiment.toml")
        manifest = Manifest(plan, engine, imported)
        manifest.save()
        todo = [s for s in plan.runs if manifest.runs[s.name]["status"] != "finished"]
        summary = SweepSummary(skipped=len(plan.runs) - len(todo), imported=len(imported))
        for spec in plan.runs:
            if spec not in todo and not RunFolder(Path(spec.run_dir)).sweep_record.is_file():
                _write_run_record(spec, RunOutcome(spec.name, "finished"))
        batches = plan_batches(plan, todo)
        label = plan.label
        start = time.time()
        if batches:
            executor = (
                LocalExecutor(jobs) if engine == "local" else DaskExecutor(jobs, scheduler, client)
            )
            with executor:
                _execute(executor, batches, manifest, summary, label, stream)
        summary.wall_seconds = time.time() - start
        manifest.save()
        return summary


def _execute(
    executor: Executor,
    batches: Sequence[BatchSpec],
    manifest: Manifest,
    summary: SweepSummary,
    label: str,
    stream: TextIO | None,
) -> None:
    """Execute the batches on ``executor`` and poll it until every one has ended (or Ctrl-C or
    SIGTERM stopped them), recording each outcome in the manifest and ``summary``."""
    names = [spec.name for batch in batches for spec in batch.runs]
    for name in names:
        manifest.set(name, status="pending")
    progress = Progress(label, len(names), min(executor.slots(), len(batches)), stream)
    starts: dict[str, tuple[float, int, Path]] = {}
    try:
        with _interruptible():
            executor.submit(batches)
            left = len(batches)
            while left:
                for batch, started in executor.started():
                    _mark_running(batch, started, starts, manifest)
                for _batch, outcomes in executor.finished():
                    left -= 1
                    for outcome in outcomes:
                        starts.pop(outcome.name, None)
                        _account(outcome, manifest, summary, progress)
                progress.show(*_progress_counts(manifest, names, starts, progress))
                time.sleep(executor.poll_seconds)
            progress.show(*_progress_counts(manifest, names, starts, progress), force=True)
    except (KeyboardInterrupt, Interrupted):
        summary.interrupted = True
        progress.stream.write("\nstopping: ending the running runs (rerun to continue)\n")
        with _uninterruptible():
            for batch, outcomes in executor.stop():  # the ones not accounted for yet
                if outcomes is None:  # still running after the grace
                    for spec in batch.runs:
                        manifest.set(spec.name, status=_disk_status(Path(spec.run_dir), None))
                    continue
                for spec, outcome in zip(batch.runs, outcomes, strict=True):
                    _stopped(outcome, spec, manifest)
            manifest.save()


@contextlib.contextmanager
def _sweep_lock(out_dir: Path) -> Iterator[None]:
    handle = open(out_dir / ".sweep.lock", "a+")  # noqa: SIM115 - held for the whole sweep
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(
                f"{out_dir} is in use by another sweep; wait for it or stop it"
            ) from None
        yield
    finally:
        handle.close()


def _account(outcome: RunOutcome, manifest: Manifest, summary: SweepSummary, progress) -> None:
    manifest.record(outcome)
    if outcome.status == "finished":
        if outcome.skipped:
            summary.skipped += 1
        else:
            summary.finished += 1
            # per run: a process of K seeds does K runs' work in its wall time
            progress.durations.append(outcome.wall_seconds / outcome.seeds_in_process)
    elif outcome.status == "failed":
        summary.failed += 1
        lines = (outcome.error or "").splitlines()
        summary.failures[outcome.name] = lines[-1] if lines else "no error output"
        summary.logs[outcome.name] = outcome.process or outcome.name
    elif outcome.status == "busy":
        summary.busy += 1
    manifest.save()


def _stopped(outcome: RunOutcome, spec: RunSpec, manifest: Manifest) -> None:
    """Record the outcome of a run whose sweep was stopped."""
    if outcome.status == "interrupted":
        manifest.set(spec.name, status=_disk_status(Path(spec.run_dir), None))
    else:
        manifest.record(outcome)


def _mark_running(
    batch: BatchSpec, started: float, starts: dict[str, tuple[float, int, Path]], manifest: Manifest
) -> None:
    for spec in batch.runs:
        starts[spec.name] = (started, len(batch.runs), batch.folder)
        manifest.set(spec.name, status="running")
