"""Run folders: ``runs/<name>/`` with ``config.json``, ``command.txt``, TensorBoard events in
``tb/``, one SB3 zip per (agent, timestep) in ``models/``, ``checkpoint.pt`` and ``results.json``.
"""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wrappers.views import AgentTimestepView

from .config import ConfigError, RunConfig
from .dqn import NextStepDQN, link_successors
from .problem import DecPOMDP, load_problem
from .trainer import CHECKPOINT, MODELS, RunError, Trainer, build_views, greedy_policy

CONFIG = "config.json"
RESULTS = "results.json"


def create_run(config: RunConfig, command: list[str]) -> Trainer:
    """Make a new run folder under ``config.log_dir`` and a trainer writing into it.

    :raises RunError: the folder exists already (nothing in it is touched).
    """
    config.validate()
    if Path(config.problem).is_file():
        config.problem = str(Path(config.problem).resolve())
    run_dir = Path(config.log_dir) / config.run_name()
    if run_dir.exists() and any(run_dir.iterdir()):
        raise RunError(
            f"run folder {run_dir} already exists; continue it with --resume {run_dir} "
            "or pick another --name"
        )
    trainer = Trainer(config, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config.save(run_dir / CONFIG)
    (run_dir / "command.txt").write_text(shlex.join(command) + "\n")
    return trainer


def read_config(run_dir: Path) -> RunConfig:
    """The config of an existing run folder.

    :raises RunError: no such folder, or no readable ``config.json`` in it.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"no run folder {run_dir}; give the folder train.py wrote (runs/<name>)")
    path = run_dir / CONFIG
    try:
        return RunConfig.load(path).validate()
    except FileNotFoundError:
        raise RunError(f"{run_dir} has no {CONFIG}; it is not a train.py run folder") from None
    except (json.JSONDecodeError, TypeError, ConfigError) as error:
        raise RunError(f"{path} is not a valid run config ({error})") from None


def resume_run(run_dir: Path) -> Trainer:
    """A trainer restored from the last checkpoint of ``run_dir``.

    :raises RunError: no checkpoint, or the run already finished.
    """
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    if not (run_dir / CHECKPOINT).is_file():
        raise RunError(
            f"{run_dir} has no {CHECKPOINT} to resume from; checkpoints are written with "
            "--checkpoint-interval N"
        )
    trainer = Trainer(config, run_dir)
    trainer.load_checkpoint()
    if trainer.iteration >= trainer.total_iterations and (run_dir / RESULTS).is_file():
        raise RunError(f"{run_dir} already finished ({trainer.iteration} iterations)")
    return trainer


@dataclass
class SavedRun:
    """The learners of a finished run, loaded with SB3's loader and linked."""

    config: RunConfig
    problem: DecPOMDP
    views: list[list[AgentTimestepView]]
    learners: list[list[NextStepDQN]]

    def greedy_policy(self) -> list[list[np.ndarray]]:
        return greedy_policy(self.problem, self.views, self.learners)


def load_run(run_dir: Path) -> SavedRun:
    """Load every ``models/agent{i}_t{t}.zip`` of a run and re-link the successors.

    :raises RunError: a model is missing, unreadable, or does not fit the run's config.
    """
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    problem = load_problem(config.problem, config.discount)
    views = build_views(problem, config)
    learners = []
    for i, chain in enumerate(views):
        row = []
        for t, view in enumerate(chain):
            path = run_dir / MODELS / f"agent{i}_t{t}.zip"
            if not path.is_file():
                raise RunError(
                    f"{path} is missing: the run has not finished (resume it with "
                    f"train.py --resume {run_dir}) or its models folder is incomplete"
                )
            try:
                row.append(NextStepDQN.load(path, env=view, device="cpu"))
            except (ValueError, KeyError, RuntimeError) as error:
                message = str(error).splitlines()[0] if str(error) else type(error).__name__
                raise RunError(
                    f"{path} cannot be loaded with the settings of {run_dir / CONFIG} "
                    f"({message}); evaluate the run folder the model was trained in, unchanged"
                ) from None
        learners.append(row)
    link_successors(learners)
    return SavedRun(config, problem, views, learners)
