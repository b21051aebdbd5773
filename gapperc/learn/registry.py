"""The committed models by name: one index, ``policies/index.toml``, shipped with the recommended
checkpoints as the package ``gapperc.models`` (so a plain ``pip install`` has them).

Every model has a role (``gap_policy``, ``selector``, ``aux``), the grid source it is meant for, its
figures (from its card's ``metrics.json``), its lineage (the models it was fine-tuned from, and for
an RL selector the gap policy it was trained over) and whether it is the recommended one: exactly
one is, per role and grid source. Every command that takes a checkpoint takes a name too
(:func:`resolve`): a model's name, or a grid source for the recommended model of that role.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.resources import files
from pathlib import Path

from gapperc.choices import GridSource, values
from gapperc.errors import ConfigError

ROLES = ("gap_policy", "selector", "aux")
INDEX = "index.toml"


@dataclass(frozen=True)
class Model:
    """One entry of the index. ``figures``: per grid source, success on the card's test doorways
    (online models) or the card's test metrics (offline ones)."""

    name: str
    role: str
    grid_source: str
    recommended: bool
    summary: str
    lineage: tuple[str, ...] = ()
    over: str = ""
    """An RL selector's gap policy underneath (its training's ``gap_policy``)."""
    figures: dict = field(default_factory=dict)
    archived: bool = False
    """Kept in ``policies/archive/`` of the repository, for a committed result or a lineage; never
    shipped in the package."""

    @property
    def checkpoint(self) -> Path | None:
        """The ``.pt`` file, where this install has it (the recommended ones always; the others in a
        checkout of the repository)."""
        return self._file(".pt")

    @property
    def card(self) -> Path | None:
        return self._file(".md")

    @property
    def repository_path(self) -> str:
        """Where the repository keeps the checkpoint."""
        return f"policies/{'archive/' if self.archived else ''}{self.name}.pt"

    def _file(self, suffix: str) -> Path | None:
        p = shipped_dir() / ("archive" if self.archived else "") / f"{self.name}{suffix}"
        return p if p.is_file() else None


def shipped_dir() -> Path:
    """The folder of the committed models: ``policies/`` of a checkout, ``gapperc/models`` of an install."""
    return Path(str(files("gapperc.models")))


@lru_cache(maxsize=1)
def models() -> tuple[Model, ...]:
    """Every model of the index, in its order."""
    doc = tomllib.loads((shipped_dir() / INDEX).read_text())
    out = []
    for name, e in doc.items():
        out.append(Model(name=name, role=e["role"], grid_source=e["grid_source"], recommended=e["recommended"],
                         summary=e["summary"], lineage=tuple(e.get("lineage", ())), over=e.get("over", ""),
                         figures=dict(e.get("figures", {})), archived=e.get("archived", False)))
    return tuple(out)


def model(name: str) -> Model:
    for m in models():
        if m.name == name:
            return m
    raise ConfigError(f"no model {name!r} in the registry; `gapperc models` lists them")


def trained_over(ck: dict) -> str | None:
    """The gap policy an RL selector checkpoint was trained over (None: the scripted one): the path its
    training recorded, or, where that file has moved since (its model archived), the registry's
    checkpoint of the same name."""
    path = ck["train"].get("gap_policy") or None
    if path is None or Path(path).exists():
        return path
    found = [m for m in models() if m.name == Path(path).stem and m.role == "gap_policy" and m.checkpoint]
    return str(found[0].checkpoint) if found else path


STANDS_IN = {"gt+view": "lidar"}
"""Grid sources without models of their own, and the source whose recommended models they take."""


def recommended(role: str, grid_source: str) -> Model:
    """The recommended model of ``role`` for ``grid_source``."""
    grid_source = STANDS_IN.get(grid_source, grid_source)
    found = [m for m in models() if m.role == role and m.grid_source == grid_source and m.recommended]
    if not found:
        raise ConfigError(f"no recommended {role} for {grid_source} grids in the registry")
    return found[0]


def resolve(spec: str | Path | None, role: str | None, grid_source: str = "lidar") -> str:
    """The checkpoint path ``spec`` names for a ``role`` (None: any): a file path as it is; a model's
    name; a grid source (``gt``, ``gt+noise``, ``lidar``) for the recommended model of that role; None
    for the recommended one for ``grid_source``. A name whose checkpoint this install lacks, or that
    names nothing, is one ConfigError line."""
    if spec is not None and (Path(spec).exists() or str(spec).endswith(".pt") or "/" in str(spec)):
        return str(spec)
    if spec is None or str(spec) in values(GridSource):
        if role is None:
            raise ConfigError(f"{spec!r}: name a model (`gapperc models` lists them) or a checkpoint file")
        m = recommended(role, grid_source if spec is None else str(spec))
    else:
        names = [x.name for x in models()]
        if str(spec) not in names:
            sources = "" if role is None else f"{', '.join(values(GridSource))} (the recommended {role}) or "
            raise ConfigError(f"{spec!r} is neither a checkpoint file nor a model in the registry; known: "
                              f"{sources}a name `gapperc models` lists")
        m = model(str(spec))
    if role is not None and m.role != role:
        raise ConfigError(f"model {m.name!r} is a {m.role}, not a {role}")
    if m.checkpoint is None:
        raise ConfigError(f"model {m.name!r} is not shipped with this install; its checkpoint is "
                          f"{m.repository_path} in the gapperc repository")
    return str(m.checkpoint)


def listing() -> list[str]:
    """``gapperc models``: one line a model, recommended first in each role."""
    lines = []
    for role in ROLES:
        lines.append(f"{role}:")
        for m in sorted((m for m in models() if m.role == role), key=lambda m: (not m.recommended, m.name)):
            fig = ", ".join(f"{s} {v:.0%}" if isinstance(v, float) else f"{s} {v}" for s, v in _headline(m).items())
            mark = "*" if m.recommended else " "
            where = "  (repository only)" if not m.checkpoint else ""
            if m.archived:
                where = "  (archive, repository only)" if not m.checkpoint else "  (archive)"
            lines.append(f" {mark} {m.name:30s} {m.grid_source:9s} {fig}{where}")
    lines.append("* the recommended model of its role for its grid source; pass a name, or a grid source for the "
                 "recommended one, wherever a checkpoint is asked for (`--gap-policy lidar`)")
    return lines


def _headline(m: Model) -> dict:
    """Success per source (online models), or τ accuracy / width error (offline ones)."""
    out = {}
    for src, v in m.figures.items():
        if isinstance(v, dict):
            key = "tau_accuracy" if m.role == "selector" else "width_error_cm"
            out[src] = f"{'tau acc.' if m.role == 'selector' else 'width err.'} {v[key]:.3g}" + (
                "" if m.role == "selector" else " cm")
        else:
            out[src] = float(v)
    return out


def show(name: str) -> str:
    """``gapperc models show NAME``: the entry, then the model card."""
    m = model(name)
    head = [f"{m.name}: {m.role} for {m.grid_source} grids" + (" (recommended)" if m.recommended else ""),
            m.summary]
    if m.lineage:
        head.append("lineage: " + " -> ".join([*m.lineage, m.name]))
    if m.over:
        head.append(f"trained over the gap policy {m.over}")
    head.append(f"checkpoint: {m.checkpoint or f'{m.repository_path} (repository only)'}")
    card = m.card.read_text() if m.card else "(no card in this install)\n"
    return "\n".join(head) + "\n\n" + card
