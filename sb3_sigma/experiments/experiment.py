"""Experiment files: the TOML configs in ``experiments/`` and the run settings they hold.

An experiment file (TOML, ``experiments/table9.1.toml``) names the thesis table it reproduces,
the seeds, the run settings shared by every configuration (``[settings]``), optional budgets of
its own (``[budget.NAME]``), and one ``[[configuration]]`` per column of the thesis's table with
the thesis's numbers beside it (the experiments of thesis chapters 6-9). Every file has the
budgets of ``sb3_sigma/experiments/budgets.toml``: ``thesis`` (the ``train.py`` defaults) and
``quick``; a file's own ``[budget.NAME]`` replaces a shared one of that name, or, with
``extends = "quick"``, adds its settings to that shared budget. Keys are ``train.py`` flags
without the dashes (``learning-rate`` or ``learning_rate``), checked against the one schema of run
settings (:mod:`sb3_sigma.learning.config`); precedence, lowest first: ``[settings]``, the
configuration, the budget, ``--set KEY=VALUE`` on the command line. Any of these tables may say
``preset = "quick"``: that preset's settings, which the table's other keys override.

:func:`load_experiment` reads and checks a file into an :class:`Experiment`;
:func:`resolve_settings` merges one configuration's settings under a budget and
:func:`run_config` builds and validates its run config. :func:`budget_text` says how outputs
name a budget (:func:`~sb3_sigma.learning.config.is_thesis_budget` tells whether a run has the
thesis's). Running the configurations is :mod:`sb3_sigma.experiments.sweep`'s job.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from ..core.problems import BUILT_IN
from ..errors import ConfigError
from ..learning.config import (
    BUDGET_KEYS,
    DEFAULTS,
    MANAGED_KEYS,
    RunConfig,
    coerce,
    field_name,
    is_thesis_budget,
    thesis_reading,
)
from ..learning.presets import load_preset

EXPERIMENT_KEYS = {"experiment", "title", "seeds", "first_seed", "settings", "budget"}
EXPERIMENT_KEYS |= {"configuration", "group", "description"}
CONFIGURATION_KEYS = {"name", "group", "thesis", "description"}
THESIS_KEYS = {"mean", "std", "optimal", "runs", "source"}
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


# --- the experiment file ----------------------------------------------------------------------


@dataclass(frozen=True)
class ThesisResult:
    """The thesis's numbers for one configuration (thesis chapters 6-9).

    :param mean: mean final reward over the runs.
    :param std: its standard deviation over the runs.
    :param optimal: runs that found the optimal policy.
    :param runs: number of runs (50 in every thesis table).
    :param source: where the numbers are printed, e.g. ``"Table 9.1"``.
    """

    mean: float
    std: float
    optimal: int
    runs: int = 50
    source: str = ""


@dataclass(frozen=True)
class Configuration:
    """One column of a thesis table: a name, optional group, its own settings, the thesis's row.

    :param name: folder-safe name; its runs are ``<name>-s<seed>``.
    :param settings: ``train.py`` settings by argparse destination (``learning_rate``).
    :param group: configurations of a group are also reported together (Table 9.3: every forced
        start of one net).
    :param thesis: the thesis's numbers, when it has some for this configuration.
    :param description: free text about the configuration.
    :param preset: the preset its settings start from (``preset = "NAME"`` in its table or in
        ``[settings]``), which the outputs name in its budget label.
    """

    name: str
    settings: dict[str, Any]
    group: str | None = None
    thesis: ThesisResult | None = None
    description: str = ""
    preset: str | None = None


@dataclass(frozen=True)
class Experiment:
    """A parsed experiment file.

    :param name: folder-safe name (``experiment``, default the file's stem).
    :param title: what reports call it (default: the name).
    :param path: the file, as an absolute path.
    :param seeds: the seeds every configuration runs with.
    :param settings: the ``[settings]`` shared by every configuration, by argparse destination.
    :param budgets: budget name -> settings; ``thesis`` (the ``train.py`` defaults) always exists.
    :param groups: group name -> the thesis's numbers for the group (or ``None``).
    :param configurations: the ``[[configuration]]`` tables, in the file's order.
    :param description: free text about the experiment.
    """

    name: str
    title: str
    path: str
    seeds: tuple[int, ...]
    settings: dict[str, Any]
    budgets: dict[str, dict[str, Any]]
    configurations: tuple[Configuration, ...]
    groups: dict[str, ThesisResult | None] = field(default_factory=dict)
    description: str = ""


def load_experiment(path: str | Path) -> Experiment:
    """Read and check an experiment file.

    :param path: the TOML file, e.g. ``experiments/table9.1.toml``.
    :return: the experiment, every setting checked against ``train.py``'s flags.
    :raises ConfigError: unreadable TOML, unknown keys, bad names or values; one line, naming
        the file.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no experiment file {path}; see experiments/*.toml") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML ({error})") from None
    where = str(path)
    _reject_unknown(data, EXPERIMENT_KEYS, where)
    name = _string(data, "experiment", where, default=path.stem)
    _check_name(name, f"{where}: experiment")
    seeds = _seeds(data, where)
    settings = _settings(data.get("settings", {}), f"{where} [settings]")
    budgets_table = data.get("budget", {})
    if not isinstance(budgets_table, dict):
        raise ConfigError(f"{where}: [budget] must be a table of budgets")
    budgets = shared_budgets()
    shared = dict(budgets)
    for budget, table in budgets_table.items():
        _check_name(budget, f"{where}: budget")
        here = f"{where} [budget.{budget}]"
        table = dict(table) if isinstance(table, dict) else table
        base = table.pop("extends", None) if isinstance(table, dict) else None
        if base is not None and base not in shared:
            raise ConfigError(
                f"{here}: extends {base!r}, but the shared budgets are {', '.join(shared)}"
            )
        budgets[budget] = {**(shared[base] if base else {}), **_settings(table, here)}
    groups = _groups(data.get("group", []), where)
    entries = data.get("configuration", [])
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{where}: needs at least one [[configuration]]")
    preset = _preset_name(data.get("settings", {}))
    configurations = tuple(_configuration(entry, groups, preset, where) for entry in entries)
    names = [c.name for c in configurations]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ConfigError(f"{where}: configuration name(s) used twice: {', '.join(duplicates)}")
    return Experiment(
        name=name,
        title=_string(data, "title", where, default=name),
        path=str(path.resolve()),
        seeds=seeds,
        settings=settings,
        budgets=budgets,
        configurations=configurations,
        groups=groups,
        description=_string(data, "description", where, default=""),
    )


def _reject_unknown(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}"
        )


def _string(table: dict, key: str, where: str, default: str) -> str:
    value = table.get(key, default)
    if not isinstance(value, str):
        raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
    return value


def _check_name(name: Any, where: str) -> None:
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise ConfigError(
            f"{where} name {name!r} must be letters, digits, '.', '_' or '-' (it names folders)"
        )


def _seeds(data: dict, where: str) -> tuple[int, ...]:
    seeds, first = data.get("seeds", 50), data.get("first_seed", 0)
    if not isinstance(first, int) or isinstance(first, bool) or first < 0:
        raise ConfigError(f"{where}: first_seed must be a non-negative integer, got {first!r}")
    if isinstance(seeds, int) and not isinstance(seeds, bool) and seeds >= 1:
        return tuple(range(first, first + seeds))
    if (
        isinstance(seeds, list)
        and seeds
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)
        and len(set(seeds)) == len(seeds)
    ):
        return tuple(seeds)
    raise ConfigError(
        f"{where}: seeds must be a count (>= 1) or a list of distinct non-negative integers, "
        f"got {seeds!r}"
    )


def _thesis(value: Any, where: str) -> ThesisResult:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: thesis must be a table {{mean, std, optimal, runs}}")
    _reject_unknown(value, THESIS_KEYS, where)
    try:
        return ThesisResult(
            mean=float(value["mean"]),
            std=float(value["std"]),
            optimal=int(value["optimal"]),
            runs=int(value.get("runs", 50)),
            source=str(value.get("source", "")),
        )
    except KeyError as missing:
        raise ConfigError(f"{where}: thesis needs {missing.args[0]}") from None
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: thesis numbers must be numbers, got {value!r}") from None


def _groups(entries: Any, where: str) -> dict[str, ThesisResult | None]:
    if not isinstance(entries, list):
        raise ConfigError(f"{where}: groups are [[group]] tables")
    groups: dict[str, ThesisResult | None] = {}
    for entry in entries:
        if not isinstance(entry, dict):
            raise ConfigError(f"{where}: groups are [[group]] tables")
        _reject_unknown(entry, {"name", "thesis", "description"}, f"{where} [[group]]")
        name = entry.get("name")
        _check_name(name, f"{where}: group")
        thesis = entry.get("thesis")
        groups[name] = None if thesis is None else _thesis(thesis, f"{where} group {name}")
    return groups


def _preset_name(table: Any) -> str | None:
    """The preset a table of settings names, if any."""
    return str(table["preset"]) if isinstance(table, dict) and "preset" in table else None


def _configuration(entry: Any, groups: dict, preset: str | None, where: str) -> Configuration:
    if not isinstance(entry, dict):
        raise ConfigError(f"{where}: configurations are [[configuration]] tables")
    name = entry.get("name")
    _check_name(name, f"{where}: configuration")
    here = f"{where} configuration {name}"
    group = entry.get("group")
    if group is not None and group not in groups:
        raise ConfigError(f"{here}: group {group!r} has no [[group]] entry")
    thesis = entry.get("thesis")
    description = entry.get("description", "")
    settings = {k: v for k, v in entry.items() if k not in CONFIGURATION_KEYS}
    return Configuration(
        name=name,
        settings=_settings(settings, here),
        group=group,
        thesis=None if thesis is None else _thesis(thesis, here),
        description=str(description),
        preset=_preset_name(entry) or preset,
    )


# --- settings -------------------------------------------------------------------------------


def shared_budgets() -> dict[str, dict[str, Any]]:
    """The budgets every experiment file has (``budgets.toml`` beside this module)."""
    text = resources.files(__package__).joinpath("budgets.toml").read_text()
    where = "sb3_sigma/experiments/budgets.toml"
    return {
        name: _settings(table, f"{where} [{name}]") for name, table in tomllib.loads(text).items()
    }


def _settings(table: Any, where: str) -> dict[str, Any]:
    """Check a table of run settings; keys become :class:`RunConfig` field names. A key
    ``preset = "NAME"`` stands for that preset's settings (``train.py --preset``), which the
    table's other keys override; a preset's former name still names it, so that the copy of an
    experiment file kept with its results reads as it did."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table of train.py settings, got {table!r}")
    settings: dict[str, Any] = {}
    if "preset" in table:
        table = dict(table)
        try:
            settings.update(load_preset(str(table.pop("preset")), former=True).settings)
        except ConfigError as error:
            raise ConfigError(f"{where}: {error}") from None
    for key, value in table.items():
        name = field_name(key)
        if name is None:
            raise ConfigError(
                f"{where}: unknown setting {key!r}; settings are train.py flags (see "
                "python train.py --help), e.g. learning-rate = 0.01"
            )
        if name in MANAGED_KEYS:
            raise ConfigError(f"{where}: {key} is set by the sweep itself; remove it")
        if isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a value, not a table")
        try:
            settings[name] = coerce(name, value)
        except ConfigError as error:
            raise ConfigError(f"{where}: {error}") from None
    return settings


def parse_assignments(assignments: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs as settings, each value parsed and checked.

    :param assignments: the ``KEY=VALUE`` texts; a key may be any spelling of a flag.
    :return: the settings by field name.
    :raises ConfigError: no ``=``, unknown or managed key, a bad value.
    """
    table = {}
    for text in assignments:
        key, equals, value = text.partition("=")
        if not equals or not key.strip():
            raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
        table[key.strip()] = value.strip()
    return _settings(table, "--set")


def run_config(settings: dict[str, Any], where: str) -> RunConfig:
    """The validated run config of settings (by field name), every other field its default.

    :raises ConfigError: an impossible combination, with ``where`` in front.
    """
    try:
        return RunConfig(**settings).validate()
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None


def _absolute_problem(settings: dict[str, Any]) -> dict[str, Any]:
    """Problem files by absolute path: runs may start in another folder or on another machine. A
    relative path is read from the current folder, the repository's root, where experiment files
    name MADP's files ``problems/NAME.dpomdp`` (:data:`~sb3_sigma.core.problems.PROBLEMS_DIR`)."""
    problem = settings.get("problem")
    if isinstance(problem, str) and problem not in BUILT_IN:
        settings = {**settings, "problem": str(Path(problem).expanduser().resolve())}
    return settings


def resolve_settings(
    experiment: Experiment,
    configuration: Configuration,
    budget: str,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One configuration's settings under a budget: ``[settings]`` < configuration < budget <
    overrides.

    :param budget: a budget of the experiment (``thesis`` always exists).
    :param overrides: settings that win over all others (``--set``).
    :return: the merged settings, a problem file by absolute path.
    :raises ConfigError: the experiment has no such budget.
    """
    if budget not in experiment.budgets:
        raise ConfigError(
            f"{experiment.path}: no budget {budget!r}; it has {', '.join(experiment.budgets)}"
        )
    merged = {
        **experiment.settings,
        **configuration.settings,
        **experiment.budgets[budget],
        **(overrides or {}),
    }
    return _absolute_problem(merged)


# --- budgets ----------------------------------------------------------------------------------


def budget_text(budget: str, thesis_budget: bool, presets: Sequence[str | None] = ()) -> str:
    """How outputs name a budget: only the thesis's own settings are called the thesis budget.

    :param budget: the budget's name in the experiment file.
    :param thesis_budget: whether the runs have the thesis's settings (:func:`is_thesis_budget`).
    :param presets: the presets the runs' configurations start from; named when every run has
        one ("preset quick: NOT the thesis budget").
    """
    if thesis_budget:
        return "thesis budget"
    if presets and all(presets):
        names = list(dict.fromkeys(str(preset) for preset in presets))
        source = ("presets " if len(names) > 1 else "preset ") + ", ".join(names)
        if budget != "thesis":
            source += f", {budget} budget"
        return f"{source}: NOT the thesis budget"
    if budget == "thesis":
        return "thesis budget with changed settings: NOT the thesis budget"
    return f"{budget} budget: NOT the thesis budget"


def _changed_of_preset(preset: str, configs: Sequence[RunConfig]) -> str:
    """The budget settings (but the iterations and restarts, which the label names anyway) in
    which every run differs from ``preset``, as ``key=value``, comma-separated."""
    try:
        base = dataclasses.replace(DEFAULTS, **load_preset(preset, former=True).settings)
    except ConfigError:  # a preset file since removed: name no changes rather than fail
        return ""
    return _changed_from(base, configs)


def _changed_from(base: RunConfig, configs: Sequence[RunConfig]) -> str:
    """The budget settings (but the iterations and restarts) in which every run differs from
    ``base``, as ``key=value``, comma-separated."""
    keys = [key for key in BUDGET_KEYS if key not in ("iterations", "restarts")]
    changed = [key for key in keys if all(getattr(c, key) != getattr(base, key) for c in configs)]
    values = {key: {str(getattr(c, key)) for c in configs} for key in changed}
    return ", ".join(f"{key}={'/'.join(sorted(values[key]))}" for key in changed)


def budget_words(
    budget: str,
    configs: Sequence[RunConfig],
    seeds: str = "",
    presets: Sequence[str | None] = (),
) -> str:
    """The budget of some runs in words that cannot be misread: "thesis settings, 1,000,000
    iterations", "thesis settings, 300,000 of the thesis's 1,000,000 iterations" (every budget
    setting the thesis's but the iterations), otherwise :func:`budget_text` and the iterations
    ("quick budget: NOT the thesis budget (8,000 iterations)", "preset quick: NOT the thesis
    budget (2,500 iterations)").

    :param budget: the budget's name in the experiment file.
    :param configs: the runs' settings.
    :param seeds: how many seeds, said after the iterations ("50 seeds").
    :param presets: the presets the runs' configurations start from (:func:`budget_text`).
    """
    low, high = min(c.iterations for c in configs), max(c.iterations for c in configs)
    iterations = f"{low:,}" if low == high else f"{low:,}-{high:,}"
    seeds = f", {seeds}" if seeds else ""
    thesis_settings = all(
        is_thesis_budget(dataclasses.replace(config, iterations=DEFAULTS.iterations))
        for config in configs
    )
    if not thesis_settings:
        restarts = sorted({c.restarts for c in configs} - {1})
        if restarts:  # train.py --restarts: each seed is the best of M trainings
            iterations += f" iterations, best of {'/'.join(map(str, restarts))} restarts"
        else:
            iterations += " iterations"
        source = budget_text(budget, False, presets)
        names = set(presets)
        changed = ""
        if presets and all(presets) and len(names) == 1:  # what the runs change of the preset
            changed = _changed_of_preset(str(names.pop()), configs)
        elif budget == "thesis" and not any(presets):  # what they change of the thesis's
            changed = _changed_from(DEFAULTS, configs)
            source = "thesis settings: NOT the thesis budget" if changed else source
        source = source.replace(":", f" with {changed}:", 1) if changed else source
        return f"{source} ({iterations}{seeds})"
    if (low, high) != (DEFAULTS.iterations, DEFAULTS.iterations):
        iterations = f"{iterations} of the thesis's {DEFAULTS.iterations:,}"
    readings: dict[str, set[str]] = {}
    for config in configs:
        for key, value in thesis_reading(config).items():
            readings.setdefault(key, set()).add(str(value))
    read = ", ".join(f"{key}={'/'.join(sorted(values))}" for key, values in readings.items())
    read = f" read with {read}" if read else ""
    return f"thesis settings{read}, {iterations} iterations{seeds}"
