"""Run folders: ``runs/<name>/``, and everything written into them.

A run folder holds ``config.json`` (the settings), ``command.txt`` (the command line), ``tb/``
(TensorBoard events), ``models/agent{i}_t{t}.zip`` (one standard SB3 zip per learner, at the end),
``best_models/agent{i}_t{t}.zip`` (the same, of the evaluation with the highest exact value, as
SB3's ``EvalCallback`` keeps ``best_model.zip``),
``checkpoint.pt`` (when checkpoints are on), ``progress.json`` (while it trains: how far,
rewritten at every evaluation), ``results.json`` (the final evaluation, or the ``"diverged"``
status) and, for runs of a sweep, ``sweep_run.json``. A run trained in a batch of seeds
(``train.py --seeds``) has no checkpoint of its own but a ``batch.json`` naming its batch
folder, which holds the batch's ``config.json`` (of its first seed), ``command.txt``,
``checkpoint.pt``, ``progress.json`` and a ``batch.json`` listing the seeds and their run
folders.
:class:`RunFolder` is the one place that knows these names; files are replaced atomically, so a
killed process never leaves half a file. Loading a run's learners is
:func:`sb3_sigma.learning.learners.load_run`.
"""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..console import signals_held
from ..errors import ConfigError, RunError
from .config import RunConfig


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)


@dataclass(frozen=True)
class RunFolder:
    """The files of one run folder.

    :param path: the folder.
    """

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def config(self) -> Path:
        return self.path / "config.json"

    @property
    def command(self) -> Path:
        return self.path / "command.txt"

    @property
    def results(self) -> Path:
        return self.path / "results.json"

    @property
    def checkpoint(self) -> Path:
        return self.path / "checkpoint.pt"

    @property
    def tensorboard(self) -> Path:
        return self.path / "tb"

    @property
    def models(self) -> Path:
        return self.path / "models"

    @property
    def batch_record(self) -> Path:
        """``batch.json``: in a batch folder its seeds and runs, in a run of a batch its batch."""
        return self.path / "batch.json"

    @property
    def progress(self) -> Path:
        """``progress.json``: the iteration reached, the iterations in all and the recent speed
        (what a sweep's ETA reads)."""
        return self.path / "progress.json"

    @property
    def sweep_record(self) -> Path:
        """What a sweep records about the run (written by the sweep, read by reports)."""
        return self.path / "sweep_run.json"

    @property
    def best_models(self) -> Path:
        """``best_models/``: the networks of the evaluation with the highest exact value."""
        return self.path / "best_models"

    def model(self, agent: int, t: int, best: bool = False) -> Path:
        """The zip of learner (``agent``, ``t``): final, or of the best evaluation."""
        return (self.best_models if best else self.models) / f"agent{agent}_t{t}.zip"

    # --- writing ------------------------------------------------------------------------------
    def ensure_new(self) -> None:
        """:raises RunError: the folder exists and is not empty (nothing in it is touched)."""
        if self.path.exists() and any(self.path.iterdir()):
            raise RunError(
                f"run folder {self.path} already exists; continue it with --resume {self.path} "
                "or pick another --name"
            )

    def create(self, config: RunConfig, command: Sequence[str]) -> None:
        """Make the folder and write its config and command line.

        :raises RunError: the folder exists and is not empty (nothing in it is touched).
        """
        self.ensure_new()
        self.path.mkdir(parents=True, exist_ok=True)
        config.save(self.config)
        self.command.write_text(shlex.join(command) + "\n")

    def write_results(self, results: dict) -> None:
        atomic_write_text(self.results, json.dumps(results, indent=2) + "\n")

    def save_models(self, learners: Sequence[Sequence], k: int = 0, best: bool = False) -> None:
        """Seed ``k``'s networks (of learners holding a batch of seeds), one standard SB3 zip
        per (agent, timestep), each replaced atomically: into ``models/``, or with ``best``
        into ``best_models/``. Ctrl-C or SIGTERM during a file's write is delivered after it."""
        (self.best_models if best else self.models).mkdir(parents=True, exist_ok=True)
        for i, chain in enumerate(learners):
            for t, learner in enumerate(chain):
                final = self.model(i, t, best)
                partial = final.with_name(final.stem + ".partial.zip")
                with signals_held():
                    learner.save_seed(k, partial)
                    os.replace(partial, final)

    def write_progress(self, iteration: int, total: int, iterations_per_second: float) -> None:
        """Replace ``progress.json``: the iteration reached, of ``total``, at this speed."""
        record = {
            "iteration": iteration,
            "total": total,
            "iterations_per_second": iterations_per_second,
        }
        atomic_write_text(self.progress, json.dumps(record) + "\n")

    def read_progress(self) -> dict | None:
        """``progress.json``, or ``None`` when there is none (or it cannot be read)."""
        try:
            record = json.loads(self.progress.read_text())
            return {key: record[key] for key in ("iteration", "total", "iterations_per_second")}
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def write_batch_record(self, record: dict) -> None:
        atomic_write_text(self.batch_record, json.dumps(record, indent=2) + "\n")

    def save_checkpoint(self, state: dict) -> None:
        """Write the state of a run (:meth:`~sb3_sigma.learning.trainer.Trainer.state_dict`)
        durably: a temporary file, fsync, then a rename, with Ctrl-C and SIGTERM delivered after
        it."""
        import torch as th  # the checkpoint is torch's format; naming the files needs no torch

        partial = self.checkpoint.with_name(self.checkpoint.name + ".partial")
        with signals_held():
            with open(partial, "wb") as handle:
                th.save(state, handle)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(partial, self.checkpoint)

    # --- reading ------------------------------------------------------------------------------
    def read_config(self) -> RunConfig:
        """The run's config.

        :raises RunError: no such folder, or no readable ``config.json`` in it.
        """
        if not self.path.is_dir():
            raise RunError(
                f"no run folder {self.path}; give the folder train.py wrote (runs/<name>)"
            )
        try:
            return RunConfig.load(self.config).validate()
        except FileNotFoundError:
            raise RunError(
                f"{self.path} has no {self.config.name}; it is not a train.py run folder"
            ) from None
        except (json.JSONDecodeError, TypeError, ConfigError) as error:
            raise RunError(f"{self.config} is not a valid run config ({error})") from None

    def read_results(self) -> dict | None:
        """``results.json``, or ``None`` when the run has not ended."""
        try:
            return json.loads(self.results.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def read_batch_record(self) -> dict | None:
        """``batch.json``, or ``None`` for a run trained alone."""
        try:
            return json.loads(self.batch_record.read_text())
        except FileNotFoundError:
            return None
        except json.JSONDecodeError as error:
            raise RunError(f"{self.batch_record} is not valid JSON ({error})") from None

    def load_checkpoint(self) -> dict:
        """The state saved by :meth:`save_checkpoint`.

        :raises RunError: no checkpoint, or one that cannot be read.
        """
        if not self.checkpoint.is_file():
            raise RunError(
                f"{self.path} has no {self.checkpoint.name} to resume from; checkpoints are "
                "written with --checkpoint-interval N"
            )
        import torch as th

        try:
            return th.load(self.checkpoint, weights_only=False)
        except Exception as error:  # a truncated or foreign file
            raise RunError(
                f"checkpoint {self.checkpoint} cannot be read ({error}); start a new run"
            ) from None
