"""Sweeps: every (configuration x seed) of an experiment file, in batches of seeds per process.

The experiment file (``experiments/*.toml``: configurations, seeds, settings, budgets) is read
and checked by :mod:`sb3_sigma.experiments.experiment`. This module plans a sweep
(:func:`plan_sweep`), groups its runs into processes (:func:`plan_batches`), executes them
(:func:`run_sweep`), records every run in the manifest and shows the progress; it is the
``sb3-sigma sweep`` command.

Every process is ``python -m sb3_sigma.train ... --log-dir OUT --torch-threads 1
--no-progress`` in a subprocess (``python train.py`` with the same flags): a batch of up to
``--seeds-per-process`` seeds of one configuration (``--seeds 0-49 --name <configuration>``,
each seed into its run folder ``<configuration>-s<seed>``, the batch's checkpoint in
``<configuration>-seeds0-49``), or one run alone (``--seed S --name <configuration>-s<S>``;
forced configurations with Adam always run alone, ``RunConfig.trains_alone``). So a sweep's
process is exactly one a researcher could start by hand, and sweeps work from any install of
the package. What the disk says is the truth, the manifest ``OUT/sweep.json`` is the record
(one entry per run):

- ``results.json`` in the run folder: finished, skipped on a restart;
- a checkpoint (``checkpoint.pt`` of a lone run, or of the batch folder its ``batch.json``
  names) but no results: continued with ``train.py --resume``, a batch as it is (whatever
  ``--seeds-per-process`` is now);
- a folder with neither (killed before its first checkpoint): removed, with its batch folder,
  and started again in a new batch of the seeds not finished.

Each run has an exclusive ``flock`` on ``OUT/locks/<name>.lock``; a process holds the locks of
all its runs while it executes, and passes them on to its ``train.py``, so a run is never
executed twice at once, even by an orphaned process of a sweep that was killed. Processes
execute on local cores (a thread per job waiting on its subprocess) or as tasks of a Dask
distributed cluster (``--engine dask --scheduler ADDRESS``), one task per process.
"""

from __future__ import annotations

import argparse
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
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ..console import duration_text, positive_int, signal_handlers
from ..errors import ConfigError, RunError, SweepError
from ..learning.config import (
    DEFAULTS,
    MAX_SEEDS,
    RunConfig,
    is_thesis_budget,
    seeds_label,
    to_arguments,
    value_text,
)
from ..learning.runs import RunFolder, atomic_write_text

# load_experiment is re-exported: ``from sb3_sigma.experiments.sweep import load_experiment,
# plan_sweep, run_sweep`` (README) works.
from .experiment import (
    Experiment,
    budget_text,
    budget_words,
    load_experiment,
    parse_assignments,
    resolve_settings,
    run_config,
)

MANIFEST = "sweep.json"
ENGINES = ("local", "dask")
#: How each run is started: the package's own entry point, so that any install can sweep.
TRAIN_COMMAND = (sys.executable, "-m", "sb3_sigma.train")
NOT_THESIS_NOTE = "NOT the thesis budget (SPEC section 3): numbers are not comparable one to one"
ERROR_TAIL_LINES = 15
#: How long to try to reach a Dask scheduler before giving up.
DASK_CONNECT_TIMEOUT = "20s"
#: Return codes of a train.py ended by Ctrl-C or SIGTERM: the run was stopped, it did not fail.
STOP_SIGNALS = (-signal.SIGINT, -signal.SIGTERM)
#: How long a stopped run gets to end after SIGTERM before it is killed.
STOP_GRACE_SECONDS = 10.0
#: Seeds of a configuration trained in one process by default: a thesis table row (50 seeds)
#: in one process, where training costs about as much per iteration as one seed alone.
DEFAULT_SEEDS_PER_PROCESS = 50
#: A run's evaluation curve in an export (where it has no TensorBoard events).
CURVE_FILE = "eval.csv.gz"


# --- the plan ---------------------------------------------------------------------------------


