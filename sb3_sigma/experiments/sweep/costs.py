"""What a process of K seeds costs, from measured figures, and so how many seeds fit in an hour.

``costs.toml`` (beside this module) holds milliseconds per iteration of K seeds trained in one
process, measured by ``python benchmarks/speed.py --seeds 1,10,50 --engines numba
--write-costs`` for the configurations of the thesis tables (Dec-Tiger h = 3, thesis settings).
Between measured K the cost is interpolated linearly, beyond the largest extrapolated from the
last two; :func:`seeds_within` picks the most seeds whose process ends within the hours a user
gives (``sb3-sigma sweep --hours-per-process``).
"""

from __future__ import annotations

import itertools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from ...errors import ConfigError
from ...learning.config import RunConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: The measured figures shipped with the package.
COSTS_FILE = Path(__file__).with_name("costs.toml")
#: What a configuration is matched on: the settings that decide what an iteration computes.
KEYS = ("problem", "horizon", "learner", "exploration", "net", "statistic", "engine")
#: Settings the figures were measured at; a run with other values has no measured cost.
MEASURED_AT = {"batch_size": 50, "buffer_size": 20_000, "gradient_steps": 1, "hidden_sizes": None}


@dataclass(frozen=True)
class Costs:
    """Measured milliseconds per iteration by configuration and seeds per process.

    :param measured: when the figures were measured (``YYYY-MM-DD``).
    :param machine: the machine they were measured on, in words.
    :param table: ``{(problem, horizon, learner, exploration, net, statistic, engine): {K: ms}}``.
    """

    measured: str
    machine: str
    table: dict[tuple, dict[int, float]]

    def milliseconds(self, config: RunConfig, trainings: int) -> float:
        """Predicted milliseconds per iteration of a process of ``trainings`` seeds (seeds
        times restarts) of ``config``.

        :raises ConfigError: no figure was measured for these settings.
        """
        key = key_of(config)
        figures = self.table.get(key)
        different = [k for k, v in MEASURED_AT.items() if getattr(config, k) != v]
        if figures is None or different:
            what = ", ".join(f"{k}={v}" for k, v in zip(KEYS, key, strict=True))
            if different:
                what += ", " + ", ".join(f"{k}={getattr(config, k)}" for k in different)
            raise ConfigError(
                f"--hours-per-process has no measured cost for {what}; pass --seeds-per-process "
                "K instead"
            )
        return interpolate(figures, trainings)

    def seeds_within(self, config: RunConfig, hours: float, most: int) -> tuple[int, float]:
        """The most seeds (at most ``most``) of ``config`` one process trains within ``hours``,
        and the hours it is predicted to take.

        :raises ConfigError: not even one seed fits, or no figure was measured.
        """

        def hours_of(k: int) -> float:
            return self.milliseconds(config, k * config.restarts) * config.iterations / 3.6e6

        if hours_of(1) > hours:
            raise ConfigError(
                f"one seed takes about {hours_of(1):.1f} h for {config.iterations:,} "
                f"iterations on the measured machine, more than "
                f"--hours-per-process {hours:g}; give more hours or fewer iterations"
            )
        k = 1
        while k < most and hours_of(k + 1) <= hours:
            k += 1
        return k, hours_of(k)


def key_of(config: RunConfig) -> tuple:
    """The configuration's :data:`KEYS` (``engine`` resolved: ``auto`` is numba on the CPU)."""
    values = {name: getattr(config, name) for name in KEYS}
    return tuple({**values, "engine": config.resolved_engine}[name] for name in KEYS)


def interpolate(figures: dict[int, float], k: int) -> float:
    """``figures`` (K -> ms) at ``k``: linear between the measured K, beyond the largest along
    the last two (never below the largest's), below the smallest the smallest's."""
    ks = sorted(figures)
    if k <= ks[0]:
        return figures[ks[0]]
    if len(ks) == 1:
        return figures[ks[0]] * k / ks[0]
    pairs = list(itertools.pairwise(ks))
    lower, upper = next(((a, b) for a, b in pairs if k <= b), pairs[-1])
    value = figures[lower] + (figures[upper] - figures[lower]) * (k - lower) / (upper - lower)
    return value if k <= ks[-1] else max(value, figures[ks[-1]])


def load_costs(path: str | Path | None = None) -> Costs:
    """Read a costs file (the format :func:`costs_text` writes).

    :param path: the file (default :data:`COSTS_FILE`).
    :raises ConfigError: the file is missing or malformed.
    """
    path = Path(COSTS_FILE if path is None else path)
    try:
        data = tomllib.loads(path.read_text())
        table = {}
        for entry in data["cost"]:
            key = tuple(entry[name] for name in KEYS)
            table[key] = {int(k): float(v) for k, v in entry["ms_per_iteration"].items()}
            if not table[key] or min(table[key]) < 1:
                raise ValueError("ms_per_iteration needs K >= 1")
        return Costs(str(data["measured"]), str(data["machine"]), table)
    except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as error:
        raise ConfigError(
            f"cannot read the measured costs {path} ({error}); rewrite it with python "
            "benchmarks/speed.py --seeds 1,10,50 --engines numba --write-costs"
        ) from None


def costs_text(rows: list[dict], measured: str, machine: str) -> str:
    """A costs file from the rows of ``benchmarks/speed.py --seeds`` (each with the settings
    of :data:`KEYS`, ``seeds`` and ``ms_per_iteration``)."""
    defaults = RunConfig()
    grouped: dict[tuple, dict[int, float]] = {}
    for row in rows:
        if "error" in row:
            continue
        settings = {"problem": "dectiger", "net": "small", "statistic": defaults.statistic,
                    **row}  # fmt: skip
        key = tuple(settings[name] for name in KEYS)
        grouped.setdefault(key, {})[int(row["seeds"])] = float(row["ms_per_iteration"])
    lines = [
        "# Milliseconds per iteration of K seeds trained in one process, thesis settings (batch",
        "# 50, memory 20,000 per learner), written by",
        "# python benchmarks/speed.py --seeds 1,10,50 --engines numba --write-costs",
        "# and read by sb3-sigma sweep --hours-per-process.",
        f'measured = "{measured}"',
        f'machine = "{machine}"',
    ]
    for key, figures in sorted(grouped.items(), key=lambda item: [str(v) for v in item[0]]):
        lines += ["", "[[cost]]"]
        lines += [f"{name} = {json.dumps(value)}" for name, value in zip(KEYS, key, strict=True)]
        ms = ", ".join(f"{k} = {figures[k]:.3f}" for k in sorted(figures))
        lines.append(f"ms_per_iteration = {{ {ms} }}")
    return "\n".join(lines) + "\n"
