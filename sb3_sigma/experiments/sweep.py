"""Sweeps: every (configuration x seed) of an experiment file as its own ``train.py`` run.

The experiment file (``experiments/*.toml``: configurations, seeds, settings, budgets) is read
and checked by :mod:`sb3_sigma.experiments.experiment`. This module plans a sweep
(:func:`plan_sweep`), executes its runs (:func:`run_sweep`), records them in the manifest and
shows the progress; it is the ``sb3-sigma sweep`` command.

Every run is ``python -m sb3_sigma.train ... --log-dir OUT --name <configuration>-s<seed>
--torch-threads 1 --no-progress`` in a subprocess (``python train.py`` with the same flags), so a
run of a sweep is exactly a run a researcher could start by hand, and sweeps work from any
install of the package. What the disk says is the truth, the manifest ``OUT/sweep.json`` is the
record:

- ``results.json`` in the run folder: finished, skipped on a restart;
- ``checkpoint.pt`` but no results: continued with ``train.py --resume``;
- a folder with neither (killed before its first checkpoint): removed and started again.

Each run holds an exclusive ``flock`` on ``OUT/locks/<name>.lock`` while it executes, passed on to
the ``train.py`` process, so a run is never executed twice at once, even by an orphaned process of
a sweep that was killed. Runs execute on local cores (a thread per job waiting on its subprocess)
or as tasks of a Dask distributed cluster (``--engine dask --scheduler ADDRESS``).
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

from ..console import positive_int
from ..errors import ConfigError, SweepError
from ..learning.config import RunConfig, is_thesis_budget, to_arguments, value_text
from ..learning.runs import RunFolder, atomic_write_text

# load_experiment is re-exported: ``from sb3_sigma.experiments.sweep import load_experiment,
# plan_sweep, run_sweep`` (README) works.
from .experiment import (
    Experiment,
    budget_text,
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


# --- the plan ---------------------------------------------------------------------------------


def default_checkpoint_interval(config: RunConfig) -> int:
    """Ten checkpoints per run: a stopped sweep loses at most a tenth of a run's work."""
    return max(1, config.iterations // 10)


@dataclass(frozen=True)
class RunSpec:
    """Everything one run of a sweep needs, picklable for a Dask worker.

    :param arguments: the ``train.py`` flags of a fresh start (``--resume`` replaces them).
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
        return Path(self.out_dir) / "locks" / f"{self.name}.lock"

    @property
    def log_stem(self) -> Path:
        return Path(self.out_dir) / "logs" / self.name


@dataclass(frozen=True)
class SweepPlan:
    """The runs of one sweep and what the manifest says about them."""

    experiment: Experiment
    budget: str
    thesis_budget: bool
    out_dir: Path
    runs: tuple[RunSpec, ...]
    configs: dict[str, RunConfig]
    overrides: dict[str, Any] = field(default_factory=dict)


def plan_sweep(
    experiment: Experiment,
    out_dir: str | Path,
    budget: str = "thesis",
    seeds: int | None = None,
    overrides: dict[str, Any] | None = None,
    only: Sequence[str] | None = None,
) -> SweepPlan:
    """Expand (configuration x seed) into run specs, every one checked as ``train.py`` would.

    :param seeds: run this many seeds (from the file's first seed) instead of the file's.
    :param only: configuration names to keep (default: all).
    :raises ConfigError: a bad budget, configuration name or setting.
    """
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
    runs, configs, thesis_flags = [], {}, []
    for configuration in configurations:
        settings = resolve_settings(experiment, configuration, budget, overrides)
        where = f"{experiment.path} configuration {configuration.name} (budget {budget})"
        config = run_config(settings, where)
        if "checkpoint_interval" not in settings:
            settings["checkpoint_interval"] = default_checkpoint_interval(config)
        thesis = budget == "thesis" and is_thesis_budget(config)
        thesis_flags.append(thesis)
        for seed in seed_list:
            name = f"{configuration.name}-s{seed}"
            managed = {
                "seed": seed, "log_dir": str(out_dir), "name": name, "torch_threads": 1,
                "progress": False,
            }  # fmt: skip
            arguments = to_arguments({**settings, **managed})
            configs[name] = run_config({**settings, **managed}, where)
            record = {
                "experiment": experiment.name,
                "configuration": configuration.name,
                "group": configuration.group,
                "seed": seed,
                "budget": budget,
                "thesis_budget": thesis,
                "note": budget_text(budget, thesis) + ("" if thesis else f" ({NOT_THESIS_NOTE})"),
            }
            runs.append(
                RunSpec(name, configuration.name, seed, tuple(arguments), str(out_dir / name),
                        str(out_dir), record)
            )  # fmt: skip
    return SweepPlan(
        experiment, budget, all(thesis_flags), out_dir, tuple(runs), configs, dict(overrides or {})
    )


# --- one run ------------------------------------------------------------------------------------


@dataclass
class RunOutcome:
    """How one execution of a run ended.

    :param status: ``finished``, ``failed``, ``interrupted`` or ``busy`` (another process holds
        the run's lock).
    :param skipped: it had finished before; nothing ran.
    :param resumed: it continued from a checkpoint.
    :param error: the tail of ``train.py``'s stderr (or why it could not start).
    :param executor: ``host:pid`` of the process that supervised it (a Dask worker's, or the
        sweep's own).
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


def run_state(run_dir: Path) -> str:
    """``finished``, ``resumable`` (a checkpoint, no results), ``partial`` or ``absent``.

    A run that diverged has ended too: its ``results.json`` says so.
    """
    folder = RunFolder(run_dir)
    if folder.results.is_file():
        return "finished"
    if folder.checkpoint.is_file():
        return "resumable"
    return "partial" if run_dir.exists() else "absent"


def _never() -> bool:
    return False


def execute_run(spec: RunSpec, should_stop: Callable[[], bool] = _never) -> RunOutcome:
    """Run (or resume, or skip) one run, holding its lock; ``train.py`` in a subprocess.

    :param should_stop: polled about twice a second; when it turns true the subprocess gets
        SIGTERM (then SIGKILL) and the outcome is ``interrupted``.
    """
    run_dir = Path(spec.run_dir)
    spec.lock_path.parent.mkdir(parents=True, exist_ok=True)
    spec.log_stem.parent.mkdir(parents=True, exist_ok=True)
    lock = os.open(spec.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return RunOutcome(
                spec.name, "busy", error=f"{spec.lock_path} is held: the run executes elsewhere"
            )
        state = run_state(run_dir)
        if state == "finished":
            return RunOutcome(spec.name, "finished", skipped=True)
        if should_stop():
            return RunOutcome(spec.name, "interrupted")
        if state == "resumable":
            command = [*TRAIN_COMMAND, "--resume", str(run_dir), "--no-progress"]
        else:
            if state == "partial":  # died before its first checkpoint: nothing to keep
                shutil.rmtree(run_dir)
            command = [*TRAIN_COMMAND, *spec.arguments]
        return _supervise(spec, command, lock, should_stop, resumed=state == "resumable")
    finally:
        os.close(lock)


def _supervise(
    spec: RunSpec, command: list[str], lock: int, should_stop: Callable[[], bool], resumed: bool
) -> RunOutcome:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out_path, err_path = spec.log_stem.with_suffix(".out"), spec.log_stem.with_suffix(".err")
    start = time.time()
    with open(out_path, "a") as out, open(err_path, "a") as err:
        banner = f"=== {_now()} {' '.join(command)}\n"
        out.write(banner)
        err.write(banner)
        out.flush()
        err.flush()
        err_offset = err.tell()
        # The lock travels with train.py: if this process dies, the run stays locked until
        # train.py ends too.
        process = subprocess.Popen(
            command, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env, pass_fds=(lock,)
        )
        stopped = _wait(process, should_stop)
    wall = time.time() - start
    outcome = RunOutcome(
        spec.name, "failed", resumed=resumed, returncode=process.returncode,
        wall_seconds=round(wall, 3), command=command,
        executor=f"{socket.gethostname()}:{os.getpid()}",
    )  # fmt: skip
    if run_state(Path(spec.run_dir)) == "finished":
        outcome.status = "finished"
    elif stopped or process.returncode in STOP_SIGNALS or _stopping(should_stop):
        outcome.status = "interrupted"
    else:
        outcome.error = _tail(err_path, err_offset) or f"train.py exited with {process.returncode}"
    _write_run_record(spec, outcome)
    return outcome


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

    def __init__(self, plan: SweepPlan, engine: str) -> None:
        self.path = plan.out_dir / MANIFEST
        previous = self._read_previous()
        self.runs: dict[str, dict] = previous.get("runs", {})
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
            "configurations": _merge_configurations(
                previous.get("configurations", []), experiment, {r.configuration for r in plan.runs}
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
            }
    order = [c.name for c in experiment.configurations]
    return sorted(
        merged.values(), key=lambda e: order.index(e["name"]) if e["name"] in order else 0
    )


def check_consistent(plan: SweepPlan) -> None:
    """Refuse to mix runs of other settings into a sweep folder.

    :raises SweepError: an existing run folder whose ``config.json`` differs from the plan.
    """
    ignored = {"log_dir", "progress", "name"}
    for spec in plan.runs:
        path = RunFolder(Path(spec.run_dir)).config
        if not path.is_file():
            continue
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue  # a run that died while starting; it is started again
        wanted = plan.configs[spec.name].to_dict()
        changed = [
            f"{key} {saved.get(key)!r} -> {wanted[key]!r}"
            for key in wanted
            if key not in ignored and saved.get(key) != wanted[key]
        ]
        if changed:
            raise SweepError(
                f"{spec.run_dir} was made with other settings ({'; '.join(changed[:3])}); "
                "use another --out for other settings or budgets"
            )


# --- progress ---------------------------------------------------------------------------------


class Progress:
    """One status line: done / running / failed / pending, elapsed and ETA.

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

    def eta_seconds(self, pending: int, running_ages: Sequence[float]) -> float | None:
        if not self.durations:
            return None
        mean = sum(self.durations) / len(self.durations)
        remaining = pending * mean + sum(max(mean - age, 0.0) for age in running_ages)
        return remaining / self.parallel

    def show(self, done: int, running_ages: Sequence[float], failed: int, force: bool = False):
        pending = self.total - done - failed - len(running_ages)
        eta = self.eta_seconds(pending, running_ages)
        line = (
            f"{self.label}: {done}/{self.total} done, {len(running_ages)} running, "
            f"{failed} failed, {pending} pending | elapsed {_duration(time.time() - self.start)}"
            f" | ETA {'?' if eta is None else _duration(eta)}"
        )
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


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


# --- engines ----------------------------------------------------------------------------------


class Interrupted(Exception):
    """Ctrl-C or SIGTERM reached the sweep."""


@contextlib.contextmanager
def _uninterruptible() -> Iterator[None]:
    """Ignore further Ctrl-C and SIGTERM while the stopped runs end (at most a few seconds)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """SIGTERM raises :class:`Interrupted` in the main thread, as Ctrl-C raises
    KeyboardInterrupt."""

    def handler(signum, frame):
        raise Interrupted(signal.Signals(signum).name)

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass
class SweepSummary:
    """What a sweep did: counts by status, and whether it was interrupted."""

    finished: int = 0
    skipped: int = 0
    failed: int = 0
    interrupted: bool = False
    busy: int = 0
    wall_seconds: float = 0.0
    failures: dict[str, str] = field(default_factory=dict)


def run_sweep(
    plan: SweepPlan,
    engine: str = "local",
    jobs: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    stream: TextIO | None = None,
) -> SweepSummary:
    """Execute every run of the plan not finished yet; record outcomes in the manifest.

    :param engine: ``local`` (subprocesses on this machine) or ``dask``.
    :param jobs: local runs at once (default: the usable cores); for ``dask`` without a
        scheduler, the workers of the local cluster started for the sweep.
    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``).
    :param client: an existing ``distributed.Client`` (e.g. on a dask-jobqueue cluster).
    :raises SweepError: the sweep folder is in use or holds runs of other settings.
    """
    if engine not in ENGINES:
        raise ConfigError(f"unknown engine {engine!r}; choose {' or '.join(ENGINES)}")
    jobs = jobs or usable_cores()
    check_sweep_size(plan, min(jobs, len(plan.runs)) if engine == "local" else 1)
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    with _sweep_lock(plan.out_dir):
        check_consistent(plan)
        shutil.copyfile(plan.experiment.path, plan.out_dir / "experiment.toml")
        manifest = Manifest(plan, engine)
        manifest.save()
        todo = [s for s in plan.runs if manifest.runs[s.name]["status"] != "finished"]
        summary = SweepSummary(skipped=len(plan.runs) - len(todo))
        for spec in plan.runs:
            if spec not in todo and not RunFolder(Path(spec.run_dir)).sweep_record.is_file():
                _write_run_record(spec, RunOutcome(spec.name, "finished"))
        label = f"{plan.experiment.name} [{budget_text(plan.budget, plan.thesis_budget)}]"
        start = time.time()
        if todo:
            if engine == "local":
                _run_local(todo, jobs, manifest, summary, Progress(label, len(todo), jobs, stream))
            else:
                _run_dask(todo, jobs, scheduler, client, manifest, summary, label, stream)
        summary.wall_seconds = time.time() - start
        manifest.save()
        return summary


def check_sweep_size(plan: SweepPlan, at_once: int) -> None:
    """Refuse, before any run starts, a sweep whose runs would not fit in memory side by side.

    :param at_once: runs that execute at the same time on this machine.
    :raises TooLargeError: one line naming the configuration, the estimate and the ways out.
    """
    from ..core.problems import load_problem
    from ..errors import UserError
    from ..learning.footprint import Footprint, check_memory, run_footprint

    checked = set()
    for spec in plan.runs:
        if spec.configuration in checked:
            continue
        checked.add(spec.configuration)
        config = plan.configs[spec.name]
        try:
            problem = load_problem(config.problem, config.discount)
        except UserError:
            continue  # the run fails with this error, recorded in the manifest
        one = run_footprint(problem, config)
        together = Footprint({part: size * at_once for part, size in one.parts.items()})
        limit = None if config.max_memory is None else int(config.max_memory * 1e9 * at_once)
        check_memory(
            together, limit, f"{at_once} run(s) at once of configuration {spec.configuration}",
            "use fewer --jobs, --set statistic=oh, a smaller horizon or buffer-size, or raise "
            "max-memory",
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
            progress.durations.append(outcome.wall_seconds)
    elif outcome.status == "failed":
        summary.failed += 1
        lines = (outcome.error or "").splitlines()
        summary.failures[outcome.name] = lines[-1] if lines else "no error output"
    elif outcome.status == "busy":
        summary.busy += 1
    manifest.save()


def _progress_counts(manifest: Manifest, names: Sequence[str], starts: dict[str, float]):
    counts = manifest.counts(names)
    done = counts.get("finished", 0)
    failed = counts.get("failed", 0) + counts.get("busy", 0)
    now = time.time()
    ages = [now - started for name, started in list(starts.items()) if name in names]
    return done, ages, failed


def _run_local(
    todo: list[RunSpec], jobs: int, manifest: Manifest, summary: SweepSummary, progress: Progress
) -> None:
    stop = threading.Event()
    starts: dict[str, float] = {}
    names = [s.name for s in todo]
    for name in names:
        manifest.set(name, status="pending")

    def job(spec: RunSpec) -> RunOutcome:
        if stop.is_set():
            return RunOutcome(spec.name, "interrupted")
        starts[spec.name] = time.time()
        manifest.set(spec.name, status="running")
        try:
            return execute_run(spec, stop.is_set)
        finally:
            starts.pop(spec.name, None)

    pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sweep-run")
    futures: dict[Future, RunSpec] = {}
    waiting: set[Future] = set()
    try:
        with _interruptible():
            futures = {pool.submit(job, spec): spec for spec in todo}
            waiting = set(futures)
            while waiting:
                for future in [f for f in waiting if f.done()]:
                    waiting.discard(future)
                    _account(future.result(), manifest, summary, progress)
                progress.show(*_progress_counts(manifest, names, starts))
                time.sleep(0.25)
            progress.show(*_progress_counts(manifest, names, starts), force=True)
    except (KeyboardInterrupt, Interrupted):
        summary.interrupted = True
        stop.set()
        progress.stream.write("\nstopping: ending the running runs (rerun to continue)\n")
        with _uninterruptible():
            for future in waiting:  # the ones not accounted for yet
                spec, outcome = futures[future], future.result()
                if outcome.status == "interrupted":
                    manifest.set(spec.name, status=_disk_status(Path(spec.run_dir), None))
                else:
                    manifest.record(outcome)
            manifest.save()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask_task(spec: RunSpec, stop_event: str) -> RunOutcome:
    """What a Dask worker runs: :func:`execute_run` with a cluster-wide stop flag."""
    import distributed

    event = distributed.Event(stop_event)
    return execute_run(spec, event.is_set)


def _run_dask(
    todo: list[RunSpec],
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
        parallel = sum(client.nthreads().values()) or 1
        progress = Progress(label, len(todo), parallel, stream)
        token = f"sb3-sigma-stop-{os.getpid()}-{time.time_ns()}"
        stop = distributed.Event(token, client=client)
        futures = {
            client.submit(_dask_task, spec, token, key=f"{spec.name}-{token}", pure=False,
                          retries=0): spec
            for spec in todo
        }  # fmt: skip
        keys = {future.key: spec.name for future, spec in futures.items()}
        names = [s.name for s in todo]
        starts: dict[str, float] = {}
        waiting = set(futures)
        try:
            with _interruptible():
                while waiting:
                    for future in [f for f in waiting if f.done()]:
                        waiting.discard(future)
                        starts.pop(futures[future].name, None)
                        _account(_dask_outcome(future, futures[future]), manifest, summary,
                                 progress)  # fmt: skip
                    _dask_running(client, keys, starts, manifest)
                    progress.show(*_progress_counts(manifest, names, starts))
                    time.sleep(0.5)
                progress.show(*_progress_counts(manifest, names, starts), force=True)
        except (KeyboardInterrupt, Interrupted):
            summary.interrupted = True
            progress.stream.write("\nstopping: ending the running runs (rerun to continue)\n")
            stack.enter_context(_uninterruptible())
            stop.set()
            pending = [f for f in futures if not f.done()]
            with contextlib.suppress(Exception):
                distributed.wait(pending, timeout=STOP_GRACE_SECONDS + 5)
            for future in waiting:  # the ones not accounted for yet
                spec = futures[future]
                if future.done():
                    outcome = _dask_outcome(future, spec)
                    if outcome.status != "interrupted":
                        manifest.record(outcome)
                        continue
                manifest.set(spec.name, status=_disk_status(Path(spec.run_dir), None))
            client.cancel(pending)
            manifest.save()


def _dask_outcome(future: Any, spec: RunSpec) -> RunOutcome:
    try:
        return future.result()
    except Exception as error:  # the task itself broke (a worker lost, a pickling error)
        return RunOutcome(spec.name, "failed", error=f"dask task failed: {error!r}")


def _dask_running(client: Any, keys: dict, starts: dict[str, float], manifest: Manifest) -> None:
    """Mark the runs the scheduler has handed to a worker as running."""
    try:
        processing = client.processing()
    except Exception:
        return
    busy = {keys[key] for tasks in processing.values() for key in tasks if key in keys}
    for name in busy:
        if name not in starts:
            starts[name] = time.time()
            manifest.set(name, status="running")


# --- the command line -------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma sweep`` flags."""
    add = parser.add_argument
    add("config", metavar="CONFIG", help="an experiment file, experiments/*.toml")
    add("--seeds", type=positive_int, default=None, metavar="N",
        help="seeds per configuration (default: the file's; the thesis ran 50)")  # fmt: skip
    add("--jobs", "-j", type=positive_int, default=None, metavar="J",
        help="runs at once (default: the usable cores)")  # fmt: skip
    add("--out", default=None, metavar="DIR",
        help="sweep folder (default: sweeps/<experiment>-<budget>)")  # fmt: skip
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
    plan = plan_sweep(
        experiment, out, args.budget, args.seeds, parse_assignments(args.assignments), only
    )
    summary = run_sweep(plan, args.engine, args.jobs, args.scheduler)
    budget = budget_text(plan.budget, plan.thesis_budget)
    print(
        f"{experiment.name} ({budget}): {summary.finished} finished now, {summary.skipped} "
        f"already finished, {summary.failed} failed, of {len(plan.runs)} runs in "
        f"{_duration(summary.wall_seconds)}; manifest {plan.out_dir / MANIFEST}"
    )
    for name, error in summary.failures.items():
        print(f"  failed {name}: {error} (see {plan.out_dir / 'logs' / name}.err)")
    if summary.busy:
        print(f"  {summary.busy} run(s) are executing in another process; rerun later")
    if summary.interrupted:
        print("stopped; run the same command again to continue where it stopped")
        return 130
    if summary.failed or summary.busy:
        return 1
    print(f"report: sb3-sigma report {plan.out_dir}")
    return 0
