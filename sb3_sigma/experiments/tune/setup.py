"""A tune's setup: the command line checked into a :class:`TuneSetup` (:func:`prepare`), what
every trial and every worker process needs."""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...errors import ConfigError
from ...learning.config import (
    DEFAULTS,
    MANAGED_KEYS,
    MAX_SEEDS,
    SETTINGS,
    VALID_COMBINATIONS,
    RunConfig,
    coerce,
    field_name,
    flag,
    seeds_label,
)
from .objective import lowest_value
from .space import FLAG_KEYS, SEARCH_SPACE, Dimension, preset_params, search_space

STUDY_FILE = "study.db"
TRIALS_DIR = "trials"


@dataclass(frozen=True)
class TunedProblem:
    """One problem every trial trains.

    :param name: a built-in name or a problem file's absolute path.
    :param optimum: its optimal value at the tune's horizon, V*.
    :param lowest: the lowest value a policy can have there, V_low
        (:func:`~.objective.lowest_value`).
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
        """What the study records of its command (:data:`~.study.STUDY_RECORD`); a rerun must match.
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
    from ...core.problems import BUILT_IN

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
    from ...core.evaluation import OPTIMUM_MAX_POLICIES, known_optimum
    from ...core.problems import BUILT_IN, load_problem
    from ...learning.presets import load_preset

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


def problems_text(setup: TuneSetup) -> str:
    """The problems' stems, ``dectiger`` or ``dectiger, dectiger_skewed``."""
    return ", ".join(problem.stem for problem in setup.problems)
