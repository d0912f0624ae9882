"""The search space of ``sb3-sigma tune``: what each trial samples, and how a sample (or an
enqueued preset) becomes a trial's settings."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ...errors import ConfigError
from ...learning.config import DEFAULTS, SETTINGS, coerce

if TYPE_CHECKING:
    import optuna

    from ...learning.presets import Preset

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
_NONE = "none"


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
