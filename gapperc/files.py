"""Outputs written safely: whole or absent, never over what the user owns, never outside ``--out``.

Every file or folder a command writes goes through :func:`atomic_output`: it is built under a hidden
temporary name beside its target (``.NAME.gapperc-tmp-PID-XXXX.SUFFIX``, the suffix kept so that
numpy, OpenCV and open3d pick the right format) and renamed into place when complete. A killed run
leaves only such temporaries; the next run that writes beside them removes those whose process is
gone. :func:`claim_output` decides up front whether a target may be written at all: an output that
is one of the inputs (or holds one) is always refused, an existing one is refused unless
``overwrite``, and even then a folder is replaced only when gapperc wrote it (it holds
:data:`MARK`).

The inputs a claim protects are those its caller names, plus every input noted in the current
:func:`input_scope` (the CLI opens one per command): the command's path arguments, and whatever
the loaders (worlds, checkpoints, bags, datasets, configs and the paths named inside them) read.
"""
from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

from gapperc.errors import GapperError


class OutputError(GapperError):
    """An output that may not be written where it was asked to go."""


MARK = ".gapperc-output"
"""A file in every folder gapperc writes: the evidence that ``--overwrite`` may replace it."""
_TMP = re.compile(r"^\.(?P<name>.+)\.gapperc-tmp-(?P<pid>\d+)-[0-9a-f]{8}")
_LEGACY_TMP = re.compile(r"^\.(?P<name>.+)\.(tmp\.npz|tmp\.mp4|partial-[0-9a-f]{8})$")
"""Temporaries of earlier gapperc versions (``np.savez`` and MP4 names, bag scratch folders)."""


def safe_name(name: object, what: str) -> str:
    """``name`` if it is a plain file name (printable, no separator, not hidden, not ``..``, not blank),
    else OutputError. For names read from files (sidecars, topics, spec fields) before they become
    path components."""
    if not isinstance(name, str) or not name.strip() or name.startswith(".") or "/" in name or "\\" in name \
            or len(name) > 200 or not name.isprintable() or name != name.strip():
        raise OutputError(f"{what} {name!r} is not a plain file name (printable, no separators, no leading dot "
                          "or surrounding spaces)")
    return name


_INPUTS: ContextVar[list[Path] | None] = ContextVar("gapperc_inputs", default=None)


@contextmanager
def input_scope() -> Iterator[None]:
    """Within it (one command), every :func:`note_input` is an input that no claim may overwrite."""
    token = _INPUTS.set([])
    try:
        yield
    finally:
        _INPUTS.reset(token)


def note_input(*paths: str | os.PathLike | None) -> None:
    """Record ``paths`` that exist on disk as inputs of the current :func:`input_scope` (outside one,
    nothing is recorded: a library caller names its inputs to :func:`claim_output` itself)."""
    noted = _INPUTS.get()
    if noted is None:
        return
    for p in paths:
        if isinstance(p, (str, os.PathLike)) and str(p) and os.path.lexists(p):
            noted.append(Path(p))


def noted_inputs() -> list[Path]:
    return list(_INPUTS.get() or ())


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _remove(path: Path) -> None:
    _LIVE.discard(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def sweep_stale(target: str | os.PathLike) -> list[Path]:
    """Remove the temporaries that killed runs left beside ``target``: ours whose process is gone,
    and the fixed-name ones of earlier versions. Returns what was removed."""
    target = Path(target)
    parent = target.parent
    if not parent.is_dir():
        return []
    gone = []
    for p in parent.glob(f".{glob_escape(target.name)}.*"):
        m, old = _TMP.match(p.name), _LEGACY_TMP.match(p.name)
        if (m is not None and m["name"] == target.name and not _alive(int(m["pid"]))) or \
                (m is None and old is not None and old["name"] == target.name):
            _remove(p)
            gone.append(p)
    return gone


def glob_escape(name: str) -> str:
    return re.sub(r"([*?\[])", r"[\1]", name)


_LIVE: set[Path] = set()
"""Temporary names handed out and not yet renamed or removed: what an abrupt end must remove."""


def temporary_sibling(target: Path) -> Path:
    """A hidden name beside ``target`` with the same suffixes, unique to this process."""
    suffix = "".join(target.suffixes[-2:]) if target.name.count(".") else ""
    tmp = target.with_name(f".{target.name}.gapperc-tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")
    _LIVE.add(tmp)
    return tmp


def remove_live_temporaries() -> None:
    """Remove every temporary still on disk under the name :func:`temporary_sibling` gave it (one
    renamed to its target is no longer there)."""
    for tmp in list(_LIVE):
        _remove(tmp)


def _resolved(p: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(p)))  # a symlink loop resolves as far as it goes


