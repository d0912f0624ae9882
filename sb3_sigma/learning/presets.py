"""Presets: named sets of ``train.py`` settings, shipped as TOML files in ``sb3_sigma/presets/``.

``train.py --preset fast`` starts from the preset's settings; flags given on the command line
override them. A preset file records how it was found::

    name = "fast"
    description = "sigma-delta-DQN on Dec-Tiger h=3, tuned for 10,000 iterations"

    [found]                      # free-form: command, trials, seeds, date, objective ...
    command = "sb3-sigma tune --learner sigma-delta ..."
    date = "2026-12-14"

    [settings]                   # RunConfig fields (train.py flags without the dashes)
    learner = "sigma-delta"
    learning_rate = 0.003

``sb3-sigma tune`` writes such a file (:func:`write_preset`).
"""

from __future__ import annotations

import math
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


def preset_path(name: str, given_by: str = "--preset") -> Path:
    """The file of preset ``name``: a shipped preset's name, or a path to a ``.toml`` file.

    :param given_by: the flag that gave it, for the error.
    :raises ConfigError: no such preset.
    """
    if name.endswith(".toml"):
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"{given_by} {name}: no such file; give a preset file or a name")
        return path
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        raise ConfigError(
            f"{given_by} {name!r} is not a preset; choose one of {', '.join(available())}, or give "
            "a .toml file"
        )
    return path


def load_preset(name: str, given_by: str = "--preset") -> Preset:
    """Read and check a preset (:func:`preset_path`).

    :param given_by: the flag that gave it, for the errors.
    :raises ConfigError: no such preset, a file that is not TOML, an unknown or managed
        setting, or a value out of range (naming the file and the key).
    """
    path = preset_path(name, given_by)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path} is not a TOML preset file ({error})") from None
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
