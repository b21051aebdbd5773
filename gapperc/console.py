"""What every command prints: lines for the user, progress bars, and the command line as typed.
Light to import: the entry point sets :data:`ARGV` before any stage is loaded."""
from __future__ import annotations

import shlex
import sys

ARGV: list[str] = []
"""The arguments the command line was given (set by :func:`gapperc.cli.main`)."""


def say(text: str, err: bool = False) -> None:
    """One line for the user: results on stdout, summaries and warnings on stderr."""
    print(text, file=sys.stderr if err else sys.stdout, flush=True)


def bar(**kw):
    """A tqdm progress bar on stderr, hidden when stderr is not a terminal."""
    from tqdm import tqdm

    return tqdm(disable=None, dynamic_ncols=True, **kw)


def command_line() -> str:
    """The command line as typed, for a model card."""
    return shlex.join(["gapperc", *ARGV])
