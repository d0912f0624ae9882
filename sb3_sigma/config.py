"""Run settings: one dataclass, defaults the thesis's (SPEC section 3), and its validation."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

LEARNERS = ("idqn", "sigma", "sigma-delta")
EXPLORATIONS = ("individual-actions", "individual-rules", "joint-rules", "sequenced")
NETS = ("small", "large")
LOSSES = ("mse", "huber")
STATISTICS = ("aoh", "oh")

#: Strategies whose decision rules are deterministic (the only ones the OH statistic allows).
DETERMINISTIC_EXPLORATIONS = ("individual-rules", "joint-rules", "sequenced")

#: Which exploration strategies each learner can use (thesis chapters 6 to 9).
VALID_COMBINATIONS = {
    "idqn": ("individual-actions", "individual-rules", "joint-rules"),
    "sigma": ("individual-actions", "individual-rules", "joint-rules"),
    "sigma-delta": ("sequenced",),
}

#: Hidden layer size of the large net per timestep (thesis section 5.3: 0, 10, 100); later
#: timesteps keep 100 (our choice: the thesis only trains h = 3).
LARGE_HIDDEN = (0, 10, 100)


class ConfigError(ValueError):
    """An impossible or malformed combination of run settings."""


@dataclass
class RunConfig:
    """Every setting of one training run. Defaults reproduce the thesis (Table 5.4, chapter 9).

    :param problem: built-in name (``dectiger``) or path of a ``.dpomdp`` file.
    :param horizon: planning horizon h (one iteration = one episode of h steps).
    :param discount: overrides the problem's discount when set.
    :param learner: ``idqn``, ``sigma`` (sigma-DQN) or ``sigma-delta`` (sigma-delta-DQN).
    :param exploration: one of :data:`EXPLORATIONS` (see :data:`VALID_COMBINATIONS`).
    :param net: ``small`` (linear) or ``large`` (one ReLU hidden layer of ``hidden_sizes[t]``).
    :param hidden_sizes: hidden layer size per timestep, overriding the net's rule (0 = none).
    :param statistic: ``aoh``: sigma over (state, joint AOH), Eq. 3.1.15 (the thesis); ``oh``:
        sigma over (state, joint observation history), Eq. 3.1.17, valid with deterministic rules
        (thesis section 11.2), exponentially smaller.
    :param iterations: training iterations (episodes).
    :param seed: seed of everything random in the run.
    :param learning_rate: RMSprop step size.
    :param batch_size: minibatch size of each gradient step.
    :param buffer_size: replay memory capacity per learner (FIFO).
    :param learning_starts: gradient steps start once a memory holds this many transitions.
    :param target_update_interval: target networks are copied every this many iterations.
    :param epsilon: exploration probability (constant).
    :param gamma: discount of the TD target.
    :param loss: ``mse`` (the thesis) or ``huber``.
    :param max_grad_norm: gradient clipping norm; ``None`` (the thesis) for none.
    :param reward_scale: rewards are multiplied by this before learning (1 = the thesis).
    :param eval_interval: iterations between evaluations.
    :param eval_episodes: simulated greedy episodes per evaluation.
    :param final_eval_episodes: simulated greedy episodes of the final evaluation.
    :param force_policy: action names or abbreviations per timestep (``OL,Li,Li``): both agents
        are first trained on a reward that makes this open-loop policy strictly best.
    :param force_max_iterations: upper bound on that forcing phase.
    :param checkpoint_interval: iterations between checkpoints (0 = only at the end).
    :param torch_threads: threads torch may use.
    :param log_dir: folder holding run folders.
    :param name: run folder name (default derived from the settings and seed).
    :param progress: show a progress bar.
    """

    problem: str = "dectiger"
    horizon: int = 3
    discount: float | None = None
    learner: str = "sigma-delta"
    exploration: str = "sequenced"
    net: str = "large"
    hidden_sizes: list[int] | None = None
    statistic: str = "aoh"
    iterations: int = 1_000_000
    seed: int = 0
    learning_rate: float = 1e-3
    batch_size: int = 50
    buffer_size: int = 20_000
    learning_starts: int = 5_000
    target_update_interval: int = 10_000
    epsilon: float = 0.1
    gamma: float = 1.0
    loss: str = "mse"
    max_grad_norm: float | None = None
    reward_scale: float = 1.0
    eval_interval: int = 1_000
    eval_episodes: int = 100
    final_eval_episodes: int = 10_000
    force_policy: list[str] | None = None
    force_max_iterations: int = 100_000
    checkpoint_interval: int = 0
    torch_threads: int = 1
    log_dir: str = "runs"
    name: str | None = None
    progress: bool = True
    extra: dict = field(default_factory=dict)

    def validate(self) -> RunConfig:
        """Reject impossible settings with one message naming the problem and the fix.

        :raises ConfigError: the first problem found.
        """
        for attr, allowed in (
            ("learner", LEARNERS),
            ("exploration", EXPLORATIONS),
            ("net", NETS),
            ("loss", LOSSES),
            ("statistic", STATISTICS),
        ):
            if getattr(self, attr) not in allowed:
                raise ConfigError(
                    f"unknown {attr} {getattr(self, attr)!r}; choose one of {', '.join(allowed)}"
                )
        if self.exploration not in VALID_COMBINATIONS[self.learner]:
            combos = "; ".join(f"{k}: {', '.join(v)}" for k, v in VALID_COMBINATIONS.items())
            raise ConfigError(
                f"learner {self.learner} cannot use {self.exploration} exploration; "
                f"valid combinations are {combos}"
            )
        if self.statistic == "oh" and (
            not self.uses_sigma or self.exploration not in DETERMINISTIC_EXPLORATIONS
        ):
            raise ConfigError(
                "--statistic oh needs deterministic decision rules and a sigma learner: use it "
                f"with --learner sigma or sigma-delta and --exploration "
                f"{', '.join(DETERMINISTIC_EXPLORATIONS)}"
            )
        positive = (
            "horizon", "iterations", "batch_size", "buffer_size", "target_update_interval",
            "eval_interval", "eval_episodes", "final_eval_episodes", "torch_threads",
        )  # fmt: skip
        for attr in positive:
            if getattr(self, attr) < 1:
                raise ConfigError(f"--{attr.replace('_', '-')} must be at least 1")
        if self.learning_starts < self.batch_size:
            raise ConfigError("--learning-starts must be at least --batch-size")
        if self.learning_starts > self.buffer_size:
            raise ConfigError("--learning-starts cannot exceed --buffer-size (memory capacity)")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ConfigError("--epsilon must be between 0 and 1")
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError("--gamma must be between 0 and 1")
        if self.learning_rate <= 0 or self.reward_scale <= 0:
            raise ConfigError("--learning-rate and --reward-scale must be positive")
        if self.checkpoint_interval < 0:
            raise ConfigError("--checkpoint-interval must be 0 (end only) or positive")
        if self.hidden_sizes is not None and len(self.hidden_sizes) != self.horizon:
            raise ConfigError(
                f"--hidden-sizes needs one size per timestep ({self.horizon} values for "
                f"--horizon {self.horizon}), got {len(self.hidden_sizes)}"
            )
        if self.force_policy is not None and len(self.force_policy) != self.horizon:
            raise ConfigError(
                f"--force-policy needs one action per timestep ({self.horizon}), "
                f"got {len(self.force_policy)}"
            )
        return self

    def hidden_size(self, t: int) -> int:
        """Hidden layer size of the timestep-t network (0 means a linear network)."""
        if self.hidden_sizes is not None:
            return int(self.hidden_sizes[t])
        if self.net == "small":
            return 0
        return LARGE_HIDDEN[min(t, len(LARGE_HIDDEN) - 1)]

    @property
    def uses_sigma(self) -> bool:
        return self.learner in ("sigma", "sigma-delta")

    @property
    def uses_rules(self) -> bool:
        return self.learner == "sigma-delta"

    def run_name(self) -> str:
        if self.name:
            return self.name
        problem = Path(self.problem).stem
        return (
            f"{problem}-h{self.horizon}-{self.learner}-{self.exploration}-{self.net}-s{self.seed}"
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RunConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown setting(s) {', '.join(unknown)} in run config")
        return cls(**data)

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> RunConfig:
        return cls.from_dict(json.loads(path.read_text()))
