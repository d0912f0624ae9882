"""The preset a tune writes, ``OUT/<preset-name>.toml``: the best trial's settings and how they
were found (``train.py --preset FILE``)."""

from __future__ import annotations

import datetime as _dt
import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...learning.config import DEFAULTS, seeds_label
from .objective import optimal_text
from .setup import TuneSetup, problems_text
from .space import NOT_IN_PRESET
from .study import counted_trials, recorded_storage

if TYPE_CHECKING:
    import optuna

#: What a preset always says, default or not: the learner it was tuned for, and its budget.
PRESET_IDENTITY = ("learner", "exploration", "statistic", "iterations")


def preset_settings(trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
    """A trial's effective settings but its problem and bookkeeping (:data:`~.space.NOT_IN_PRESET`):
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
    from ...learning.presets import Preset, write_preset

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
