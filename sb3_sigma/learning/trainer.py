"""The lockstep trainer: all 2h learners (n agents x h timesteps) trained one episode at a time.

One iteration (SPEC section 3, thesis Alg. 4, DESIGN "the data's path"):

1. **Plan.** For t = 0..h-1 and each agent, the decision rule is reconstructed from the agent's
   network in one batched forward pass over all its histories (Alg. 2), shaped by the exploration
   strategy; sigma_{t+1} follows from sigma_t and the joint rule (Eq. 3.1.15)
   (:mod:`sb3_sigma.learning.planning`).
2. **Simulate.** The agents act by their planned rules; the episode is stepped by
   :func:`~sb3_sigma.core.simulate.transition`, the dynamics (and draws) of the PettingZoo
   :class:`~sb3_sigma.core.env.DecPOMDPEnv`.
3. **Store.** The episode goes once into the shared
   :class:`~sb3_sigma.learning.replay.EpisodeMemory`.
4. **Learn.** Once the memory holds ``learning_starts`` episodes every learner takes one gradient
   step; every ``target_update_interval`` iterations all target networks are copied.
5. **Watch.** Every ``eval_interval`` iterations: the greedy plan's exact value, a simulated
   mean, whether it is optimal and an equilibrium, TD losses and speed, to TensorBoard.

A non-finite loss or Q-value stops the run (:class:`~sb3_sigma.errors.DivergedError`): the last
checkpoint and the TensorBoard events stay as they were, and ``results.json`` records the
``"diverged"`` status.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch as th
from gymnasium.utils import seeding

from ..core.evaluation import evaluate_policy, known_optimum
from ..core.forcing import parse_forced_policy, reachable_follows
from ..core.histories import extend_aoh
from ..core.problems import load_problem
from ..core.simulate import sample_rows, transition
from ..errors import ConfigError, DivergedError, RunError
from .config import RunConfig, flag, is_thesis_budget
from .exploration import Exploration
from .footprint import check_run_size
from .learners import build_learners, build_views, layouts_of, new_memory
from .planning import greedy_policy, plan_episode
from .runs import RunFolder

#: What a run that diverged can change; the one line of a divergence names them.
DIVERGENCE_FIXES = "lower --learning-rate or --reward-scale, or set --max-grad-norm or --loss huber"


class Trainer:
    """Trains every learner of one run and writes its run folder.

    Make one with :meth:`create` (a new run folder) or :meth:`resume` (from a checkpoint).

    :param config: the run settings.
    :param folder: the run folder it writes (a :class:`RunFolder` or its path).
    """

    def __init__(self, config: RunConfig, folder: RunFolder | str | Path) -> None:
        self.config = config.validate()
        self.folder = folder if isinstance(folder, RunFolder) else RunFolder(Path(folder))
        problem = load_problem(config.problem, config.discount)
        check_run_size(problem, config)
        th.set_num_threads(config.torch_threads)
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
        self.memory = new_memory(problem, config, self.layouts)
        self.learners = build_learners(self.views, config, self.memory)
        self.exploration = Exploration(config.exploration, config.epsilon)
        self.rng = np.random.default_rng(config.seed)
        # The simulator's generator as PettingZoo's DecPOMDPEnv.reset(seed=seed) leaves it (it
        # draws a start state), so that runs keep the numbers of the trainer that stepped it.
        self.env_rng = seeding.np_random(config.seed)[0]
        sample_rows(problem.b0[None], self.env_rng)
        self.optimum = known_optimum(problem, h)
        self.iteration = 0
        self.force_ended_at: int | None = None if self.forced else 0
        self.force_reached: bool | None = None
        self.loss_sums = np.zeros((n, h))
        self.loss_counts = 0
        self.history: list[dict] = []

    @classmethod
    def create(cls, config: RunConfig, command: Sequence[str]) -> Trainer:
        """A trainer writing a new run folder ``<log_dir>/<run name>``.

        Everything is checked and built before the folder is made.

        :raises RunError: the folder exists already (nothing in it is touched).
        """
        config.validate()
        if Path(config.problem).is_file():
            config.problem = str(Path(config.problem).resolve())
        folder = RunFolder(Path(config.log_dir) / config.run_name())
        folder.ensure_new()
        trainer = cls(config, folder)
        folder.create(config, command)
        return trainer

    @classmethod
    def resume(cls, run_dir: str | Path) -> Trainer:
        """A trainer restored from the last checkpoint of ``run_dir``.

        :raises RunError: no checkpoint, or the run already ended.
        """
        folder = RunFolder(Path(run_dir))
        config = folder.read_config()
        ended = folder.read_results()
        if ended is not None and ended.get("status") == "diverged":
            raise RunError(
                f"{folder.path} already ended: training diverged at iteration "
                f"{ended.get('iteration')}; start a new run with other settings"
            )
        state = folder.load_checkpoint()
        trainer = cls(config, folder)
        trainer.load_state_dict(state)
        if trainer.iteration >= trainer.total_iterations and folder.results.is_file():
            raise RunError(f"{folder.path} already finished ({trainer.iteration} iterations)")
        return trainer

    # ----------------------------------------------------------------------------- one iteration
    @property
    def forcing(self) -> bool:
        return self.force_ended_at is None

    def run_iteration(self) -> None:
        """Plan, simulate, store and learn one episode (the five steps of the module docstring).

        :raises DivergedError: a non-finite Q-value or loss, naming the learner.
        """
        problem, h, n = self.problem, self.config.horizon, self.problem.n_agents
        plan = plan_episode(problem, self.layouts, self.learners, self.exploration, [self.rng])
        rules = plan.seed_rules(0)
        state = sample_rows(problem.b0[None], self.env_rng)
        current = np.zeros(n, dtype=np.int64)
        histories = np.zeros((n, h), dtype=np.int64)
        actions = np.zeros((n, h), dtype=np.int64)
        rewards = np.zeros(h, dtype=np.float32)
        for t in range(h):
            histories[:, t] = current
            for i in range(n):
                actions[i, t] = sample_rows(rules[t][i][current[i : i + 1]], self.rng)[0]
            joint_action = problem.joint_action(actions[:, t])
            reward, state, joint_observation = transition(
                problem, state, np.array([joint_action]), [self.env_rng]
            )
            r = float(reward[0])
            if self.forcing:
                r = 0.0 if joint_action == self.forced[t] else -10.0
            rewards[t] = r * self.config.reward_scale
            obs = problem.individual_observations(int(joint_observation[0]))
            for i in range(n):
                A, O = problem.n_actions[i], problem.n_observations[i]
                current[i] = extend_aoh(current[i], actions[i, t], obs[i], A, O)
        self.memory.add(histories[None], actions[None], rewards[None], plan.sigmas, plan.rule_rows)
        self.iteration += 1
        if self.memory.size >= self.config.learning_starts:
            for i in range(n):
                for t in range(h):
                    learner = self.learners[i][t]
                    learner.train(gradient_steps=1, batch_size=self.config.batch_size)
                    if not math.isfinite(learner.last_loss):
                        raise DivergedError(f"agent {i} at t={t} has a non-finite loss")
                    self.loss_sums[i, t] += learner.last_loss
            self.loss_counts += 1
        if self.iteration % self.config.target_update_interval == 0:
            for chain in self.learners:
                for learner in chain:
                    learner.sync_target()

    # -------------------------------------------------------------------------------- evaluation
    def greedy_policy(self) -> list[list[np.ndarray]]:
        return greedy_policy(self.problem, self.layouts, self.learners)

    def evaluate(self, episodes: int) -> dict:
        """Exact value and simulated mean of the greedy joint policy."""
        return evaluate_policy(
            self.problem, self.greedy_policy(), episodes, self.optimum,
            rng=np.random.default_rng([self.config.seed, self.iteration]),
        )  # fmt: skip

    def _maybe_end_forcing(self) -> None:
        c = self.config
        reached = self.memory.size >= c.learning_starts and reachable_follows(
            self.problem, self.greedy_policy(), self.forced
        )
        if reached or self.iteration >= c.force_max_iterations:
            self.force_ended_at = self.iteration
            self.force_reached = reached
            self.memory.clear()

    # ---------------------------------------------------------------------------------- the loop
    def train(self) -> dict:
        """Run to the end of the budget, writing TensorBoard events, checkpoints, models and
        ``results.json``; returns the results.

        :raises DivergedError: training diverged; ``results.json`` then has status
            ``"diverged"`` and the last checkpoint is left as it was.
        """
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        c = self.config
        writer = SummaryWriter(str(self.folder.tensorboard), purge_step=self.iteration + 1)
        start, tick, tick_iteration = time.time(), time.time(), self.iteration
        bar = tqdm(
            total=self.total_iterations, initial=self.iteration, disable=not c.progress,
            unit="it", dynamic_ncols=True, file=sys.stderr,
        )  # fmt: skip
        try:
            while self.iteration < self.total_iterations:
                self.run_iteration()
                bar.update(1)
                if self.iteration % c.eval_interval == 0:
                    if self.forcing:
                        self._maybe_end_forcing()
                    now = time.time()
                    speed = (self.iteration - tick_iteration) / max(now - tick, 1e-9)
                    tick, tick_iteration = now, self.iteration
                    self._log_evaluation(writer, bar, speed)
                if c.checkpoint_interval and self.iteration % c.checkpoint_interval == 0:
                    self.folder.save_checkpoint(self.state_dict())
        except DivergedError as error:
            # The iteration that diverged never counted; the last checkpoint stays as it was.
            at = self.iteration + 1
            message = f"training diverged at iteration {at}: {error}; {DIVERGENCE_FIXES}"
            self.folder.write_results(
                {"run": self.folder.name, "status": "diverged", "iteration": at,
                 "error": message, "wall_seconds": round(time.time() - start, 3)}
            )  # fmt: skip
            raise DivergedError(message) from None
        finally:
            bar.close()
            writer.flush()
            writer.close()
        return self.finish(time.time() - start)

    @property
    def total_iterations(self) -> int:
        """The budget, plus the forcing phase when there is one."""
        if self.forced is None:
            return self.config.iterations
        if self.force_ended_at is None:
            return self.config.iterations + self.config.force_max_iterations
        return self.force_ended_at + self.config.iterations

    def _log_evaluation(self, writer, bar, speed: float) -> None:
        result = self.evaluate(self.config.eval_episodes)
        step = self.iteration
        writer.add_scalar("eval/mean_reward", result["mean_reward"], step)
        writer.add_scalar("eval/exact_value", result["exact_value"], step)
        writer.add_scalar("eval/equilibrium", float(result["equilibrium"]), step)
        if result["optimal"] is not None:
            writer.add_scalar("eval/optimal", float(result["optimal"]), step)
        writer.add_scalar("time/iterations_per_second", speed, step)
        if self.forced is not None:
            writer.add_scalar("force/active", float(self.forcing), step)
        if self.loss_counts:
            for i, chain in enumerate(self.loss_sums):
                for t, total in enumerate(chain):
                    writer.add_scalar(f"loss/agent{i}_t{t}", total / self.loss_counts, step)
            self.loss_sums[:] = 0.0
            self.loss_counts = 0
        self.history.append({"iteration": step, **result})
        bar.set_postfix(
            eval=f"{result['mean_reward']:.2f}", exact=f"{result['exact_value']:.4f}",
            opt=result["optimal"], eq=result["equilibrium"],
        )  # fmt: skip

    def finish(self, seconds: float) -> dict:
        """Save the models and the final evaluation as ``results.json``."""
        self.folder.save_models(self.learners)
        result = self.evaluate(self.config.final_eval_episodes)
        results = {
            "run": self.folder.name,
            "status": "finished",
            "iterations": self.iteration,
            "final_episodes": self.config.final_eval_episodes,
            **result,
            "optimum": self.optimum,
            "wall_seconds": round(seconds, 3),
            "force_phase_iterations": self.force_ended_at if self.forced else None,
            "thesis_budget": is_thesis_budget(self.config),
        }
        self.folder.write_results(results)
        if self.config.checkpoint_interval:
            self.folder.save_checkpoint(self.state_dict())
        return results

    # --------------------------------------------------------------------- saving and restoring
    def state_dict(self) -> dict:
        """Everything the run needs to continue bit for bit, each component's own state."""
        return {
            "iteration": self.iteration,
            "force_ended_at": self.force_ended_at,
            "force_reached": self.force_reached,
            "learners": [[learner.state_dict() for learner in chain] for chain in self.learners],
            "memory": self.memory.state_dict(),
            "rng": self.rng.bit_generator.state,
            "env_rng": self.env_rng.bit_generator.state,
            "torch_rng": th.get_rng_state(),
            "loss_sums": self.loss_sums,
            "loss_counts": self.loss_counts,
            "history": self.history,
        }

    def load_state_dict(self, state: dict) -> None:
        self.iteration = state["iteration"]
        self.force_ended_at = state["force_ended_at"]
        self.force_reached = state["force_reached"]
        for chain, saved_chain in zip(self.learners, state["learners"], strict=True):
            for learner, saved in zip(chain, saved_chain, strict=True):
                learner.load_state_dict(saved)
        self.memory.load_state_dict(state["memory"])
        self.rng.bit_generator.state = state["rng"]
        self.env_rng.bit_generator.state = state["env_rng"]
        th.set_rng_state(state["torch_rng"])
        self.loss_sums = state["loss_sums"]
        self.loss_counts = state["loss_counts"]
        self.history = state["history"]
