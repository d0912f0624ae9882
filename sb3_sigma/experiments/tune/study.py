"""The Optuna study of a tune: its storage (with the heartbeat that retries a killed worker's
trial), sampler and pruner, opening it and checking it was made with the same settings, and
what it holds (the trials that count, the complete ones best first, the trials to enqueue)."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import ConfigError
from ...learning.config import DEFAULTS, SETTINGS
from .setup import TuneSetup

if TYPE_CHECKING:
    import optuna

#: The study user attribute recording what the study was made with.
STUDY_RECORD = "tune"
#: Optuna's heartbeat: a trial whose worker stopped beating this long ago is failed and retried.
HEARTBEAT_SECONDS = 60
GRACE_SECONDS = 180
MAX_RETRY = 2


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
    """Create the study (recording :meth:`~.setup.TuneSetup.record`) or load it and check that
    it was made with the same settings; the worker's sampler is :func:`make_sampler`'s.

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
