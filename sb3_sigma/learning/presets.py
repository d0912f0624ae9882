"""Presets: named sets of ``train.py`` settings, shipped as TOML files in ``sb3_sigma/presets/``.

``train.py --preset quick`` starts from the preset's settings; flags given on the command line
override them. A preset file records how it was found::

    name = "sigma-delta"
    description = "what it is for, in one line"

    [found]                      # free-form: command, trials, seeds, date, objective ...
    command = "sb3-sigma tune --learner sigma-delta ..."
    date = "2026-12-14"
    formerly = "fast-oh-expected"          # the name it had before (optional)
    evaluated_by = "fast-oh-expected-dectiger"   # its row in experiments/presets.toml (optional)
    evaluated_seeds = 50         # on Dec-Tiger h=3, the evaluation seeds 0-49 ...
    evaluated_optimal = 50       # ... of which this many ended with an optimal policy

    [settings]                   # RunConfig fields (train.py flags without the dashes)
    learner = "sigma-delta"
    learning_rate = 0.003

``sb3-sigma presets`` lists the shipped presets; ``sb3-sigma tune`` writes such a file
(:func:`write_preset`). Presets no longer shipped lie in the repository's
``experiments/presets/`` (:data:`RETIRED_DIR`), loadable by path
(``--preset experiments/presets/fast.toml``). A former name (a renamed preset's ``formerly``, a
retired preset's name) is refused on the command line with the name to use instead; the records
of runs made under it (experiment files, sweep manifests) still resolve it (:func:`load_preset`
with ``former=True``).
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .config import MANAGED_KEYS, SETTINGS, coerce, field_name, flag

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: Where the shipped presets live.
PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"
#: Where the retired presets live: in a checkout of the repository only, not in the package.
RETIRED_DIR = PRESET_DIR.parent.parent / "experiments" / "presets"
#: How a retired preset's file is given from the repository's root.
RETIRED_PATH = "experiments/presets/{name}.toml"


@dataclass
class Preset:
    """One preset: its settings (by :class:`~sb3_sigma.learning.config.RunConfig` field) and the
    record of how it was found.

    :param name: the preset's name (its file name without ``.toml``).
    :param description: one line saying what it is for.
    :param settings: field name -> value, checked against the settings' schema.
    :param found: how it was found (command, trials, seeds, date, ...), as written.
    """

    name: str
    description: str
    settings: dict[str, Any] = field(default_factory=dict)
    found: dict[str, Any] = field(default_factory=dict)


def available() -> list[str]:
    """The names of the shipped presets, sorted."""
    return sorted(path.stem for path in PRESET_DIR.glob("*.toml"))


def renamed() -> dict[str, str]:
    """The shipped presets' former names (``formerly`` in their ``[found]``): former -> name."""
    names = {}
    for path in PRESET_DIR.glob("*.toml"):
        found = _read(path).get("found")
        former = found.get("formerly") if isinstance(found, dict) else None
        if isinstance(former, str):
            names[former] = path.stem
    return names


def preset_path(name: str, given_by: str = "--preset", former: bool = False) -> Path:
    """The file of preset ``name``: a shipped preset's name, or a path to a ``.toml`` file.

    :param given_by: the flag that gave it, for the error.
    :param former: also accept a former name (a renamed preset's ``formerly``, or a retired
        preset's name while :data:`RETIRED_DIR` has its file): for the records of runs made
        under it, which name it as it was called then.
    :raises ConfigError: no such preset; a former name (when not ``former``) names the one to use.
    """
    if name.endswith(".toml"):
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"{given_by} {name}: no such file; give a preset file or a name")
        return path
    path = PRESET_DIR / f"{name}.toml"
    if path.is_file():
        return path
    new_name = renamed().get(name)
    retired = RETIRED_DIR / f"{name}.toml"
    if former and new_name is not None:
        return PRESET_DIR / f"{new_name}.toml"
    if former and retired.is_file():
        return retired
    listing = "see sb3-sigma presets"
    if new_name is not None:
        raise ConfigError(
            f"{given_by} {name!r} is the former name of preset {new_name!r}; use {given_by} "
            f"{new_name} ({listing})"
        )
    if retired.is_file():
        raise ConfigError(
            f"{given_by} {name!r} is a retired preset; give its file, {given_by} "
            f"{os.path.relpath(retired)} ({listing})"
        )
    raise ConfigError(
        f"{given_by} {name!r} is not a preset; choose one of {', '.join(available())} "
        f"({listing}), or give a .toml file"
    )


def _read(path: Path) -> dict[str, Any]:
    """A preset file's TOML.

    :raises ConfigError: it is not TOML.
    """
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path} is not a TOML preset file ({error})") from None


def load_preset(name: str, given_by: str = "--preset", former: bool = False) -> Preset:
    """Read and check a preset (:func:`preset_path`).

    :param given_by: the flag that gave it, for the errors.
    :param former: also accept a former name (:func:`preset_path`).
    :raises ConfigError: no such preset, a file that is not TOML, an unknown or managed
        setting, or a value out of range (naming the file and the key).
    """
    path = preset_path(name, given_by, former)
    data = _read(path)
    raw = data.get("settings", {})
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: [settings] must be a table of train.py settings")
    settings = {}
    for key, value in raw.items():
        name_of = field_name(key)
        if name_of is None:
            raise ConfigError(f"{path}: unknown setting {key!r}; use train.py's flag names")
        if name_of in MANAGED_KEYS:
            raise ConfigError(f"{path}: a preset cannot set {flag(name_of)}; give it as a flag")
        try:
            settings[name_of] = coerce(name_of, value)
        except ConfigError as error:
            raise ConfigError(f"{path}: {error}") from None
    found = data.get("found", {})
    return Preset(
        name=str(data.get("name", path.stem)),
        description=str(data.get("description", "")),
        settings=settings,
        found=found if isinstance(found, dict) else {},
    )


def write_preset(path: Path, preset: Preset) -> None:
    """Write ``preset`` as a preset file that :func:`load_preset` reads back to the same
    settings (settings in the order of the schema)."""
    lines = [f"name = {_toml(preset.name)}", f"description = {_toml(preset.description)}", ""]
    lines.append("[found]")
    lines += [f"{key} = {_toml(value)}" for key, value in preset.found.items()]
    lines += ["", "[settings]"]
    for name in SETTINGS:
        if name in preset.settings and preset.settings[name] is not None:
            lines.append(f"{name} = {_toml(preset.settings[name])}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _toml(value: Any) -> str:
    """A TOML literal of a string, bool, number or list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"a preset value must be finite, got {value}")
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(item) for item in value) + "]"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{text}"'
