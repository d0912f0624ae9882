"""Where a sweep's processes execute: local cores or a Dask distributed cluster, behind one
interface that :func:`~.run.run_sweep` polls.

An :class:`Executor` takes every :class:`~.plan.BatchSpec` at once (:meth:`Executor.submit`),
each executed by :func:`~.batch.execute_batch`; the sweep then polls it, every
:attr:`Executor.poll_seconds`, for the batches that began (:meth:`Executor.started`) and those
that ended with their outcomes (:meth:`Executor.finished`), and on Ctrl-C or SIGTERM asks it to
end the running ones (:meth:`Executor.stop`). :class:`LocalExecutor` runs up to ``jobs``
processes at once on this machine (a thread per job waiting on its subprocess);
:class:`DaskExecutor` submits one task per process to a Dask cluster (``--engine dask
--scheduler ADDRESS``, or a local cluster started for the sweep).
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from ...errors import SweepError
from .batch import STOP_GRACE_SECONDS, RunOutcome, execute_batch
from .plan import BatchSpec

ENGINES = ("local", "dask")
#: How long to try to reach a Dask scheduler before giving up.
DASK_CONNECT_TIMEOUT = "20s"


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


class Executor(ABC):
    """Executes the batches of a sweep, each as :func:`~.batch.execute_batch`, and tells the
    sweep how they stand; a context manager around the resources it holds (threads, a Dask
    client). Its futures (``concurrent.futures`` or ``distributed``) are kept by batch."""

    #: Seconds between two polls of the sweep.
    poll_seconds: float

    def __init__(self) -> None:
        self._futures: dict[Any, BatchSpec] = {}
        self._waiting: set[Any] = set()
        self._ended: set[str] = set()

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        return None

    @abstractmethod
    def slots(self) -> int:
        """How many processes execute at once."""

    @abstractmethod
    def _submit(self, batch: BatchSpec) -> Any:
        """Start executing ``batch``; its future."""

    @abstractmethod
    def _outcomes(self, future: Any, batch: BatchSpec) -> list[RunOutcome]:
        """The outcomes of a finished future, one per run of ``batch.runs``."""

    @abstractmethod
    def _began(self) -> list[tuple[BatchSpec, float]]:
        """The batches seen to begin executing since the last call, each once, and when."""

    @abstractmethod
    def stop(self) -> list[tuple[BatchSpec, list[RunOutcome] | None]]:
        """Stop the running batches and wait for them to end (a few seconds).

        :return: every batch :meth:`finished` has not returned, with its outcomes (``None``:
            it did not end in time).
        """

    def submit(self, batches: Sequence[BatchSpec]) -> None:
        """Queue every batch."""
        for batch in batches:
            future = self._submit(batch)
            self._futures[future] = batch
            self._waiting.add(future)

    def started(self) -> list[tuple[BatchSpec, float]]:
        """The batches that began executing since the last call, and when: each once, and never
        one that :meth:`finished` has returned (it may have begun and ended between two polls).
        """
        return [(batch, when) for batch, when in self._began() if batch.name not in self._ended]

    def finished(self) -> list[tuple[BatchSpec, list[RunOutcome]]]:
        """The batches that ended since the last call, with their outcomes.

        :raises Exception: a local batch that raised (a Dask task's error is a failed outcome).
        """
        ended = []
        for future in [f for f in self._waiting if f.done()]:
            self._waiting.discard(future)
            batch = self._futures[future]
            self._ended.add(batch.name)
            ended.append((batch, self._outcomes(future, batch)))
        return ended


class LocalExecutor(Executor):
    """Up to ``jobs`` ``train.py`` processes at once on this machine, a thread waiting on each.

    :param jobs: processes at once.
    """

    poll_seconds = 0.25

    def __init__(self, jobs: int) -> None:
        super().__init__()
        self.jobs = jobs
        self._stop = threading.Event()
        self._started: queue.SimpleQueue[tuple[BatchSpec, float]] = queue.SimpleQueue()
        self._pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sweep-run")

    def __exit__(self, *exc_info: object) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def slots(self) -> int:
        return self.jobs

    def _job(self, batch: BatchSpec) -> list[RunOutcome]:
        if self._stop.is_set():
            return [RunOutcome(spec.name, "interrupted") for spec in batch.runs]
        self._started.put((batch, time.time()))
        return execute_batch(batch, self._stop.is_set)

    def _submit(self, batch: BatchSpec) -> Any:
        return self._pool.submit(self._job, batch)

    def _outcomes(self, future: Any, batch: BatchSpec) -> list[RunOutcome]:
        return future.result()

    def _began(self) -> list[tuple[BatchSpec, float]]:
        began = []
        while not self._started.empty():
            began.append(self._started.get())
        return began

    def stop(self) -> list[tuple[BatchSpec, list[RunOutcome] | None]]:
        self._stop.set()
        return [(self._futures[f], f.result()) for f in self._waiting]


def _dask_task(batch: BatchSpec, stop_event: str) -> list[RunOutcome]:
    """What a Dask worker runs: :func:`~.batch.execute_batch` with a cluster-wide stop flag."""
    import distributed

    event = distributed.Event(stop_event)
    return execute_batch(batch, event.is_set)


class DaskExecutor(Executor):
    """A Dask task per ``train.py`` process, on a running cluster or on a local one started for
    the sweep; a cluster-wide ``distributed.Event`` asks the tasks to stop.

    :param jobs: without ``scheduler`` or ``client``, the workers of the local cluster.
    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``).
    :param client: an existing ``distributed.Client`` (e.g. on a dask-jobqueue cluster).
    :raises SweepError: no ``distributed`` package, or an unreachable scheduler (on entering).
    """

    poll_seconds = 0.5

    def __init__(self, jobs: int, scheduler: str | None = None, client: Any = None) -> None:
        super().__init__()
        self.jobs, self.scheduler, self.client = jobs, scheduler, client
        self._stack = contextlib.ExitStack()
        self._keys: dict[str, BatchSpec] = {}
        self._token = f"sb3-sigma-stop-{os.getpid()}-{time.time_ns()}"
        self._reported: set[str] = set()

    def __enter__(self) -> DaskExecutor:
        try:
            import distributed
        except ImportError:
            raise SweepError(
                "--engine dask needs the distributed package: pip install 'dask[distributed]'"
            ) from None
        with contextlib.ExitStack() as stack:
            if self.client is None and self.scheduler is None:
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=self.jobs, threads_per_worker=1, processes=True,
                        dashboard_address=None,
                    )
                )  # fmt: skip
                self.client = stack.enter_context(distributed.Client(cluster))
            elif self.client is None:
                try:
                    self.client = stack.enter_context(
                        distributed.Client(self.scheduler, timeout=DASK_CONNECT_TIMEOUT)
                    )
                except OSError as error:
                    raise SweepError(
                        f"cannot reach the Dask scheduler at {self.scheduler} ({error})"
                    ) from None
            self._event = distributed.Event(self._token, client=self.client)
            self._stack = stack.pop_all()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stack.close()

    def slots(self) -> int:
        return sum(self.client.nthreads().values()) or 1

    def _submit(self, batch: BatchSpec) -> Any:
        key = f"{batch.name}-{self._token}"
        self._keys[key] = batch
        return self.client.submit(_dask_task, batch, self._token, key=key, pure=False, retries=0)

    def _outcomes(self, future: Any, batch: BatchSpec) -> list[RunOutcome]:
        try:
            return future.result()
        except Exception as error:  # the task itself broke (a worker lost, a pickling error)
            message = f"dask task {batch.name} failed: {error!r}"
            return [
                RunOutcome(spec.name, "failed", error=message, process=batch.name)
                for spec in batch.runs
            ]

    def _began(self) -> list[tuple[BatchSpec, float]]:
        """The batches the scheduler has handed to a worker."""
        try:
            processing = self.client.processing()
        except Exception:
            return []
        busy = {key for tasks in processing.values() for key in tasks if key in self._keys}
        now = time.time()
        began = [(self._keys[key], now) for key in busy - self._reported]
        self._reported |= busy
        return began

    def stop(self) -> list[tuple[BatchSpec, list[RunOutcome] | None]]:
        import distributed

        self._event.set()
        pending = [f for f in self._futures if not f.done()]
        with contextlib.suppress(Exception):
            distributed.wait(pending, timeout=STOP_GRACE_SECONDS + 5)
        ended = [
            (self._futures[f], self._outcomes(f, self._futures[f]) if f.done() else None)
            for f in self._waiting
        ]
        self.client.cancel(pending)
        return ended
