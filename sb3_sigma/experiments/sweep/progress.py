"""The progress line of a sweep: done / running / failed / pending, elapsed, ETA and how far
the running processes are.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from ...console import duration_text
from ...learning.runs import RunFolder
from .manifest import Manifest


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
