"""``--from-export``: a sweep continued from an export (``sb3-sigma report --export``, e.g. the
committed ``experiments/results/<table>``) first copies in the finished runs the export holds.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ...errors import SweepError
from ...learning.runs import RunFolder
from ..experiment import Experiment
from .manifest import MANIFEST
from .plan import SweepPlan, changed_settings, run_state

#: A run's evaluation curve in an export (where it has no TensorBoard events).
CURVE_FILE = "eval.csv.gz"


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
