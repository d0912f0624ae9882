"""``sb3-sigma report SWEEP_DIR --export DIR``: what the report needs of a sweep, copied into a
small folder to commit (the manifest, the experiment file, per run ``results.json``,
``config.json`` and ``eval.csv.gz``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ...core.problems import BUILT_IN, PROBLEMS_DIR
from ...errors import ReportError
from ...learning.runs import RunFolder
from ..sweep import CURVE_FILE, MANIFEST
from .curves import write_curve_csv
from .records import Sweep, load_sweep

#: Manifest entries of a run an export leaves out: how it was started, with this machine's paths
#: (its ``config.json`` holds every setting).
UNEXPORTED_RUN_KEYS = ("arguments", "command")


def export_results(sweep_dir: str | Path, export_dir: str | Path) -> list[Path]:
    """Copy what the report needs of a sweep into a small folder to commit.

    ``export_dir`` gets the manifest (without each run's :data:`UNEXPORTED_RUN_KEYS`, with
    ``exported_from``), the sweep's copy of the experiment file and per run folder its
    ``results.json``, ``config.json`` and evaluation curve as :data:`CURVE_FILE`: no models,
    checkpoints or TensorBoard events. Paths of the machine that ran the sweep are cut
    (:func:`shareable`): to the experiment file's name, the sweep folder's name and
    ``problems/NAME.dpomdp`` for a problem file. Files of a run that the sweep no longer has are
    removed, but a finished run is never lost (:func:`dropped_runs`), and exporting the same runs
    again writes the same bytes (the manifest's runs in the file's order of configurations, then by
    seed, however the sweep folder came by them). ``sb3-sigma report export_dir`` regenerates
    the sweep's tables from it alone.

    :param sweep_dir: the sweep folder (or an earlier export).
    :param export_dir: the folder, e.g. ``experiments/results/table9.1``.
    :return: the files written.
    :raises ReportError: not a sweep folder, the export folder is the sweep folder, or
        exporting would lose finished runs of an earlier export there.
    """
    sweep = load_sweep(sweep_dir)
    out = Path(export_dir)
    if out.resolve() == sweep.path.resolve():
        raise ReportError(f"--export {out} is the sweep folder itself; give another folder")
    dropped = dropped_runs(sweep, out)
    if dropped:
        more = f" (+{len(dropped) - 3} more)" if len(dropped) > 3 else ""
        names = ", ".join(dropped[:3]) + more
        raise ReportError(
            f"{out} holds finished runs that {sweep.path} has not ({names}); "
            f"continue the sweep with --from-export {out} first, or give another --export folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    # an earlier export keeps the name of the sweep it came from
    origin = sweep.manifest.get("exported_from", str(sweep.path))
    manifest = shareable(dict(sweep.manifest, exported_from=origin))
    rank = {entry["name"]: i for i, entry in enumerate(sweep.manifest.get("configurations", []))}

    def place(item: tuple[str, dict]) -> tuple:  # by configuration, then seed: the same bytes
        name, entry = item  # however the sweep came by its runs
        configuration = entry.get("configuration")
        return rank.get(configuration, len(rank)), str(configuration), entry.get("seed", 0), name

    manifest["runs"] = {
        name: {key: value for key, value in entry.items() if key not in UNEXPORTED_RUN_KEYS}
        for name, entry in sorted(sweep.manifest["runs"].items(), key=place)
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    written = [out / MANIFEST]
    copy = sweep.manifest.get("config_copy")
    if copy and (sweep.path / copy).is_file():
        shutil.copyfile(sweep.path / copy, out / copy)
        written.append(out / copy)
    for run in sweep.runs:
        target = out / run.run_dir.relative_to(sweep.path)
        folder = RunFolder(run.run_dir)
        for source, name in ((folder.results, "results.json"), (folder.config, "config.json")):
            if not source.is_file():
                (target / name).unlink(missing_ok=True)
                continue
            target.mkdir(parents=True, exist_ok=True)
            if name == "config.json":
                record = shareable(json.loads(source.read_text()))
                (target / name).write_text(json.dumps(record, indent=2) + "\n")
            else:
                shutil.copyfile(source, target / name)
            written.append(target / name)
        if run.curves:
            target.mkdir(parents=True, exist_ok=True)
            write_curve_csv(target / CURVE_FILE, run.curves)
            written.append(target / CURVE_FILE)
        else:
            (target / CURVE_FILE).unlink(missing_ok=True)
    return written


#: The entries of a manifest or a run's ``config.json`` that hold paths of the machine.
LOCAL_PATHS = ("config_file", "exported_from", "log_dir")


def shareable(record: dict) -> dict:
    """``record`` with each of :data:`LOCAL_PATHS` cut to its last part, and a problem file's
    path to ``problems/NAME.dpomdp`` (:data:`~sb3_sigma.core.problems.PROBLEMS_DIR`, where the
    experiment files name it; sweeps match a run's problem by the file's name)."""
    shared = dict(record)
    for key in LOCAL_PATHS:
        if isinstance(shared.get(key), str):
            shared[key] = Path(shared[key]).name
    problem = shared.get("problem")
    if isinstance(problem, str) and problem not in BUILT_IN:
        shared["problem"] = f"{PROBLEMS_DIR}/{Path(problem).name}"
    return shared


def dropped_runs(sweep: Sweep, export_dir: Path) -> list[str]:
    """The finished runs of an earlier export in ``export_dir`` that exporting ``sweep`` there
    would lose: those the sweep has not finished (a sweep on a fresh clone, not continued from
    the export with ``sb3-sigma sweep --from-export``)."""
    if not (export_dir / MANIFEST).is_file():
        return []
    have = {run.name for run in sweep.runs if run.results is not None}
    earlier = load_sweep(export_dir)
    return [run.name for run in earlier.runs if run.results is not None and run.name not in have]
