"""Layered configuration: TOML files in configs/ loaded into frozen dataclasses.

Defaults live in the dataclasses; a TOML file overrides some of them, the command line
overrides the file. An unknown key is an error at once, naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from hdmap.errors import ConfigError, MissingFileError

T = TypeVar("T")


def packaged_config(name: str) -> Path:
    """Path of a TOML file shipped in configs/ (installed as the hdmap.configs package)."""
    path = Path(str(resources.files("hdmap.configs").joinpath(f"{name}.toml")))
    if not path.is_file():
        raise MissingFileError(f"{path}: no packaged config named {name!r}")
    return path


def config_path(name_or_path: str | Path) -> Path:
    """A TOML path as given, or the packaged config of that name."""
    path = Path(name_or_path)
    return path if path.suffix == ".toml" else packaged_config(str(name_or_path))


def read_toml(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: config file not found")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from err


# Plain scalar fields take only values of their type (an int where a float is asked too):
# a quoted "false" in a TOML file or a checkpoint is truthy and would pass silently.
_SCALARS: dict[type, Any] = {
    bool: lambda v: isinstance(v, bool),
    int: lambda v: isinstance(v, int) and not isinstance(v, bool),
    float: lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    str: lambda v: isinstance(v, str),
}


def from_dict(cls: type[T], data: dict[str, Any], source: str, **overrides: Any) -> T:
    """Build dataclass `cls` from `data` (nested dataclasses from nested tables), then
    apply `overrides` (None values are ignored)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{source}: unknown keys {unknown} for {cls.__name__}; expected {sorted(fields)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{name}] must be a table")
            value = from_dict(hint, value, f"{source} [{name}]")
        elif isinstance(value, list):
            value = tuple(value)
        elif hint in _SCALARS and not _SCALARS[hint](value):
            raise ConfigError(f"{source}: {name} = {value!r}; expected {hint.__name__}")
        values[name] = value
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return cls(**values)
    except (TypeError, ConfigError) as err:     # a bad value found by the dataclass's own checks too
        raise ConfigError(f"{source}: {err}") from err


def to_dict(config: Any) -> dict[str, Any]:
    """The resolved config as plain data, to write beside outputs."""
    return dataclasses.asdict(config)
