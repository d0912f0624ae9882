"""A run's evaluation curves: read from its TensorBoard events or from the ``eval.csv.gz`` of an
export, and written as that file."""

from __future__ import annotations

import csv
import gzip
import io
import logging
import math
from pathlib import Path

import numpy as np

from ...learning.runs import RunFolder
from ..sweep import CURVE_FILE

#: A run's curves: per tag, (iterations, values).
Curves = dict[str, tuple[np.ndarray, np.ndarray]]
#: The tags of a run's evaluation curve the report reads, and their columns in ``eval.csv.gz``.
CURVE_COLUMNS = {
    "eval/mean_reward": "mean_reward",
    "eval/exact_value": "exact_value",
    "eval/optimal": "optimal",
}


def read_curves(run_dir: Path) -> Curves:
    """The run's evaluation curves (the tags of :data:`CURVE_COLUMNS` it has) as (iterations,
    values): from its TensorBoard events, or where it has no ``tb/``, from its
    :data:`CURVE_FILE` (:func:`read_curve_csv`); ``{}`` when it has neither."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = RunFolder(run_dir).tensorboard
    if not tb.is_dir():
        csv_file = Path(run_dir) / CURVE_FILE
        return read_curve_csv(csv_file) if csv_file.is_file() else {}
    events = EventAccumulator(str(tb), size_guidance={"scalars": 0})
    # A resumed run's writer purges what it logged after its checkpoint (``purge_step``), which
    # TensorBoard announces with one warning per run: expected here, so not shown.
    tb_logger = logging.getLogger("tensorboard")
    level = tb_logger.level
    tb_logger.setLevel(logging.ERROR)
    try:
        events.Reload()
    finally:
        tb_logger.setLevel(level)
    available = set(events.Tags().get("scalars", []))
    curves = {}
    for tag in CURVE_COLUMNS:
        if tag in available:
            scalars = events.Scalars(tag)
            steps = np.array([s.step for s in scalars], dtype=np.int64)
            values = np.array([s.value for s in scalars], dtype=float)
            # A resumed run may repeat steps logged after its last checkpoint: keep the last.
            last = {int(step): value for step, value in zip(steps, values, strict=True)}
            order = sorted(last)
            curves[tag] = (np.array(order), np.array([last[s] for s in order]))
    return curves


def _value_text(value: float) -> str:
    """A TensorBoard value (a float32) in the fewest digits that give it back."""
    return np.format_float_positional(np.float32(value), unique=True, trim="-")


def write_curve_csv(path: Path, curves: Curves) -> None:
    """Write curves as a gzipped CSV: ``iteration`` and a column per tag (:data:`CURVE_COLUMNS`),
    empty where a tag has no value at that iteration; the same bytes for the same curves."""
    tags = [tag for tag in CURVE_COLUMNS if tag in curves]
    steps, values = aligned([curves[tag] for tag in tags])
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(["iteration", *(CURVE_COLUMNS[tag] for tag in tags)])
    for k, step in enumerate(steps):
        cells = ["" if math.isnan(v) else _value_text(v) for v in values[:, k]]
        writer.writerow([int(step), *cells])
    path.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))


def read_curve_csv(path: Path) -> Curves:
    """Curves written by :func:`write_curve_csv`, the same numbers as from the events (float32)."""
    with gzip.open(path, "rt", newline="") as handle:
        records = list(csv.DictReader(handle))
    curves = {}
    for tag, column in CURVE_COLUMNS.items():
        if not records or column not in records[0]:
            continue
        pairs = [(int(r["iteration"]), float(r[column])) for r in records if r[column] != ""]
        steps = np.array([step for step, _ in pairs], dtype=np.int64)
        values = np.array([value for _, value in pairs], dtype=np.float32).astype(float)
        curves[tag] = (steps, values)
    return curves


def aligned(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Runs' curves on the union of their steps, ``nan`` where a run has no value."""
    steps = np.unique(np.concatenate([s for s, _ in curves])) if curves else np.zeros(0)
    values = np.full((len(curves), steps.size), np.nan)
    for k, (s, v) in enumerate(curves):
        values[k, np.searchsorted(steps, s)] = v
    return steps, values
