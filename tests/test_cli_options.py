"""The command line is read from the config dataclasses (gapperc/options.py, from the source, without
importing them): each option's default must be the imported dataclass's own, its help the field's
docstring, and cli.py must write no default of its own."""
from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
from enum import Enum
from pathlib import Path

import click
import pytest
import typer

ROOT = Path(__file__).resolve().parents[1]


def _commands():
    from gapperc.cli import app

    def walk(cmd, prefix):
        if isinstance(cmd, click.Group):
            for name, sub in cmd.commands.items():
                yield from walk(sub, prefix + [name])
        else:
            yield " ".join(prefix), cmd

    return dict(walk(typer.main.get_command(app), []))


def _field(cls, path):
    """The imported dataclass field at ``path`` below ``cls``, and the class that holds it."""
    from gapperc.learn.online import OnlineConfig

    for name in path:
        f = {f.name: f for f in dataclasses.fields(cls)}[name]
        if name == path[-1]:
            return f, cls
        if f.metadata.get("overrides"):
            cls = {"OnlineConfig": OnlineConfig}[f.metadata["overrides"]]
        else:
            cls = f.default_factory if f.default_factory is not dataclasses.MISSING else type(f.default)


def _docstring(name, cls):
    """The docstring under field ``name`` in the source of the class (or base) that declares it."""
    for klass in cls.__mro__:
        if name in klass.__dict__.get("__annotations__", {}):
            lines = inspect.getsource(klass).splitlines()
            i = next(i for i, line in enumerate(lines) if line.strip().startswith(f"{name}:"))
            if not lines[i + 1].strip().startswith('"""'):
                return ""
            doc = []
            for line in lines[i + 1:]:
                doc.append(line.strip())
                if doc[-1].endswith('"""') and len("".join(doc)) > 3:
                    break
            return " ".join(" ".join(doc).strip('"').split())
    return ""


def test_every_option_default_is_its_config_fields_own():
    """For every command and option: the default shown and used is the imported dataclass field's
    (an override of a --config file defaults to None and names the field's default in its help), and
    its help begins as the field's docstring does."""
    from gapperc.cli import COMMANDS
    from gapperc.options import REQUIRED, command_of, options_of

    checked = 0
    for functions in COMMANDS.values():
        for target in functions:
            module, function = f"gapperc.commands.{target}".split(":")
            cls_name, _ = command_of(module, function)
            top = getattr(importlib.import_module(module), cls_name)
            for opt in options_of(module, cls_name):
                f, cls = _field(top, opt.path)
                default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
                where = (target, opt.path)
                if {g.name: g for g in dataclasses.fields(top)}[opt.path[0]].metadata.get("overrides"):
                    shown = str(default.value if isinstance(default, Enum) else default)
                    assert opt.default is None and "[default: the config's, else" in opt.help, where
                    assert f"else {shown}]" in opt.help or not shown, (where, opt.help)
                elif default is dataclasses.MISSING:
                    assert opt.default is REQUIRED, where
                elif isinstance(default, tuple) and isinstance(opt.default, str):
                    assert opt.default.split(",") == list(default), where
                else:
                    assert opt.default == default, (where, opt.default, default)
                words = _docstring(f.name, cls).split()[:4]
                assert opt.help.split()[:len(words)] == words or "`" in " ".join(words), (where, opt.help, words)
                checked += 1
    assert checked > 100, checked


def test_a_command_runs_with_the_default_it_shows(tmp_path):
    """`make-world --count 2` with no --seed draws the worlds of the documented default seed, and its
    help shows it: the default used is the default shown."""
    from helpers import cli

    r = cli("make-world", "--help")
    assert r.returncode == 0 and "[default: 0]" in " ".join(r.stdout.split())
    a, b = cli("make-world", "--out", tmp_path / "a", "--count", "2"), \
        cli("make-world", "--out", tmp_path / "b", "--count", "2", "--seed", "0")
    assert a.returncode == b.returncode == 0, a.stderr + b.stderr
    assert (tmp_path / "a" / "set.json").read_bytes() == (tmp_path / "b" / "set.json").read_bytes()


def test_cli_py_writes_no_default_and_stays_small():
    """cli.py declares no option of its own (no typer.Option / typer.Argument), and is under 300 lines."""
    text = (ROOT / "gapperc" / "cli.py").read_text()
    assert len(text.splitlines()) < 300
    calls = [n for n in ast.walk(ast.parse(text)) if isinstance(n, ast.Call) and
             isinstance(n.func, ast.Attribute) and n.func.attr in ("Option", "Argument")]
    assert not calls, [ast.unparse(c) for c in calls]


@pytest.mark.parametrize("argv, needle", [
    (("evaluate", "--out", "x", "--trials", "0"), "need at least one trial"),
    (("raycast-world", "w.json", "--out", "x.npz", "--rpm", "nan"), "must be a finite number"),
    (("evaluate", "--out", "x", "--physics", "icy"), "'icy' is not one of"),
    (("train", "gap-policy", "--out", "x", "--steps", "0"), "steps, envs, workers"),
])
def test_a_bad_value_is_one_line(argv, needle, tmp_path):
    """A value the config refuses, a non-finite float and an unknown choice: one line, exit 2."""
    from helpers import cli, refused

    refused(cli(*argv, cwd=tmp_path), needle)
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.npz").exists()
