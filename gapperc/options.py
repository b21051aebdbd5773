"""Command-line options read from the config dataclasses they set.

Each option's type, default and help come from one dataclass field and that field's docstring,
read from the package's source with :mod:`ast`, so that no stage is imported until its command
runs and ``--help`` stays instant. A field whose type is itself a dataclass of the package is
flattened into its own fields. A field's ``metadata`` may say:

- ``"argument": True``: a positional argument, not an option;
- ``"flag": "--name"`` (or ``"--yes/--no"``): the option's name, where it is not the field's;
- ``"min": N``: the smallest value the command line takes;
- on a nested config: ``"only"`` (the sub-fields offered), ``"flags"`` (sub-field → flag name),
  and ``"overrides": "ClassName"``: the field receives a ``dict`` of the sub-fields given on the
  command line (``None`` when not), to lay over a ``--config`` file.
"""
from __future__ import annotations

import ast
import functools
import math
import re
import types
import typing
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Optional

import gapperc
from gapperc import choices

REQUIRED = object()
"""The default of a field without one: a required option or argument."""

FIELD_CHOICES = {"physics": choices.Physics, "drive": choices.Drive, "noise": choices.LidarPreset,
                 "odometry": choices.Preset, "start": choices.Start, "return_mode": choices.ReturnMode,
                 "recovery": choices.Recovery}
"""The choice of a config's ``str`` field, by the field's name, where the config keeps plain strings."""

_NAMESPACE = {"Path": Path, "Optional": Optional, "Any": Any, **{name: getattr(choices, name) for name in dir(choices)
                                                                   if isinstance(getattr(choices, name), type)}}


@dataclass(frozen=True)
class Field:
    """One dataclass field as the source writes it."""

    name: str
    annotation: str
    default: Any
    doc: str
    metadata: dict
    module: str
    """The module that defines the field's class, where its names resolve."""


@dataclass(frozen=True)
class Option:
    """One command-line parameter: ``path`` is the field's place below the command's args class."""

    path: tuple[str, ...]
    type: Any
    default: Any
    help: str
    flag: Optional[str]
    argument: bool
    min: Optional[float] = None


@functools.cache
def _module(module: str) -> ast.Module:
    root = Path(gapperc.__file__).parent.joinpath(*module.split(".")[1:])
    path = root / "__init__.py" if root.is_dir() else root.with_suffix(".py")
    return ast.parse(path.read_text(), str(path))


def _resolve(module: str, name: str) -> tuple[str, Optional[ast.AST]]:
    """Where ``name`` (a class or a constant) seen in ``module`` is defined: (module, node); an import
    under ``if TYPE_CHECKING:`` counts."""
    body = _module(module).body
    for node in body + [n for b in body if isinstance(b, ast.If) for n in b.body]:
        if isinstance(node, ast.ClassDef) and node.name == name:
            return module, node
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return module, node.value
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("gapperc"):
            for alias in node.names:
                if (alias.asname or alias.name) == name:
                    return _resolve(node.module, alias.name)
    raise LookupError(f"{name} is not defined in {module}")


def _literal(module: str, node: ast.AST) -> Any:
    """A default as written: a literal, a constant of the module, or a member of a choice."""
    if isinstance(node, ast.Name):
        return _literal(*_resolve(module, node.id))
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and hasattr(choices, node.value.id):
        return getattr(getattr(choices, node.value.id), node.attr)
    if isinstance(node, ast.Call):  # a nested config's default instance: its own fields give the defaults
        return REQUIRED
    if isinstance(node, (ast.Tuple, ast.List)):
        items = []
        for e in node.elts:
            items += list(_literal(module, e.value)) if isinstance(e, ast.Starred) else [_literal(module, e)]
        return tuple(items) if isinstance(node, ast.Tuple) else items
    if isinstance(node, ast.Dict):
        return {_literal(module, k): _literal(module, v) for k, v in zip(node.keys, node.values)}
    return ast.literal_eval(node)


@functools.cache
def fields_of(module: str, cls: str) -> tuple[str, tuple[Field, ...]]:
    """The fields of dataclass ``cls`` as seen from ``module``: (its module, fields in order)."""
    where, node = _resolve(module, cls)
    if not isinstance(node, ast.ClassDef):
        raise LookupError(f"{cls} in {module} is not a class")
    out, body = [], node.body
    for i, stmt in enumerate(body):
        if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
            continue
        nxt = body[i + 1] if i + 1 < len(body) else None
        doc = nxt.value.value if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None),
                                                                          ast.Constant) else ""
        default, metadata = REQUIRED, {}
        value = stmt.value
        if isinstance(value, ast.Call) and getattr(value.func, "id", None) == "field":
            kw = {k.arg: k.value for k in value.keywords}
            metadata = _literal(where, kw["metadata"]) if "metadata" in kw else {}
            if "default" in kw:
                default = _literal(where, kw["default"])
        elif value is not None:
            default = _literal(where, value)
        doc = re.sub(r":\w+:`~?([^`]+)`", r"\1", " ".join(doc.split())).replace("``", "")
        out.append(Field(stmt.target.id, ast.unparse(stmt.annotation), default, doc, metadata, where))
    for base in node.bases:  # a base's options after the class's own
        out += fields_of(where, ast.unparse(base))[1]
    return where, tuple(out)


def _is_dataclass(module: str, name: str) -> bool:
    try:
        _, node = _resolve(module, name)
    except LookupError:
        return False
    return isinstance(node, ast.ClassDef) and any(
        getattr(d, "id", None) == "dataclass" or getattr(getattr(d, "func", None), "id", None) == "dataclass"
        for d in node.decorator_list)


