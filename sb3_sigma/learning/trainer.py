"""The lockstep trainer: all 2h learners (n agents x h timesteps) trained one episode at a time.

One iteration (thesis Alg. 4):

1. **Plan.** For t = 0..h-1 and each agent, the decision rule is reconstructed from the agent's
   network in one batched forward pass over all its histories (Alg. 2), shaped by the exploration
   strategy; sigma_{t+1} follows from sigma_t and the joint rule (Eq. 3.1.15)
   (:mod:`sb3_sigma.learning.planning`).
2. **Simulate.** The agents act by their planned rules; the episode is stepped by
   :func:`~sb3_sigma.core.simulate.transition`, the dynamics (and draws) of the PettingZoo
   :class:`~sb3_sigma.core.env.DecPOMDPEnv`.
3. **Store.** The episode goes once into the shared
   :class:`~sb3_sigma.learning.replay.EpisodeMemory`.
4. **Learn.** Once the memory holds ``learning_starts`` episodes every learner takes
   ``gradient_steps`` gradient steps (one in the thesis); every ``target_update_interval``
   iterations all target networks are copied (or moved a fraction ``tau`` of the way).
5. **Watch.** Every ``eval_interval`` iterations: the greedy plan's exact value, a simulated
   mean, whether it is optimal and an equilibrium, TD losses and speed, to TensorBoard. The
   networks of the evaluation with the highest exact value so far go to ``best_models/`` (as
   SB3's ``EvalCallback`` keeps ``best_model.zip``; the value is exact, so the choice is free of
   evaluation noise), and ``results.json`` names it under ``"best"``.

**K seeds at once** (``train.py --seeds 0-49``). Every step above runs for all K seeds in one
array operation (the learners hold the K seeds' networks as stacked parameters, the memory holds
K rings, each seed draws from its own generators), and each seed's numbers are exactly those it
has trained alone. Every seed writes its own run folder, identical to a lone run's but for its
checkpoint: the batch's checkpoint lives in the batch folder (:mod:`sb3_sigma.learning.runs`),
which ``--resume`` continues. A lone run is K = 1.

**Restarts** (``--restarts M``, :mod:`sb3_sigma.learning.restarts`). Each seed's M restarts
are seeds of the batch like any other (restart r of seed s is seed s + 100,000 r), each with its
run folder inside the seed's; once a seed's restarts have all ended, the seed's run folder
receives the best one's models and results.

**Forced starts in a batch** (thesis section 9.4, ``--force-policy``). Each seed's forcing phase
ends at its own evaluation (:meth:`Trainer._maybe_end_forcing`), and from then on the seed keeps
its own clock: its memory window restarts (``EpisodeMemory.clear`` of that seed), its epsilon
schedule counts from its end of forcing, it is held out of the gradient steps until its window
holds ``learning_starts`` episodes (``learning`` of ``NextStepDQN.train``), and it finishes
after its own ``iterations`` (:meth:`Trainer.finish` of that seed), so each seed's numbers are
still those it has trained alone.

A non-finite loss or Q-value stops the run (:class:`~sb3_sigma.errors.DivergedError`): the last
checkpoint and the TensorBoard events stay as they were, and ``results.json`` records the
``"diverged"`` status. In a batch only that seed stops: its ``results.json`` records it, the
other seeds go on, and the process ends with that error once they finish.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch as th
from gymnasium.utils import seeding

from ..core.evaluation import beats, evaluate_policies_batch, known_optimum
from ..core.forcing import parse_forced_policy, reachable_follows
from ..core.problems import load_problem
from ..core.simulate import episodes_batch, sample_rows_batch
from ..errors import ConfigError, DivergedError, RunError
from .allocator import keep_freed_memory
from .config import LARGEST_SEED, MAX_SEEDS, RunConfig, flag, is_thesis_budget, seeds_label
from .exploration import Exploration
from .footprint import check_run_size
from .joint_adam import step_together
from .learners import build_learners, build_views, layouts_of, new_memory
from .planning import Plan, plan_episode
from .restarts import (
    RESTART_SEED_STRIDE,
    RESTARTS_SUFFIX,
    restart_folder,
    restart_seeds,
    write_chosen,
)
from .runs import RunFolder

#: ``Trainer.train``'s ``on_evaluation``: ``(trainer, evaluations per seed)``.
EvaluationCallback = Callable[["Trainer", list[dict | None]], None]

#: What ``results.json``'s ``"best"`` keeps of the best evaluation, besides its iteration.
BEST_KEYS = ("exact_value", "optimal", "equilibrium")

#: What a run that diverged can change; the one line of a divergence names them.
DIVERGENCE_FIXES = "lower --learning-rate or --reward-scale, or set --max-grad-norm or --loss huber"


class Trainer:
    """Trains every learner of one run, or of a batch of seeds, and writes their run folders.

    Make one with :meth:`create` (new run folders) or :meth:`resume` (from a checkpoint).

    :param config: the run settings (of the first seed, for a batch).
    :param folder: where the checkpoint goes: the run folder of a lone run, the batch folder of a
        batch (a :class:`RunFolder` or its path).
    :param seeds: the seeds trained together (default: ``[config.seed]``, a lone run). The run
        folders of a batch are ``config.seed_config(seed).run_name()`` beside ``folder``. With
        ``config.restarts`` M > 1 each seed trains M restarts
        (:mod:`~sb3_sigma.learning.restarts`): the batch is then one of restarts, and
        :attr:`seeds`, :attr:`runs` and :attr:`configs` are theirs, while :attr:`run_seeds` and
        :attr:`seed_runs` are the seeds' own.
    """

    def __init__(
        self, config: RunConfig, folder: RunFolder | str | Path, seeds: Sequence[int] | None = None
    ) -> None:
        self.config = config.validate()
        self.folder = folder if isinstance(folder, RunFolder) else RunFolder(Path(folder))
        self.run_seeds = [config.seed] if seeds is None else [int(seed) for seed in seeds]
        if len(set(self.run_seeds)) < len(self.run_seeds):
            raise ConfigError(f"seeds {self.run_seeds} name a seed twice; name each once")
        M = config.restarts
        self.seeds = [r for seed in self.run_seeds for r in restart_seeds(seed, M)]
        K = len(self.seeds)
        if M > 1 and (len(set(self.seeds)) < K or max(self.seeds) > LARGEST_SEED):
            raise ConfigError(
                f"--restarts {M} trains seed s + {RESTART_SEED_STRIDE:,} r as restart r of seed "
                f"s; for seeds {seeds_label(self.run_seeds)} that gives a seed twice or above "
                f"{LARGEST_SEED:,}: choose seeds below {RESTART_SEED_STRIDE:,}"
            )
        if K > MAX_SEEDS:
            raise ConfigError(
                f"{len(self.run_seeds)} seeds x --restarts {M} are {K} trainings in one process, "
                f"more than {MAX_SEEDS}; train fewer seeds at once"
            )
        if K > 1 and config.trains_alone:
            raise ConfigError(
                f"{flag('force_policy')} with --optimizer {config.optimizer} trains one seed per "
                "process (the optimizer's step count is shared by a batch's seeds, whose forcing "
                "phases end apart); give one --seed and --restarts 1, or use --optimizer rmsprop"
            )
        if config.device != "cpu" and not th.cuda.is_available():
            raise ConfigError(f"--device {config.device}: torch sees no GPU here; use --device cpu")
        if len(self.run_seeds) == 1:  # with restarts, the run folder beside their batch folder
            self.seed_configs = [config]
            home = self.folder.path if M == 1 else self.folder.path.parent / config.run_name()
            self.seed_runs = [RunFolder(home)]
        else:
            self.seed_configs = [config.seed_config(seed) for seed in self.run_seeds]
            self.seed_runs = [
                RunFolder(self.folder.path.parent / c.run_name()) for c in self.seed_configs
            ]
        if M == 1:
            self.configs, self.runs = self.seed_configs, self.seed_runs
        else:  # restart r of a seed: that seed's run trained alone with the restart's seed
            self.configs = [
                dataclasses.replace(c, seed=seed, restarts=1, name=f"r{r}")
                for c in self.seed_configs
                for r, seed in enumerate(restart_seeds(c.seed, M))
            ]
            self.runs = [restart_folder(run, r) for run in self.seed_runs for r in range(M)]
        problem = load_problem(config.problem, config.discount)
        check_run_size(problem, config, n_seeds=K)
        th.set_num_threads(config.torch_threads)
        keep_freed_memory()
        self.problem = problem
        try:
            self.forced = (
                parse_forced_policy(problem, config.force_policy) if config.force_policy else None
            )
        except ConfigError as error:
            raise ConfigError(f"{flag('force_policy')} {error}") from None
        h, n = config.horizon, problem.n_agents
        self.views = build_views(problem, config)
        self.layouts = layouts_of(self.views)
        self.memory = new_memory(problem, config, self.layouts, K)
        self.learners = build_learners(self.views, config, self.memory, self.seeds)
        self.exploration = Exploration(config.exploration, config.epsilon)
        self.rngs = [np.random.default_rng(seed) for seed in self.seeds]
        # Each seed's simulator generator as PettingZoo's DecPOMDPEnv.reset(seed=seed) leaves it
        # (it draws a start state), so that runs keep the numbers of the trainer that stepped it.
        self.env_rngs = [seeding.np_random(seed)[0] for seed in self.seeds]
        sample_rows_batch(np.broadcast_to(problem.b0, (K, problem.n_states)), self.env_rngs)
        self.optimum = known_optimum(problem, h, config.optimum)
        self.iteration = 0
        #: per seed, the iteration its forcing phase ended (``None``: it goes on; unforced: 0)
        self.force_ended_at: list[int | None] = [None if self.forced else 0] * K
        self.force_reached: list[bool | None] = [None] * K
        #: per seed, its results.json once it reached the end of its budget (else ``None``)
        self.results: list[dict | None] = [None] * K
        #: per seed, why it diverged (``""``: it did not) and at which iteration
        self.diverged = [""] * K
        self.diverged_at = [0] * K
        self.loss_sums = np.zeros((K, n, h))
        self.loss_counts = np.zeros(K, dtype=np.int64)
        self.history: list[list[dict]] = [[] for _ in range(K)]
        #: per seed, its best evaluation after its forcing phase (``None``: none yet)
        self.best: list[dict | None] = [None] * K

    @classmethod
    def create(
        cls, config: RunConfig, command: Sequence[str], seeds: Sequence[int] | None = None
    ) -> Trainer:
        """A trainer writing new run folders in ``config.log_dir``: ``<run name>`` for a lone
        run, one per seed plus the batch folder ``config.batch_name(seeds)`` for a batch.

        Everything is checked and built before any folder is made.

        :raises RunError: a folder exists already (nothing in it is touched).
        """
        config.validate()
        config.engine = config.resolved_engine  # the run folder records the engine that ran
        if seeds is not None and len(seeds) == 1:  # --seeds 5 --name cfg: --seed 5 --name cfg-s5
            config = config.seed_config(seeds[0])
        if Path(config.problem).is_file():
            config.problem = str(Path(config.problem).resolve())
        seeds = [config.seed] if seeds is None else list(seeds)
        config.seed = seeds[0]
        log_dir = Path(config.log_dir)
        lone = len(seeds) == 1 and config.restarts == 1
        if len(seeds) > 1:
            name = config.batch_name(seeds)
        else:
            name = config.run_name() + ("" if lone else RESTARTS_SUFFIX)
        folder = RunFolder(log_dir / name)
        folder.ensure_new()
        trainer = cls(config, folder, seeds)
        for run in trainer.seed_runs:
            run.ensure_new()
        folder.create(config, command)
        if not lone:
            names = [run.name for run in trainer.seed_runs]
            folder.write_batch_record({"seeds": seeds, "runs": names})
            for run, seed_config in zip(trainer.seed_runs, trainer.seed_configs, strict=True):
                run.create(seed_config, command)
                run.write_batch_record({"batch": folder.name, "seed": seed_config.seed})
        if config.restarts > 1:
            for run, restart_config in zip(trainer.runs, trainer.configs, strict=True):
                run.create(restart_config, command)
                batch = Path("..", "..", folder.name)  # from <run>/restarts/r<r>
                run.write_batch_record({"batch": str(batch), "seed": restart_config.seed})
        return trainer

    @classmethod
    def resume(cls, run_dir: str | Path) -> Trainer:
        """A trainer restored from the last checkpoint of ``run_dir`` (a lone run or a batch
        folder).

        :raises RunError: no checkpoint, the run already ended, or ``run_dir`` is one seed of a
            batch (resume its batch folder).
        """
        folder = RunFolder(Path(run_dir))
        config = folder.read_config()
        record = folder.read_batch_record()
        if record is not None and "batch" in record:
            batch = folder.path.parent / str(record["batch"])
            raise RunError(
                f"{folder.path} is seed {record.get('seed')} of a batch; resume the batch with "
                f"--resume {batch}"
            )
        seeds = None if record is None else [int(seed) for seed in record["seeds"]]
        ended = folder.read_results()
        if ended is not None and ended.get("status") == "diverged":
            raise RunError(
                f"{folder.path} already ended: training diverged at iteration "
                f"{ended.get('iteration')}; start a new run with other settings"
            )
        state = folder.load_checkpoint()
        trainer = cls(config, folder, seeds)
        trainer.load_state_dict(state)
        finished = all(run.results.is_file() for run in trainer.runs + trainer.seed_runs)
        if trainer.iteration >= trainer.total_iterations and finished:
            raise RunError(f"{folder.path} already finished ({trainer.iteration} iterations)")
        return trainer

    # ----------------------------------------------------------------------------- one iteration
    @property
    def forcing(self) -> np.ndarray:
        """Per seed, whether it is still in its forcing phase, ``bool [K]``."""
        return np.array([ended is None for ended in self.force_ended_at])

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @property
    def finished(self) -> list[bool]:
        """Per seed, whether it reached the end of its budget (its results.json is written)."""
        return [result is not None for result in self.results]

    @property
    def active(self) -> list[int]:
        """The indices of the seeds still training: neither diverged nor finished."""
        return [k for k, why in enumerate(self.diverged) if not why and self.results[k] is None]

    def end_of(self, k: int) -> int:
        """The iteration at which seed ``k`` ends: its budget after its forcing phase (while it
        is forced, the latest it can end)."""
        c = self.config
        ended = self.force_ended_at[k]
        return c.iterations + (c.force_max_iterations if ended is None else ended)

    def run_iteration(self) -> None:
        """Plan, simulate, store and learn one episode of every seed (the five steps of the
        module docstring).

        :raises DivergedError: a lone run's (or every seed's) Q-values or loss are non-finite,
            naming the learner.
        """
        h, n = self.config.horizon, self.problem.n_agents
        at = self.iteration + 1
        since = [0 if ended is None else self.iteration - ended for ended in self.force_ended_at]
        epsilons = [self.config.epsilon_at(iteration) for iteration in since]
        self.exploration.epsilon = epsilons[0] if len(set(since)) == 1 else np.array(epsilons)
        plan = plan_episode(
            self.problem, self.layouts, self.learners, self.exploration, self.rngs, strict=False,
            agent_rewards=self.config.expected_rewards,
        )  # fmt: skip
        if any(plan.diverged):
            self._diverge(plan.diverged, at)
        histories, actions, rewards = self._simulate(plan)
        self.memory.add(histories, actions, rewards, plan.sigmas, plan.rule_rows)
        self.iteration += 1
        learning = self.memory.sizes >= self.config.learning_starts
        if learning.any():
            remaining = self.config.progress_remaining(since[0])  # unforced: since = iteration
            # No learner reads another's parameters after its step (learner (i, t) reads its
            # successor's, which steps after it), so every Adam can step at the end, at once.
            c = self.config
            joint = c.optimizer == "adam" and c.gradient_steps == 1 and learning.all()
            joint = joint and c.resolved_engine == "torch"  # numba steps each Adam itself
            for i in range(n):
                for t in range(h):
                    learner = self.learners[i][t]
                    learner._current_progress_remaining = remaining  # for the step size's schedule
                    learner.train(c.gradient_steps, c.batch_size, learning, defer_step=joint)
                    losses = learner.last_losses
                    finite = np.isfinite(losses) | ~learning
                    if not finite.all():
                        why = np.where(finite, "", f"agent {i} at t={t} has a non-finite loss")
                        self._diverge(why, at)
                    self.loss_sums[:, i, t] += np.where(finite & learning, losses, 0.0)
            if joint:
                step_together(
                    [learner.policy.optimizer for chain in self.learners for learner in chain]
                )
            self.loss_counts += learning
        if self.iteration % self.config.target_update_interval == 0:
            for chain in self.learners:
                for learner in chain:
                    learner.sync_target()

    def _simulate(self, plan: Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One episode of every seed by its planned rules
        (:func:`~sb3_sigma.core.simulate.episodes_batch`): the AOH indices and actions ``[K, n, h]``
        and each agent's (scaled) reward ``[K, n, h]``: the sampled (or forced) reward, the same
        for every agent, or with ``expected_rewards`` each agent's expected reward after its AOH
        and action (:attr:`~sb3_sigma.learning.planning.Plan.agent_rewards`)."""
        problem, h, n, K = self.problem, self.config.horizon, self.problem.n_agents, self.n_seeds
        histories, actions, team, joint_actions = episodes_batch(
            problem, plan.rules, self.env_rngs, self.rngs
        )
        if self.forced is not None:
            forced_reward = np.where(joint_actions == np.asarray(self.forced[:h]), 0.0, -10.0)
            team = np.where(self.forcing[:, None], forced_reward, team)
        rewards = np.zeros((K, n, h), dtype=np.float32)
        if plan.agent_rewards is None:
            rewards[...] = (team * self.config.reward_scale)[:, None, :]
        else:
            seeds = np.arange(K)
            for t in range(h):
                for i, table in enumerate(plan.agent_rewards[t]):
                    expected = table[seeds, histories[:, i, t], actions[:, i, t]]
                    rewards[:, i, t] = expected * self.config.reward_scale
        return histories, actions, rewards

    def _diverge(self, why: Sequence[str], at: int) -> None:
        """Stop the seeds that ``why`` names (a reason per seed, ``""`` for none): a lone run
        raises; in a batch the seed's ``results.json`` records it and the others go on.

        :raises DivergedError: a lone run, or the last seed of a batch, diverged.
        """
        for k in [k for k in self.active if why[k]]:
            self.diverged[k], self.diverged_at[k] = str(why[k]), at
            if self.n_seeds > 1:
                self._write_divergence(k)
        self._choose_restarts()
        if any(self.diverged) and (self.n_seeds == 1 or not self.active):
            raise DivergedError(self.diverged[0] if self.n_seeds == 1 else "every seed diverged")

    def _write_divergence(self, k: int) -> None:
        at = self.diverged_at[k]
        message = f"training diverged at iteration {at}: {self.diverged[k]}; {DIVERGENCE_FIXES}"
        self.runs[k].write_results(
            {"run": self.runs[k].name, "status": "diverged", "iteration": at, "error": message,
             "wall_seconds": round(self.wall_seconds, 3)}
        )  # fmt: skip

    # -------------------------------------------------------------------------------- evaluation
    def greedy_plan(self) -> Plan:
        """The greedy joint policies of every seed's networks."""
        return plan_episode(self.problem, self.layouts, self.learners, None, None, strict=False)

    def greedy_policy(self, k: int = 0) -> list[list[np.ndarray]]:
        """Seed ``k``'s greedy joint policy, ``rules[t][i]``."""
        return self.greedy_plan().seed_rules(k)

    def evaluate(self, episodes: int, seeds: Sequence[int] | None = None) -> list[dict | None]:
        """Exact value and simulated mean of the greedy joint policy of every seed still
        training, or of ``seeds`` (indices; ``None`` for any other seed); seed s's episodes are
        drawn from ``default_rng([s, iteration])``."""
        active = self.active if seeds is None else list(seeds)
        plan = self.greedy_plan()
        policies = [[rule[active] for rule in joint] for joint in plan.rules]
        rngs = [np.random.default_rng([self.seeds[k], self.iteration]) for k in active]
        results = evaluate_policies_batch(self.problem, policies, episodes, self.optimum, rngs)
        evaluations: list[dict | None] = [None] * self.n_seeds
        for k, result in zip(active, results, strict=True):
            evaluations[k] = result
        return evaluations

    def _keep_if_best(self, k: int, iteration: int, evaluation: dict, save: bool = True) -> None:
        """Make ``evaluation`` (at ``iteration``) seed ``k``'s best when its exact value beats
        the best so far (:func:`~sb3_sigma.core.evaluation.beats`), saving the networks into
        ``best_models/`` (with ``save``: they are those of ``iteration``). Evaluations of the
        forcing phase never count: the forced policy is not the seed's own."""
        ended = self.force_ended_at[k]
        if ended is None or iteration <= ended:
            return
        best = self.best[k]
        if not beats(evaluation["exact_value"], None if best is None else best["exact_value"]):
            return
        if save:
            self.runs[k].save_models(self.learners, k, best=True)
        self.best[k] = {"iteration": iteration, **{key: evaluation[key] for key in BEST_KEYS}}

    def _maybe_end_forcing(self) -> None:
        """End the forcing phase of every seed whose greedy policy follows the forced one (once
        its memory holds ``learning_starts`` episodes), or that has been forced for
        ``force_max_iterations``: its memory restarts with the true reward."""
        c = self.config
        plan, ended = None, []
        for k in [k for k in self.active if self.force_ended_at[k] is None]:
            reached = False
            if self.memory.sizes[k] >= c.learning_starts:
                plan = self.greedy_plan() if plan is None else plan
                reached = reachable_follows(self.problem, plan.seed_rules(k), self.forced)
            if reached or self.iteration >= c.force_max_iterations:
                self.force_ended_at[k], self.force_reached[k] = self.iteration, reached
                ended.append(k)
        if ended:
            self.memory.clear(ended)

    # ---------------------------------------------------------------------------------- the loop
    def train(self, on_evaluation: EvaluationCallback | None = None) -> list[dict]:
        """Run to the end of the budget, writing TensorBoard events, checkpoints, models and
        ``results.json``; returns every seed's results.

        :param on_evaluation: called after every periodic evaluation with the trainer and each
            seed's evaluation (``None`` for a seed that diverged); an exception it raises ends
            training there and propagates (``sb3-sigma tune`` prunes trials this way), leaving
            the TensorBoard events written so far and no ``results.json``.

        :raises DivergedError: training diverged (a lone run, or any seed of a batch once the
            others have finished); the seed's ``results.json`` then has status ``"diverged"``
            and the last checkpoint is left as it was.
        """
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        c = self.config
        self._started = time.time() - self._previous_seconds
        writers = {
            k: SummaryWriter(str(self.runs[k].tensorboard), purge_step=self.iteration + 1)
            for k in self.active
        }
        tick, tick_iteration = time.time(), self.iteration
        bar = tqdm(
            total=self.total_iterations, initial=self.iteration, disable=not c.progress,
            unit="it", dynamic_ncols=True, file=sys.stderr,
        )  # fmt: skip
        try:
            while self.active and self.iteration < self.total_iterations:
                self.run_iteration()
                bar.update(1)
                for k in [k for k in writers if self.diverged[k]]:
                    writers.pop(k).close()
                if self.iteration % c.eval_interval == 0:
                    if self.forcing.any():
                        self._maybe_end_forcing()
                        bar.total = self.total_iterations
                    now = time.time()
                    speed = (self.iteration - tick_iteration) / max(now - tick, 1e-9)
                    tick, tick_iteration = now, self.iteration
                    evaluations = self._log_evaluation(writers, bar, speed)
                    self.folder.write_progress(self.iteration, self.total_iterations, speed)
                    if on_evaluation is not None:
                        on_evaluation(self, evaluations)
                ending = [k for k in self.active if self.iteration >= self.end_of(k)]
                if ending and len(ending) < len(self.active):  # the last ones finish below
                    self.finish(ending)
                    for k in ending:
                        writers.pop(k).close()
                if c.checkpoint_interval and self.iteration % c.checkpoint_interval == 0:
                    self.folder.save_checkpoint(self.state_dict())
        except DivergedError:
            # The iteration that diverged never counted; the last checkpoint stays as it was.
            if self.n_seeds == 1:
                self._write_divergence(0)
                message = self.runs[0].read_results()["error"]
                raise DivergedError(message) from None
        finally:
            bar.close()
            for writer in writers.values():
                writer.flush()
                writer.close()
        if self.active:
            self.finish(self.active)
        results = self.seed_results()
        self.folder.progress.unlink(missing_ok=True)  # it tells how far a run that trains is
        if any(self.diverged):
            seeds = [self.seeds[k] for k, why in enumerate(self.diverged) if why]
            first = self.diverged.index(next(why for why in self.diverged if why))
            raise DivergedError(
                f"{len(seeds)} of {self.n_seeds} seeds diverged (seed "
                f"{', '.join(map(str, seeds))}; seed {self.seeds[first]} at iteration "
                f"{self.diverged_at[first]}: {self.diverged[first]}); their results.json say so, "
                f"the other seeds finished; {DIVERGENCE_FIXES}"
            )
        return results

    @property
    def wall_seconds(self) -> float:
        """Seconds spent training, over every session of the run."""
        started = getattr(self, "_started", None)
        return self._previous_seconds if started is None else time.time() - started

    _previous_seconds = 0.0

    @property
    def total_iterations(self) -> int:
        """The budget, plus the forcing phase when there is one: the iteration at which the
        last seed still training ends (at most; while a seed is forced, the latest it can)."""
        if self.forced is None:
            return self.config.iterations
        return max((self.end_of(k) for k in self.active), default=self.iteration)

    def _log_evaluation(self, writers: dict, bar, speed: float) -> list[dict | None]:
        evaluations = self.evaluate(self.config.eval_episodes)
        step = self.iteration
        means = self.loss_sums / np.maximum(self.loss_counts, 1)[:, None, None]
        for k, writer in writers.items():
            result = evaluations[k]
            writer.add_scalar("eval/mean_reward", result["mean_reward"], step)
            writer.add_scalar("eval/exact_value", result["exact_value"], step)
            writer.add_scalar("eval/equilibrium", float(result["equilibrium"]), step)
            if result["optimal"] is not None:
                writer.add_scalar("eval/optimal", float(result["optimal"]), step)
            writer.add_scalar("time/iterations_per_second", speed, step)
            if self.forced is not None:
                writer.add_scalar("force/active", float(self.forcing[k]), step)
            if self.loss_counts[k]:
                for i, chain in enumerate(means[k]):
                    for t, mean in enumerate(chain):
                        writer.add_scalar(f"loss/agent{i}_t{t}", mean, step)
        self.loss_sums[:] = 0.0
        self.loss_counts[:] = 0
        for k in self.active:
            self.history[k].append({"iteration": step, **evaluations[k]})
            self._keep_if_best(k, step, evaluations[k])
        running = [evaluations[k] for k in self.active]
        bar.set_postfix(progress_fields(running, self.n_seeds, sum(self.finished)))
        return evaluations

    def finish(self, seeds: Sequence[int]) -> None:
        """Save the models and final evaluation of seeds ``seeds`` (indices of running seeds,
        at the end of their budgets) as their ``results.json`` (:attr:`results`); a seed whose
        ``results.json`` of this iteration exists already is left as it is. The checkpoint is
        saved once no seed is left training."""
        evaluations = self.evaluate(self.config.final_eval_episodes, seeds)
        for k in seeds:
            run = self.runs[k]
            written = run.read_results()  # by a batch killed while it finished, then resumed
            if written is not None and written.get("iterations") == self.iteration:
                self.results[k] = written
                continue
            run.save_models(self.learners, k)
            self._keep_if_best(k, self.iteration, evaluations[k])  # when not evaluated before
            result = {
                "run": run.name,
                "status": "finished",
                "iterations": self.iteration,
                "final_episodes": self.config.final_eval_episodes,
                **evaluations[k],
                "optimum": self.optimum,
                "wall_seconds": round(self.wall_seconds, 3),
                "seeds_in_process": self.n_seeds,
                "force_phase_iterations": self.force_ended_at[k] if self.forced else None,
                "best": self.best[k],
                "thesis_budget": is_thesis_budget(self.config),
            }
            run.write_results(result)
            self.results[k] = result
        self._choose_restarts()
        if self.config.checkpoint_interval and not self.active:
            self.folder.save_checkpoint(self.state_dict())

    def _choose_restarts(self) -> None:
        """Give every seed whose restarts have all ended (finished or diverged) the best
        restart's models and results (:func:`~sb3_sigma.learning.restarts.write_chosen`), once."""
        M = self.config.restarts
        if M == 1:
            return
        for j, run in enumerate(self.seed_runs):
            members = range(j * M, (j + 1) * M)
            ended = all(self.results[k] is not None or self.diverged[k] for k in members)
            if ended and not run.results.is_file():
                restarts = [self.runs[k] for k in members]
                write_chosen(run, restarts, [self.seeds[k] for k in members])

    def seed_results(self) -> list[dict]:
        """The results of every seed that finished: its ``results.json`` (with restarts, the
        chosen restart's)."""
        if self.config.restarts == 1:
            return [result for result in self.results if result is not None]
        written = (run.read_results() for run in self.seed_runs)
        return [r for r in written if r is not None and r.get("status") == "finished"]

    # --------------------------------------------------------------------- saving and restoring
    def state_dict(self) -> dict:
        """Everything the run needs to continue bit for bit, each component's own state."""
        return {
            "iteration": self.iteration,
            "seeds": self.seeds,
            "force_ended_at": self.force_ended_at,
            "force_reached": self.force_reached,
            "finished": self.finished,
            "diverged": self.diverged,
            "diverged_at": self.diverged_at,
            "learners": [[learner.state_dict() for learner in chain] for chain in self.learners],
            "memory": self.memory.state_dict(),
            "rngs": [rng.bit_generator.state for rng in self.rngs],
            "env_rngs": [rng.bit_generator.state for rng in self.env_rngs],
            "torch_rng": th.get_rng_state(),
            "loss_sums": self.loss_sums,
            "loss_counts": self.loss_counts,
            "history": self.history,
            "wall_seconds": self.wall_seconds,
        }

    def load_state_dict(self, state: dict) -> None:
        if state.get("seeds", self.seeds) != self.seeds:
            raise RunError(
                f"{self.folder.checkpoint} holds seeds {state['seeds']}, not {self.seeds}; "
                "resume the folder it was written in"
            )
        self.iteration = state["iteration"]
        self.force_ended_at = _seed_list(state["force_ended_at"], self.n_seeds)
        self.force_reached = _seed_list(state["force_reached"], self.n_seeds)
        finished = state.get("finished", [False] * self.n_seeds)
        self.results = [
            run.read_results() if done else None
            for run, done in zip(self.runs, finished, strict=True)
        ]
        self.diverged, self.diverged_at = list(state["diverged"]), list(state["diverged_at"])
        for chain, saved_chain in zip(self.learners, state["learners"], strict=True):
            for learner, saved in zip(chain, saved_chain, strict=True):
                learner.load_state_dict(saved)
        self.memory.load_state_dict(state["memory"])
        for rng, saved in zip(self.rngs, state["rngs"], strict=True):
            rng.bit_generator.state = saved
        for rng, saved in zip(self.env_rngs, state["env_rngs"], strict=True):
            rng.bit_generator.state = saved
        th.set_rng_state(state["torch_rng"])
        self.loss_sums = state["loss_sums"]
        self.loss_counts = np.broadcast_to(state["loss_counts"], (self.n_seeds,)).astype(np.int64)
        self.history = state["history"]
        self.best = [None] * self.n_seeds
        for k, entries in enumerate(self.history):  # the choices made up to the checkpoint
            for entry in entries:
                self._keep_if_best(k, entry["iteration"], entry, save=False)
        self._previous_seconds = float(state["wall_seconds"])


