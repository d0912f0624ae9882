"""A sweep's plan: its runs (configuration x seed), their processes, and what is on disk.

:func:`plan_sweep` expands an experiment file into one :class:`RunSpec` per run, every one
checked as ``train.py`` would; :func:`plan_batches` groups the runs not finished yet into
``train.py`` processes (:class:`BatchSpec`): a batch of up to ``--seeds-per-process`` seeds of
one configuration, or one run alone. :func:`run_state` reads what the disk says of a run, and
:func:`check_consistent` and :func:`check_sweep_size` refuse a sweep before any run starts.
"""

from __future__ import annotations

import filecmp
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...core.problems import BUILT_IN
from ...errors import ConfigError, RunError, SweepError
from ...learning.config import (
    DEFAULTS,
    MAX_SEEDS,
    RunConfig,
    is_thesis_budget,
    to_arguments,
)
from ...learning.runs import RunFolder
from ..experiment import Experiment, budget_text, budget_words, resolve_settings, run_config
from .costs import load_costs

#: Seeds of a configuration trained in one process by default: a thesis table row (50 seeds)
#: in one process, where training costs about as much per iteration as one seed alone.
DEFAULT_SEEDS_PER_PROCESS = 50
#: What a sweep at another budget than the thesis's says (the thesis's budget: Table 5.4 and
#: section 5.3, 1,000,000 iterations per run, 50 runs per configuration).
NOT_THESIS_NOTE = (
    "NOT the thesis budget (thesis Table 5.4 and section 5.3): numbers are not comparable one to "
    "one"
)


