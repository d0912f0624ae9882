"""Restarts (``train.py --restarts M``): M independent trainings of one seed, keep the best.

Independent learners settle at equilibria of the Dec-POMDP, and which one depends on the seed
(on dectiger_skewed and 2generals most seeds end at the same few non-optimal equilibria). A
restart is a fresh training from other initial networks and draws; with the model known, the
exact value of each restart's final greedy policy picks the best, as JESP's random restarts do
(beyond the thesis, which trains each seed once).

Restart r of seed s trains with seed s + 100,000 r: restart 0 is the plain run (so the best of M
is never below it, and ``--restarts 1`` is the run without restarts). The M restarts of every
seed train as one seed-batched process, whose batch folder is ``<run>-restarts`` for one seed and
the usual ``<name>-seeds<seeds>`` for several. Restart r of run folder ``<run>`` lives in
``<run>/restarts/r<r>/``, a complete run folder of its own (the very networks of
``train.py --seed s + 100,000 r`` alone; exact values to float64 rounding, which batched
evaluations sum in another order). Once they all end, the run folder receives the chosen
restart's ``models/``, ``best_models/``, ``tb/`` and ``results.json``, the latter with a
``"restarts"`` record of every restart's seed and value.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence

from ..core.evaluation import beats
from .runs import RunFolder

#: Restart r of seed s trains with seed ``s + r * RESTART_SEED_STRIDE``.
RESTART_SEED_STRIDE = 100_000
#: The batch folder of one seed's restarts is its run folder's name with this suffix.
RESTARTS_SUFFIX = "-restarts"


def restart_seeds(seed: int, restarts: int) -> list[int]:
    """The training seeds of the ``restarts`` restarts of seed ``seed`` (module docstring)."""
    return [int(seed) + r * RESTART_SEED_STRIDE for r in range(restarts)]


def restart_folder(run: RunFolder, r: int) -> RunFolder:
    """The run folder of restart ``r`` of ``run``."""
    return RunFolder(run.path / "restarts" / f"r{r}")


def choose_restart(results: Sequence[dict | None]) -> int | None:
    """The finished restart with the highest final exact value, chosen as a run chooses its
    best evaluation (:func:`~sb3_sigma.core.evaluation.beats`: of values equal to float noise,
    the first). ``None``: none finished."""
    chosen, best = None, None
    for r, result in enumerate(results):
        finished = result is not None and result.get("status") == "finished"
        if finished and beats(result["exact_value"], best):
            chosen, best = r, result["exact_value"]
    return chosen


def write_chosen(run: RunFolder, members: Sequence[RunFolder], seeds: Sequence[int]) -> dict:
    """Give ``run`` the models, TensorBoard events and results of its best restart (all of
    ``members`` have ended); ``results.json`` is written last, so a run interrupted here is
    chosen again on resume. Returns the run's results.

    :param seeds: each restart's training seed.
    """
    results = [member.read_results() for member in members]
    chosen = choose_restart(results)
    record = {
        "chosen": chosen,
        "seeds": list(seeds),
        "status": [None if result is None else result.get("status") for result in results],
        "exact_values": [(result or {}).get("exact_value") for result in results],
        "optimal": [(result or {}).get("optimal") for result in results],
    }
    if chosen is None:  # every restart diverged: the run reports the first one's divergence
        result = {**results[0], "run": run.name, "restarts": record}
    else:
        source = members[chosen]
        for name in ("models", "best_models", "tb"):
            if (source.path / name).is_dir():
                shutil.copytree(source.path / name, run.path / name, dirs_exist_ok=True)
        result = {**results[chosen], "run": run.name, "restarts": record}
    run.write_results(result)
    return result
