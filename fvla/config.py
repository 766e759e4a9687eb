"""Typed configuration: frozen dataclasses with the paper's defaults, loaded from a JSON file
and overridden on the command line with ``--set name=value``.

Every stage keeps its settings in such a dataclass; nothing tunable hides in the code.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path
from typing import Any, TypeVar

from fvla.errors import FvlaError
from fvla.files import read_json

C = TypeVar("C")


def _coerce(name: str, value: Any, field_type: Any) -> Any:
    """Convert a JSON or command-line value to the field's declared type."""
    if field_type is bool:
        if isinstance(value, str):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise FvlaError(f"setting {name!r} must be true or false, got {value!r}")
        return bool(value)
    if field_type in (int, float):
        try:
            converted = field_type(value)
        except (TypeError, ValueError):
            raise FvlaError(
                f"setting {name!r} must be a number ({field_type.__name__}), got {value!r}"
            ) from None
        if field_type is int and isinstance(value, float) and value != converted:
            raise FvlaError(f"setting {name!r} must be a whole number, got {value!r}")
        return converted
    if field_type is str:
        return str(value)
    return value


def build_config(cls: type[C], values: dict[str, Any], source: str) -> C:
    """Make ``cls`` from a mapping of field names to values, rejecting unknown names."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise FvlaError(
            f"{source}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    kwargs = {name: _coerce(name, value, hints[name]) for name, value in values.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise FvlaError(f"{source}: {exc}") from None


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """Parse ``name=value`` strings from ``--set`` options."""
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise FvlaError(f"--set expects name=value, got {item!r} (arguments that are not settings go "
                            "before --set)")
        out[name.strip()] = value.strip()
    return out


def load_config(cls: type[C], path: str | Path | None = None,
                overrides: list[str] | None = None) -> C:
    """Defaults of ``cls``, then the JSON file at ``path`` (if any), then ``--set`` overrides."""
    return load_configs((cls,), path, overrides)[0]


def _read_json_object(path: Path) -> dict[str, Any]:
    loaded = read_json(path, f"config file not found: {path}")
    if not isinstance(loaded, dict):
        raise FvlaError(f"{path}: expected a JSON object of settings")
    return loaded


def load_configs(classes: tuple[type, ...], path: str | Path | None = None,
                 overrides: list[str] | None = None) -> tuple:
    """Several stages' settings from one file and one set of ``--set`` overrides (for commands
    that run several stages): each name goes to the class that declares it."""
    values: dict[str, Any] = {}
    if path is not None:
        values.update(_read_json_object(Path(path)))
    values.update(parse_overrides(overrides))
    owners = {f.name: cls for cls in classes for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(owners))
    if unknown:
        raise FvlaError(f"{path or '--set'}: unknown setting(s) {', '.join(unknown)}; known: "
                        f"{', '.join(sorted(owners))}")
    return tuple(build_config(cls, {k: v for k, v in values.items() if owners[k] is cls}, str(path or "--set"))
                 for cls in classes)


def changed_settings(config: Any) -> dict[str, Any]:
    """The settings of a config dataclass that differ from its defaults (what a benchmark prints
    beside its figures)."""
    default = type(config)()
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
            if getattr(config, f.name) != getattr(default, f.name)}


def add_config_arguments(parser: argparse.ArgumentParser, settings: str) -> None:
    """The ``--config FILE`` and ``--set name=value`` options every stage's commands take."""
    parser.add_argument("--config", type=Path, help=f"JSON file of {settings} settings")
    parser.add_argument("--set", action="extend", nargs="+", metavar="NAME=VALUE",
                        help="override settings (--set a=1 b=2, or --set a=1 --set b=2)")