def _seed_list(saved, n_seeds: int) -> list:
    """A checkpoint's per-seed list (one value for every seed in checkpoints written before
    each seed had its own forcing phase)."""
    return list(saved) if isinstance(saved, list) else [saved] * n_seeds


def progress_fields(evaluations: Sequence[dict], n_seeds: int, finished: int = 0) -> dict[str, str]:
    """What the progress bar shows of the latest evaluation: a lone run's simulated mean, exact
    value, optimality and equilibrium; for a batch how many of the seeds still training are
    optimal now and the best and worst exact values (and how many finished or diverged)."""
    if n_seeds == 1 and evaluations:
        (result,) = evaluations
        return {
            "eval": f"{result['mean_reward']:.2f}", "exact": f"{result['exact_value']:.4f}",
            "opt": str(result["optimal"]), "eq": str(result["equilibrium"]),
        }  # fmt: skip
    exact = [result["exact_value"] for result in evaluations]
    fields = {
        "optimal": f"{sum(bool(result['optimal']) for result in evaluations)}/{len(evaluations)}",
        "best": f"{max(exact):.4f}" if exact else "-",
        "worst": f"{min(exact):.4f}" if exact else "-",
    }
    if finished:
        fields["finished"] = str(finished)
    if len(evaluations) + finished < n_seeds:
        fields["diverged"] = str(n_seeds - len(evaluations) - finished)
    return fields
