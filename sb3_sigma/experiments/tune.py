"""``sb3-sigma tune``: an Optuna search over ``train.py``'s settings, in the style of rl-zoo3.

Each trial is ONE seed-batched :class:`~sb3_sigma.learning.trainer.Trainer`: the sampled
settings trained on ``--seeds-per-trial`` seeds at once (``OUT/trials/trial-<n>-s<seed>``, the
batch folder ``trial-<n>-seeds<first>-<last>``). After every periodic evaluation the trial
reports its objective so far (:func:`score_trial`) to Optuna at ``step = iteration``, and the
pruner may stop it there (a pruned trial's run folders hold no ``results.json``).

What a tune folder ``OUT`` holds:

- ``study.db``: the Optuna study (SQLite, unless ``--storage`` names another database);
- ``trials/``: the run folders of every trial;
- ``<preset-name>.toml``: the best trial's settings as a preset (``train.py --preset FILE``);
- ``report.md``, ``optimization_history.png``, ``param_importances.png``.

Rerunning the same command continues the study: completed and pruned trials count toward
``--trials``; a trial stopped by Ctrl-C is retried once with the same parameters; a trial whose
worker was killed is failed by Optuna's heartbeat once it is stale and retried (at most twice).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import hashlib
import json
import multiprocessing
import os
import re
import shlex
import signal
import statistics
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..console import (
    duration_text,
    non_negative_int,
    positive_int,
    signal_handlers,
    unit_fraction,
)
from ..errors import ConfigError
from ..learning.config import (
    DEFAULTS,
    LEARNERS,
    MANAGED_KEYS,
    MAX_SEEDS,
    SETTINGS,
    STATISTICS,
    VALID_COMBINATIONS,
    RunConfig,
    coerce,
    field_name,
    flag,
    seeds_label,
)
from ..learning.exploration import STRATEGIES

if TYPE_CHECKING:
    import optuna

    from ..core.problem import DecPOMDP
    from ..learning.presets import Preset

PROG = "sb3-sigma tune"
STUDY_FILE = "study.db"
TRIALS_DIR = "trials"
REPORT_FILE = "report.md"
HISTORY_PLOT = "optimization_history.png"
IMPORTANCE_PLOT = "param_importances.png"
#: The exit status of a tune stopped by Ctrl-C (as ``sb3-sigma sweep``).
INTERRUPTED_STATUS = 130
INTERRUPTED_MESSAGE = "interrupted; rerun the same command to resume"
#: The study user attribute recording what the study was made with.
STUDY_RECORD = "tune"
#: Periodic evaluations (before the end) that a seed must be optimal at to count as stable.
STABILITY_WINDOW = 3
#: The settings given by tune's own flags: ``--set`` may not give them.
FLAG_KEYS = {
    "problem": "--problem",
    "horizon": "--horizon",
    "learner": "--learner",
    "exploration": "--exploration",
    "statistic": "--statistic",
    "iterations": "--iterations",
    "eval_interval": "--evaluations",
}
#: The settings of a trial that a preset leaves out (the run's problem and bookkeeping).
NOT_IN_PRESET = (
    "problem", "horizon", "discount", "optimum", "seed", "log_dir", "name", "progress",
    "torch_threads",
)  # fmt: skip
#: What a preset always says, default or not: the learner it was tuned for, and its budget.
PRESET_IDENTITY = ("learner", "exploration", "statistic", "iterations")
#: Optuna's heartbeat: a trial whose worker stopped beating this long ago is failed and retried.
HEARTBEAT_SECONDS = 60
GRACE_SECONDS = 180
MAX_RETRY = 2
#: How long the workers of an interrupted ``--jobs`` tune have, together, to stop on the
#: Ctrl-C a terminal sent them too, before the parent passes its SIGINT on to those still running.
FORWARD_SECONDS = 5.0
#: How many trials ``report.md`` lists.
REPORT_TRIALS = 10
_NONE = "none"


# --- the search space -------------------------------------------------------------------------


@dataclass(frozen=True)
class Dimension:
    """One searched setting.

    :param name: the parameter's name: the :class:`~sb3_sigma.learning.config.RunConfig` field
        it sets (``hidden_size`` alone is no field: it sets ``hidden_sizes = [w] * horizon``).
    :param choices: the values of a categorical parameter (``"none"`` stands for ``None``).
    :param low: the lower bound of a log-uniform float parameter.
    :param high: its upper bound.
    :param needs: the parameter is searched only when this setting is not ``None`` (in the
        trial: sampled, or fixed by ``--set``).
    :param fixed_by: the settings which, given by ``--set``, take the parameter out of the search.
    """

    name: str
    choices: tuple[Any, ...] = ()
    low: float | None = None
    high: float | None = None
    needs: str | None = None
    fixed_by: tuple[str, ...] = ()

    def suggest(self, trial: optuna.trial.BaseTrial) -> Any:
        """Sample the parameter in ``trial`` (Optuna's value: ``"none"``, not ``None``)."""
        if self.choices:
            return trial.suggest_categorical(self.name, list(self.choices))
        return trial.suggest_float(self.name, self.low, self.high, log=True)

    @property
    def settings(self) -> tuple[str, ...]:
        return self.fixed_by or (self.name,)


#: What ``sb3-sigma tune`` searches, in this order (names are ``RunConfig`` fields but
#: ``hidden_size``, the width of every timestep's hidden layer, 0 for a linear network). A
#: ``--set`` of a setting removes its dimension; ``exploration_fraction`` is searched only when
#: ``exploration_initial_eps`` is not none (epsilon then falls linearly, SB3's schedule). Batch
#: sizes stop at 64 and gradient steps at 2: a sigma learner's step is dominated by its
#: minibatch of 2,602-wide inputs, so 128 or 4 made a trial cost 2 to 4 times as much.
SEARCH_SPACE: tuple[Dimension, ...] = (
    Dimension("learning_rate", low=1e-4, high=3e-2),
    Dimension("reward_scale", choices=(0.01, 0.03, 0.1, 0.3, 1.0)),
    Dimension("batch_size", choices=(16, 32, 64)),
    Dimension("buffer_size", choices=(500, 1000, 2000, 5000, 10000, 20000)),
    Dimension("learning_starts", choices=(100, 250, 500, 1000, 2000)),
    Dimension("target_update_interval", choices=(1, 10, 50, 100, 250, 500, 1000)),
    Dimension("tau", choices=(1.0, 0.5, 0.1, 0.01)),
    Dimension("gradient_steps", choices=(1, 2)),
    Dimension("epsilon", choices=(0.01, 0.05, 0.1, 0.2, 0.3)),
    Dimension("exploration_initial_eps", choices=(_NONE, 0.5, 1.0)),
    Dimension(
        "exploration_fraction", choices=(0.05, 0.1, 0.25, 0.5), needs="exploration_initial_eps"
    ),
    Dimension("loss", choices=("mse", "huber")),
    Dimension("optimizer", choices=("rmsprop", "adam")),
    Dimension("double_dqn", choices=(False, True)),
    Dimension("hidden_size", choices=(0, 16, 64), fixed_by=("net", "hidden_sizes")),
)


def search_space(fixed: Sequence[str]) -> tuple[Dimension, ...]:
    """The dimensions of :data:`SEARCH_SPACE` that none of the ``fixed`` settings removes."""
    return tuple(d for d in SEARCH_SPACE if not set(d.settings) & set(fixed))


def sample_params(
    trial: optuna.trial.BaseTrial, space: Sequence[Dimension], base: dict[str, Any]
) -> dict[str, Any]:
    """Sample every dimension of ``space`` whose condition holds (:attr:`Dimension.needs`,
    judged on the value sampled before it, or else on ``base``)."""
    params: dict[str, Any] = {}
    for dimension in space:
        if dimension.needs is not None:
            value = params.get(dimension.needs, base.get(dimension.needs))
            if value is None or value == _NONE:
                continue
        params[dimension.name] = dimension.suggest(trial)
    return params


def effective_settings(base: dict[str, Any], params: dict[str, Any]) -> dict[str, Any]:
    """The settings of a trial: ``base`` with the sampled ``params``, made valid.

    ``hidden_size`` w becomes ``hidden_sizes = [w] * horizon``; ``"none"`` becomes ``None``.
    ``learning_starts`` is clamped into ``[batch_size, buffer_size]`` (a memory must hold a
    minibatch before learning starts, and can never hold more than its size), so every sampled
    combination gives one valid run, the same every time.
    """
    settings = dict(base)
    for name, value in params.items():
        value = None if value == _NONE else value
        if name == "hidden_size":
            settings["hidden_sizes"] = [int(value)] * int(settings["horizon"])
        else:
            settings[name] = coerce(name, value)
    low, high = settings["batch_size"], settings["buffer_size"]
    settings["learning_starts"] = min(max(settings["learning_starts"], low), max(high, low))
    return settings


def preset_params(
    preset: Preset, base: dict[str, Any], space: Sequence[Dimension]
) -> dict[str, Any]:
    """The parameters of a trial that trains ``preset``'s settings: what ``--enqueue`` puts
    first in the study. The preset must agree with the study on everything the search does not
    hold (the study's budget, ``iterations`` and the evaluations, and its problem aside), and its
    searched values must lie in the search space.

    :param preset: the preset (:func:`~sb3_sigma.learning.presets.load_preset`).
    :param base: the study's settings before sampling.
    :param space: the searched dimensions.
    :raises ConfigError: naming the first setting that differs or lies outside the space.
    """
    settings = {name: getattr(DEFAULTS, name) for name in SETTINGS if name in base}
    settings.update({k: v for k, v in preset.settings.items() if k in base})
    own = f"--enqueue {preset.name}"
    searched = {setting for d in space for setting in (d.name, *d.fixed_by)}
    for name, value in settings.items():
        if name in searched or name in NOT_IN_PRESET or name in ("iterations", "eval_interval"):
            continue
        if value != base[name]:
            text = ",".join(map(str, value)) if isinstance(value, list) else value
            if name in FLAG_KEYS:
                fix = f"give the study {FLAG_KEYS[name]} {text}"
            elif value == getattr(DEFAULTS, name):
                fix = f"drop the study's --set {name}"
            else:
                fix = f"give the study --set {name}={text}"
            raise ConfigError(
                f"{own}: the preset has {name}={value!r} where this study's trials have "
                f"{base[name]!r}; {fix}, or enqueue a preset of its settings"
            )
    params: dict[str, Any] = {}
    for dimension in space:
        needs = dimension.needs
        if needs is not None and params.get(needs, settings.get(needs)) in (None, _NONE):
            continue
        if dimension.name == "hidden_size":
            sizes = settings.get("hidden_sizes")
            if sizes is None or len(set(sizes)) != 1 or len(sizes) != base["horizon"]:
                raise ConfigError(
                    f"{own}: its network ({'net ' + settings['net'] if sizes is None else sizes}) "
                    f"is not one hidden width for each of the {base['horizon']} timesteps, as "
                    "the search's hidden_size is; give the study --set hidden_sizes=... or "
                    "--set net=..."
                )
            value = int(sizes[0])
        else:
            value = _NONE if settings[dimension.name] is None else settings[dimension.name]
        inside = (
            value in dimension.choices
            if dimension.choices
            else dimension.low <= value <= dimension.high
        )
        if not inside:
            span = dimension.choices or f"{dimension.low:g} to {dimension.high:g}"
            raise ConfigError(
                f"{own}: its {dimension.name} {value} is outside the search space ({span}); "
                f"give the study --set {dimension.name}={value} to fix it"
            )
        params[dimension.name] = value
    return params


def enqueue_presets(study: optuna.Study, setup: TuneSetup) -> list[str]:
    """Enqueue each ``--enqueue`` preset once per study (user attribute ``"enqueued"``).

    :return: the presets enqueued now (not those a former run enqueued).
    """
    known = {t.user_attrs.get("enqueued") for t in study.get_trials(deepcopy=False)}
    added = []
    for name, params in setup.enqueued:
        if name not in known:
            study.enqueue_trial(dict(params), user_attrs={"enqueued": name})
            added.append(name)
    return added


# --- the objective ----------------------------------------------------------------------------

#: One periodic evaluation of a trial: the iteration and every seed's evaluation (``None``: the
#: seed diverged).
Evaluation = tuple[int, Sequence["dict | None"]]


@dataclass(frozen=True)
class Score:
    """A trial's objective and its parts (:func:`score_trial`).

    :param value: the objective, ``final + (stable + speed + closeness) / (6 K)``.
    :param optimal: how many seeds are optimal at the end.
    :param n_seeds: K.
    :param final: F, the fraction of seeds optimal at the end.
    :param stable: S, the fraction optimal at each of the last evaluations and at the end.
    :param speed: T, the mean of ``1 - first optimal iteration / iterations`` (0: never).
    :param closeness: C, the mean normalised exact value at the end.
    :param first_optimal: per seed, the first evaluation's iteration at which it was optimal.
    """

    value: float
    optimal: int
    n_seeds: int
    final: float
    stable: float
    speed: float
    closeness: float
    first_optimal: tuple[int | None, ...]

    def record(self, iteration: int) -> dict[str, Any]:
        """What a trial stores of its score (user attribute ``"score"``)."""
        return {
            "iteration": iteration, "optimal": self.optimal, "seeds": self.n_seeds,
            "F": self.final, "S": self.stable, "T": self.speed, "C": self.closeness,
            "first_optimal": list(self.first_optimal),
        }  # fmt: skip


def _is_optimal(evaluation: dict | None) -> bool:
    return evaluation is not None and bool(evaluation.get("optimal"))


def score_trial(
    history: Sequence[Evaluation],
    end: Sequence[dict | None],
    iterations: int,
    optimum: float,
    lowest: float,
) -> Score:
    """The objective of a trial of K seeds, to maximise.

    ``objective = F + (S + T + C) / (6 K)``, where

    - F: the fraction of seeds exactly optimal at the end (``end[k]["optimal"]``): what a
      thesis table reports, so what the search is for;
    - S: the fraction of seeds optimal at each of the last :data:`STABILITY_WINDOW` periodic
      evaluations and at the end (stability: a seed that found the optimum and stays there);
    - T: the mean over seeds of ``1 - i_k / iterations`` with ``i_k`` the first periodic
      evaluation at which seed k was optimal, 0 for a seed never optimal (speed);
    - C: the mean over seeds of ``clip((V - V_low) / (V* - V_low), 0, 1)`` with V the seed's
      exact value at the end, V* the optimum and V_low the lowest value any policy can have
      (closeness: a signal for the sampler and the pruner while no seed is optimal yet).

    S, T and C lie in [0, 1], so the three tie-breaks add at most ``1 / (2 K)``, less than the
    ``1 / K`` of one more optimal seed: a trial with more optimal seeds always scores higher. A
    diverged seed (``None``) counts as not optimal, with C = 0. During training the same formula
    scores the evaluations so far, the latest one standing for the end.

    :param history: the periodic evaluations, oldest first: ``(iteration, evaluations)``.
    :param end: every seed's final evaluation (``None``: diverged).
    :param iterations: the trial's budget (T's denominator).
    :param optimum: the optimal value V*.
    :param lowest: V_low (:func:`lowest_value`).
    :return: the objective and its parts.
    """
    K = len(end)
    if K == 0:
        raise ValueError("a trial has at least one seed")
    window = [evaluations for _, evaluations in history[-STABILITY_WINDOW:]] + [end]
    final = sum(_is_optimal(e) for e in end) / K
    stable = sum(all(_is_optimal(w[k]) for w in window) for k in range(K)) / K
    first = tuple(
        next((i for i, evaluations in history if _is_optimal(evaluations[k])), None)
        for k in range(K)
    )
    speed = sum(0.0 if i is None else min(max(1.0 - i / iterations, 0.0), 1.0) for i in first) / K
    span = optimum - lowest
    closeness = 0.0
    for e in end:
        if e is not None:
            closeness += 1.0 if span <= 0 else min(max((e["exact_value"] - lowest) / span, 0), 1)
    closeness /= K
    value = final + (stable + speed + closeness) / (6 * K)
    return Score(value, round(final * K), K, final, stable, speed, closeness, first)


def pool_scores(scores: Sequence[Score], n_problems: int) -> Score:
    """The objective of a trial over ``n_problems`` problems, K seeds each: the P K seeds scored
    as one trial, ``F + (S + T + C) / (6 P K)`` with F, S, T, C the means of the problems'
    own (a problem not trained yet counts as no seed optimal, with C = 0). One more optimal
    seed on any problem still outweighs every tie-break; for one problem it is that problem's
    :func:`score_trial`, to the bit.

    :param scores: the problems' :func:`score_trial` so far, in the study's problem order.
    :param n_problems: P, the problems each trial trains.
    """
    if not scores or len(scores) > n_problems:
        raise ValueError(f"{len(scores)} scores for {n_problems} problems")
    P, K = n_problems, scores[0].n_seeds
    final, stable, speed, closeness = (
        sum(getattr(score, part) for score in scores) / P
        for part in ("final", "stable", "speed", "closeness")
    )
    value = final + (stable + speed + closeness) / (6 * P * K)
    first = tuple(i for score in scores for i in score.first_optimal)
    first += (None,) * (K * (P - len(scores)))
    optimal = sum(score.optimal for score in scores)
    return Score(value, optimal, P * K, final, stable, speed, closeness, first)


def lowest_value(problem: DecPOMDP, horizon: int) -> float:
    """The lowest value any policy can have: ``sum_{t < h} discount^t * min R``."""
    return float(sum(problem.discount**t for t in range(horizon)) * float(problem.R.min()))


# --- the setup --------------------------------------------------------------------------------


@dataclass(frozen=True)
class TunedProblem:
    """One problem every trial trains.

    :param name: a built-in name or a problem file's absolute path.
    :param optimum: its optimal value at the tune's horizon, V*.
    :param lowest: the lowest value a policy can have there, V_low (:func:`lowest_value`).
    """

    name: str
    optimum: float
    lowest: float

    @property
    def stem(self) -> str:
        return Path(self.name).stem


@dataclass(frozen=True)
class TuneSetup:
    """Everything a tune (and each of its worker processes) needs, checked; picklable.

    :param base: every run setting but the managed ones, for every trial before sampling (its
        ``problem`` is the first of ``problems``).
    :param space: the names of the searched dimensions.
    :param fixed: the settings ``--set`` gave.
    :param problems: the problems each trial trains, in order (``--problem``, repeatable).
    :param enqueued: ``(preset, params)`` of each ``--enqueue``, the first trials to run.
    """

    base: dict[str, Any]
    space: tuple[str, ...]
    fixed: tuple[str, ...]
    seeds: tuple[int, ...]
    trials: int
    out: str
    storage: str
    study_name: str
    sampler: str
    sampler_seed: int
    pruner: str
    startup_trials: int
    warmup_steps: int
    jobs: int
    preset_name: str
    command: tuple[str, ...]
    problems: tuple[TunedProblem, ...]
    evaluations: int = 0
    enqueued: tuple[tuple[str, dict[str, Any]], ...] = ()

    @property
    def iterations(self) -> int:
        return int(self.base["iterations"])

    @property
    def dimensions(self) -> tuple[Dimension, ...]:
        return tuple(d for d in SEARCH_SPACE if d.name in self.space)

    @property
    def trials_dir(self) -> Path:
        return Path(self.out) / TRIALS_DIR

    def record(self, by_path: bool = False) -> dict[str, Any]:
        """What the study records of its command (:data:`STUDY_RECORD`); a rerun must match.
        A problem file is recorded by its name and content (:func:`problem_identity`), not its
        path, so that machines sharing a study may keep the file in different places.

        :param by_path: the record as studies made before that kept it: by absolute path.
        """

        def named(problem: str) -> str:
            return problem if by_path else problem_identity(problem)

        settings = {**self.base, "problem": named(self.base["problem"])}
        record = {
            "settings": settings, "seeds": seeds_label(self.seeds),
            "iterations": self.iterations, "search_space": list(self.space),
        }  # fmt: skip
        if len(self.problems) > 1:  # a one-problem study keeps the record it always had
            record["problems"] = [named(problem.name) for problem in self.problems]
        return json.loads(json.dumps(record))

    def trial_name(self, number: int, problem: int = 0) -> str:
        """Trial ``number``'s run name on ``problems[problem]``: ``trial-<n>``, or with several
        problems ``trial-<n>-<problem stem>``."""
        if len(self.problems) == 1:
            return f"trial-{number}"
        return f"trial-{number}-{self.problems[problem].stem}"


def problem_identity(problem: str) -> str:
    """A built-in problem's name, or a problem file's name and the SHA-256 of its bytes."""
    from ..core.problems import BUILT_IN

    if problem in BUILT_IN:
        return problem
    digest = hashlib.sha256(Path(problem).read_bytes()).hexdigest()
    return f"{Path(problem).name} sha256:{digest}"


def parse_fixed(assignments: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` as settings by field name, each value checked.

    :raises ConfigError: no ``=``, an unknown key, a key tune sets itself, a bad value.
    """
    fixed: dict[str, Any] = {}
    for text in assignments:
        key, equals, value = text.partition("=")
        key = key.strip()
        if not equals or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
        name = field_name(key)
        if name is None:
            raise ConfigError(
                f"--set {key}: unknown setting; settings are train.py flags without the dashes "
                "(see python train.py --help), e.g. --set learning_rate=0.01"
            )
        if name in FLAG_KEYS:
            raise ConfigError(f"--set {key}: give it with {FLAG_KEYS[name]} instead")
        if name in MANAGED_KEYS:
            raise ConfigError(f"--set {key}: tune sets {flag(name)} itself for every trial")
        fixed[name] = coerce(name, value.strip())
        if name == "restarts" and fixed[name] != 1:
            raise ConfigError(
                f"--set {key}: a trial trains each seed once (its objective counts seeds); tune "
                "without it and train the preset with --restarts"
            )
    return fixed


def default_out(stems: Sequence[str], horizon: int, learner: str, exploration: str) -> Path:
    """``tunes/<problem stem>-h<h>-<learner>-<exploration>`` (the stems joined by ``+``)."""
    return Path("tunes") / f"{'+'.join(stems)}-h{horizon}-{learner}-{exploration}"


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path.expanduser().resolve()}"


def prepare(args: argparse.Namespace, command: Sequence[str] | None = None) -> TuneSetup:
    """Check the command line and the base settings; nothing is written.

    :param command: the command line recorded in the preset (default: ``sys.argv``).
    :raises ConfigError: a bad flag or ``--set``, invalid base settings, a problem without a
        known optimum.
    """
    from ..core.evaluation import OPTIMUM_MAX_POLICIES, known_optimum
    from ..core.problems import BUILT_IN, load_problem
    from ..learning.presets import load_preset

    if args.evaluations > args.iterations:
        raise ConfigError(
            f"--evaluations {args.evaluations} exceeds --iterations {args.iterations}; evaluate "
            "at most once per iteration"
        )
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.preset_name):
        raise ConfigError(f"--preset-name {args.preset_name!r}: use letters, digits, _ . -")
    if args.seeds_per_trial > MAX_SEEDS:
        raise ConfigError(f"--seeds-per-trial must be at most {MAX_SEEDS}")
    fixed = parse_fixed(args.assignments)
    exploration = args.exploration or VALID_COMBINATIONS[args.learner][0]
    given = args.problem or [DEFAULTS.problem]
    names = [
        name if name in BUILT_IN or not Path(name).is_file()
        else str(Path(name).expanduser().resolve())
        for name in given
    ]  # fmt: skip
    stems = [Path(name).stem for name in names]
    if len(set(stems)) < len(stems):
        twice = next(stem for stem in stems if stems.count(stem) > 1)
        raise ConfigError(f"--problem {twice} is given twice; give each problem once")
    if len(names) > 1 and "optimum" in fixed:
        raise ConfigError(
            "--set optimum gives one problem's optimum, and this tune has several problems; "
            "tune a problem whose optimum is unknown on its own"
        )
    settings = {
        **{name: getattr(DEFAULTS, name) for name in SETTINGS if name not in MANAGED_KEYS},
        "problem": names[0], "horizon": args.horizon, "learner": args.learner,
        "exploration": exploration, "statistic": args.statistic, "iterations": args.iterations,
        "eval_interval": args.iterations // args.evaluations, **fixed,
    }  # fmt: skip
    problems = []
    for name, shown in zip(names, given, strict=True):
        RunConfig(**{**settings, "problem": name}).validate()
        problem = load_problem(name, settings["discount"])
        optimum = known_optimum(problem, args.horizon, settings["optimum"])
        if optimum is None:
            raise ConfigError(
                f"the optimal value of {problem.name} at horizon {args.horizon} is unknown (more "
                f"than {OPTIMUM_MAX_POLICIES} policies to enumerate) and tuning scores trials by "
                "it; give it with --set optimum=V, or tune a smaller --horizon (sb3-sigma solve "
                f"{shown} --horizon H shows an optimum)"
            )
        problems.append(TunedProblem(name, float(optimum), lowest_value(problem, args.horizon)))
    out = Path(args.out) if args.out else default_out(stems, args.horizon, args.learner,
                                                       exploration)  # fmt: skip
    out = out.expanduser().resolve()
    space = search_space(list(fixed))
    enqueued = []
    for name in dict.fromkeys(args.enqueue):
        preset = load_preset(name, "--enqueue")
        enqueued.append((preset.name, preset_params(preset, settings, space)))
    first = args.first_seed
    return TuneSetup(
        base=settings,
        space=tuple(d.name for d in space),
        fixed=tuple(fixed),
        seeds=tuple(range(first, first + args.seeds_per_trial)),
        trials=args.trials,
        out=str(out),
        storage=args.storage or sqlite_url(out / STUDY_FILE),
        study_name=args.study_name or out.name,
        sampler=args.sampler,
        sampler_seed=args.sampler_seed,
        pruner=args.pruner,
        startup_trials=args.startup_trials,
        warmup_steps=int(args.warmup_fraction * args.iterations),
        jobs=args.jobs,
        preset_name=args.preset_name,
        command=tuple(command if command is not None else ["sb3-sigma", *sys.argv[1:]]),
        problems=tuple(problems),
        evaluations=args.evaluations,
        enqueued=tuple(enqueued),
    )


# --- the study --------------------------------------------------------------------------------


def quiet_optuna() -> None:
    """Optuna logs every trial (a failed one with its traceback); tune prints its own lines."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    warnings.filterwarnings("ignore", category=FutureWarning, module="optuna")


def make_storage(url: str) -> optuna.storages.RDBStorage:
    """An RDB storage with Optuna's heartbeat: a trial whose worker was killed is failed once
    it is stale and retried with the same parameters (at most :data:`MAX_RETRY` times).

    An SQLite storage begins every transaction with ``BEGIN IMMEDIATE`` (:func:`_serialize`).
    """
    import optuna

    sqlite = url.startswith("sqlite")
    # pysqlite's own implicit BEGIN is turned off, so that _serialize's BEGIN IMMEDIATE is the one
    engine = {"connect_args": {"timeout": 60, "isolation_level": None}} if sqlite else None
    with warnings.catch_warnings():  # the heartbeat is "experimental" since Optuna 2.8
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            from optuna.storages import RetryHeartbeatStaleTrialCallback as Retry

            callback = {"heartbeat_stale_trial_callback": Retry(max_retry=MAX_RETRY)}
        except ImportError:  # optuna < 4.9
            from optuna.storages import RetryFailedTrialCallback

            callback = {"failed_trial_callback": RetryFailedTrialCallback(max_retry=MAX_RETRY)}
        storage = optuna.storages.RDBStorage(
            url, engine_kwargs=engine, heartbeat_interval=HEARTBEAT_SECONDS,
            grace_period=GRACE_SECONDS, **callback,
        )  # fmt: skip
    if sqlite:
        _serialize(storage.engine)
    return storage


def _serialize(engine: Any) -> None:
    """Begin each transaction of ``engine`` (SQLite) with ``BEGIN IMMEDIATE``: it takes the
    database's write lock first, so that a read and the write that depends on it are atomic.

    Optuna hands a waiting (enqueued) trial to a worker by reading that it is waiting and then
    marking it running, with ``SELECT ... FOR UPDATE``, which SQLite ignores: two ``--jobs``
    workers that asked at the same moment both got the trial (a retried trial of a resumed tune,
    say), and the second one's run folder already existed. Other workers now wait for the lock
    (up to the connection's 60 s timeout).
    """
    import sqlalchemy

    sqlalchemy.event.listen(engine, "begin", lambda connection: connection.exec_driver_sql(
        "BEGIN IMMEDIATE"))  # fmt: skip


def make_sampler(
    setup: TuneSetup, worker: int = 0, existing: int = 0
) -> optuna.samplers.BaseSampler:
    """TPE or random, seeded from ``--sampler-seed``, the worker and the trials already in the
    study, so that parallel workers and resumed runs do not repeat each other's samples."""
    import numpy as np
    import optuna

    seed = int(np.random.SeedSequence([setup.sampler_seed, worker, existing]).generate_state(1)[0])
    if setup.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=setup.startup_trials)


def make_pruner(setup: TuneSetup) -> optuna.pruners.BasePruner:
    import optuna

    if setup.pruner == "none":
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(
        n_startup_trials=setup.startup_trials, n_warmup_steps=setup.warmup_steps
    )


def _storage_or_error(url: str) -> optuna.storages.RDBStorage:
    try:
        return make_storage(url)
    except Exception as error:  # sqlalchemy: a bad URL, a missing driver, an unreachable server
        raise ConfigError(f"--storage {hide_password(url)}: {error}") from None


def open_study(setup: TuneSetup, worker: int = 0) -> optuna.Study:
    """Create the study (recording :meth:`TuneSetup.record`) or load it and check that it was
    made with the same settings; the worker's sampler is :func:`make_sampler`'s.

    :raises ConfigError: the study was made with other settings, or a new study would mix its
        trial folders with another's.
    """
    import optuna

    Path(setup.out).mkdir(parents=True, exist_ok=True)
    storage = _storage_or_error(setup.storage)
    study = optuna.create_study(
        storage=storage, study_name=setup.study_name, direction="maximize",
        pruner=make_pruner(setup), load_if_exists=True,
    )  # fmt: skip
    study.sampler = make_sampler(setup, worker, len(study.get_trials(deepcopy=False)))
    record = setup.record()
    stored = study.user_attrs.get(STUDY_RECORD)
    if stored is None:
        if study.get_trials(deepcopy=False):
            raise ConfigError(
                f"study {setup.study_name} in {hide_password(setup.storage)} was not made by "
                "sb3-sigma tune; use another --study-name or --out"
            )
        if setup.trials_dir.is_dir() and any(setup.trials_dir.iterdir()):
            raise ConfigError(
                f"{setup.trials_dir} holds the trials of another study; use another --out"
            )
        study.set_user_attr(STUDY_RECORD, record)
    elif (filled := _filled(stored, record)) not in (record, setup.record(by_path=True)):
        differ = _differences(filled, record)
        raise ConfigError(
            f"{setup.out}: study {setup.study_name} was made with other settings (differs in "
            f"{', '.join(differ)}); use another --out or the same flags"
        )
    return study


def _filled(stored: dict, record: dict) -> dict:
    """``stored`` with each setting it lacks and ``record`` has set to that setting's default:
    a study made before a setting existed was made with its default."""
    settings = stored.get("settings", {})
    defaults = json.loads(json.dumps({
        name: getattr(DEFAULTS, name) for name in record["settings"]
        if name not in settings and name in SETTINGS
    }))  # fmt: skip
    return {**stored, "settings": {**defaults, **settings}}


def _differences(stored: dict, record: dict) -> list[str]:
    names = [key for key in record if key != "settings" and stored.get(key) != record[key]]
    old, new = stored.get("settings", {}), record["settings"]
    names += [key for key in sorted(set(old) | set(new)) if old.get(key) != new.get(key)]
    return names or ["its record"]


def counted_trials(study: optuna.Study) -> int:
    """The trials that count toward ``--trials``: complete and pruned ones."""
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def enqueue_interrupted(study: optuna.Study) -> list[int]:
    """Enqueue once, with the same parameters, every trial that Ctrl-C stopped (user attribute
    ``"interrupted"``); the retry records ``retry_of``.

    :return: the numbers of the trials enqueued again.
    """
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    retried = {t.user_attrs.get("retry_of") for t in trials}
    again = []
    for trial in trials:
        interrupted = trial.user_attrs.get("interrupted") is True
        if trial.state == TrialState.FAIL and interrupted and trial.number not in retried:
            study.enqueue_trial(dict(trial.params), user_attrs={"retry_of": trial.number})
            again.append(trial.number)
    return again


# --- one trial --------------------------------------------------------------------------------


def trial_config(
    setup: TuneSetup, params: dict[str, Any], number: int, problem: int = 0
) -> RunConfig:
    """The validated run config of trial ``number`` on ``setup.problems[problem]``.

    :raises ConfigError: the settings cannot run (naming the trial).
    """
    settings = effective_settings(setup.base, params)
    settings.update(
        problem=setup.problems[problem].name, seed=setup.seeds[0],
        log_dir=str(setup.trials_dir), name=setup.trial_name(number, problem), progress=False,
        torch_threads=1,
    )  # fmt: skip
    try:
        return RunConfig(**settings).validate()
    except ConfigError as error:
        raise ConfigError(f"trial {number}'s settings cannot run: {error}; fix --set") from None


def _final_result(run: Any) -> dict | None:
    """A seed's final evaluation from its ``results.json`` (``None``: it diverged)."""
    results = run.read_results()
    return results if results is not None and results.get("status") == "finished" else None


def _say(text: str) -> None:
    print(text, flush=True)


class Interrupts:
    """Ctrl-C that never lands inside a write to the study.

    While a trial trains (:meth:`training`) Ctrl-C raises ``KeyboardInterrupt`` at once, as
    Python's default handler does; anywhere else (Optuna's ``ask`` and ``tell``, a report to the
    study) it is held and raised at the next :meth:`check`: after the write, or after the trial
    in progress was recorded. So an interrupted trial is always recorded as one.
    """

    def __init__(self) -> None:
        self.pending = False
        self.armed = False

    def handler(self, signum: int, frame: Any) -> None:
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt
        self.pending = True

    def check(self) -> None:
        """Raise the ``KeyboardInterrupt`` of a Ctrl-C held since the last check."""
        if self.pending:
            self.pending = False
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def training(self) -> Iterator[None]:
        """Ctrl-C raises at once inside the block."""
        self.check()
        self.armed = True
        try:
            yield
        finally:
            self.armed = False

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Ctrl-C waits for the end of the block (inside :meth:`training`)."""
        armed, self.armed = self.armed, False
        try:
            yield
        finally:
            self.armed = armed
        self.check()

    def installed(self) -> contextlib.AbstractContextManager[None]:
        """This handler for SIGINT in the block (where the main thread runs it)."""
        return signal_handlers({signal.SIGINT: self.handler})


class Objective:
    """The objective Optuna optimises: trains one trial's seeds and scores them.

    :param setup: the tune's settings.
    :param interrupts: where Ctrl-C may stop a trial (:class:`Interrupts`).
    """

    def __init__(self, setup: TuneSetup, interrupts: Interrupts | None = None) -> None:
        self.setup = setup
        self.interrupts = interrupts or Interrupts()

    def __call__(self, trial: optuna.Trial) -> float:
        try:
            if trial.user_attrs.get("interrupted") is not None:  # copied into a retry
                trial.set_user_attr("interrupted", False)
            params = sample_params(trial, self.setup.dimensions, self.setup.base)
            configs = [
                trial_config(self.setup, params, trial.number, p)
                for p in range(len(self.setup.problems))
            ]
            trial.set_user_attr("config", configs[0].to_dict())
            self.interrupts.check()
            return self._train(trial, configs)
        except KeyboardInterrupt:
            trial.set_user_attr("interrupted", True)
            _say(f"trial {trial.number}: interrupted")
            raise

    def _train(self, trial: optuna.Trial, configs: Sequence[RunConfig]) -> float:
        """Train the trial on every problem in turn (:meth:`_train_problem`); the pooled
        objective (:func:`pool_scores`)."""
        setup, n = self.setup, trial.number
        retry = trial.user_attrs.get("retry_of")
        _say(f"trial {n}: started" + (f" (retry of trial {retry})" if retry is not None else ""))
        done: list[tuple[Score, int]] = []  # each problem trained: its score, its last iteration
        for p, config in enumerate(configs):
            done.append(self._train_problem(trial, p, config, done))
        score = pool_scores([score for score, _ in done], len(setup.problems))
        trial.set_user_attr("score", self._record(score, done))
        _say(
            f"trial {n}: complete, {score.optimal}/{score.n_seeds} optimal, objective "
            f"{score.value:.4f}"
        )
        return score.value

    def _train_problem(
        self, trial: optuna.Trial, p: int, config: RunConfig, done: list[tuple[Score, int]]
    ) -> tuple[Score, int]:
        """Train trial ``trial`` on problem ``p`` after the problems ``done``. After each
        periodic evaluation it reports the pooled objective so far at ``step = p * iterations +
        iteration`` (so that a step means the same in every trial) and may be pruned, from the
        warm-up on.

        :return: the problem's score and its last iteration.
        """
        import optuna

        from ..errors import DivergedError
        from ..learning.trainer import Trainer

        setup, n, problem = self.setup, trial.number, self.setup.problems[p]
        where = f"{problem.stem} " * (len(setup.problems) > 1)
        trainer = Trainer.create(config, list(setup.command), list(setup.seeds))
        history: list[Evaluation] = []

        def on_evaluation(trainer: Trainer, evaluations: list[dict | None]) -> None:
            iteration = trainer.iteration
            history.append((iteration, list(evaluations)))
            current = score_trial(history, evaluations, setup.iterations, problem.optimum,
                                  problem.lowest)  # fmt: skip
            so_far = [*done, (current, iteration)]
            score = pool_scores([score for score, _ in so_far], len(setup.problems))
            with self.interrupts.held():
                trial.report(score.value, p * setup.iterations + iteration)
                trial.set_user_attr("score", self._record(score, so_far))
                prune = iteration >= setup.warmup_steps and trial.should_prune()
            _say(
                f"trial {n}: {where}iteration {iteration}/{setup.iterations}, "
                f"{current.optimal}/{current.n_seeds} optimal, objective {score.value:.4f}"
            )
            if prune:
                _say(f"trial {n}: pruned at {where}iteration {iteration}")
                raise optuna.TrialPruned(f"pruned at {where}iteration {iteration}")

        with contextlib.suppress(DivergedError), self.interrupts.training():
            trainer.train(on_evaluation=on_evaluation)  # diverged seeds score as not optimal
        end = [_final_result(run) for run in trainer.runs]
        score = score_trial(history, end, setup.iterations, problem.optimum, problem.lowest)
        return score, trainer.iteration

    def _record(self, pooled: Score, done: Sequence[tuple[Score, int]]) -> dict[str, Any]:
        """What the trial stores of its score (user attribute ``"score"``): the ``pooled``
        record (:func:`pool_scores` of ``done``) at the last problem's iteration, with several
        problems each one's record under ``"problems"`` (by stem)."""
        problems = self.setup.problems
        record = pooled.record(done[-1][1])
        if len(problems) > 1:
            record["problems"] = {
                problem.stem: score.record(iteration)
                for problem, (score, iteration) in zip(problems, done, strict=False)
            }
        return record


def run_trials(setup: TuneSetup, worker: int = 0, study: optuna.Study | None = None) -> None:
    """One worker: run trials on the study until ``--trials`` of them count.

    :param study: the study as :func:`open_study` opened it (default: open it here).
    :raises KeyboardInterrupt: Ctrl-C, once the trial it stopped is recorded.
    """
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    quiet_optuna()
    study = open_study(setup, worker) if study is None else study
    if counted_trials(study) >= setup.trials:
        return
    interrupts = Interrupts()
    enough = MaxTrialsCallback(setup.trials, states=(TrialState.COMPLETE, TrialState.PRUNED))
    with interrupts.installed():
        study.optimize(
            Objective(setup, interrupts), gc_after_trial=True,
            callbacks=[enough, lambda study, trial: interrupts.check()],
        )  # fmt: skip
        interrupts.check()


def _worker(setup: TuneSetup, worker: int) -> None:
    """A ``--jobs`` worker process: errors as one line, Ctrl-C as a quiet exit."""
    from ..console import user_errors

    try:
        with user_errors(f"{PROG} (worker {worker})"):
            run_trials(setup, worker)
    except KeyboardInterrupt:
        raise SystemExit(INTERRUPTED_STATUS) from None


def run_workers(setup: TuneSetup) -> list[int]:
    """``--jobs`` worker processes (spawned), each optimising the same study; their exit codes.

    SIGINT stops the tune even where it was started with SIGINT ignored (a background job of a
    shell script): the workers are then interrupted as by Ctrl-C.

    :raises KeyboardInterrupt: Ctrl-C or SIGINT to this process, or to every worker that had not
        finished, once every worker has stopped.
    """
    context = multiprocessing.get_context("spawn")
    workers = [
        context.Process(target=_worker, args=(setup, worker), name=f"tune-worker-{worker}")
        for worker in range(setup.jobs)
    ]
    try:
        with signal_handlers({signal.SIGINT: signal.default_int_handler}):
            for process in workers:
                process.start()
            for process in workers:
                process.join()
    except KeyboardInterrupt:
        with ignored_interrupts():
            started = [process for process in workers if process.pid is not None]
            deadline = time.monotonic() + FORWARD_SECONDS
            for process in started:  # Ctrl-C reached the workers too; a plain SIGINT did not
                process.join(timeout=max(deadline - time.monotonic(), 0.0))
            for process in started:
                if process.is_alive():
                    os.kill(process.pid, signal.SIGINT)
            for process in started:
                process.join()
        raise
    codes = [int(process.exitcode or 0) for process in workers]
    if INTERRUPTED_STATUS in codes and set(codes) <= {0, INTERRUPTED_STATUS}:
        raise KeyboardInterrupt  # the workers were interrupted, not this process
    return codes


def ignored_interrupts() -> contextlib.AbstractContextManager[None]:
    """Ignore Ctrl-C while the block runs (writing the outputs of a stopped tune)."""
    return signal_handlers({signal.SIGINT: signal.SIG_IGN})


# --- the outputs ------------------------------------------------------------------------------


def hide_password(url: str) -> str:
    """A storage URL without its password."""
    return re.sub(r"(://[^:/@]+:)[^@]+@", r"\1***@", url)


def recorded_storage(url: str) -> str:
    """The storage as the preset and the report record it: without its password, and a SQLite
    file inside the current folder by its path from there (``sqlite:///tunes/fast/study.db``),
    so that a preset shipped from a checkout names no folder of the machine that tuned it."""
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if path.is_absolute() and path.is_relative_to(Path.cwd()):
            return f"sqlite:///{path.relative_to(Path.cwd()).as_posix()}"
    return hide_password(url)


def tuned_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Complete trials of this tune (those with a ``"config"``), best first."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    trials = [t for t in trials if "config" in t.user_attrs and t.value is not None]
    return sorted(trials, key=lambda t: (-t.value, t.number))


def preset_settings(trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
    """A trial's effective settings but its problem and bookkeeping (:data:`NOT_IN_PRESET`):
    the learner it was tuned for (:data:`PRESET_IDENTITY`) and every other setting that is not
    ``train.py``'s default."""
    config = trial.user_attrs["config"]
    return {
        k: v for k, v in config.items()
        if k not in NOT_IN_PRESET and v is not None
        and (k in PRESET_IDENTITY or v != getattr(DEFAULTS, k))
    }  # fmt: skip


def write_tuned_preset(study: optuna.Study, setup: TuneSetup, best: Any) -> Path:
    """``OUT/<preset-name>.toml``: the best trial's settings and how they were found."""
    from ..learning.presets import Preset, write_preset

    score = best.user_attrs.get("score", {})
    base = setup.base
    description = (
        f"{base['learner']} ({base['exploration']}) on {problems_text(setup)} "
        f"h={base['horizon']}, tuned for {setup.iterations} iterations by sb3-sigma tune"
    )
    found = {
        "command": shlex.join(setup.command),
        "trials": counted_trials(study),
        "seeds": seeds_label(setup.seeds),
        "iterations": setup.iterations,
        "date": _dt.date.today().isoformat(),
        "objective": float(best.value),
        "optimal": optimal_text(score, setup),
        "trial": best.number,
        "storage": recorded_storage(setup.storage),
        "study": setup.study_name,
    }
    if len(setup.problems) > 1:
        found["problems"] = [problem.stem for problem in setup.problems]
    path = Path(setup.out) / f"{setup.preset_name}.toml"
    write_preset(path, Preset(setup.preset_name, description, preset_settings(best), found))
    return path


def problems_text(setup: TuneSetup) -> str:
    """The problems' stems, ``dectiger`` or ``dectiger, dectiger_skewed``."""
    return ", ".join(problem.stem for problem in setup.problems)


def optimal_text(score: dict, setup: TuneSetup) -> str:
    """A trial's optimal seeds at the end: ``17/20``, or with several problems each one's and
    the sum, ``dectiger 12/20, 2generals 0/20 (12/40)``."""
    K = len(setup.seeds)
    total = f"{score.get('optimal', 0)}/{K * len(setup.problems)}"
    by_problem = score.get("problems")
    if len(setup.problems) == 1 or not by_problem:
        return total
    parts = [
        f"{problem.stem} {by_problem[problem.stem]['optimal']}/{K}"
        if problem.stem in by_problem else f"{problem.stem} -"
        for problem in setup.problems
    ]  # fmt: skip
    return f"{', '.join(parts)} ({total})"


def _format_value(value: Any) -> str:
    if isinstance(value, float) and not isinstance(value, bool):
        return f"{value:.4g}"
    return str(value)


def _first_optimal_text(score: dict) -> str:
    reached = [i for i in score.get("first_optimal", []) if i is not None]
    if not reached:
        return "-"
    return f"{statistics.median(reached):g} ({len(reached)} seeds)"


def _seconds(trial: Any) -> float:
    if trial.datetime_start is None or trial.datetime_complete is None:
        return 0.0
    return (trial.datetime_complete - trial.datetime_start).total_seconds()


def report_lines(study: optuna.Study, setup: TuneSetup, notes: Sequence[str]) -> list[str]:
    """``report.md``: the best trials, the counts by state and the wall time."""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    counts = {state: sum(t.state == state for t in trials) for state in TrialState}
    ranked = tuned_trials(study)
    pruned = [t for t in trials if t.state == TrialState.PRUNED and t.value is not None]
    ranked += sorted(pruned, key=lambda t: (-t.value, t.number))
    finished = [t for t in trials if t.datetime_complete is not None]
    span = 0.0
    if finished:
        start = min(t.datetime_start for t in finished if t.datetime_start is not None)
        span = (max(t.datetime_complete for t in finished) - start).total_seconds()
    base, K, P = setup.base, len(setup.seeds), len(setup.problems)
    optima = ", ".join(f"{problem.optimum:g}" for problem in setup.problems)
    lines = [
        f"# sb3-sigma tune: {setup.study_name}",
        "",
        f"- command: `{shlex.join(setup.command)}`",
        f"- problem{'s' * (P > 1)} {problems_text(setup)}, horizon {base['horizon']}, learner "
        f"{base['learner']}, exploration {base['exploration']}, statistic {base['statistic']}",
        f"- seeds {seeds_label(setup.seeds)} (K = {K}) per trial"
        + (" on each problem in turn" if P > 1 else "")
        + f", {setup.iterations} iterations, an evaluation every {base['eval_interval']}; "
        f"optim{'a' if P > 1 else 'um'} {optima}",
        f"- searched: {', '.join(setup.space) or 'nothing'}"
        + (f"; fixed by --set: {', '.join(setup.fixed)}" if setup.fixed else ""),
        "- objective: F + (S + T + C) / (6K): F the fraction of seeds optimal at the end, S "
        "stable (optimal at the last 3 evaluations and the end), T speed, C closeness of the "
        "value (see `sb3_sigma.experiments.tune.score_trial`)"
        + (
            f"; the {P} problems' seeds pooled as P K = {P * K} seeds (`pool_scores`)"
            if P > 1
            else ""
        ),  # fmt: skip
        f"- trials: {counts[TrialState.COMPLETE]} complete, {counts[TrialState.PRUNED]} pruned, "
        f"{counts[TrialState.FAIL]} failed, {counts[TrialState.RUNNING]} running, "
        f"{counts[TrialState.WAITING]} waiting (--trials {setup.trials})",
        f"- wall time: {duration_text(sum(_seconds(t) for t in trials))} of trials, "
        f"{duration_text(span)} from the first start to the last end",
        f"- storage `{recorded_storage(setup.storage)}`, study `{setup.study_name}`",
        "",
    ]
    if ranked and ranked[0].state == TrialState.COMPLETE:
        best = ranked[0]
        lines += [f"Best trial: {best.number} (objective {best.value:.4f}); preset "
                  f"`{setup.preset_name}.toml`.", ""]  # fmt: skip
    lines += [
        f"## The best {min(REPORT_TRIALS, len(ranked))} trials (complete first, then pruned "
        "at their last evaluation)",
        "",
        "| trial | state | objective | optimal | median first optimal | params |",
        "|---:|---|---:|---:|---:|---|",
    ]
    for t in ranked[:REPORT_TRIALS]:
        score = t.user_attrs.get("score", {})
        params = ", ".join(f"{k}={_format_value(v)}" for k, v in t.params.items())
        if "enqueued" in t.user_attrs:
            params = f"preset {t.user_attrs['enqueued']} (enqueued): {params}"
        lines.append(
            f"| {t.number} | {t.state.name.lower()} | {t.value:.4f} | "
            f"{optimal_text(score, setup)} | {_first_optimal_text(score)} | {params} |"
        )
    lines += ["", "## Figures", "", *notes, ""]
    return lines


def plot_figures(study: optuna.Study, setup: TuneSetup) -> list[str]:
    """``optimization_history.png`` and ``param_importances.png``; the lines report.md says
    about them (why one was not drawn)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization.matplotlib import (
        plot_optimization_history,
        plot_param_importances,
    )

    out, notes = Path(setup.out), []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        axes = plot_optimization_history(study)
        axes.figure.savefig(out / HISTORY_PLOT, dpi=100, bbox_inches="tight")
        plt.close(axes.figure)
        notes.append(f"![optimization history]({HISTORY_PLOT})")
        why = _no_importances(study)
        if why is None:
            try:
                axes = plot_param_importances(study, evaluator=_importance_evaluator())
                axes.figure.savefig(out / IMPORTANCE_PLOT, dpi=100, bbox_inches="tight")
                plt.close(axes.figure)
                notes.append(f"![parameter importances]({IMPORTANCE_PLOT})")
            except Exception as error:  # an evaluator that cannot fit these few trials
                why = f"Optuna could not compute them ({' '.join(str(error).split())})"
        if why is not None:
            (out / IMPORTANCE_PLOT).unlink(missing_ok=True)
            notes.append(f"{IMPORTANCE_PLOT} not drawn: {why}.")
    return notes


def _no_importances(study: optuna.Study) -> str | None:
    """Why the parameter importances cannot be computed, or ``None``."""
    trials = tuned_trials(study)
    if len(trials) < 2:
        return f"importances need at least 2 complete trials, the study has {len(trials)}"
    names = {name for t in trials for name in t.params}
    if not any(len({repr(t.params.get(name)) for t in trials}) > 1 for name in names):
        return "no parameter varies among the complete trials"
    return None


def _importance_evaluator() -> Any:
    """fANOVA (Optuna's default) where scikit-learn is installed, else PED-ANOVA."""
    import optuna

    try:
        import sklearn  # noqa: F401
    except ImportError:
        return optuna.importance.PedAnovaImportanceEvaluator()
    return optuna.importance.FanovaImportanceEvaluator(seed=0)


def write_outputs(study: optuna.Study, setup: TuneSetup) -> Path | None:
    """The preset, ``report.md`` and the figures, once a trial is complete.

    :return: the preset's path (``None``: no complete trial yet, nothing written).
    """
    ranked = tuned_trials(study)
    if not ranked:
        return None
    path = write_tuned_preset(study, setup, ranked[0])
    notes = plot_figures(study, setup)
    report = Path(setup.out) / REPORT_FILE
    report.write_text("\n".join(report_lines(study, setup, notes)), encoding="utf-8")
    return path


# --- the command line -------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sb3-sigma tune`` flags."""
    add = parser.add_argument
    add("--learner", choices=LEARNERS, required=True)
    add("--exploration", choices=STRATEGIES, default=None,
        help="default: sequenced for sigma-delta, individual-actions otherwise")  # fmt: skip
    add("--problem", action="append", default=None, metavar="PROBLEM",
        help=f"a built-in name or a .dpomdp file (default {DEFAULTS.problem}); repeat it to "
        "tune one preset on several problems: each trial trains its seeds on every problem in "
        "turn, and the objective pools them")  # fmt: skip
    add("--horizon", type=positive_int, default=DEFAULTS.horizon, metavar="H",
        help=f"default {DEFAULTS.horizon}")  # fmt: skip
    add("--statistic", choices=STATISTICS, default=DEFAULTS.statistic)
    add("--trials", type=positive_int, required=True, metavar="N",
        help="complete and pruned trials the study should hold (a rerun continues it)")  # fmt: skip
    add("--seeds-per-trial", type=positive_int, required=True, metavar="K",
        help="seeds trained at once in each trial")  # fmt: skip
    add(
        "--first-seed",
        type=non_negative_int,
        default=1000,
        metavar="S",
        help="the trials' seeds are S .. S+K-1 (default 1000, apart from sweeps' 0-49)",
    )  # noqa: E501 fmt: skip
    add("--iterations", type=positive_int, required=True, metavar="N",
        help="training iterations of every trial")  # fmt: skip
    add("--evaluations", type=positive_int, default=20, metavar="N",
        help="periodic evaluations per trial: where it reports and may be pruned "
        "(default 20)")  # fmt: skip
    add("--jobs", "-j", type=positive_int, default=1, metavar="J",
        help="worker processes sharing the study (default 1: in this process)")  # fmt: skip
    add("--out", default=None, metavar="DIR",
        help="tune folder (default tunes/<problem>-h<H>-<learner>-<exploration>)")  # fmt: skip
    add("--storage", default=None, metavar="URL",
        help="an Optuna RDB URL (sqlite:///..., postgresql://..., mysql://...) several machines "
        "can share (default: sqlite OUT/study.db)")  # fmt: skip
    add("--study-name", default=None, metavar="NAME", help="default: the name of OUT")
    add("--sampler", choices=("tpe", "random"), default="tpe")
    add("--sampler-seed", type=non_negative_int, default=0, metavar="SEED")
    add("--pruner", choices=("median", "none"), default="median")
    add("--startup-trials", type=non_negative_int, default=5, metavar="N",
        help="random trials before TPE, and complete trials before the pruner prunes "
        "(default 5)")  # fmt: skip
    add("--warmup-fraction", type=unit_fraction, default=0.5, metavar="F",
        help="no pruning in the first F of the iterations (default 0.5: earlier, before any "
        "seed is optimal, the objective is its closeness tie-break alone)")  # fmt: skip
    add("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
        help="fix a train.py setting for every trial and take it out of the search "
        "(repeatable)")  # fmt: skip
    add("--enqueue", action="append", default=[], metavar="PRESET",
        help="start the search from a preset (a name or a .toml file): its settings are the "
        "first trial, once per study (repeatable)")  # fmt: skip
    add("--preset-name", default="tuned", metavar="NAME",
        help="the preset written as OUT/NAME.toml (default tuned)")  # fmt: skip


def run_study(study: optuna.Study, setup: TuneSetup) -> int:
    """Run the study to ``--trials`` (in this process, or in ``--jobs`` workers).

    :return: 0, or 1 when a worker process failed.
    """
    done = counted_trials(study)
    if done >= setup.trials:
        _say(f"study {setup.study_name} already has {done} trials (--trials {setup.trials})")
        return 0
    again = enqueue_interrupted(study)
    if again:
        _say(f"retrying interrupted trial(s) {', '.join(map(str, again))}")
    for name in enqueue_presets(study, setup):
        _say(f"enqueued preset {name}: the next trial trains its settings")
    if setup.jobs == 1:
        run_trials(setup, study=study)
        return 0
    codes = run_workers(setup)
    failed = [worker for worker, code in enumerate(codes) if code != 0]
    if failed:
        print(f"{PROG}: worker(s) {', '.join(map(str, failed))} failed (see above)",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def main(args: argparse.Namespace) -> int:
    """``sb3-sigma tune``: 0 when ``--trials`` trials count, 130 when stopped by Ctrl-C."""
    setup = prepare(args)
    started = time.time()
    try:
        quiet_optuna()
        study = open_study(setup)  # refuses a study made with other settings: nothing written
        try:
            status = run_study(study, setup)
        finally:
            with ignored_interrupts():
                summary = _finish(study, setup, time.time() - started)
    except KeyboardInterrupt:
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return INTERRUPTED_STATUS
    _say(summary)
    return status


def _finish(study: optuna.Study, setup: TuneSetup, seconds: float) -> str:
    """Write the outputs; the summary line."""
    preset = write_outputs(study, setup)
    done = counted_trials(study)
    if preset is None:
        return f"{setup.study_name}: {done} trials, none complete yet ({duration_text(seconds)})"
    best = tuned_trials(study)[0]
    score = best.user_attrs.get("score", {})
    return (
        f"{setup.study_name}: {done} of --trials {setup.trials} trials in "
        f"{duration_text(seconds)}; "
        f"best trial {best.number}, objective {best.value:.4f}, {optimal_text(score, setup)} "
        f"optimal; wrote {preset} and {Path(setup.out) / REPORT_FILE}"
    )


__all__ = [
    "SEARCH_SPACE",
    "Dimension",
    "Objective",
    "Score",
    "TunedProblem",
    "TuneSetup",
    "add_arguments",
    "effective_settings",
    "lowest_value",
    "main",
    "open_study",
    "pool_scores",
    "prepare",
    "sample_params",
    "score_trial",
    "search_space",
    "write_outputs",
]
