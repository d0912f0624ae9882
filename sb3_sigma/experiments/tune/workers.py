"""What runs the trials: the :class:`Objective` that trains one trial, the Ctrl-C that never
lands inside a write to the study (:class:`Interrupts`), one worker's loop (:func:`run_trials`)
and the ``--jobs`` worker processes (:func:`run_workers`)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import time
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from ...console import signal_handlers
from ...errors import ConfigError
from ...learning.config import RunConfig
from .objective import Evaluation, Score, pool_scores, score_trial
from .setup import TRIALS_DIR, TuneSetup
from .space import effective_settings, sample_params
from .study import counted_trials, open_study, quiet_optuna

if TYPE_CHECKING:
    import optuna

PROG = "sb3-sigma tune"
#: The exit status of a tune stopped by Ctrl-C (as ``sb3-sigma sweep``).
INTERRUPTED_STATUS = 130
#: How long the workers of an interrupted ``--jobs`` tune have, together, to stop on the
#: Ctrl-C a terminal sent them too, before the parent passes its SIGINT on to those still running.
FORWARD_SECONDS = 5.0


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
            # a study is shared with its tune folder: it names the trials folder from there
            trial.set_user_attr("config", {**configs[0].to_dict(), "log_dir": TRIALS_DIR})
            self.interrupts.check()
            return self._train(trial, configs)
        except KeyboardInterrupt:
            trial.set_user_attr("interrupted", True)
            _say(f"trial {trial.number}: interrupted")
            raise

    def _train(self, trial: optuna.Trial, configs: Sequence[RunConfig]) -> float:
        """Train the trial on every problem in turn (:meth:`_train_problem`); the pooled
        objective (:func:`~.objective.pool_scores`)."""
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

        from ...errors import DivergedError
        from ...learning.trainer import Trainer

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
        record (:func:`~.objective.pool_scores` of ``done``) at the last problem's iteration,
        with several problems each one's record under ``"problems"`` (by stem)."""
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

    :param study: the study as :func:`~.study.open_study` opened it (default: open it here).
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
    from ...console import user_errors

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
