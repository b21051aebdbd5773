"""Dataclass configs from TOML files plus overrides, with unknown keys refused."""
from __future__ import annotations

import math
import tomllib
import types
import typing
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

from gapperc.errors import ConfigError

T = TypeVar("T")


def build_config(cls: type[T], path: str | Path | None = None, section: str | None = None, **overrides: Any) -> T:
    """``cls`` from defaults, then the TOML file at ``path`` (optionally one ``[section]``), then the
    non-``None`` ``overrides``. Lists become tuples. Unknown keys raise :class:`ConfigError`. The file,
    and every string value that names a path on disk (a spec's world set, a config's checkpoint), are
    noted as inputs that the command's outputs may not overwrite."""
    from gapperc.files import note_input

    note_input(path)
    values: dict[str, Any] = {}
    if path is not None:
        try:
            doc = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{path}: not a readable TOML file ({err})") from err
        if section is not None and (not isinstance(doc.get(section), dict) or set(doc) - {section}):
            raise ConfigError(f"{path}: expected exactly one [{section}] table")
        values = dict(doc[section]) if section else doc
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}unknown {cls.__name__} key(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    note_input(*(v for v in values.values() if isinstance(v, str)))
    try:
        return cls(**values)
    except TypeError as err:
        raise ConfigError(f"{cls.__name__}: {err}") from err


def _conforms(value: Any, hint: Any, inf_ok: bool = False) -> bool:
    """Whether ``value`` is of the annotated type (bool is not a number; int is a float; numbers not
    NaN, and finite unless ``inf_ok``)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(value, a, inf_ok) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and (
            math.isfinite(value) or (inf_ok and value == math.inf))
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(v, args[0]) for v in value)
        return len(value) == len(args) and all(_conforms(v, a) for v, a in zip(value, args))
    if origin is dict:
        return isinstance(value, dict)
    return True  # a type this check does not know: the class's own validation decides


def _describe(hint: Any) -> str:
    text = str(hint).replace("typing.", "")
    return {"<class 'float'>": "a finite number", "<class 'int'>": "an integer", "<class 'str'>": "a string",
            "<class 'bool'>": "true or false"}.get(text, text)


def check_fields(obj: Any) -> None:
    """Refuse a dataclass instance whose field values are not of their annotated types (a string for
    a list of strings, 2.5 for an integer, NaN for a number; +inf only where it is the default).
    Configs call it first in ``__post_init__``."""
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        inf_ok = isinstance(f.default, float) and f.default == math.inf
        if f.name in hints and not _conforms(value, hints[f.name], inf_ok):
            raise ConfigError(f"{type(obj).__name__}.{f.name} must be {_describe(hints[f.name])}, got {value!r}")
