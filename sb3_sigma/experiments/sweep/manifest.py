"""The manifest ``OUT/sweep.json``: the record of a sweep, one entry per run.

What the disk says is the truth (:func:`~.plan.run_state`), the manifest is the record: the
experiment, the budget and every run's status, command and error, written by the process that
drives the sweep.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ...errors import SweepError
from ...learning.config import value_text
from ...learning.runs import atomic_write_text
from ..experiment import Experiment
from .batch import RunOutcome, _now
from .plan import NOT_THESIS_NOTE, SweepPlan, run_state

MANIFEST = "sweep.json"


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
            "hours_per_process": plan.hours_per_process,
            "process_hours": {
                name: {"seeds": seeds, "hours": round(hours, 3)}
                for name, (seeds, hours) in plan.process_hours.items()
            },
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
