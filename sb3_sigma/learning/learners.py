"""The learners of a run: one Gymnasium view and one :class:`NextStepDQN` per (agent, timestep),
each bootstrapping from the same agent's learner of the next timestep; built new for training
(:func:`build_learners`) or loaded from a finished run folder (:func:`load_run`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.utils import LinearSchedule

from wrappers.views import AgentTimestepView

from ..core.inputs import InputLayout
from ..core.problem import DecPOMDP
from ..core.problems import load_problem
from ..errors import RunError
from .config import DEFAULT_RMSPROP_EPS, OPTIMIZERS, RunConfig
from .dqn import NextStepDQN, link_successors
from .footprint import check_evaluation_size
from .planning import greedy_policy
from .replay import EpisodeMemory
from .runs import RunFolder


def build_views(problem: DecPOMDP, config: RunConfig) -> list[list[AgentTimestepView]]:
    """The view of every (agent, timestep): ``views[i][t]``."""
    return [
        [
            AgentTimestepView(
                problem,
                config.horizon,
                i,
                t,
                config.uses_sigma,
                config.uses_rules,
                config.statistic,
                config.empty_history_input,
            )  # fmt: skip
            for t in range(config.horizon)
        ]
        for i in range(problem.n_agents)
    ]


def layouts_of(views: Sequence[Sequence[AgentTimestepView]]) -> list[list[InputLayout]]:
    """The input layouts of the views, ``layouts[i][t]``."""
    return [[view.layout for view in chain] for chain in views]


def new_memory(problem: DecPOMDP, config: RunConfig, layouts, n_seeds: int = 1) -> EpisodeMemory:
    """The episode memory of ``n_seeds`` runs, storing sigma and the earlier agents' rules when
    the learners see them."""
    n, h = problem.n_agents, config.horizon
    sigma_sizes = [layout.sigma_size for layout in layouts[0]] if config.uses_sigma else None
    rule_sizes = [layout.rule_size for layout in layouts[n - 1]] if config.uses_rules else None
    return EpisodeMemory(config.buffer_size, n, h, sigma_sizes, rule_sizes, n_seeds)


def optimizer_kwargs(config: RunConfig) -> dict:
    """The keyword arguments of every network's optimizer (SB3's ``optimizer_kwargs``)."""
    if config.optimizer != "rmsprop":
        return {}
    if config.rmsprop_eps == DEFAULT_RMSPROP_EPS:  # torch's own: the kwargs of earlier runs
        return {"alpha": config.rmsprop_alpha}
    return {"alpha": config.rmsprop_alpha, "eps": config.rmsprop_eps}


def learning_rate(config: RunConfig) -> float | LinearSchedule:
    """SB3's ``learning_rate`` of every learner: ``--learning-rate``, or SB3's linear schedule
    from it to ``--learning-rate-final`` over the run (the trainer sets each learner's
    ``progress_remaining``, :meth:`RunConfig.progress_remaining`)."""
    if config.learning_rate_final is None:
        return config.learning_rate
    return LinearSchedule(config.learning_rate, config.learning_rate_final, 1.0)


def build_learners(
    views: Sequence[Sequence[AgentTimestepView]],
    config: RunConfig,
    memory: EpisodeMemory,
    seeds: Sequence[int] | None = None,
) -> list[list[NextStepDQN]]:
    """One learner per (agent, timestep), ``learners[i][t]``, reading ``memory``, linked to its
    successor, holding the networks of every seed.

    Seeds: seed s's networks of (i, t) from ``s * 1000 + i * h + t``, its minibatch sampling
    from ``s * 7919 + i * h + t``, whatever other seeds it is trained with.

    :param seeds: the seeds trained together (default: ``[config.seed]``).
    """
    h = config.horizon
    seeds = [config.seed] if seeds is None else list(seeds)
    learners = []
    for i, chain in enumerate(views):
        row = []
        for t, view in enumerate(chain):
            hidden = config.hidden_size(t)
            row.append(
                NextStepDQN(
                    "MlpPolicy",
                    view,
                    loss=config.loss,
                    double_dqn=config.double_dqn,
                    sparse_inputs=config.sparse_inputs,
                    engine=config.resolved_engine,
                    learning_rate=learning_rate(config),
                    batch_size=config.batch_size,
                    gamma=config.gamma,
                    tau=config.tau,
                    gradient_steps=config.gradient_steps,
                    max_grad_norm=math.inf
                    if config.max_grad_norm is None
                    else config.max_grad_norm,
                    policy_kwargs={
                        "net_arch": [hidden] if hidden > 0 else [],
                        "optimizer_class": getattr(th.optim, OPTIMIZERS[config.optimizer]),
                        "optimizer_kwargs": optimizer_kwargs(config),
                        "weight_init": config.weight_init,
                    },
                    replay_buffer_kwargs={
                        "memory": memory,
                        "layout": view.layout,
                        "next_layout": chain[t + 1].layout if t + 1 < h else None,
                        "seeds": [s * 7_919 + i * h + t for s in seeds],
                    },
                    seeds=[s * 1_000 + i * h + t for s in seeds],
                    seed=seeds[0] * 1_000 + i * h + t,
                    device=config.device,
                )  # fmt: skip
            )
        learners.append(row)
    if config.empty_history_input == "one-tied":
        for i, chain in enumerate(views):
            if chain[0].layout.constant_input:
                zero_first_weights(learners[i][0])
    link_successors(learners)
    return learners


def zero_first_weights(learner: NextStepDQN) -> None:
    """Set the first-layer weights of every seed's online and target network to zero (the
    ``one-tied`` start of a constant-input learner), leaving its biases as drawn."""
    with th.no_grad():
        for network in (learner.policy.q_net, learner.policy.q_net_target):
            network.layers[0].weight.zero_()


def load_learners(
    folder: RunFolder, views: Sequence[Sequence[AgentTimestepView]], best: bool = False
) -> list[list[NextStepDQN]]:
    """Every ``models/agent{i}_t{t}.zip`` (with ``best``: ``best_models/``) loaded with SB3's
    loader, successors linked.

    :raises RunError: a model is missing, unreadable, or does not fit the views.
    """
    if best and not folder.best_models.is_dir():
        raise RunError(
            f"{folder.path} has no {folder.best_models.name}/ (it was trained before runs kept "
            "the networks of their best evaluation); evaluate its final models, without --best"
        )
    learners = []
    for i, chain in enumerate(views):
        row = []
        for t, view in enumerate(chain):
            path = folder.model(i, t, best)
            if not path.is_file():
                raise RunError(
                    f"{path} is missing: the run has not finished (resume it with "
                    f"train.py --resume {folder.path}) or its models folder is incomplete"
                )
            try:
                row.append(NextStepDQN.load(path, env=view, device="cpu"))
            except (ValueError, KeyError, RuntimeError) as error:
                message = str(error).splitlines()[0] if str(error) else type(error).__name__
                raise RunError(
                    f"{path} cannot be loaded with the settings of {folder.config} "
                    f"({message}); evaluate the run folder the model was trained in, "
                    "unchanged"
                ) from None
        learners.append(row)
    link_successors(learners)
    return learners


@dataclass
class SavedRun:
    """The learners of a finished run, loaded with SB3's loader and linked."""

    config: RunConfig
    problem: DecPOMDP
    views: list[list[AgentTimestepView]]
    learners: list[list[NextStepDQN]]

    def greedy_policy(self) -> list[list[np.ndarray]]:
        return greedy_policy(self.problem, layouts_of(self.views), self.learners)


def load_run(run_dir: str | Path, max_memory: float | None = None, best: bool = False) -> SavedRun:
    """Load the learners of a run folder, after checking that they and an exact evaluation fit
    in memory.

    :param max_memory: GB the evaluation may use (default: the memory available).
    :param best: load the networks of the run's best evaluation (``best_models/``), not the
        final ones.
    :raises RunError: the folder, its config or a model is missing or does not fit.
    :raises TooLargeError: evaluating the run would need more memory than allowed.
    """
    folder = RunFolder(Path(run_dir))
    config = folder.read_config()
    record = folder.read_batch_record()
    if record is not None and "runs" in record:
        first = folder.path.parent / str(record["runs"][0])
        raise RunError(
            f"{folder.path} is the batch folder of seeds {record['seeds']}, which holds no "
            f"models; evaluate one seed's run folder, e.g. {first}"
        )
    problem = load_problem(config.problem, config.discount)
    check_evaluation_size(problem, config, max_memory)
    views = build_views(problem, config)
    return SavedRun(config, problem, views, load_learners(folder, views, best))
