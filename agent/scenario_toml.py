"""Reading a scenario's TOML and refusing what is wrong in it: the file read, a table taken out
of it, unknown keys refused, a table built into its dataclass with its missing keys named, and
the one-key check every table's `__post_init__` makes. Each raises `ConfigError`."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from agent.guidance.params import ConfigError, build_dataclass


def check_key(condition: bool, key: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"key '{key}' {message}")


T = typing.TypeVar("T")


def build_table(cls: type[T], table: Mapping[str, Any], where: str) -> T:
    """build_dataclass plus a clear refusal of missing required keys (it would raise TypeError)."""
    if isinstance(table, Mapping):
        assert dataclasses.is_dataclass(cls)
        for spec in dataclasses.fields(cls):
            required = (
                spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING
            )
            if required and spec.name not in table:
                raise ConfigError(f"{where}: missing required key '{spec.name}'")
    try:
        return build_dataclass(cls, table, where)
    except ConfigError:
        raise
    except ValueError as err:  # VehicleLimits raises plain ValueError
        raise ConfigError(f"{where}: {err}") from None


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as file:
            return tomllib.load(file)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def refuse_unknown(doc: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(repr(k) for k in unknown)}")


def sub_table(doc: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    table = doc.get(key, {})
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: '{key}' must be a table ([{key}])")
    return table