def _within(inner: Path, outer: Path) -> bool:
    return inner == outer or outer in inner.parents


def check_not_input(out: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (), folder: bool = False,
                    what: str = "output") -> Path:
    """``out`` as a Path, or OutputError when it is one of ``inputs`` or of the noted inputs, lies
    inside an input folder, or (a ``folder``) holds an input: the rule of every output. Inputs not on
    disk (a named world set such as ``test``, an unset option) protect nothing and are passed over."""
    out = Path(out)
    r = _resolved(out)
    for inp in [*inputs, *noted_inputs()]:
        if inp is None or not str(inp) or not os.path.lexists(inp):
            continue
        i = _resolved(inp)
        if _within(r, i) or (folder and _within(i, r)):
            raise OutputError(f"{what} {out} would overwrite the input {inp}; choose another --out")
    return out


def claim_output(out: str | os.PathLike, *, inputs: Iterable[str | os.PathLike] = (), overwrite: bool = False,
                 folder: bool = False, what: str = "output") -> Path:
    """Check that ``out`` may be written, before any work starts; returns it as a Path.

    Refused: ``out`` is an input, lies inside an input folder, or (a folder) holds an input; ``out``
    exists and ``overwrite`` is false; ``out`` is a file where a folder is asked for, or the
    reverse; ``out`` is a folder gapperc did not write (no :data:`MARK`), even with ``overwrite``."""
    out = check_not_input(out, inputs=inputs, folder=folder, what=what)
    if not (out.exists() or out.is_symlink()):
        if out.parent.exists() and not out.parent.is_dir():
            raise OutputError(f"{what} {out}: {out.parent} is a file, not a folder")
        return out
    if folder and not out.is_dir():
        raise OutputError(f"{what} {out} is a file; a folder is written there")
    if not folder and out.is_dir():
        raise OutputError(f"{what} {out} is a folder; a file is written there")
    if folder and not any(out.iterdir()):
        return out
    if not overwrite:
        raise OutputError(f"{what} {out} exists (pass --overwrite to replace it)")
    if folder and not (out / MARK).is_file():
        raise OutputError(f"{what} {out} holds files gapperc did not write; it is never replaced, choose another --out")
    return out


def claim_outputs(outs: Iterable[str | os.PathLike], *, inputs: Iterable[str | os.PathLike] = (),
                  overwrite: bool = False, what: str = "output") -> list[Path]:
    """:func:`claim_output` for each of the files one command writes, which must also be distinct
    (``--out g.png`` would make the grids and their preview one file)."""
    outs, inputs = [Path(o) for o in outs], list(inputs)
    seen: dict[Path, Path] = {}
    for o in outs:
        r = _resolved(o)
        if r in seen:
            raise OutputError(f"{what} {seen[r]} and {o} would be the same file; choose another --out")
        seen[r] = o
        claim_output(o, inputs=inputs, overwrite=overwrite, what=what)
    return outs


def mark_folder(folder: Path) -> None:
    """Put :data:`MARK` in ``folder``: gapperc wrote it, so ``--overwrite`` may replace it."""
    (Path(folder) / MARK).write_text("written by gapperc; `--overwrite` may replace this folder\n")


@contextmanager
def atomic_output(target: str | os.PathLike, *, folder: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target`` to write (a file, or with ``folder`` an existing empty
    folder that gets :data:`MARK`); on success it replaces ``target``, on any error it is removed.
    The caller has already :func:`claim_output` ``target``."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(target)
    tmp = temporary_sibling(target)
    try:
        if folder:
            tmp.mkdir()
            mark_folder(tmp)
        yield tmp
        if folder and target.is_dir():
            old = temporary_sibling(target)
            os.replace(target, old)
            os.replace(tmp, target)
            _remove(old)
        else:
            os.replace(tmp, target)
        _LIVE.discard(tmp)
    except OSError as err:  # a full or read-only disk: say which output could not be written
        _remove(tmp)
        raise OutputError(f"{target}: cannot write it ({err.strerror or err})") from err
    except BaseException:
        _remove(tmp)
        raise


def write_bytes(target: str | os.PathLike, data: bytes) -> Path:
    """``data`` to ``target`` through a temporary name."""
    with atomic_output(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def write_text(target: str | os.PathLike, text: str) -> Path:
    return write_bytes(target, text.encode())


def strict_json(obj):
    """``obj`` with every non-finite float (NaN, ±inf: not JSON) replaced by None, numpy scalars and
    arrays as plain numbers and lists."""
    import math

    import numpy as np

    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(target: str | os.PathLike, obj, *, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """``obj`` as strict JSON (NaN written as null) through a temporary name."""
    import json

    return write_text(target, json.dumps(strict_json(obj), indent=indent, sort_keys=sort_keys, allow_nan=False))
