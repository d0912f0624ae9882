"""Sweeps: every (configuration x seed) of an experiment file, in batches of seeds per process.

The experiment file (``experiments/*.toml``: configurations, seeds, settings, budgets) is read
and checked by :mod:`sb3_sigma.experiments.experiment`. This package is the ``sb3-sigma sweep``
command, a module per job:

- :mod:`.plan`: the runs (:func:`plan_sweep`), the seeds per process and the batches
  (:func:`plan_batches`), what the disk says of a run, the checks before a sweep starts;
- :mod:`.batch`: one process (:func:`execute_batch`): its locks, its ``train.py``, its outcome;
- :mod:`.executors`: the local cores or a Dask cluster, behind one interface;
- :mod:`.run`: one sweep (:func:`run_sweep`), the loop that polls the executor;
- :mod:`.manifest` and :mod:`.progress`: the record ``OUT/sweep.json`` and the progress line;
- :mod:`.export`: ``--from-export``, the finished runs of an export copied in;
- :mod:`.cli`: the flags and what the command prints.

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

Each run has an exclusive ``flock`` on ``OUT/locks/<name>.lock`` (:mod:`.batch`). Processes
execute on local cores (a thread per job waiting on its subprocess) or as tasks of a Dask
distributed cluster (``--engine dask --scheduler ADDRESS``), one task per process.
"""

# What the CLI, the report and users import from here (``from sb3_sigma.experiments.sweep
# import load_experiment, plan_sweep, run_sweep`` works, as the README shows).
from ..experiment import load_experiment
from .batch import execute_batch
from .cli import add_arguments, main
from .export import CURVE_FILE
from .manifest import MANIFEST, Manifest
from .plan import NOT_THESIS_NOTE, check_consistent, lock_path, plan_batches, plan_sweep
from .progress import Progress, Running
from .run import run_sweep

__all__ = [
    "CURVE_FILE",
    "MANIFEST",
    "NOT_THESIS_NOTE",
    "Manifest",
    "Progress",
    "Running",
    "add_arguments",
    "check_consistent",
    "execute_batch",
    "load_experiment",
    "lock_path",
    "main",
    "plan_batches",
    "plan_sweep",
    "run_sweep",
]
