"""The ``gapperc`` command: argument parsing only. Each subcommand is one function of
:mod:`gapperc.commands`, its options read from the dataclass it takes (:mod:`gapperc.options`)."""
from __future__ import annotations

import functools
import sys

import typer

from gapperc.options import command

app = typer.Typer(help="gapperc: occupancy-map perception and datasets for robots that pass narrow gaps.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False, rich_markup_mode=None)
train_app = typer.Typer(help="Training: the regressor and supervised selector offline, the policies online (PPO).",
                        no_args_is_help=True)
models_app = typer.Typer(help="The committed models: `gapperc models` lists them, `gapperc models show NAME` "
                              "prints one's card.", invoke_without_command=True)
app.add_typer(train_app, name="train")
app.add_typer(models_app, name="models")


def _is_output(name: str) -> bool:
    return name == "out" or name.endswith("_out")


def guarded(fn):
    """Run a command in its own :func:`~gapperc.files.input_scope`, with every path argument that is
    not an output (``--out``, ``--*-out``) noted as an input that nothing may overwrite; turn a
    user-caused :class:`GapperError`, or a file system's refusal (read-only, full, a file where a
    folder is expected), into one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from gapperc.errors import GapperError
        from gapperc.files import input_scope, note_input

        try:
            with input_scope():
                for name, value in kwargs.items():
                    if _is_output(name):
                        continue
                    for v in value if isinstance(value, (list, tuple)) else [value]:
                        note_input(*(v.split(",") if isinstance(v, str) else [v]))
                return fn(*args, **kwargs)
        except GapperError as err:
            typer.echo(f"gapperc: error: {err}", err=True)
            raise typer.Exit(2) from None
        except OSError as err:
            where = f"{err.filename}: " if err.filename else ""
            typer.echo(f"gapperc: error: {where}{err.strerror or err}", err=True)
            raise typer.Exit(2) from None

    return wrapper


COMMANDS = {
    app: ["world:make_world", "perception:render_grid", "sensors:raycast_world", "perception:fuse", "bags:record",
          "bags:bag_to_grid", "dataset:build_dataset", "dataset:fit_noise", "evaluate:noise_report",
          "evaluate:twin", "evaluate:evaluate_policy", "evaluate:evaluate", "evaluate:demo"],
    train_app: ["learn:train_aux", "learn:train_selector", "learn:train_gap_policy"],
    models_app: ["models:models_show"],
}
"""Each group's commands, as ``module:function`` of :mod:`gapperc.commands`; a command's name is
its function's, dashed (``train_aux`` under ``train`` is ``aux``, ``models_show`` is ``show``)."""

for group, functions in COMMANDS.items():
    for target in functions:
        module, function = target.split(":")
        name = function.removeprefix("train_").removeprefix("models_").replace("_", "-")
        group.command(name)(command(f"gapperc.commands.{module}:{function}", guarded))


@models_app.callback()
def models(ctx: typer.Context) -> None:
    """List the registry: every committed model, its role, grid source and figures; * marks the
    recommended one of each role for each grid source."""
    if ctx.invoked_subcommand is None:
        from gapperc.learn.registry import listing

        for line in listing():
            typer.echo(line)


def _usage_errors() -> tuple[type, ...]:
    """Click's usage-error base: typer's own fork of click (typer >= 0.26) or click itself."""
    errors = [e for e in (getattr(typer, "TyperException", None),) if e is not None]
    try:
        import click

        errors.append(click.exceptions.ClickException)
    except ImportError:
        pass
    return tuple(errors)


def main(argv: list[str] | None = None) -> int:
    """The entry point (``argv`` defaults to the command line): usage errors as one line and exit
    status 2; SIGTERM and Ctrl-C end the run through the same clean-up as an error (temporaries
    removed, workers stopped)."""
    from gapperc.console import ARGV
    from gapperc.signals import ending_promptly

    ARGV[:] = sys.argv[1:] if argv is None else [str(a) for a in argv]
    with ending_promptly():
        try:
            code = app(args=argv, standalone_mode=False, prog_name="gapperc")
        except _usage_errors() as err:
            if type(err).__name__ == "NoArgsIsHelpError":  # bare `gapperc`: its help was printed
                return 2
            typer.echo(f"gapperc: error: {err.format_message()}", err=True)
            return getattr(err, "exit_code", 2) or 2
        except (KeyboardInterrupt, typer.Abort):
            code = 130
    if code == 130:  # typer turns Ctrl-C into exit status 130
        typer.echo("gapperc: interrupted", err=True)
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
