"""The lockstep trainer: all 2h learners (n agents x h timesteps) trained one episode at a time.

One iteration (SPEC section 3, thesis Alg. 4, DESIGN "the data's path"):

1. **Plan.** For t = 0..h-1 and each agent, the decision rule is reconstructed from the agent's
   network in one batched forward pass over all its histories (Alg. 2), shaped by the exploration
   strategy; sigma_{t+1} follows from sigma_t and the joint rule (Eq. 3.1.15). Planning the whole
   episode first is exact: Q^i_t is only trained after step t and every target network only
   changes every C iterations, so nothing the plan depends on changes during the episode.
2. **Simulate.** The agents act by their planned rules in the PettingZoo simulator.
3. **Store.** The episode goes once into the shared :class:`~sb3_sigma.memory.EpisodeMemory`.
4. **Learn.** Once the memory holds ``learning_starts`` episodes every learner takes one gradient
   step; every ``target_update_interval`` iterations all target networks are copied.
5. **Watch.** Every ``eval_interval`` iterations: the greedy plan's exact value, a simulated
   mean, whether it is optimal and an equilibrium, TD losses and speed, to TensorBoard.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch as th

from wrappers.views import AgentTimestepView

from .config import ConfigError, RunConfig
from .dqn import NextStepDQN, link_successors
from .env import DecPOMDPEnv, sample_rows, simulate_returns
from .exploration import Exploration, one_hot_rule
from .histories import extend_aoh
from .memory import EpisodeMemory
from .policy import evaluate, is_equilibrium
from .problem import DecPOMDP, load_problem
from .statistic import SigmaTracker, sigma_sequence

CHECKPOINT = "checkpoint.pt"
MODELS = "models"
_EMPTY = np.zeros(0, dtype=np.float32)

#: Published optimal values of the built-in Dec-Tiger, undiscounted (SPEC section 1).
DECTIGER_OPTIMUM = {1: -2.0, 2: -4.0, 3: 5.190812, 4: 4.8028, 5: 7.0265}


#: A policy is called optimal when its exact value is within this of the optimum (the published
#: Dec-Tiger values have 4 decimals).
OPTIMAL_TOLERANCE = 1e-4


class RunError(RuntimeError):
    """A run folder that is missing, incomplete or does not match its config."""


@dataclass
class Plan:
    """One episode's decision rules and contexts.

    :param rules: ``rules[t][i]`` is agent i's rule at t, ``[n_aoh, A^i]``.
    :param sigmas: flattened float32 sigma_t per step (``None`` for i-DQN).
    :param rule_rows: flattened float32 rules of agents 0..n-2 per step (``None`` unless
        sigma-delta-DQN).
    """

    rules: list[list[np.ndarray]]
    sigmas: list[np.ndarray] | None
    rule_rows: list[np.ndarray] | None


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
            )
            for t in range(config.horizon)
        ]
        for i in range(problem.n_agents)
    ]


def plan_episode(
    problem: DecPOMDP,
    views: Sequence[Sequence[AgentTimestepView]],
    learners: Sequence[Sequence[NextStepDQN]],
    exploration: Exploration | None,
    rng: np.random.Generator | None,
) -> Plan:
    """Reconstruct every step's joint rule from the networks (Alg. 2) and roll sigma forward.

    :param exploration: shapes the rules; ``None`` gives the greedy plan (and draws nothing).
    """
    n, horizon = problem.n_agents, len(views[0])
    first = views[0][0]
    sees_sigma, sees_rules = first.sees_sigma, first.sees_rules
    explore = exploration.draw(horizon, n, rng) if exploration is not None else None
    tracker = SigmaTracker(problem, first.statistic) if sees_sigma else None
    rules, sigmas, rule_rows = [], [] if sees_sigma else None, [] if sees_rules else None
    for t in range(horizon):
        sigma_row = tracker.sigma.ravel().astype(np.float32) if sees_sigma else None
        joint, earlier = [], []
        for i in range(n):
            view = views[i][t]
            context = view.context(sigma_row, np.concatenate(earlier) if earlier else _EMPTY)
            q = learners[i][t].history_q_values(
                th.from_numpy(view.history_table), th.from_numpy(context)
            )
            greedy = q.argmax(dim=1).numpy()
            A = problem.n_actions[i]
            if exploration is None:
                rule = one_hot_rule(greedy, A)
            else:
                rule = exploration.rule(greedy, A, bool(explore[t, i]), rng)
            joint.append(rule)
            if sees_rules and i < n - 1:
                earlier.append(rule.ravel().astype(np.float32))
        rules.append(joint)
        if sees_sigma:
            sigmas.append(sigma_row)
            if t + 1 < horizon:
                tracker.step(joint)
        if sees_rules:
            rule_rows.append(np.concatenate(earlier) if earlier else _EMPTY)
    return Plan(rules, sigmas, rule_rows)


def greedy_policy(
    problem: DecPOMDP,
    views: Sequence[Sequence[AgentTimestepView]],
    learners: Sequence[Sequence[NextStepDQN]],
) -> list[list[np.ndarray]]:
    """The greedy joint policy of the networks (no exploration), ``rules[t][i]``."""
    return plan_episode(problem, views, learners, None, None).rules


def known_optimum(problem: DecPOMDP, horizon: int) -> float | None:
    """The optimal value when it is published (built-in Dec-Tiger) or cheap to compute."""
    builtin_dectiger = problem.name == "dectiger" and problem.source == "built-in"
    if builtin_dectiger and problem.discount == 1.0 and horizon in DECTIGER_OPTIMUM:
        return DECTIGER_OPTIMUM[horizon]
    from .solve import EnumerationTooLarge, solve

    try:
        return solve(problem, horizon, max_policies=5_000).value
    except EnumerationTooLarge:
        return None


def parse_forced_policy(problem: DecPOMDP, names: Sequence[str]) -> list[int]:
    """Joint action per step of the open-loop policy in which every agent takes ``names[t]``.

    An action is given by its name, a unique prefix, or the initials of its hyphenated parts
    (``OL`` for ``open-left``, ``Li`` for ``listen``), case-insensitively.
    """
    joint = []
    for t, name in enumerate(names):
        actions = [
            _resolve_action(problem.action_names[i], name, t) for i in range(problem.n_agents)
        ]
        joint.append(problem.joint_action(actions))
    return joint


def _resolve_action(action_names: Sequence[str], given: str, t: int) -> int:
    key = given.strip().lower()
    lowered = [a.lower() for a in action_names]
    if key in lowered:
        return lowered.index(key)
    initials = [
        "".join(part[0] for part in a.replace("_", "-").split("-") if part) for a in lowered
    ]
    matches = [k for k, a in enumerate(initials) if a == key]
    if len(matches) != 1:
        matches = [k for k, a in enumerate(lowered) if a.startswith(key)]
    if len(matches) != 1:
        raise ConfigError(
            f"--force-policy step {t}: {given!r} names no single action; actions are "
            f"{', '.join(action_names)}"
        )
    return matches[0]


def reachable_follows(
    problem: DecPOMDP, rules: Sequence[Sequence[np.ndarray]], joint: Sequence[int]
) -> bool:
    """Whether, on every history the greedy rules reach, every agent takes the forced action."""
    sigmas = sigma_sequence(problem, rules)
    for t, joint_rule in enumerate(rules):
        forced = problem.individual_actions(joint[t])
        n_aoh = [len(rule) for rule in joint_rule]
        weights = sigmas[t].reshape(problem.n_states, *n_aoh)
        for i, rule in enumerate(joint_rule):
            others = tuple(k for k in range(weights.ndim) if k != i + 1)
            reached = weights.sum(axis=others) > 0
            if not np.all(rule[reached, forced[i]] == 1.0):
                return False
    return True


class Trainer:
    """Trains every learner of one run and writes its run folder.

    :param config: the run settings.
    :param run_dir: the run folder (see :func:`sb3_sigma.runs.create_run` and
        :func:`sb3_sigma.runs.resume_run`, which also write and check its config).
    """

    def __init__(self, config: RunConfig, run_dir: Path) -> None:
        self.config = config.validate()
        self.run_dir = Path(run_dir)
        th.set_num_threads(config.torch_threads)
        problem = load_problem(config.problem, config.discount)
        self.problem = problem
        self.forced = (
            parse_forced_policy(problem, config.force_policy) if config.force_policy else None
        )
        h, n = config.horizon, problem.n_agents
        self.views = build_views(problem, config)
        self.learners = [
            [
                self._make_learner(self.views[i][t], seed=config.seed * 1_000 + i * h + t)
                for t in range(h)
            ]
            for i in range(n)
        ]
        link_successors(self.learners)
        sigma_sizes = [v.sigma_size for v in self.views[0]] if config.uses_sigma else None
        rule_sizes = (
            [self.views[n - 1][t].rule_size for t in range(h)] if config.uses_rules else None
        )
        self.memory = EpisodeMemory(config.buffer_size, n, h, sigma_sizes, rule_sizes)
        for i in range(n):
            for t in range(h):
                successor = self.views[i][t + 1].features if t + 1 < h else None
                self.learners[i][t].replay_buffer.bind(
                    self.memory, i, t, self.views[i][t].features, successor,
                    seed=config.seed * 7_919 + i * h + t,
                )  # fmt: skip
        self.exploration = Exploration(config.exploration, config.epsilon)
        self.rng = np.random.default_rng(config.seed)
        self.env = DecPOMDPEnv(problem, h)
        self.env.reset(seed=config.seed)
        self.optimum = known_optimum(problem, h)
        self.iteration = 0
        self.force_ended_at: int | None = None if self.forced else 0
        self.force_reached: bool | None = None
        self.loss_sums = np.zeros((n, h))
        self.loss_counts = 0
        self.history: list[dict] = []

    def _make_learner(self, view: AgentTimestepView, seed: int) -> NextStepDQN:
        c = self.config
        hidden = c.hidden_size(view.t)
        return NextStepDQN(
            "MlpPolicy",
            view,
            loss=c.loss,
            learning_rate=c.learning_rate,
            buffer_size=c.buffer_size,
            learning_starts=c.learning_starts,
            batch_size=c.batch_size,
            gamma=c.gamma,
            target_update_interval=c.target_update_interval,
            exploration_initial_eps=c.epsilon,
            exploration_final_eps=c.epsilon,
            max_grad_norm=math.inf if c.max_grad_norm is None else c.max_grad_norm,
            policy_kwargs={
                "net_arch": [hidden] if hidden > 0 else [],
                "optimizer_class": th.optim.RMSprop,
            },
            seed=seed,
            device="cpu",
        )

    # ----------------------------------------------------------------------------- one iteration
    @property
    def forcing(self) -> bool:
        return self.force_ended_at is None

    def run_iteration(self) -> None:
        """Plan, simulate, store and learn one episode (the five steps of the module docstring)."""
        problem, h, n = self.problem, self.config.horizon, self.problem.n_agents
        plan = plan_episode(problem, self.views, self.learners, self.exploration, self.rng)
        self.env.reset()
        names = self.env.possible_agents
        current = np.zeros(n, dtype=np.int64)
        histories = np.zeros((n, h), dtype=np.int64)
        actions = np.zeros((n, h), dtype=np.int64)
        rewards = np.zeros(h, dtype=np.float32)
        for t in range(h):
            histories[:, t] = current
            for i in range(n):
                actions[i, t] = sample_rows(plan.rules[t][i][current[i : i + 1]], self.rng)[0]
            obs, reward, *_ = self.env.step({names[i]: int(actions[i, t]) for i in range(n)})
            r = reward[names[0]]
            if self.forcing:
                r = 0.0 if problem.joint_action(actions[:, t]) == self.forced[t] else -10.0
            rewards[t] = r * self.config.reward_scale
            for i in range(n):
                A, O = problem.n_actions[i], problem.n_observations[i]
                current[i] = extend_aoh(current[i], actions[i, t], obs[names[i]], A, O)
        self.memory.add(histories, actions, rewards, plan.sigmas, plan.rule_rows)
        self.iteration += 1
        if self.memory.size >= self.config.learning_starts:
            for i in range(n):
                for t in range(h):
                    learner = self.learners[i][t]
                    learner.train(gradient_steps=1, batch_size=self.config.batch_size)
                    self.loss_sums[i, t] += learner.last_loss
            self.loss_counts += 1
        if self.iteration % self.config.target_update_interval == 0:
            for chain in self.learners:
                for learner in chain:
                    learner.sync_target()

    # -------------------------------------------------------------------------------- evaluation
    def greedy_policy(self) -> list[list[np.ndarray]]:
        return greedy_policy(self.problem, self.views, self.learners)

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
        ``results.json``; returns the results."""
        from torch.utils.tensorboard import SummaryWriter
        from tqdm import tqdm

        c = self.config
        writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.iteration + 1)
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
                    self.save_checkpoint()
        finally:
            bar.close()
        writer.flush()
        results = self.finish(time.time() - start)
        writer.close()
        return results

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
        self.save_models()
        result = self.evaluate(self.config.final_eval_episodes)
        results = {
            "run": self.run_dir.name,
            "iterations": self.iteration,
            "final_episodes": self.config.final_eval_episodes,
            **result,
            "optimum": self.optimum,
            "wall_seconds": round(seconds, 3),
            "force_phase_iterations": self.force_ended_at if self.forced else None,
            "thesis_budget": self.config.iterations == 1_000_000,
        }
        _atomic_write_text(self.run_dir / "results.json", json.dumps(results, indent=2) + "\n")
        if self.config.checkpoint_interval:
            self.save_checkpoint()
        return results

    # --------------------------------------------------------------------- saving and restoring
    def save_models(self) -> None:
        """One standard SB3 zip per (agent, timestep): ``models/agent{i}_t{t}.zip``."""
        folder = self.run_dir / MODELS
        folder.mkdir(parents=True, exist_ok=True)
        for i, chain in enumerate(self.learners):
            for t, learner in enumerate(chain):
                final = folder / f"agent{i}_t{t}.zip"
                partial = folder / f"agent{i}_t{t}.partial.zip"
                learner.save(partial)
                os.replace(partial, final)

    def save_checkpoint(self) -> None:
        """Everything the run needs to continue bit for bit, written atomically."""
        state = {
            "iteration": self.iteration,
            "force_ended_at": self.force_ended_at,
            "force_reached": self.force_reached,
            "learners": [
                [
                    {
                        "policy": learner.policy.state_dict(),
                        "optimizer": learner.policy.optimizer.state_dict(),
                        "n_updates": learner._n_updates,
                        "sampler": learner.replay_buffer.rng.bit_generator.state,
                    }
                    for learner in chain
                ]
                for chain in self.learners
            ],
            "memory": self.memory.state_dict(),
            "rng": self.rng.bit_generator.state,
            "env_rng": self.env.np_random.bit_generator.state,
            "env_seed": self.env.np_random_seed,
            "torch_rng": th.get_rng_state(),
            "loss_sums": self.loss_sums,
            "loss_counts": self.loss_counts,
            "history": self.history,
        }
        partial = self.run_dir / (CHECKPOINT + ".partial")
        with open(partial, "wb") as handle:
            th.save(state, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, self.run_dir / CHECKPOINT)

    def load_checkpoint(self) -> None:
        path = self.run_dir / CHECKPOINT
        try:
            state = th.load(path, weights_only=False)
        except Exception as error:  # a truncated or foreign file
            raise RunError(f"checkpoint {path} cannot be read ({error}); start a new run") from None
        self.iteration = state["iteration"]
        self.force_ended_at = state["force_ended_at"]
        self.force_reached = state["force_reached"]
        for chain, saved_chain in zip(self.learners, state["learners"], strict=True):
            for learner, saved in zip(chain, saved_chain, strict=True):
                learner.policy.load_state_dict(saved["policy"])
                learner.policy.optimizer.load_state_dict(saved["optimizer"])
                learner._n_updates = saved["n_updates"]
                learner.replay_buffer.rng.bit_generator.state = saved["sampler"]
        self.memory.load_state_dict(state["memory"])
        self.rng.bit_generator.state = state["rng"]
        self.env.np_random.bit_generator.state = state["env_rng"]
        th.set_rng_state(state["torch_rng"])
        self.loss_sums = state["loss_sums"]
        self.loss_counts = state["loss_counts"]
        self.history = state["history"]


def evaluate_policy(
    problem: DecPOMDP,
    policy: Sequence[Sequence[np.ndarray]],
    episodes: int,
    optimum: float | None,
    rng: np.random.Generator,
) -> dict:
    """Simulated mean over ``episodes``, exact value, optimal (``None``: unknown), equilibrium."""
    exact = evaluate(problem, policy)
    returns = simulate_returns(problem, policy, episodes, rng)
    return {
        "mean_reward": float(returns.mean()),
        "std_reward": float(returns.std()),
        "exact_value": float(exact),
        "optimal": None if optimum is None else bool(exact >= optimum - OPTIMAL_TOLERANCE),
        "equilibrium": bool(is_equilibrium(problem, policy)),
    }


def _atomic_write_text(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)