def _nested(f: Field) -> Optional[str]:
    """The config class a field nests (flattened into its fields), if it nests one."""
    return f.metadata.get("overrides") or (f.annotation if _is_dataclass(f.module, f.annotation) else None)


def _type(annotation: str, name: str) -> Any:
    """The parsed type of a field: a preset's name as its choice, a list of names as one
    comma-separated string."""
    hint = eval(annotation, dict(_NAMESPACE))  # an annotation of the package's own source, never user input
    optional = isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union
    if optional:
        (hint,) = [a for a in typing.get_args(hint) if a is not type(None)]
    if hint is str and name in FIELD_CHOICES:
        hint = FIELD_CHOICES[name]
    elif typing.get_origin(hint) is tuple and typing.get_args(hint)[-1] is Ellipsis:
        hint = str
    return Optional[hint] if optional else hint


def options_of(module: str, cls: str, path: tuple[str, ...] = (), only=None, flags=None,
               overrides: bool = False) -> list[Option]:
    """The command-line parameters of args class ``cls``, nested configs flattened."""
    out = []
    for f in fields_of(module, cls)[1]:
        if only is not None and f.name not in only:
            continue
        nested = _nested(f)
        if nested:
            out += options_of(f.module, nested, path + (f.name,), f.metadata.get("only"), f.metadata.get("flags"),
                              overrides=bool(f.metadata.get("overrides")))
            continue
        kind, default, doc = _type(f.annotation, f.name), f.default, f.doc
        if overrides:
            shown = default.value if isinstance(default, Enum) else default if default != "" else "none"
            doc = f"{doc} [default: the config's, else {shown}]".strip()
            kind, default = (kind if typing.get_origin(kind) is typing.Union else Optional[kind]), None
        elif isinstance(default, tuple) and kind is str:
            default = ",".join(default)
        out.append(Option(path + (f.name,), kind, default, doc, (flags or {}).get(f.name, f.metadata.get("flag")),
                          bool(f.metadata.get("argument")), f.metadata.get("min")))
    return out


def _finite(value):
    import typer

    if isinstance(value, float) and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


def parameter(option: Option):
    """The typer parameter of ``option``."""
    import typer

    required = option.default is REQUIRED
    kw = dict(help=option.help or None, show_default=not required and option.default is not None)
    base = typing.get_args(option.type)[0] if typing.get_origin(option.type) is typing.Union else option.type
    if base is float:
        kw["callback"] = _finite
    if option.min is not None:
        kw["min"] = option.min
    if typing.get_origin(base) is list and not option.argument:
        kw["metavar"] = f"<{typing.get_args(base)[0].__name__.lower()}>"
    if option.argument:
        return typer.Argument(... if required else option.default, **kw)
    flags = (option.flag,) if option.flag else ()
    return typer.Option(... if required else option.default, *flags, **kw)


def build(module: str, cls: str, values: dict) -> Any:
    """Import ``module`` and construct args class ``cls`` from the parsed ``values`` (keyed by
    option path), building each nested config from its own values."""
    import dataclasses
    import importlib

    def make(mod: str, name: str, path: tuple[str, ...]):
        where, fields = fields_of(mod, name)
        kwargs = {}
        for f in fields:
            key, nested = path + (f.name,), _nested(f)
            if f.metadata.get("overrides"):
                kinds = {g.name: g.annotation for g in fields_of(f.module, nested)[1]}
                kwargs[f.name] = {k[-1]: _plain(v, kinds[k[-1]]) for k, v in values.items()
                                  if k[:-1] == key and v is not None}
            elif nested and any(k[:len(key)] == key for k in values):
                kwargs[f.name] = make(f.module, nested, key)
            elif key in values:
                kwargs[f.name] = _plain(values[key], f.annotation)
        target = getattr(importlib.import_module(where), name)
        assert dataclasses.is_dataclass(target), name
        return target(**kwargs)

    return make(module, cls, ())


def _plain(value: Any, annotation: str) -> Any:
    """A parsed value as the config holds it: a choice as its string where the field is a ``str``,
    a comma-separated list as a tuple."""
    plain_str = annotation.replace("Optional[str]", "str").replace(" | None", "") == "str"
    if isinstance(value, Enum) and plain_str:
        return value.value
    if isinstance(value, str) and annotation.startswith("tuple[str, ..."):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    return value


def command_of(module: str, function: str) -> tuple[str, str]:
    """A command function's args class (its one parameter's annotation) and its docstring."""
    for node in _module(module).body:
        if isinstance(node, ast.FunctionDef) and node.name == function:
            return ast.unparse(node.args.args[0].annotation), ast.get_docstring(node) or ""
    raise LookupError(f"{function} is not defined in {module}")


def command(function: str, guard) -> Any:
    """The typer command of ``"module:function"``: its parameters read from the args class, the
    call importing ``module``, building the args and running ``function`` through ``guard``."""
    import importlib
    import inspect

    module, name = function.split(":")
    cls, doc = command_of(module, name)
    options = options_of(module, cls)
    names = [o.path[-1] for o in options]
    assert len(set(names)) == len(names), f"{function}: an option name twice in {names}"

    def run(**kwargs):
        args = build(module, cls, {o.path: kwargs[o.path[-1]] for o in options})
        return getattr(importlib.import_module(module), name)(args)

    params = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=parameter(o), annotation=o.type)
              for n, o in zip(names, options)]
    run.__signature__ = inspect.Signature(params)
    run.__annotations__ = {n: o.type for n, o in zip(names, options)}
    run.__doc__, run.__name__ = doc, name
    return guard(run)