def default_checkpoint_interval(config: RunConfig) -> int:
    """Ten checkpoints per run: a stopped sweep loses at most a tenth of a run's work."""
    return max(1, config.iterations // 10)


@dataclass(frozen=True)
class RunSpec:
    """Everything one run of a sweep needs, picklable for a Dask worker.

    :param arguments: the ``train.py`` flags of a fresh start of the run alone (a batch starts
        with :attr:`SweepPlan.batch_arguments` and ``--resume`` replaces both).
    :param run_dir: absolute run folder ``OUT/<name>``.
    :param out_dir: absolute sweep folder (holds ``locks/`` and ``logs/``).
    :param record: written to ``<run_dir>/sweep_run.json`` when the run ends.
    """

    name: str
    configuration: str
    seed: int
    arguments: tuple[str, ...]
    run_dir: str
    out_dir: str
    record: dict = field(default_factory=dict, hash=False, compare=False)

    @property
    def lock_path(self) -> Path:
        return lock_path(self.out_dir, self.name)


def lock_path(out_dir: str | Path, name: str) -> Path:
    """The lock of run ``name`` of the sweep in ``out_dir``."""
    return Path(out_dir) / "locks" / f"{name}.lock"


@dataclass(frozen=True)
class SweepPlan:
    """The runs of one sweep and what the manifest says about them.

    :param seeds_per_process: the most seeds of a configuration one ``train.py`` trains
        (forced configurations with Adam: always one).
    :param batch_arguments: per configuration, the ``train.py`` flags of a batch of its seeds
        but ``--seeds`` (``--name <configuration>``, so that the seeds' run folders are the
        runs' ``<configuration>-s<seed>``).
    """

    experiment: Experiment
    budget: str
    thesis_budget: bool
    out_dir: Path
    runs: tuple[RunSpec, ...]
    configs: dict[str, RunConfig]
    overrides: dict[str, Any] = field(default_factory=dict)
    seeds_per_process: int = DEFAULT_SEEDS_PER_PROCESS
    batch_arguments: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def budget_words(self) -> str:
        """The budget in words that cannot be misread, as the report says it (``thesis
        settings, 500,000 of the thesis's 1,000,000 iterations``)."""
        return budget_words(self.budget, list(self.configs.values()), presets=self.presets)

    @property
    def label(self) -> str:
        """The progress line's name: the experiment and its budget
        (``table8.1 [thesis settings, 500,000 of the thesis's 1,000,000 iterations]``)."""
        return f"{self.experiment.name} [{self.budget_words}]"

    @property
    def presets(self) -> list[str | None]:
        """The preset each run's configuration starts from (``None``: none)."""
        preset = {c.name: c.preset for c in self.experiment.configurations}
        return [preset[spec.configuration] for spec in self.runs]

    def process_size(self, configuration: str) -> int:
        """The most seeds of ``configuration`` one process trains (one for a forced start that
        trains alone, ``RunConfig.trains_alone``; with ``--restarts M`` at most
        ``MAX_SEEDS // M``, the trainings one process may hold)."""
        spec = next(s for s in self.runs if s.configuration == configuration)
        config = self.configs[spec.name]
        if config.trains_alone:
            return 1
        return min(self.seeds_per_process, MAX_SEEDS // config.restarts)


def plan_sweep(
    experiment: Experiment,
    out_dir: str | Path,
    budget: str = "thesis",
    seeds: int | None = None,
    overrides: dict[str, Any] | None = None,
    only: Sequence[str] | None = None,
    seeds_per_process: int | None = None,
) -> SweepPlan:
    """Expand (configuration x seed) into run specs, every one checked as ``train.py`` would.

    :param seeds: run this many seeds (from the file's first seed) instead of the file's.
    :param only: configuration names to keep (default: all).
    :param seeds_per_process: the most seeds of a configuration trained in one process
        (default :data:`DEFAULT_SEEDS_PER_PROCESS`; forced configurations with Adam always one).
    :raises ConfigError: a bad budget, configuration name or setting.
    """
    if seeds_per_process is None:
        seeds_per_process = DEFAULT_SEEDS_PER_PROCESS
    if not 1 <= seeds_per_process <= MAX_SEEDS:
        raise ConfigError(
            f"--seeds-per-process must be from 1 to {MAX_SEEDS}, got {seeds_per_process}"
        )
    out_dir = Path(out_dir).expanduser().resolve()
    if seeds is not None:
        start = experiment.seeds[0]
        seed_list: tuple[int, ...] = tuple(range(start, start + seeds))
    else:
        seed_list = experiment.seeds
    configurations = experiment.configurations
    if only:
        known = {c.name for c in configurations}
        missing = [name for name in only if name not in known]
        if missing:
            raise ConfigError(
                f"no configuration {', '.join(missing)} in {experiment.path}; it has "
                f"{', '.join(sorted(known))}"
            )
        configurations = tuple(c for c in configurations if c.name in only)
    runs, configs, thesis_flags, batch_arguments = [], {}, [], {}
    for configuration in configurations:
        settings = resolve_settings(experiment, configuration, budget, overrides)
        where = f"{experiment.path} configuration {configuration.name} (budget {budget})"
        config = run_config(settings, where)
        if "checkpoint_interval" not in settings:
            settings["checkpoint_interval"] = default_checkpoint_interval(config)
        thesis = budget == "thesis" and is_thesis_budget(config)
        thesis_flags.append(thesis)
        shared = {"log_dir": str(out_dir), "torch_threads": 1, "progress": False}
        batch_arguments[configuration.name] = tuple(
            to_arguments({**settings, **shared, "name": configuration.name})
        )
        for seed in seed_list:
            name = f"{configuration.name}-s{seed}"
            managed = {**shared, "seed": seed, "name": name}
            arguments = to_arguments({**settings, **managed})
            configs[name] = run_config({**settings, **managed}, where)
            record = {
                "experiment": experiment.name,
                "configuration": configuration.name,
                "group": configuration.group,
                "seed": seed,
                "budget": budget,
                "thesis_budget": thesis,
                "note": budget_text(budget, thesis, [configuration.preset])
                + ("" if thesis else f" ({NOT_THESIS_NOTE})"),
            }
            runs.append(
                RunSpec(name, configuration.name, seed, tuple(arguments), str(out_dir / name),
                        str(out_dir), record)
            )  # fmt: skip
    return SweepPlan(
        experiment, budget, all(thesis_flags), out_dir, tuple(runs), configs,
        dict(overrides or {}), seeds_per_process, batch_arguments,
    )  # fmt: skip


# --- the processes -----------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchSpec:
    """One ``train.py`` process of a sweep: one run alone, or a batch of seeds of a
    configuration; picklable for a Dask worker.

    :param name: the folder it trains in (``OUT/<name>``): the run folder of a run alone, the
        batch folder ``<configuration>-seeds<label>`` of a batch; its logs are
        ``OUT/logs/<name>.out`` and ``.err``.
    :param runs: the runs of the plan it executes, by seed.
    :param arguments: the flags of a fresh batch but ``--seeds`` (a run alone starts with its own
        :attr:`RunSpec.arguments`).
    :param resume: continue ``OUT/<name>`` from its checkpoint instead of starting afresh.
    :param locks: the runs whose locks it holds besides its own (every run of a resumed batch
        folder, also those the plan no longer has).
    """

    name: str
    configuration: str
    runs: tuple[RunSpec, ...]
    arguments: tuple[str, ...]
    out_dir: str
    resume: bool = False
    locks: tuple[str, ...] = ()

    @property
    def folder(self) -> Path:
        return Path(self.out_dir) / self.name

    @property
    def log_stem(self) -> Path:
        return Path(self.out_dir) / "logs" / self.name

    @property
    def lock_names(self) -> list[str]:
        return sorted({*self.locks, *(spec.name for spec in self.runs)})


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
    :param process: the :attr:`BatchSpec.name` of the process that ran it (its logs).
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


def batch_folder(run_dir: Path) -> RunFolder | None:
    """The batch folder that trained the run in ``run_dir`` (its ``batch.json``), or ``None``
    for a run trained alone."""
    try:
        record = RunFolder(run_dir).read_batch_record()
    except (RunError, OSError):
        return None
    if not isinstance(record, dict) or "batch" not in record:
        return None
    return RunFolder(run_dir.parent / str(record["batch"]))


def resume_folder(run_dir: Path) -> RunFolder | None:
    """The folder whose checkpoint continues the run: the run folder of a run alone, the batch
    folder of a run of a batch; ``None`` when there is no checkpoint to continue from."""
    folder = RunFolder(run_dir)
    if folder.checkpoint.is_file():
        return folder
    batch = batch_folder(run_dir)
    return batch if batch is not None and batch.checkpoint.is_file() else None


def run_state(run_dir: Path) -> str:
    """``finished``, ``resumable`` (a checkpoint of the run or its batch, no results),
    ``partial`` or ``absent``.

    A run that diverged has ended too: its ``results.json`` says so.
    """
    if RunFolder(run_dir).results.is_file():
        return "finished"
    if resume_folder(run_dir) is not None:
        return "resumable"
    return "partial" if run_dir.exists() else "absent"


def _batch_name(configuration: str, seeds: Sequence[int]) -> str:
    """The batch folder ``train.py --seeds SEEDS --name CONFIGURATION`` writes."""
    return RunConfig(name=configuration).batch_name(seeds)


def _split(specs: Sequence[RunSpec], size: int) -> list[tuple[RunSpec, ...]]:
    """``specs`` in the fewest consecutive groups of at most ``size``, as even as can be (60
    seeds by 50: two of 30, which end together)."""
    count = -(-len(specs) // size)
    base, extra = divmod(len(specs), count) if count else (0, 0)
    groups, start = [], 0
    for index in range(count):
        end = start + base + (index < extra)
        groups.append(tuple(specs[start:end]))
        start = end
    return groups


def plan_batches(plan: SweepPlan, runs: Sequence[RunSpec] | None = None) -> list[BatchSpec]:
    """Group the runs not finished yet into ``train.py`` processes, from what is on disk.

    Per configuration: a batch folder with a checkpoint is resumed as it is, with its runs
    (whatever :attr:`SweepPlan.seeds_per_process` is now), a run alone with a checkpoint is
    resumed alone, and the other seeds are split into batches of at most
    :meth:`SweepPlan.process_size`. Nothing is written.

    :param runs: the runs to group (default: all the plan's); finished ones are left out.
    """
    by_configuration: dict[str, list[RunSpec]] = {}
    for spec in plan.runs if runs is None else runs:
        by_configuration.setdefault(spec.configuration, []).append(spec)
    out = str(plan.out_dir)
    batches = []
    for configuration, specs in by_configuration.items():
        fresh: list[RunSpec] = []
        resumed: dict[Path, list[RunSpec]] = {}
        for spec in specs:
            run_dir = Path(spec.run_dir)
            if RunFolder(run_dir).results.is_file():
                continue
            home = resume_folder(run_dir)
            if home is None:
                fresh.append(spec)
            else:
                resumed.setdefault(home.path, []).append(spec)
        for home, members in resumed.items():
            try:
                record = RunFolder(home).read_batch_record() or {}
            except RunError:
                record = {}
            locks = tuple(str(name) for name in record.get("runs", ()))
            batches.append(
                BatchSpec(home.name, configuration, tuple(members), (), out, True, locks)
            )
        for group in _split(sorted(fresh, key=lambda s: s.seed), plan.process_size(configuration)):
            if len(group) == 1:
                batches.append(BatchSpec(group[0].name, configuration, group, group[0].arguments,
                                         out))  # fmt: skip
            else:
                name = _batch_name(configuration, [spec.seed for spec in group])
                arguments = plan.batch_arguments[configuration]
                batches.append(BatchSpec(name, configuration, group, arguments, out))
    return batches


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


# --- the manifest -----------------------------------------------------------------------------


class Manifest:
    """``OUT/sweep.json``: the experiment, budget and every run's status, command and error.

    Only the process driving the sweep writes it, atomically, whenever something changes.
    """

    def __init__(self, plan: SweepPlan, engine: str, imported: dict[str, dict] | None = None):
        """
        :param imported: the export's records of the runs copied from it (wall time, process,
            attempts), kept for the runs this manifest has no record of.
        """
        self.path = plan.out_dir / MANIFEST
        previous = self._read_previous()
        self.runs: dict[str, dict] = previous.get("runs", {})
        for name, record in (imported or {}).items():
            self.runs.setdefault(name, dict(record))
        experiment = plan.experiment
        self.header = {
            "experiment": experiment.name,
            "title": experiment.title,
            "description": experiment.description,
            "config_file": experiment.path,
            "config_copy": "experiment.toml",
            "budget": plan.budget,
            "thesis_budget": plan.thesis_budget,
            "budget_note": "thesis budget" if plan.thesis_budget else NOT_THESIS_NOTE,
            "overrides": {key: value_text(key, value) for key, value in plan.overrides.items()},
            "engine": engine,
            "seeds_per_process": plan.seeds_per_process,
            "configurations": _merge_configurations(
                previous.get("configurations", []),
                experiment,
                {r.configuration for r in plan.runs}
                | {r["configuration"] for r in (imported or {}).values() if "configuration" in r},
            ),
            "groups": {
                name: None if thesis is None else asdict(thesis)
                for name, thesis in experiment.groups.items()
            },
            "started": _now(),
        }
        for spec in plan.runs:
            entry = self.runs.setdefault(spec.name, {"attempts": 0})
            entry.update(
                configuration=spec.configuration,
                group=spec.record["group"],
                seed=spec.seed,
                arguments=list(spec.arguments),
                run_dir=spec.name,
            )
            entry["status"] = _disk_status(Path(spec.run_dir), entry.get("status"))
        self.lock = threading.Lock()

    def _read_previous(self) -> dict:
        if not self.path.is_file():
            return {}
        try:
            return json.loads(self.path.read_text())
        except json.JSONDecodeError as error:
            raise SweepError(f"{self.path} is not valid JSON ({error}); move it away") from None

    def set(self, name: str, **values: Any) -> None:
        with self.lock:
            self.runs[name].update(values, updated=_now())

    def record(self, outcome: RunOutcome) -> None:
        entry = {
            "status": outcome.status,
            "returncode": outcome.returncode,
            "error": outcome.error,
        }
        if not outcome.skipped:
            entry["wall_seconds"] = outcome.wall_seconds
            entry["resumed"] = outcome.resumed
            entry["attempts"] = self.runs[outcome.name].get("attempts", 0) + 1
            entry["command"] = outcome.command
            entry["executor"] = outcome.executor
            entry["process"] = outcome.process
        self.set(outcome.name, **entry)

    def counts(self, names: Sequence[str]) -> dict[str, int]:
        counts: dict[str, int] = {}
        for name in names:
            status = self.runs[name]["status"]
            counts[status] = counts.get(status, 0) + 1
        return counts

    def save(self) -> None:
        with self.lock:
            payload = {**self.header, "updated": _now(), "runs": self.runs}
            atomic_write_text(self.path, json.dumps(payload, indent=2) + "\n")


def _disk_status(run_dir: Path, recorded: str | None) -> str:
    state = run_state(run_dir)
    if state == "finished":
        return "finished"
    if recorded == "failed":
        return "failed"
    return "resumable" if state == "resumable" else "pending"


def _merge_configurations(previous: list[dict], experiment: Experiment, used: set[str]) -> list:
    merged = {entry["name"]: entry for entry in previous}
    for c in experiment.configurations:
        if c.name in used:
            merged[c.name] = {
                "name": c.name,
                "group": c.group,
                "description": c.description,
                "thesis": None if c.thesis is None else asdict(c.thesis),
                "preset": c.preset,
            }
    order = [c.name for c in experiment.configurations]
    return sorted(
        merged.values(), key=lambda e: order.index(e["name"]) if e["name"] in order else 0
    )


def check_consistent(plan: SweepPlan) -> None:
    """Refuse to mix runs of other settings into a sweep folder.

    A setting added after a run was made is absent from its ``config.json``; the run used that
    setting's default (every new setting's default keeps the old behaviour), so it is compared
    as the default.

    :raises SweepError: an existing run folder whose ``config.json`` differs from the plan.
    """
    for spec in plan.runs:
        changed = changed_settings(plan, spec, Path(spec.run_dir))
        if changed:
            raise SweepError(
                f"{spec.run_dir} was made with other settings ({'; '.join(changed[:3])}); "
                "use another --out for other settings or budgets"
            )


def changed_settings(plan: SweepPlan, spec: RunSpec, run_dir: Path) -> list[str]:
    """How the ``config.json`` in ``run_dir`` differs from the plan's run ``spec``, as
    ``"key old -> new"`` (empty when it matches, or when there is no readable one), in the
    settings that can change its numbers (how often it was checkpointed cannot)."""
    path = RunFolder(run_dir).config
    if not path.is_file():
        return []
    try:
        saved = {**DEFAULTS.to_dict(), **json.loads(path.read_text())}
    except json.JSONDecodeError:
        return []  # a run that died while starting; it is started again
    wanted = plan.configs[spec.name].to_dict()
    ignored = {"log_dir", "progress", "name", "checkpoint_interval"}  # they change no number
    return [
        f"{key} {saved.get(key)!r} -> {wanted[key]!r}"
        for key in wanted
        if key not in ignored and saved.get(key) != wanted[key]
    ]


def export_records(export: Path) -> dict[str, dict]:
    """The run records of an export's manifest, by run name.

    :raises SweepError: it has no readable manifest.
    """
    try:
        return json.loads((export / MANIFEST).read_text()).get("runs", {})
    except (OSError, json.JSONDecodeError, AttributeError):
        raise SweepError(
            f"--from-export {export} has no readable {MANIFEST}; give a folder written by "
            "sb3-sigma report --export"
        ) from None


def exported_seeds(export_dir: str | Path, experiment: Experiment) -> int:
    """How many seeds, from the experiment's first, cover every run of an export's manifest (0
    for none, or a manifest that cannot be read: :func:`import_finished` says why)."""
    try:
        records = export_records(Path(export_dir))
        last = max((int(record["seed"]) for record in records.values()), default=None)
    except (SweepError, ValueError, AttributeError, KeyError, TypeError):
        return 0
    return 0 if last is None else max(0, last - experiment.seeds[0] + 1)


def import_finished(plan: SweepPlan, export_dir: str | Path) -> dict[str, dict]:
    """Copy the finished runs of an export (``sb3-sigma report --export``, e.g. the committed
    ``experiments/results/table9.1``) into the sweep folder, so that a sweep continued from a
    fresh clone skips them and its next export keeps them.

    Only the plan's runs that the sweep folder does not have are copied (what the export keeps
    of them: ``results.json``, ``config.json`` and :data:`CURVE_FILE`); nothing is written
    unless every finished run of the export was made with the plan's settings.

    :return: the runs copied, each with the export's manifest record of it (wall time,
        process, attempts).
    :raises SweepError: no export there, an exported run of other settings, or a run finished
        in the export that the sweep folder has started too.
    """
    export = Path(export_dir)
    records = export_records(export)
    finished = [s for s in plan.runs if RunFolder(export / s.name).results.is_file()]
    for spec in finished:
        changed = changed_settings(plan, spec, export / spec.name)
        if changed:
            raise SweepError(
                f"{export / spec.name} was made with other settings ({'; '.join(changed[:3])}); "
                "continue it with the budget and --set flags it was made with"
            )
    todo = []
    for spec in finished:
        state = run_state(Path(spec.run_dir))
        if state in ("resumable", "partial"):
            raise SweepError(
                f"{spec.name} is finished in {export} and started in {plan.out_dir} too; remove "
                f"{spec.run_dir} to use the exported run, or sweep without --from-export"
            )
        if state == "absent":
            todo.append(spec)
    for spec in todo:
        source, target = RunFolder(export / spec.name), RunFolder(Path(spec.run_dir))
        target.path.mkdir(parents=True)
        pairs = [(source.results, target.results), (source.config, target.config)]
        for origin, copy in [*pairs, (source.path / CURVE_FILE, target.path / CURVE_FILE)]:
            if origin.is_file():
                shutil.copyfile(origin, copy)
    return {spec.name: records.get(spec.name, {}) for spec in todo}


# --- progress ---------------------------------------------------------------------------------


class Progress:
    """One status line: done / running / failed / pending, elapsed and ETA, and how far the
    running processes are (their ``progress.json``).

    On a terminal the line is redrawn in place; otherwise a line is printed when the counts
    change and at most every ``interval`` seconds.
    """

    def __init__(self, label: str, total: int, parallel: int, stream: TextIO | None = None):
        self.label, self.total, self.parallel = label, total, max(1, parallel)
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.time()
        self.durations: list[float] = []
        self.last_line, self.last_time = "", 0.0
        self._records: dict[Path, tuple[int, dict | None]] = {}

    def eta_seconds(self, pending: int, running: Sequence[Running]) -> float | None:
        """Seconds until every run is done: finished runs' mean duration for the pending ones
        (before any finished, what the running processes' speed projects), and for each
        running run what its process's speed leaves (else the mean less its age)."""
        projected = [run.age + run.left for run in running if run.left is not None]
        if self.durations:
            mean = sum(self.durations) / len(self.durations)
        elif projected:
            mean = sorted(projected)[len(projected) // 2]
        else:
            return None
        remaining = pending * mean + sum(
            max(mean - run.age, 0.0) if run.left is None else run.left for run in running
        )
        return remaining / self.parallel

    def record(self, folder: Path) -> dict | None:
        """A running process's ``progress.json``, read again only when it changed."""
        run = RunFolder(folder)
        try:
            stamp = run.progress.stat().st_mtime_ns
        except OSError:
            return None
        if folder not in self._records or self._records[folder][0] != stamp:
            self._records[folder] = (stamp, run.read_progress())
        return self._records[folder][1]

    def show(
        self, done: int, running: Sequence[Running], failed: int,
        iterations: tuple[int, int] | None = None, force: bool = False,
    ) -> None:  # fmt: skip
        """Print the line.

        :param iterations: iterations reached and in all, over the running processes that
            report them.
        """
        pending = self.total - done - failed - len(running)
        eta = self.eta_seconds(pending, running)
        line = (
            f"{self.label}: {done}/{self.total} done, {len(running)} running, "
            f"{failed} failed, {pending} pending | elapsed "
            f"{duration_text(time.time() - self.start)}"
            f" | ETA {'?' if eta is None else duration_text(eta)}"
        )
        if iterations is not None:
            line += f" | iterations {iterations[0]:,}/{iterations[1]:,}"
        counts = line.split(" | ")[0]
        now = time.time()
        if self.tty:
            self.stream.write("\r\033[K" + line)
            if force:
                self.stream.write("\n")
        elif counts != self.last_line or now - self.last_time > 60:
            self.stream.write(line + "\n")
            self.last_line, self.last_time = counts, now
        self.stream.flush()


@dataclass(frozen=True)
class Running:
    """A running run, as a share of its process (a process of K runs does K runs' work in its
    wall time): its age and, when its process reports its speed, the seconds it has left."""

    age: float
    left: float | None = None


# --- engines ----------------------------------------------------------------------------------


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
    ``plan.seeds_per_process`` seeds (:func:`plan_batches`); record outcomes in the manifest.

    :param engine: ``local`` (subprocesses on this machine) or ``dask`` (a task per process).
    :param jobs: local processes at once (default: the usable cores); for ``dask`` without a
        scheduler, the workers of the local cluster started for the sweep.
    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``).
    :param client: an existing ``distributed.Client`` (e.g. on a dask-jobqueue cluster).
    :param from_export: first copy the finished runs of this export in (:func:`import_finished`).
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
            if engine == "local":
                progress = Progress(label, len(todo), min(jobs, len(batches)), stream)
                _run_local(batches, jobs, manifest, summary, progress)
            else:
                _run_dask(batches, jobs, scheduler, client, manifest, summary, label, stream)
        summary.wall_seconds = time.time() - start
        manifest.save()
        return summary


def check_sweep_size(plan: SweepPlan, jobs: int) -> None:
    """Refuse, before any run starts, a sweep whose processes would not fit in memory side by
    side.

    :param jobs: processes that execute at the same time on this machine, each training up to
        :meth:`SweepPlan.process_size` seeds of its configuration.
    :raises TooLargeError: one line naming the configuration, the estimate and the ways out.
    """
    from ..core.problems import load_problem
    from ..errors import UserError
    from ..learning.footprint import Footprint, check_memory, run_footprint

    first: dict[str, RunSpec] = {}
    counts: dict[str, int] = {}
    for spec in plan.runs:
        first.setdefault(spec.configuration, spec)
        counts[spec.configuration] = counts.get(spec.configuration, 0) + 1
    sizes = {c: min(plan.process_size(c), n) for c, n in counts.items()}
    at_once = min(jobs, sum(-(-counts[c] // sizes[c]) for c in counts))
    for configuration, spec in first.items():
        config = plan.configs[spec.name]
        try:
            problem = load_problem(config.problem, config.discount)
        except UserError:
            continue  # the run fails with this error, recorded in the manifest
        one = run_footprint(problem, config, n_seeds=sizes[configuration])
        together = Footprint({part: size * at_once for part, size in one.parts.items()})
        limit = None if config.max_memory is None else int(config.max_memory * 1e9 * at_once)
        check_memory(
            together, limit,
            f"{at_once * sizes[configuration]} run(s) at once of configuration {configuration}",
            "use fewer --jobs or --seeds-per-process, --set statistic=oh, a smaller horizon or "
            "buffer-size, or raise max-memory",
        )  # fmt: skip


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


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


def _progress_counts(
    manifest: Manifest,
    names: Sequence[str],
    starts: dict[str, tuple[float, int, Path]],
    progress: Progress,
) -> tuple[int, list[Running], int, tuple[int, int] | None]:
    """Runs done, the running ones, runs failed and the iterations reached and in all of the
    running processes that report them, for :meth:`Progress.show`.

    :param starts: per running run, when its process started, how many runs it trains and its
        folder (whose ``progress.json`` tells how far it is).
    """
    counts = manifest.counts(names)
    done = counts.get("finished", 0)
    failed = counts.get("failed", 0) + counts.get("busy", 0)
    now = time.time()
    running, records = [], {}
    for started, size, folder in list(starts.values()):
        if folder not in records:
            records[folder] = progress.record(folder)
        record, left = records[folder], None
        if record is not None and record["iterations_per_second"] > 0:
            left = (record["total"] - record["iteration"]) / record["iterations_per_second"] / size
        running.append(Running((now - started) / size, left))
    reported = [record for record in records.values() if record is not None]
    iterations = (
        (sum(r["iteration"] for r in reported), sum(r["total"] for r in reported))
        if reported else None
    )  # fmt: skip
    return done, running, failed, iterations


def _mark_running(batch: BatchSpec, starts: dict[str, tuple[float, int, Path]], manifest) -> None:
    started = time.time()
    for spec in batch.runs:
        starts[spec.name] = (started, len(batch.runs), batch.folder)
        manifest.set(spec.name, status="running")


def _run_local(
    batches: list[BatchSpec],
    jobs: int,
    manifest: Manifest,
    summary: SweepSummary,
    progress: Progress,
) -> None:
    stop = threading.Event()
    starts: dict[str, tuple[float, int, Path]] = {}
    names = [spec.name for batch in batches for spec in batch.runs]
    for name in names:
        manifest.set(name, status="pending")

    def job(batch: BatchSpec) -> list[RunOutcome]:
        if stop.is_set():
            return [RunOutcome(spec.name, "interrupted") for spec in batch.runs]
        _mark_running(batch, starts, manifest)
        try:
            return execute_batch(batch, stop.is_set)
        finally:
            for spec in batch.runs:
                starts.pop(spec.name, None)

    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sweep-run")
    futures: dict[Future, BatchSpec] = {}
    waiting: set[Future] = set()
    try:
        with _interruptible():
            futures = {pool.submit(job, batch): batch for batch in batches}
            waiting = set(futures)
            while waiting:
                for future in [f for f in waiting if f.done()]:
                    waiting.discard(future)
                    for outcome in future.result():
                        _account(outcome, manifest, summary, progress)
                progress.show(*_progress_counts(manifest, names, starts, progress))
                time.sleep(0.25)
            progress.show(*_progress_counts(manifest, names, starts, progress), force=True)
    except (KeyboardInterrupt, Interrupted):
        summary.interrupted = True
        stop.set()
        progress.stream.write("\nstopping: ending the running runs (rerun to continue)\n")
        with _uninterruptible():
            for future in waiting:  # the ones not accounted for yet
                batch = futures[future]
                for spec, outcome in zip(batch.runs, future.result(), strict=True):
                    _stopped(outcome, spec, manifest)
            manifest.save()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask_task(batch: BatchSpec, stop_event: str) -> list[RunOutcome]:
    """What a Dask worker runs: :func:`execute_batch` with a cluster-wide stop flag."""
    import distributed

    event = distributed.Event(stop_event)
    return execute_batch(batch, event.is_set)


def _run_dask(
    batches: list[BatchSpec],
    jobs: int,
    scheduler: str | None,
    client: Any,
    manifest: Manifest,
    summary: SweepSummary,
    label: str,
    stream: TextIO | None,
) -> None:
    try:
        import distributed
    except ImportError:
        raise SweepError(
            "--engine dask needs the distributed package: pip install 'dask[distributed]'"
        ) from None
    with contextlib.ExitStack() as stack:
        if client is None:
            if scheduler is None:
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=jobs, threads_per_worker=1, processes=True,
                        dashboard_address=None,
                    )
                )  # fmt: skip
                client = stack.enter_context(distributed.Client(cluster))
            else:
                try:
                    client = stack.enter_context(
                        distributed.Client(scheduler, timeout=DASK_CONNECT_TIMEOUT)
                    )
                except OSError as error:
                    raise SweepError(
                        f"cannot reach the Dask scheduler at {scheduler} ({error})"
                    ) from None
        names = [spec.name for batch in batches for spec in batch.runs]
        parallel = min(sum(client.nthreads().values()) or 1, len(batches))
        progress = Progress(label, len(names), parallel, stream)
        token = f"sb3-sigma-stop-{os.getpid()}-{time.time_ns()}"
        stop = distributed.Event(token, client=client)
        futures = {
            client.submit(_dask_task, batch, token, key=f"{batch.name}-{token}", pure=False,
                          retries=0): batch
            for batch in batches
        }  # fmt: skip
        keys = {future.key: batch for future, batch in futures.items()}
        starts: dict[str, tuple[float, int, Path]] = {}
        waiting = set(futures)
        try:
            with _interruptible():
                while waiting:
                    for future in [f for f in waiting if f.done()]:
                        waiting.discard(future)
                        for outcome in _dask_outcomes(future, futures[future]):
                            starts.pop(outcome.name, None)
                            _account(outcome, manifest, summary, progress)
                    _dask_running(client, keys, starts, manifest)
                    progress.show(*_progress_counts(manifest, names, starts, progress))
                    time.sleep(0.5)
                progress.show(*_progress_counts(manifest, names, starts, progress), force=True)
        except (KeyboardInterrupt, Interrupted):
            summary.interrupted = True
            progress.stream.write("\nstopping: ending the running runs (rerun to continue)\n")
            stack.enter_context(_uninterruptible())
            stop.set()
            pending = [f for f in futures if not f.done()]
            with contextlib.suppress(Exception):
                distributed.wait(pending, timeout=STOP_GRACE_SECONDS + 5)
            for future in waiting:  # the ones not accounted for yet
                batch = futures[future]
                if future.done():
                    for spec, outcome in zip(batch.runs, _dask_outcomes(future, batch),
                                             strict=True):  # fmt: skip
                        _stopped(outcome, spec, manifest)
                    continue
                for spec in batch.runs:
                    manifest.set(spec.name, status=_disk_status(Path(spec.run_dir), None))
            client.cancel(pending)
            manifest.save()


def _dask_outcomes(future: Any, batch: BatchSpec) -> list[RunOutcome]:
    try:
        return future.result()
    except Exception as error:  # the task itself broke (a worker lost, a pickling error)
        message = f"dask task {batch.name} failed: {error!r}"
        return [
            RunOutcome(spec.name, "failed", error=message, process=batch.name)
            for spec in batch.runs
        ]


def _dask_running(
    client: Any, keys: dict, starts: dict[str, tuple[float, int, Path]], manifest: Manifest
) -> None:
    """Mark the runs of the processes the scheduler has handed to a worker as running."""
    try:
        processing = client.processing()
    except Exception:
        return
    busy = {key for tasks in processing.values() for key in tasks if key in keys}
    for key in busy:
        batch = keys[key]
        if batch.runs[0].name not in starts:
            _mark_running(batch, starts, manifest)


# --- the command line -------------------------------------------------------------------------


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
            experiment, out, args.budget, seeds, overrides, names, args.seeds_per_process
        )

    plan = planned(only, args.seeds)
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
