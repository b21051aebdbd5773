"""Dataclass configs from TOML files plus overrides, with unknown keys refused."""
from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

from gapperc.errors import ConfigError

T = TypeVar("T")


def build_config(cls: type[T], path: str | Path | None = None, section: str | None = None, **overrides: Any) -> T:
    """``cls`` from defaults, then the TOML file at ``path`` (optionally one ``[section]``), then the
    non-``None`` ``overrides``. Lists become tuples. Unknown keys raise :class:`ConfigError`."""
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
        raise ConfigError(f"{where}unknown {cls.__name__} key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return cls(**values)
    except TypeError as err:
        raise ConfigError(f"{cls.__name__}: {err}") from err
