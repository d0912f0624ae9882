"""Run settings: one dataclass, :class:`RunConfig`, and the one schema of every setting.

Each field of :class:`RunConfig` carries a :class:`Setting` in its metadata: its help text, its
kind, choices and bounds. Everything else is generated from it:

- ``train.py``'s flags (:func:`add_arguments`): ``--learning-rate`` for ``learning_rate``;
- the checks of experiment-file keys and ``--set KEY=VALUE`` (:func:`coerce`, :func:`field_name`);
- the flags a sweep passes to ``train.py`` (:func:`to_arguments`);
- :meth:`RunConfig.validate`, whose messages name the flags.

Defaults are the thesis's settings (Table 5.4, section 5.3, chapter 9).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core.inputs import EMPTY_HISTORY_INPUTS
from ..errors import ConfigError
from .exploration import STRATEGIES

LEARNERS = ("idqn", "sigma", "sigma-delta")
NETS = ("small", "large")
STATISTICS = ("aoh", "oh")
#: Loss name -> the ``torch.nn.functional`` function that computes it.
LOSSES = {"mse": "mse_loss", "huber": "smooth_l1_loss"}
#: Optimizer name -> the ``torch.optim`` class of every network.
OPTIMIZERS = {"rmsprop": "RMSprop", "adam": "Adam"}
#: ``--engine``: the compiled step (numba), torch's, or numba where it is supported.
ENGINE_CHOICES = ("auto", "numba", "torch")
#: Whether ``--engine auto`` takes the numba engine where it is supported.
AUTO_NUMBA = True

#: The networks' initialisations: torch's ``nn.Linear`` and Keras's ``Dense`` (Glorot, zero bias).
WEIGHT_INITS = ("torch", "glorot")
#: torch's RMSprop ``eps``, the default of ``--rmsprop-eps``.
DEFAULT_RMSPROP_EPS = 1e-8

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

#: The largest seed: the learners' seeds derive from it (``s * 1000 + ...``, SB3 seeds numpy's
#: legacy generator, which takes seeds below 2**32).
LARGEST_SEED = 4_000_000
#: The most restarts of a seed (``--restarts``, :mod:`sb3_sigma.learning.restarts`).
MAX_RESTARTS = 40


@dataclass(frozen=True)
class Setting:
    """What one :class:`RunConfig` field accepts.

    :param help: the flag's help text.
    :param kind: ``int``, ``float``, ``str``, ``ints`` / ``names`` (comma-separated lists of
        integers / names), or ``switch`` (a flag without a value).
    :param choices: the allowed values of a ``str`` setting.
    :param minimum: the smallest allowed value (of every item, for ``ints``).
    :param maximum: the largest allowed value.
    :param above: values must be strictly greater than this.
    :param below: values must be strictly less than this.
    :param optional: ``None`` is allowed (``none`` on the command line).
    :param aliases: further flags for the same setting.
    :param budget: part of a run's budget: a run has the thesis's budget only when every budget
        setting has its default (:func:`is_thesis_budget`).
    :param managed: set by a sweep for every run; an experiment file may not set it.
    """

    help: str
    kind: str
    choices: tuple[str, ...] | None = None
    minimum: float | None = None
    maximum: float | None = None
    above: float | None = None
    below: float | None = None
    optional: bool = False
    aliases: tuple[str, ...] = ()
    budget: bool = False
    managed: bool = False


def _setting(default: Any, help: str, kind: str, **options: Any) -> Any:
    return field(default=default, metadata={"setting": Setting(help, kind, **options)})


@dataclass
class RunConfig:
    """Every setting of one training run; the defaults reproduce the thesis.

    Each field's help, kind and bounds are in its :class:`Setting` (``train.py --help`` prints
    them).
    """

    problem: str = _setting("dectiger", "built-in name or .dpomdp path", "str")
    horizon: int = _setting(3, "planning horizon h (an iteration is one episode of h steps)",
                            "int", minimum=1)  # fmt: skip
    discount: float | None = _setting(None, "override the problem's discount", "float",
                                      above=0.0, maximum=1.0, optional=True)  # fmt: skip
    optimum: float | None = _setting(None, "the problem's optimal value at --horizon, known from "
                                     "elsewhere (default: published for Dec-Tiger, else "
                                     "enumerated when that is cheap)", "float",
                                     optional=True)  # fmt: skip
    learner: str = _setting("sigma-delta", "i-DQN, sigma-DQN or sigma-delta-DQN", "str",
                            choices=LEARNERS)  # fmt: skip
    exploration: str = _setting("sequenced", "exploration strategy", "str", choices=STRATEGIES)
    net: str = _setting("large", "small (linear) or large (hidden layer of 0, 10, 100 per t)",
                        "str", choices=NETS)  # fmt: skip
    hidden_sizes: list[int] | None = _setting(
        None, "hidden size per timestep, e.g. 0,10,100 (overrides --net)", "ints",
        minimum=0, optional=True,
    )  # fmt: skip
    statistic: str = _setting(
        "aoh", "sigma over (state, joint AOH), Eq. 3.1.15, or over (state, joint OH), Eq. 3.1.17, "
        "for deterministic rules", "str", choices=STATISTICS,
    )  # fmt: skip
    iterations: int = _setting(1_000_000, "training iterations (episodes)", "int", minimum=1,
                               budget=True)  # fmt: skip
    seed: int = _setting(0, "seed of everything random in the run", "int", minimum=0,
                         maximum=LARGEST_SEED, managed=True)  # fmt: skip
    learning_rate: float = _setting(1e-3, "RMSprop step size", "float", above=0.0, budget=True)
    learning_rate_final: float | None = _setting(
        None, "step size at the end of the run, reached linearly from --learning-rate over "
        "the --iterations (SB3's LinearSchedule as the learning_rate; default: a constant "
        "--learning-rate)", "float", minimum=0.0, optional=True, budget=True,
    )  # fmt: skip
    batch_size: int = _setting(50, "minibatch size of each gradient step", "int", minimum=1,
                               budget=True)  # fmt: skip
    buffer_size: int = _setting(20_000, "replay memory per learner (FIFO)", "int", minimum=1,
                                aliases=("--memory-size",), budget=True)  # fmt: skip
    learning_starts: int = _setting(5_000, "gradient steps start once the memory holds this many "
                                    "episodes", "int", minimum=1, budget=True)  # fmt: skip
    target_update_interval: int = _setting(10_000, "iterations between target copies", "int",
                                           minimum=1, budget=True)  # fmt: skip
    epsilon: float = _setting(
        0.1, "exploration probability (SB3's exploration_final_eps; constant unless "
        "--exploration-initial-eps is set)", "float", minimum=0.0, maximum=1.0,
        aliases=("--exploration-final-eps",), budget=True,
    )  # fmt: skip
    exploration_initial_eps: float | None = _setting(
        None, "epsilon at iteration 0, falling linearly to --epsilon over "
        "--exploration-fraction of the iterations (SB3's; default: a constant --epsilon)",
        "float", minimum=0.0, maximum=1.0, optional=True, budget=True,
    )  # fmt: skip
    exploration_fraction: float = _setting(
        0.1, "fraction of --iterations over which epsilon falls from --exploration-initial-eps "
        "to --epsilon (SB3's)", "float", above=0.0, maximum=1.0, budget=True,
    )  # fmt: skip
    gamma: float = _setting(1.0, "discount of the TD target", "float", minimum=0.0, maximum=1.0,
                            budget=True)  # fmt: skip
    loss: str = _setting("mse", "TD loss", "str", choices=tuple(LOSSES), budget=True)
    optimizer: str = _setting("rmsprop", "optimizer of every network (SB3's optimizer_class): "
                              "RMSprop (the thesis) or Adam", "str", choices=tuple(OPTIMIZERS),
                              budget=True)  # fmt: skip
    rmsprop_alpha: float = _setting(0.99, "smoothing constant of RMSprop's squared-gradient "
                                    "average (torch's alpha, 0.99; Keras and TensorFlow use 0.9)",
                                    "float", above=0.0, below=1.0, budget=True)  # fmt: skip
    rmsprop_eps: float = _setting(DEFAULT_RMSPROP_EPS, "term added to RMSprop's denominator "
                                  "sqrt(v) + eps (torch's eps, 1e-8; Keras uses 1e-7)", "float",
                                  above=0.0, budget=True)  # fmt: skip
    weight_init: str = _setting("torch", "initial weights: torch's nn.Linear (kaiming-uniform "
                                "weights and biases) or Keras's Dense (glorot: Glorot-uniform "
                                "weights, zero biases)", "str", choices=WEIGHT_INITS,
                                budget=True)  # fmt: skip
    empty_history_input: str = _setting(
        "one", "input of the i-DQN learners at t = 0, whose history is empty (the thesis leaves "
        "it open): one, a constant 1 (Q(a) = w_a + b_a); zero, a constant 0 (Q(a) = b_a, the "
        "bias alone); one-tied, a constant 1 whose weights start at 0. With --weight-init "
        "glorot (zero biases) zero and one-tied start with every action tied. Sigma learners "
        "see sigma_0 at t = 0 and are unaffected", "str", choices=EMPTY_HISTORY_INPUTS,
        budget=True,
    )  # fmt: skip
    gradient_steps: int = _setting(1, "gradient steps of every learner per iteration (SB3's)",
                                   "int", minimum=1, budget=True)  # fmt: skip
    tau: float = _setting(1.0, "target update coefficient (SB3's): 1 copies the online network "
                          "every --target-update-interval iterations, less moves the target "
                          "that fraction of the way", "float", above=0.0, maximum=1.0,
                          budget=True)  # fmt: skip
    double_dqn: bool = _setting(False, "double-DQN targets: the successor's online network "
                                "picks the next action, its target network values it", "switch",
                                budget=True)  # fmt: skip
    max_grad_norm: float | None = _setting(None, "gradient clipping norm (off by default)",
                                           "float", above=0.0, optional=True,
                                           budget=True)  # fmt: skip
    reward_scale: float = _setting(1.0, "multiply rewards before learning", "float", above=0.0,
                                   budget=True)  # fmt: skip
    expected_rewards: bool = _setting(
        False, "each learner stores its expected reward given its own history and action under "
        "the episode's decision rules, computed exactly from the model and sigma_t, in place of "
        "the sampled reward (same targets in expectation, less noise; beyond the thesis)",
        "switch", budget=True,
    )  # fmt: skip
    restarts: int = _setting(
        1, "train each seed this many times, from other initial networks and draws, and keep the "
        "restart whose final greedy policy has the highest exact value (M times the cost; beyond "
        "the thesis)", "int", minimum=1, maximum=MAX_RESTARTS, budget=True,
    )  # fmt: skip
    eval_interval: int = _setting(1_000, "iterations between evaluations", "int", minimum=1,
                                  budget=True)  # fmt: skip
    eval_episodes: int = _setting(100, "simulated greedy episodes per evaluation", "int",
                                  minimum=1, budget=True)  # fmt: skip
    final_eval_episodes: int = _setting(10_000, "simulated greedy episodes of the final "
                                        "evaluation", "int", minimum=1, budget=True)  # fmt: skip
    force_policy: list[str] | None = _setting(
        None, "force both agents into this action sequence first, e.g. OL,Li,Li", "names",
        optional=True,
    )  # fmt: skip
    force_max_iterations: int = _setting(100_000, "upper bound on the forcing phase", "int",
                                         minimum=1)  # fmt: skip
    checkpoint_interval: int = _setting(0, "iterations between checkpoints, 0 = only at the end",
                                        "int", minimum=0)  # fmt: skip
    max_memory: float | None = _setting(
        None, "refuse to start when the run would need more than this many GB (default: the "
        "memory available)", "float", above=0.0, optional=True,
    )  # fmt: skip
    torch_threads: int = _setting(1, "threads torch may use", "int", minimum=1, managed=True)
    sparse_inputs: str = _setting(
        "auto", "first layers on the non-zero inputs only, with an exact lazy RMSprop: auto "
        "(where measured faster: 256+ inputs into a hidden layer of 32+ units), on or off (the "
        "dense network; the same numbers to float rounding)", "str", choices=("auto", "on", "off"),
    )  # fmt: skip
    engine: str = _setting(
        "auto", "what computes the gradient steps: torch (autograd and torch's optimizers), "
        "numba (a compiled step for every seed at once, in place on the same tensors; CPU "
        "only; the same numbers to float rounding, 1.2 to 2.7 times as fast) or auto (numba on "
        "the CPU where numba is installed, else torch)", "str", choices=ENGINE_CHOICES,
    )  # fmt: skip
    device: str = _setting("cpu", "torch device of the networks: cpu, or cuda (cuda:N) where "
                           "torch sees a GPU", "str")  # fmt: skip
    log_dir: str = _setting("runs", "folder of run folders", "str", managed=True)
    name: str | None = _setting(None, "run folder name (default: from the settings and seed)",
                                "str", optional=True, managed=True)  # fmt: skip
    progress: bool = _setting(True, "progress bar", "switch", managed=True)

    def validate(self) -> RunConfig:
        """Reject impossible settings with one message naming the flag and the fix.

        :raises ConfigError: the first problem found.
        """
        for f in dataclasses.fields(self):
            _check(f.name, getattr(self, f.name))
        if self.exploration not in VALID_COMBINATIONS[self.learner]:
            combos = "; ".join(f"{k}: {', '.join(v)}" for k, v in VALID_COMBINATIONS.items())
            raise ConfigError(
                f"--learner {self.learner} cannot use --exploration {self.exploration}; "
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
        if self.device != "cpu" and not re.fullmatch(r"cuda(:\d+)?", self.device):
            raise ConfigError(f"--device {self.device!r} is not cpu, cuda or cuda:N")
        for name in ("rmsprop_alpha", "rmsprop_eps"):
            if self.optimizer != "rmsprop" and getattr(self, name) != getattr(DEFAULTS, name):
                raise ConfigError(
                    f"{flag(name)} only applies to --optimizer rmsprop, not {self.optimizer}: "
                    "drop it or use --optimizer rmsprop"
                )
        if self.learning_rate_final is not None and self.force_policy is not None:
            raise ConfigError(
                "--learning-rate-final cannot be used with --force-policy (seeds leave their "
                "forcing phases at different iterations, and a batch shares one step size): "
                "drop one of them"
            )
        if self.expected_rewards and self.force_policy is not None:
            raise ConfigError(
                "--expected-rewards cannot be used with --force-policy (the forcing phase "
                "learns from its own rewards): drop one of them"
            )
        if self.engine == "numba":
            why = self.numba_unsupported()
            if why is not None:
                raise ConfigError(f"--engine numba {why}; use --engine torch")
        if self.learning_starts < self.batch_size:
            raise ConfigError("--learning-starts must be at least --batch-size")
        if self.learning_starts > self.buffer_size:
            raise ConfigError("--learning-starts cannot exceed --buffer-size (memory capacity)")
        for name, what in (("hidden_sizes", "size"), ("force_policy", "action")):
            values = getattr(self, name)
            if values is not None and len(values) != self.horizon:
                raise ConfigError(
                    f"{flag(name)} needs one {what} per timestep ({self.horizon} for --horizon "
                    f"{self.horizon}), got {len(values)}"
                )
        return self

    def hidden_size(self, t: int) -> int:
        """Hidden layer size of the timestep-t network (0 means a linear network)."""
        if self.hidden_sizes is not None:
            return int(self.hidden_sizes[t])
        if self.net == "small":
            return 0
        return LARGE_HIDDEN[min(t, len(LARGE_HIDDEN) - 1)]

    def epsilon_at(self, iteration: int) -> float:
        """The exploration probability of iteration ``iteration`` (0-based): a constant
        ``epsilon``, or SB3's linear schedule (``get_linear_fn``) from
        ``exploration_initial_eps`` down to ``epsilon`` over ``exploration_fraction`` of the
        ``iterations`` (SB3's ``LinearSchedule``, its arithmetic to the last bit)."""
        start, fraction = self.exploration_initial_eps, self.exploration_fraction
        progress = 1 - self.progress_remaining(iteration)
        if start is None or progress > fraction:
            return self.epsilon
        return start + progress * (self.epsilon - start) / fraction

    def progress_remaining(self, iteration: int) -> float:
        """SB3's ``progress_remaining`` at iteration ``iteration`` (0-based) of the run, which
        its schedules (here the step size's, ``--learning-rate-final``) are functions of."""
        return 1.0 - iteration / self.iterations

    def numba_unsupported(self) -> str | None:
        """Why the numba engine cannot run these settings (``None``: it can)."""
        if self.device != "cpu":
            return f"runs on the CPU only, not --device {self.device}"
        try:
            import numba  # noqa: F401
        except ImportError:
            return "needs numba (pip install numba)"
        return None

    @property
    def resolved_engine(self) -> str:
        """The engine that computes the gradient steps: ``--engine``, with ``auto`` resolved
        (numba where :meth:`numba_unsupported` finds nothing and :data:`AUTO_NUMBA`)."""
        if self.engine != "auto":
            return self.engine
        return "numba" if AUTO_NUMBA and self.numba_unsupported() is None else "torch"

    @property
    def uses_sigma(self) -> bool:
        return self.learner in ("sigma", "sigma-delta")

    @property
    def uses_rules(self) -> bool:
        return self.learner == "sigma-delta"

    @property
    def trains_alone(self) -> bool:
        """A forced start whose optimizer counts its steps for all seeds at once (Adam's bias
        correction): its seeds' forcing phases end apart, so it trains one seed per process."""
        return bool(self.force_policy) and self.optimizer != "rmsprop"

    def run_name(self) -> str:
        if self.name:
            return self.name
        problem = Path(self.problem).stem
        return (
            f"{problem}-h{self.horizon}-{self.learner}-{self.exploration}-{self.net}-s{self.seed}"
        )

    def seed_config(self, seed: int) -> RunConfig:
        """The config of seed ``seed`` of a batch (``train.py --seeds``): this one with its seed
        and, when a ``--name`` is given, the name ``<name>-s<seed>``."""
        name = None if self.name is None else f"{self.name}-s{seed}"
        return dataclasses.replace(self, seed=int(seed), name=name)

    def batch_name(self, seeds: Sequence[int]) -> str:
        """The folder name of a batch of seeds: ``<name or settings>-seeds<seeds>``."""
        base = self.name or self.run_name().removesuffix(f"-s{self.seed}")
        return f"{base}-seeds{seeds_label(seeds)}"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> RunConfig:
        unknown = sorted(set(data) - set(SETTINGS))
        if unknown:
            raise ConfigError(f"unknown setting(s) {', '.join(unknown)} in run config")
        if "engine" not in data:  # written before --engine: trained by torch
            data = {**data, "engine": "torch"}
        return cls(**data)

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> RunConfig:
        return cls.from_dict(json.loads(path.read_text()))


#: Every setting's schema, by field name, in the order of the fields.
SETTINGS: dict[str, Setting] = {
    f.name: f.metadata["setting"] for f in dataclasses.fields(RunConfig)
}
DEFAULTS = RunConfig()
#: The settings that make up a run's cost and learning dynamics.
BUDGET_KEYS = tuple(name for name, s in SETTINGS.items() if s.budget)
#: The settings a sweep sets itself for every run.
MANAGED_KEYS = tuple(name for name, s in SETTINGS.items() if s.managed)


def flag(name: str) -> str:
    """The ``train.py`` flag of a setting: ``--learning-rate`` for ``learning_rate``."""
    if SETTINGS[name].kind == "switch" and getattr(DEFAULTS, name):
        return "--no-" + name.replace("_", "-")
    return "--" + name.replace("_", "-")


def field_name(key: str) -> str | None:
    """The setting a key names: any spelling of its flag (``learning-rate``, ``learning_rate``,
    ``--learning-rate``, an alias such as ``memory-size``), or ``None``."""
    key = key.strip().lstrip("-").replace("-", "_")
    if key in SETTINGS:
        return key
    for name, s in SETTINGS.items():
        if key in (a.lstrip("-").replace("-", "_") for a in s.aliases):
            return name
    return None


#: The budget settings the thesis leaves open, with the values that read it: its networks'
#: initialisation and what the t = 0 learner's empty history is fed (docs/results.md). A run
#: that changes only these, to these values, has the thesis budget; its labels name the reading.
THESIS_READINGS: dict[str, tuple] = {
    "weight_init": ("torch", "glorot"),
    "empty_history_input": ("one", "zero", "one-tied"),
}


def is_thesis_budget(config: RunConfig) -> bool:
    """Whether every budget setting has the thesis's value (Table 5.4), or, where the thesis
    leaves it open, one of its readings (:data:`THESIS_READINGS`)."""
    return all(
        getattr(config, key) == getattr(DEFAULTS, key)
        or getattr(config, key) in THESIS_READINGS.get(key, ())
        for key in BUDGET_KEYS
    )


def thesis_reading(config: RunConfig) -> dict[str, Any]:
    """The settings of :data:`THESIS_READINGS` in which ``config`` differs from the defaults."""
    return {
        key: getattr(config, key)
        for key in THESIS_READINGS
        if getattr(config, key) != getattr(DEFAULTS, key)
    }


# --- values -----------------------------------------------------------------------------------


def parse_text(name: str, text: str) -> Any:
    """A setting's value from command-line text (``"0.01"``, ``"0,10,100"``, ``"none"``).

    :raises ConfigError: text that is not of the setting's kind.
    """
    s = SETTINGS[name]
    text = text.strip()
    if s.optional and text.lower() in ("none", "null"):
        return None
    try:
        if s.kind == "int":
            return int(text)
        if s.kind == "float":
            return float(text)
        if s.kind == "ints":
            return [int(x) for x in text.split(",")]
        if s.kind == "names":
            return [x.strip() for x in text.split(",") if x.strip()]
        if s.kind == "switch":
            lowered = text.lower()
            if lowered not in ("true", "false"):
                raise ValueError(text)
            return lowered == "true"
    except ValueError:
        raise ConfigError(f"{flag(name)} expects {_kind_text(s)}, got {text!r}") from None
    return text


def coerce(name: str, value: Any) -> Any:
    """A setting's value from an experiment file or ``--set`` (text is parsed), checked.

    :raises ConfigError: a value of the wrong kind or out of range.
    """
    s = SETTINGS[name]
    if isinstance(value, str) and s.kind != "str":
        value = parse_text(name, value)
    elif s.kind == "float" and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    _check(name, value)
    return value


def _kind_text(s: Setting) -> str:
    return {
        "int": "an integer",
        "float": "a number",
        "str": "a text",
        "ints": "comma-separated integers",
        "names": "comma-separated names",
        "switch": "true or false",
    }[s.kind] + (" or none" if s.optional else "")


def _check(name: str, value: Any) -> None:
    s = SETTINGS[name]
    if value is None and s.optional:
        return
    items = value if s.kind in ("ints", "names") and isinstance(value, list) else [value]
    item_type = {"int": int, "ints": int, "float": (int, float), "str": str, "names": str}
    if s.kind == "switch":
        ok = isinstance(value, bool)
    elif s.kind in ("ints", "names") and not isinstance(value, list):
        ok = False
    else:
        ok = all(isinstance(v, item_type[s.kind]) and not isinstance(v, bool) for v in items) and (
            s.kind not in ("ints", "names") or len(items) > 0
        )
    if not ok:
        raise ConfigError(f"{flag(name)} expects {_kind_text(s)}, got {value!r}")
    if s.choices is not None and value not in s.choices:
        raise ConfigError(f"{flag(name)} {value!r} is not one of {', '.join(s.choices)}")
    if s.kind in ("int", "float", "ints"):
        for v in items:
            if not math.isfinite(v):
                raise ConfigError(f"{flag(name)} must be a finite number, got {v}")
            if (
                (s.minimum is not None and v < s.minimum)
                or (s.maximum is not None and v > s.maximum)
                or (s.above is not None and v <= s.above)
                or (s.below is not None and v >= s.below)
            ):
                raise ConfigError(f"{flag(name)} must be {_range_text(s)}, got {v}")


def _range_text(s: Setting) -> str:
    low = None
    if s.above is not None:
        low = f"greater than {s.above:g}"
    elif s.minimum is not None:
        low = f"at least {s.minimum:g}"
    high = None
    if s.below is not None:
        high = f"less than {s.below:g}"
    elif s.maximum is not None:
        high = f"at most {s.maximum:g}"
    return " and ".join(text for text in (low, high) if text)


def value_text(name: str, value: Any) -> str:
    """A value as ``train.py`` reads it: a list becomes comma-separated text."""
    if value is None:
        return "none"
    if isinstance(value, list):
        return ",".join(str(item) for item in value)
    return str(value)


# --- the command line -------------------------------------------------------------------------


def _argparse_type(name: str):
    def parse(text: str) -> Any:
        try:
            return parse_text(name, text)
        except ConfigError as error:
            message = str(error)
            raise argparse.ArgumentTypeError(message[message.index("expects") :]) from None

    parse.__name__ = SETTINGS[name].kind  # argparse names the type in some messages
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`RunConfig` field, with its help and default."""
    for name, s in SETTINGS.items():
        default = getattr(DEFAULTS, name)
        if s.kind == "switch":
            action = "store_false" if default else "store_true"
            parser.add_argument(flag(name), dest=name, action=action, help=f"no {s.help}"
                                if default else s.help)  # fmt: skip
            continue
        shown = "" if default is None else f" ({value_text(name, default)})"
        parser.add_argument(
            flag(name),
            *s.aliases,
            dest=name,
            type=_argparse_type(name),
            default=default,
            metavar=name.upper() if s.choices is None else "{" + ",".join(s.choices) + "}",
            help=s.help + shown,
        )


def from_namespace(args: argparse.Namespace) -> RunConfig:
    """The run config of parsed ``train.py`` flags, validated."""
    return RunConfig(**{name: getattr(args, name) for name in SETTINGS}).validate()


def to_arguments(settings: dict[str, Any]) -> list[str]:
    """``train.py`` flags for settings (by field name), in the fields' order; a switch appears
    only when it differs from its default."""
    arguments: list[str] = []
    for name in SETTINGS:
        if name not in settings:
            continue
        value = settings[name]
        if SETTINGS[name].kind == "switch":
            if value != getattr(DEFAULTS, name):
                arguments.append(flag(name))
            continue
        arguments += [flag(name), value_text(name, value)]
    return arguments


#: The most seeds one process trains (``--seeds``).
MAX_SEEDS = 1_000


def parse_seeds(text: str) -> list[int]:
    """The seeds of ``--seeds``: a range ``0-49``, a list ``0,3,7`` or both ``0-4,10``.

    :raises ConfigError: not such a list, a repeated seed, or more than :data:`MAX_SEEDS`.
    """
    seeds: list[int] = []
    for part in text.split(","):
        first, _, last = part.strip().partition("-")
        if not first.isdigit() or (last and not last.isdigit()) or int(last or first) < int(first):
            raise ConfigError(
                f"--seeds {text!r} is not a list of seeds; give a range like 0-49, a list like "
                "0,3,7, or both (0-4,10)"
            )
        seeds += range(int(first), int(last or first) + 1)
        if seeds and seeds[-1] > LARGEST_SEED:
            raise ConfigError(f"--seeds {text!r}: seeds go up to {LARGEST_SEED:,}")
        if len(seeds) > MAX_SEEDS:
            raise ConfigError(f"--seeds {text!r} names more than {MAX_SEEDS} seeds; split them")
    repeated = sorted({seed for seed in seeds if seeds.count(seed) > 1})
    if repeated:
        raise ConfigError(f"--seeds {text!r} names seed {repeated[0]} twice; name each once")
    return seeds


def seeds_label(seeds: Sequence[int]) -> str:
    """Seeds as in a folder name: ``0-49`` for a range, else ``0_3_7``."""
    seeds = list(seeds)
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return "_".join(str(seed) for seed in seeds)
