"""One process of a sweep: :func:`execute_batch` runs (or resumes, or skips) a
:class:`~.plan.BatchSpec` as ``python -m sb3_sigma.train`` in a subprocess, holding the locks
of all its runs, and supervises it until it ends or is asked to stop.

Each run has an exclusive ``flock`` on ``OUT/locks/<name>.lock``; a process holds the locks of
all its runs while it executes, and passes them on to its ``train.py``, so a run is never
executed twice at once, even by an orphaned process of a sweep that was killed.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ...learning.config import seeds_label
from ...learning.runs import RunFolder, atomic_write_text
from .plan import BatchSpec, RunSpec, _batch_name, batch_folder, lock_path, resume_folder, run_state

#: How each run is started: the package's own entry point, so that any install can sweep.
TRAIN_COMMAND = (sys.executable, "-m", "sb3_sigma.train")
ERROR_TAIL_LINES = 15
#: Return codes of a train.py ended by Ctrl-C or SIGTERM: the run was stopped, it did not fail.
STOP_SIGNALS = (-signal.SIGINT, -signal.SIGTERM)
#: How long a stopped run gets to end after SIGTERM before it is killed.
STOP_GRACE_SECONDS = 10.0


@dataclass
class RunOutcome:
    """How one execution of a run ended.

    :param status: ``finished``, ``failed``, ``interrupted`` or ``busy`` (another process holds
        the lock of the run, or of a run of its batch).
    :param skipped: it had finished before; nothing ran.
    :param resumed: it continued from a checkpoint.
    :param error: the tail of ``train.py``'s stderr (or why it could not start).
    :param executor: ``host:pid`` of the process that supervised it (a Dask worker's, or the
        sweep's own).
    :param process: the :attr:`~.plan.BatchSpec.name` of the process that ran it (its logs).
    :param seeds_in_process: how many runs that process trained together.
    """

    name: str
    status: str
    skipped: bool = False
    resumed: bool = False
    returncode: int | None = None
    error: str | None = None
    wall_seconds: float = 0.0
    command: list[str] | None = None
    executor: str | None = None
    process: str | None = None
    seeds_in_process: int = 1


def _never() -> bool:
    return False


def execute_batch(batch: BatchSpec, should_stop: Callable[[], bool] = _never) -> list[RunOutcome]:
    """Run (or resume, or skip) the runs of one process, holding all their locks; ``train.py``
    in a subprocess. Runs finished in the meantime are skipped, the others trained together.

    :param should_stop: polled about twice a second; when it turns true the subprocess gets
        SIGTERM (then SIGKILL) and the outcomes are ``interrupted``.
    :return: one outcome per run of ``batch.runs``, in their order.
    """
    out = Path(batch.out_dir)
    (out / "locks").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        locks = []
        for name in batch.lock_names:
            path = lock_path(out, name)
            lock = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            stack.callback(os.close, lock)
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                error = f"{path} is held: the run executes elsewhere"
                return [RunOutcome(spec.name, "busy", error=error) for spec in batch.runs]
            locks.append(lock)
        outcomes = {
            spec.name: RunOutcome(spec.name, "finished", skipped=True)
            for spec in batch.runs
            if run_state(Path(spec.run_dir)) == "finished"
        }
        todo = [spec for spec in batch.runs if spec.name not in outcomes]
        if todo and should_stop():
            outcomes.update((spec.name, RunOutcome(spec.name, "interrupted")) for spec in todo)
        elif todo:
            if batch.resume:
                command = [*TRAIN_COMMAND, "--resume", str(batch.folder), "--no-progress"]
            else:
                command = _fresh_command(batch, todo)
            for outcome in _supervise(batch, todo, command, locks, should_stop):
                outcomes[outcome.name] = outcome
        return [outcomes[spec.name] for spec in batch.runs]


def _fresh_command(batch: BatchSpec, todo: Sequence[RunSpec]) -> list[str]:
    """Remove what runs killed before their first checkpoint left (and their batch folders);
    the command that trains ``todo`` afresh."""
    seeds = [spec.seed for spec in todo]
    stale = []  # the batch folder itself, when a process died before its first checkpoint
    if len(todo) > 1:
        stale.append(Path(batch.out_dir) / _batch_name(batch.configuration, seeds))
    for spec in todo:
        run_dir = Path(spec.run_dir)
        if not run_dir.exists() or resume_folder(run_dir) is not None:
            continue  # a checkpoint appeared: train.py refuses, the next start resumes it
        old = batch_folder(run_dir)
        stale += [run_dir] + ([] if old is None else [old.path])
    for path in stale:
        if path.is_dir() and not RunFolder(path).checkpoint.is_file():
            shutil.rmtree(path, ignore_errors=True)  # another batch may remove it at once
    if len(todo) == 1:
        return [*TRAIN_COMMAND, *todo[0].arguments]
    label = seeds_label(seeds)  # 0-49 for a range, which --seeds reads too
    text = label if "-" in label else ",".join(map(str, seeds))
    return [*TRAIN_COMMAND, *batch.arguments, "--seeds", text]


def _supervise(
    batch: BatchSpec,
    todo: Sequence[RunSpec],
    command: list[str],
    locks: Sequence[int],
    should_stop: Callable[[], bool],
) -> list[RunOutcome]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out_path, err_path = batch.log_stem.with_suffix(".out"), batch.log_stem.with_suffix(".err")
    start = time.time()
    with open(out_path, "a") as out, open(err_path, "a") as err:
        banner = f"=== {_now()} {' '.join(command)}\n"
        out.write(banner)
        err.write(banner)
        out.flush()
        err.flush()
        err_offset = err.tell()
        # The locks travel with train.py: if this process dies, the runs stay locked until
        # train.py ends too.
        process = subprocess.Popen(
            command, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env,
            pass_fds=tuple(locks),
        )  # fmt: skip
        stopped = _wait(process, should_stop)
    wall = time.time() - start
    interrupted = stopped or process.returncode in STOP_SIGNALS or _stopping(should_stop)
    error = None
    outcomes = []
    for spec in todo:
        outcome = RunOutcome(
            spec.name, "failed", resumed=batch.resume, returncode=process.returncode,
            wall_seconds=round(wall, 3), command=command,
            executor=f"{socket.gethostname()}:{os.getpid()}", process=batch.name,
            seeds_in_process=len(todo),
        )  # fmt: skip
        if run_state(Path(spec.run_dir)) == "finished":
            outcome.status = "finished"
        elif interrupted:
            outcome.status = "interrupted"
        else:
            if error is None:
                error = _tail(err_path, err_offset) or f"train.py exited with {process.returncode}"
            outcome.error = error
        _write_run_record(spec, outcome)
        outcomes.append(outcome)
    return outcomes


def _stopping(should_stop: Callable[[], bool]) -> bool:
    try:
        return bool(should_stop())
    except Exception:  # an unreachable Dask scheduler: finishing the run loses nothing
        return False


def _wait(process: subprocess.Popen, should_stop: Callable[[], bool]) -> bool:
    """Wait for the process; True when it was stopped on request."""
    while True:
        try:
            process.wait(timeout=0.5)
            return False
        except subprocess.TimeoutExpired:
            pass
        if _stopping(should_stop):
            process.terminate()
            try:
                process.wait(timeout=STOP_GRACE_SECONDS)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            return True


def _tail(path: Path, offset: int) -> str:
    with open(path, errors="replace") as handle:
        handle.seek(offset)
        lines = [line.rstrip() for line in handle.read().splitlines() if line.strip()]
    return "\n".join(lines[-ERROR_TAIL_LINES:])


def _write_run_record(spec: RunSpec, outcome: RunOutcome) -> None:
    run_dir = Path(spec.run_dir)
    if not run_dir.is_dir():
        return
    record = {**spec.record, "status": outcome.status, "updated": _now()}
    atomic_write_text(RunFolder(run_dir).sweep_record, json.dumps(record, indent=2) + "\n")


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")
