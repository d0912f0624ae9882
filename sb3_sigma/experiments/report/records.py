"""A sweep folder as found on disk: its manifest and, per run, ``results.json``, ``config.json``
and evaluation curves."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ...errors import ConfigError, ReportError
from ...learning.config import RunConfig
from ...learning.runs import RunFolder
from ..sweep import MANIFEST
from .curves import Curves, read_curves
from .statistics import first_optimal_iteration, optimal_flags


@dataclass
class RunRecord:
    """One run of the sweep as found on disk."""

    name: str
    configuration: str
    group: str | None
    seed: int
    run_dir: Path
    status: str
    results: dict | None = None
    config: dict | None = None
    error: str | None = None

    @property
    def finished(self) -> bool:
        """It ended with a final evaluation (not unfinished, failed or diverged)."""
        return self.results is not None and self.results.get("status", "finished") == "finished"

    def __post_init__(self) -> None:
        if self.results is not None and self.results.get("status") == "diverged":
            self.status, self.error = "diverged", self.results.get("error")

    @cached_property
    def curves(self) -> Curves:
        """The run's evaluation curves (:func:`read_curves`), read once."""
        return read_curves(self.run_dir)

    @cached_property
    def run_config(self) -> RunConfig | None:
        """Its ``config.json`` as a :class:`RunConfig`; ``None`` when missing or not readable."""
        try:
            return None if self.config is None else RunConfig.from_dict(self.config)
        except (ConfigError, TypeError):
            return None

    @property
    def optimum(self) -> float | None:
        """The optimal value of its ``results.json``; ``None`` when unknown."""
        optimum = (self.results or {}).get("optimum")
        return None if optimum is None else float(optimum)

    def optimal_flags(self) -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`~.statistics.optimal_flags` of its curves."""
        return optimal_flags(self.curves, self.optimum)

    def first_optimal(self) -> float | None:
        """:func:`~.statistics.first_optimal_iteration` of its curves."""
        return first_optimal_iteration(self.curves, self.optimum)


@dataclass
class Sweep:
    """A sweep folder: its manifest and runs."""

    path: Path
    manifest: dict
    runs: list[RunRecord] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.manifest.get("experiment", self.path.name)

    @property
    def configurations(self) -> list[dict]:
        return self.manifest.get("configurations", [])


def load_sweep(path: str | Path) -> Sweep:
    """Read ``sweep.json`` and every run's ``results.json`` and ``config.json``.

    :raises ReportError: no such folder, or no readable manifest in it.
    """
    path = Path(path)
    if not path.is_dir():
        raise ReportError(f"no sweep folder {path}; give the --out folder of sb3-sigma sweep")
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise ReportError(f"{path} has no {MANIFEST}; it is not a sb3-sigma sweep folder") from None
    except json.JSONDecodeError as error:
        raise ReportError(f"{path / MANIFEST} is not valid JSON ({error})") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("runs"), dict):
        raise ReportError(f"{path / MANIFEST} has no runs; it is not a sb3-sigma sweep manifest")
    sweep = Sweep(path, manifest)
    for name, entry in manifest["runs"].items():
        run_dir = path / entry.get("run_dir", name)
        sweep.runs.append(
            RunRecord(
                name=name,
                configuration=entry.get("configuration", name),
                group=entry.get("group"),
                seed=int(entry.get("seed", 0)),
                run_dir=run_dir,
                status=entry.get("status", "unknown"),
                results=_read_json(RunFolder(run_dir).results),
                config=_read_json(RunFolder(run_dir).config),
                error=entry.get("error"),
            )
        )
    sweep.runs.sort(key=lambda r: (_order(sweep, r.configuration), r.seed))
    return sweep


def _order(sweep: Sweep, configuration: str) -> int:
    names = [c["name"] for c in sweep.configurations]
    return names.index(configuration) if configuration in names else len(names)


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