def default_checkpoint_interval(config: RunConfig) -> int:
    """Ten checkpoints per run: a stopped sweep loses at most a tenth of a run's work."""
    return max(1, config.iterations // 10)


@dataclass(frozen=True)
class RunSpec:
    """Everything one run of a sweep needs, picklable for a Dask worker.

    :param arguments: the ``train.py`` flags of a fresh start of the run alone (a batch starts
        with :attr:`SweepPlan.batch_arguments` and ``--resume`` replaces both).
    :param run_dir: absolute run folder ``OUT/<name>``.
    :param out_dir: absolute sweep folder (holds ``locks/`` and ``logs/``).
    :param record: written to ``<run_dir>/sweep_run.json`` when the run ends.
    """

    name: str
    configuration: str
    seed: int
    arguments: tuple[str, ...]
    run_dir: str
    out_dir: str
    record: dict = field(default_factory=dict, hash=False, compare=False)

    @property
    def lock_path(self) -> Path:
        return lock_path(self.out_dir, self.name)


def lock_path(out_dir: str | Path, name: str) -> Path:
    """The lock of run ``name`` of the sweep in ``out_dir``."""
    return Path(out_dir) / "locks" / f"{name}.lock"


@dataclass(frozen=True)
class SweepPlan:
    """The runs of one sweep and what the manifest says about them.

    :param seeds_per_process: the most seeds of a configuration one ``train.py`` trains
        (forced configurations with Adam: always one).
    :param batch_arguments: per configuration, the ``train.py`` flags of a batch of its seeds
        but ``--seeds`` (``--name <configuration>``, so that the seeds' run folders are the
        runs' ``<configuration>-s<seed>``).
    :param hours_per_process: the hours a process may take (``--hours-per-process``), or
        ``None`` where ``seeds_per_process`` decides.
    :param process_hours: with ``hours_per_process``, per configuration its seeds per process
        and the hours such a process is predicted to take (:mod:`.costs`).
    :param costs_source: with ``hours_per_process``, where those costs come from, in words
        (``costs measured DATE on MACHINE``).
    """

    experiment: Experiment
    budget: str
    thesis_budget: bool
    out_dir: Path
    runs: tuple[RunSpec, ...]
    configs: dict[str, RunConfig]
    overrides: dict[str, Any] = field(default_factory=dict)
    seeds_per_process: int = DEFAULT_SEEDS_PER_PROCESS
    batch_arguments: dict[str, tuple[str, ...]] = field(default_factory=dict)
    hours_per_process: float | None = None
    process_hours: dict[str, tuple[int, float]] = field(default_factory=dict)
    costs_source: str = ""

    @property
    def budget_words(self) -> str:
        """The budget in words that cannot be misread, as the report says it (``thesis
        settings, 500,000 of the thesis's 1,000,000 iterations``)."""
        return budget_words(self.budget, list(self.configs.values()), presets=self.presets)

    @property
    def label(self) -> str:
        """The progress line's name: the experiment and its budget
        (``table8.1 [thesis settings, 500,000 of the thesis's 1,000,000 iterations]``)."""
        return f"{self.experiment.name} [{self.budget_words}]"

    @property
    def presets(self) -> list[str | None]:
        """The preset each run's configuration starts from (``None``: none)."""
        preset = {c.name: c.preset for c in self.experiment.configurations}
        return [preset[spec.configuration] for spec in self.runs]

    def process_size(self, configuration: str) -> int:
        """The most seeds of ``configuration`` one process trains (one for a forced start that
        trains alone, ``RunConfig.trains_alone``; with ``--restarts M`` at most
        ``MAX_SEEDS // M``, the trainings one process may hold)."""
        spec = next(s for s in self.runs if s.configuration == configuration)
        config = self.configs[spec.name]
        if config.trains_alone:
            return 1
        planned = self.process_hours.get(configuration, (self.seeds_per_process, 0.0))[0]
        return min(planned, MAX_SEEDS // config.restarts)


def plan_sweep(
    experiment: Experiment,
    out_dir: str | Path,
    budget: str = "thesis",
    seeds: int | None = None,
    overrides: dict[str, Any] | None = None,
    only: Sequence[str] | None = None,
    seeds_per_process: int | None = None,
    hours_per_process: float | None = None,
) -> SweepPlan:
    """Expand (configuration x seed) into run specs, every one checked as ``train.py`` would.

    :param seeds: run this many seeds (from the file's first seed) instead of the file's.
    :param only: configuration names to keep (default: all).
    :param seeds_per_process: the most seeds of a configuration trained in one process
        (default :data:`DEFAULT_SEEDS_PER_PROCESS`; forced configurations with Adam always one).
    :param hours_per_process: instead, as many seeds per process as the measured costs
        (:mod:`.costs`) say end within these hours.
    :raises ConfigError: a bad budget, configuration name or setting; both the seeds and the
        hours per process given; a configuration with no measured cost, or not one seed of it
        fitting in the hours.
    """
    if hours_per_process is not None and seeds_per_process is not None:
        raise ConfigError(
            "--hours-per-process and --seeds-per-process both set the seeds per process; give "
            "one of them"
        )
    if hours_per_process is not None and not hours_per_process > 0:
        raise ConfigError(f"--hours-per-process must be above 0, got {hours_per_process:g}")
    if seeds_per_process is None:
        seeds_per_process = DEFAULT_SEEDS_PER_PROCESS
    if not 1 <= seeds_per_process <= MAX_SEEDS:
        raise ConfigError(
            f"--seeds-per-process must be from 1 to {MAX_SEEDS}, got {seeds_per_process}"
        )
    out_dir = Path(out_dir).expanduser().resolve()
    if seeds is not None:
        start = experiment.seeds[0]
        seed_list: tuple[int, ...] = tuple(range(start, start + seeds))
    else:
        seed_list = experiment.seeds
    configurations = experiment.configurations
    if only:
        known = {c.name for c in configurations}
        missing = [name for name in only if name not in known]
        if missing:
            raise ConfigError(
                f"no configuration {', '.join(missing)} in {experiment.path}; it has "
                f"{', '.join(sorted(known))}"
            )
        configurations = tuple(c for c in configurations if c.name in only)
    runs, configs, thesis_flags, batch_arguments, process_hours = [], {}, [], {}, {}
    costs = load_costs() if hours_per_process is not None else None
    for configuration in configurations:
        settings = resolve_settings(experiment, configuration, budget, overrides)
        where = f"{experiment.path} configuration {configuration.name} (budget {budget})"
        config = run_config(settings, where)
        if "checkpoint_interval" not in settings:
            settings["checkpoint_interval"] = default_checkpoint_interval(config)
        thesis = budget == "thesis" and is_thesis_budget(config)
        thesis_flags.append(thesis)
        if costs is not None and not config.trains_alone:
            most = min(len(seed_list), MAX_SEEDS // config.restarts)
            try:
                process_hours[configuration.name] = costs.seeds_within(
                    config, hours_per_process, most
                )
            except ConfigError as error:
                raise ConfigError(f"configuration {configuration.name}: {error}") from None
        shared = {"log_dir": str(out_dir), "torch_threads": 1, "progress": False}
        batch_arguments[configuration.name] = tuple(
            to_arguments({**settings, **shared, "name": configuration.name})
        )
        for seed in seed_list:
            name = f"{configuration.name}-s{seed}"
            managed = {**shared, "seed": seed, "name": name}
            arguments = to_arguments({**settings, **managed})
            configs[name] = run_config({**settings, **managed}, where)
            record = {
                "experiment": experiment.name,
                "configuration": configuration.name,
                "group": configuration.group,
                "seed": seed,
                "budget": budget,
                "thesis_budget": thesis,
                "note": budget_text(budget, thesis, [configuration.preset])
                + ("" if thesis else f" ({NOT_THESIS_NOTE})"),
            }
            runs.append(
                RunSpec(name, configuration.name, seed, tuple(arguments), str(out_dir / name),
                        str(out_dir), record)
            )  # fmt: skip
    return SweepPlan(
        experiment, budget, all(thesis_flags), out_dir, tuple(runs), configs,
        dict(overrides or {}), seeds_per_process, batch_arguments, hours_per_process,
        process_hours, f"costs measured {costs.measured} on {costs.machine}" if costs else "",
    )  # fmt: skip


# --- the processes -----------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchSpec:
    """One ``train.py`` process of a sweep: one run alone, or a batch of seeds of a
    configuration; picklable for a Dask worker.

    :param name: the folder it trains in (``OUT/<name>``): the run folder of a run alone, the
        batch folder ``<configuration>-seeds<label>`` of a batch; its logs are
        ``OUT/logs/<name>.out`` and ``.err``.
    :param runs: the runs of the plan it executes, by seed.
    :param arguments: the flags of a fresh batch but ``--seeds`` (a run alone starts with its own
        :attr:`RunSpec.arguments`).
    :param resume: continue ``OUT/<name>`` from its checkpoint instead of starting afresh.
    :param locks: the runs whose locks it holds besides its own (every run of a resumed batch
        folder, also those the plan no longer has).
    """

    name: str
    configuration: str
    runs: tuple[RunSpec, ...]
    arguments: tuple[str, ...]
    out_dir: str
    resume: bool = False
    locks: tuple[str, ...] = ()

    @property
    def folder(self) -> Path:
        return Path(self.out_dir) / self.name

    @property
    def log_stem(self) -> Path:
        return Path(self.out_dir) / "logs" / self.name

    @property
    def lock_names(self) -> list[str]:
        return sorted({*self.locks, *(spec.name for spec in self.runs)})


def batch_folder(run_dir: Path) -> RunFolder | None:
    """The batch folder that trained the run in ``run_dir`` (its ``batch.json``), or ``None``
    for a run trained alone."""
    try:
        record = RunFolder(run_dir).read_batch_record()
    except (RunError, OSError):
        return None
    if not isinstance(record, dict) or "batch" not in record:
        return None
    return RunFolder(run_dir.parent / str(record["batch"]))


def resume_folder(run_dir: Path) -> RunFolder | None:
    """The folder whose checkpoint continues the run: the run folder of a run alone, the batch
    folder of a run of a batch; ``None`` when there is no checkpoint to continue from."""
    folder = RunFolder(run_dir)
    if folder.checkpoint.is_file():
        return folder
    batch = batch_folder(run_dir)
    return batch if batch is not None and batch.checkpoint.is_file() else None


def run_state(run_dir: Path) -> str:
    """``finished``, ``resumable`` (a checkpoint of the run or its batch, no results),
    ``partial`` or ``absent``.

    A run that diverged has ended too: its ``results.json`` says so.
    """
    if RunFolder(run_dir).results.is_file():
        return "finished"
    if resume_folder(run_dir) is not None:
        return "resumable"
    return "partial" if run_dir.exists() else "absent"


def _batch_name(configuration: str, seeds: Sequence[int]) -> str:
    """The batch folder ``train.py --seeds SEEDS --name CONFIGURATION`` writes."""
    return RunConfig(name=configuration).batch_name(seeds)


def _split(specs: Sequence[RunSpec], size: int) -> list[tuple[RunSpec, ...]]:
    """``specs`` in the fewest consecutive groups of at most ``size``, as even as can be (60
    seeds by 50: two of 30, which end together)."""
    count = -(-len(specs) // size)
    base, extra = divmod(len(specs), count) if count else (0, 0)
    groups, start = [], 0
    for index in range(count):
        end = start + base + (index < extra)
        groups.append(tuple(specs[start:end]))
        start = end
    return groups


def plan_batches(plan: SweepPlan, runs: Sequence[RunSpec] | None = None) -> list[BatchSpec]:
    """Group the runs not finished yet into ``train.py`` processes, from what is on disk.

    Per configuration: a batch folder with a checkpoint is resumed as it is, with its runs
    (whatever :attr:`SweepPlan.seeds_per_process` is now), a run alone with a checkpoint is
    resumed alone, and the other seeds are split into batches of at most
    :meth:`SweepPlan.process_size`. Nothing is written.

    :param runs: the runs to group (default: all the plan's); finished ones are left out.
    """
    by_configuration: dict[str, list[RunSpec]] = {}
    for spec in plan.runs if runs is None else runs:
        by_configuration.setdefault(spec.configuration, []).append(spec)
    out = str(plan.out_dir)
    batches = []
    for configuration, specs in by_configuration.items():
        fresh: list[RunSpec] = []
        resumed: dict[Path, list[RunSpec]] = {}
        for spec in specs:
            run_dir = Path(spec.run_dir)
            if RunFolder(run_dir).results.is_file():
                continue
            home = resume_folder(run_dir)
            if home is None:
                fresh.append(spec)
            else:
                resumed.setdefault(home.path, []).append(spec)
        for home, members in resumed.items():
            try:
                record = RunFolder(home).read_batch_record() or {}
            except RunError:
                record = {}
            locks = tuple(str(name) for name in record.get("runs", ()))
            batches.append(
                BatchSpec(home.name, configuration, tuple(members), (), out, True, locks)
            )
        for group in _split(sorted(fresh, key=lambda s: s.seed), plan.process_size(configuration)):
            if len(group) == 1:
                batches.append(BatchSpec(group[0].name, configuration, group, group[0].arguments,
                                         out))  # fmt: skip
            else:
                name = _batch_name(configuration, [spec.seed for spec in group])
                arguments = plan.batch_arguments[configuration]
                batches.append(BatchSpec(name, configuration, group, arguments, out))
    return batches


# --- checks before a sweep starts -------------------------------------------------------------


def check_consistent(plan: SweepPlan) -> None:
    """Refuse to mix runs of other settings into a sweep folder.

    A setting added after a run was made is absent from its ``config.json``; the run used that
    setting's default (every new setting's default keeps the old behaviour), so it is compared
    as the default.

    :raises SweepError: an existing run folder whose ``config.json`` differs from the plan.
    """
    for spec in plan.runs:
        changed = changed_settings(plan, spec, Path(spec.run_dir))
        if changed:
            raise SweepError(
                f"{spec.run_dir} was made with other settings ({'; '.join(changed[:3])}); "
                "use another --out for other settings or budgets"
            )


def changed_settings(plan: SweepPlan, spec: RunSpec, run_dir: Path) -> list[str]:
    """How the ``config.json`` in ``run_dir`` differs from the plan's run ``spec``, as
    ``"key old -> new"`` (empty when it matches, or when there is no readable one), in the
    settings that can change its numbers (how often it was checkpointed cannot); a problem file
    is compared by :func:`same_problem`, not by the folder it was read from."""
    path = RunFolder(run_dir).config
    if not path.is_file():
        return []
    try:
        saved = {**DEFAULTS.to_dict(), **json.loads(path.read_text())}
    except json.JSONDecodeError:
        return []  # a run that died while starting; it is started again
    wanted = plan.configs[spec.name].to_dict()
    # they change no number; the engines agree to float rounding, and a run folder records the
    # engine that ran (``auto`` resolved)
    ignored = {"log_dir", "progress", "name", "checkpoint_interval", "engine"}
    if same_problem(saved.get("problem"), wanted["problem"]):
        ignored.add("problem")
    return [
        f"{key} {saved.get(key)!r} -> {wanted[key]!r}"
        for key in wanted
        if key not in ignored and saved.get(key) != wanted[key]
    ]


def same_problem(recorded: Any, wanted: str) -> bool:
    """Whether a run made on ``recorded`` was made on the problem ``wanted``: the same built-in,
    or problem files of the same name, with the same bytes where both are on this machine.

    A run records the absolute path it read its file from; the same MADP file lies elsewhere in
    another checkout or on another machine (``problems/`` at each repository's root), so an
    export keeps its runs wherever the file is now.

    :param recorded: the ``problem`` of a run's ``config.json``.
    :param wanted: the plan's ``problem``: a built-in name or an absolute path.
    """
    if recorded == wanted:
        return True
    if not isinstance(recorded, str) or BUILT_IN.keys() & {recorded, wanted}:
        return False
    old, new = Path(recorded), Path(wanted)
    if old.name != new.name:
        return False
    if old.is_file() and new.is_file():
        return filecmp.cmp(old, new, shallow=False)
    return True


def check_sweep_size(plan: SweepPlan, jobs: int) -> None:
    """Refuse, before any run starts, a sweep whose processes would not fit in memory side by
    side.

    :param jobs: processes that execute at the same time on this machine, each training up to
        :meth:`SweepPlan.process_size` seeds of its configuration.
    :raises TooLargeError: one line naming the configuration, the estimate and the ways out.
    """
    from ...core.problems import load_problem
    from ...errors import UserError
    from ...learning.footprint import Footprint, check_memory, run_footprint

    first: dict[str, RunSpec] = {}
    counts: dict[str, int] = {}
    for spec in plan.runs:
        first.setdefault(spec.configuration, spec)
        counts[spec.configuration] = counts.get(spec.configuration, 0) + 1
    sizes = {c: min(plan.process_size(c), n) for c, n in counts.items()}
    at_once = min(jobs, sum(-(-counts[c] // sizes[c]) for c in counts))
    for configuration, spec in first.items():
        config = plan.configs[spec.name]
        try:
            problem = load_problem(config.problem, config.discount)
        except UserError:
            continue  # the run fails with this error, recorded in the manifest
        one = run_footprint(problem, config, n_seeds=sizes[configuration])
        together = Footprint({part: size * at_once for part, size in one.parts.items()})
        limit = None if config.max_memory is None else int(config.max_memory * 1e9 * at_once)
        check_memory(
            together, limit,
            f"{at_once * sizes[configuration]} run(s) at once of configuration {configuration}",
            "use fewer --jobs or --seeds-per-process, --set statistic=oh, a smaller horizon or "
            "buffer-size, or raise max-memory",
        )  # fmt: skip
