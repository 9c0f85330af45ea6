"""Layered configuration shared by every role: defaults < config file < environment < flags.

One TOML or JSON file may configure every role: a role reads its own table (``[agent]``,
``[server]``, ``[controller]``) when present, else the whole file. Mistakes become one-line
``UsageError``s naming the file or the field, never tracebacks.
"""

from __future__ import annotations

import json
import tomllib
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Self

from pydantic import ValidationError
from pydantic_settings import BaseSettings, InitSettingsSource, PydanticBaseSettingsSource

from protocol.errors import UsageError

_FILE_VALUES: ContextVar[dict[str, Any] | None] = ContextVar("deepracing_config_file_values", default=None)


def read_config_file(path: str | Path, section: str) -> dict[str, Any]:
    """The ``section`` table of a TOML/JSON file, or the whole file when it has no such table."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"config file {p} does not exist")
    kind = "JSON" if p.suffix.lower() == ".json" else "TOML"
    try:
        data = json.loads(p.read_text()) if kind == "JSON" else tomllib.loads(p.read_text())
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"config file {p} is not valid {kind}: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"config file {p} must hold a table/object of settings")
    table = data.get(section, data)
    if not isinstance(table, dict):
        raise UsageError(f"config file {p}: [{section}] must be a table")
    return table


def describe_validation_error(exc: ValidationError) -> str:
    """``field.sub: message; …`` — short enough for one line."""
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e.get("loc", ())) or "settings"
        msg = e.get("msg", "")
        if e.get("type") == "value_error":  # our validators' own words, without pydantic's "Value error, "
            msg = msg.removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


class LayeredSettings(BaseSettings):
    """Base of every role's settings; subclasses set ``env_prefix`` and ``env_nested_delimiter="__"``."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # first wins: flags (init) > environment > file > defaults
        return (init_settings, env_settings, InitSettingsSource(settings_cls, _FILE_VALUES.get() or {}))

    @classmethod
    def load(cls, config_file: str | Path | None, section: str, overrides: dict[str, Any] | None = None) -> Self:
        """Merge the layers; ``overrides`` holds only what the user gave on the command line."""
        values = read_config_file(config_file, section) if config_file else {}
        token = _FILE_VALUES.set(values)
        try:
            return cls(**(overrides or {}))
        except ValidationError as exc:
            raise UsageError(f"invalid {section} configuration: {describe_validation_error(exc)}") from None
        finally:
            _FILE_VALUES.reset(token)
