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

A module per job:

- :mod:`.space`: the search space, a sample (or an enqueued preset) as a trial's settings;
- :mod:`.objective`: a trial's score, pooled over several problems;
- :mod:`.setup`: the command line checked into a :class:`TuneSetup`;
- :mod:`.study`: the Optuna study, its storage, sampler and pruner;
- :mod:`.workers`: the trial's training, Ctrl-C, one worker's loop and the ``--jobs`` processes;
- :mod:`.report` and :mod:`.preset`: ``report.md`` with its figures, and the preset written;
- :mod:`.cli`: the flags, the study run to ``--trials`` and the summary line.
"""

# What the CLI, the tests and users import from here.
from .cli import add_arguments, main
from .objective import Score, lowest_value, pool_scores, score_trial
from .preset import PRESET_IDENTITY, preset_settings
from .report import write_outputs
from .setup import TunedProblem, TuneSetup, parse_fixed, prepare
from .space import (
    NOT_IN_PRESET,
    SEARCH_SPACE,
    Dimension,
    effective_settings,
    preset_params,
    sample_params,
    search_space,
)
from .study import STUDY_RECORD, make_storage, open_study, quiet_optuna
from .workers import Objective

__all__ = [
    "NOT_IN_PRESET",
    "PRESET_IDENTITY",
    "SEARCH_SPACE",
    "STUDY_RECORD",
    "Dimension",
    "Objective",
    "Score",
    "TunedProblem",
    "TuneSetup",
    "add_arguments",
    "effective_settings",
    "lowest_value",
    "main",
    "make_storage",
    "open_study",
    "parse_fixed",
    "pool_scores",
    "prepare",
    "preset_params",
    "preset_settings",
    "quiet_optuna",
    "sample_params",
    "score_trial",
    "search_space",
    "write_outputs",
]
