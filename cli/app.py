"""The one typer app. Each concern registers its commands from its own module."""

from __future__ import annotations

import importlib
import sys

import click
import typer

app = typer.Typer(
    name="snare-feat",
    help="Extract CLIP features for SNARE once, then train and evaluate MAGiC from the feature store.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Options that take several values after one flag (`--annotations a.json b.json`), as well as repeated.
MULTI_VALUE_OPTIONS = frozenset({"--annotations"})

# Modules that add commands to `app` when imported (heavy imports stay inside the commands).
COMMAND_MODULES = ("cli.store_cmds", "cli.train_cmds", "cli.render_cmds", "cli.demo_cmds")


def get_app() -> typer.Typer:
    """The app with every command registered (for the console script and for tests)."""
    for name in COMMAND_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:  # a command module that exists but fails to import is a real error
                raise
    return app


def expand_multi_values(argv: list[str]) -> list[str]:
    """`--annotations a b` -> `--annotations a --annotations b` (click options take one value each)."""
    out: list[str] = []
    current = None
    for arg in argv:
        if arg.startswith("-"):
            current = arg if arg in MULTI_VALUE_OPTIONS else None
            out.append(arg)
        elif current and out[-1] != current:
            out.extend([current, arg])
        else:
            out.append(arg)
    return out


def main() -> None:
    """Console-script entry point: our own errors print as one line, without a traceback."""
    from snare_features.errors import SnareFeatError

    try:
        get_app()(args=expand_multi_values(sys.argv[1:]), standalone_mode=False)
    except SnareFeatError as err:
        typer.echo(f"error: {err}", err=True)
        raise SystemExit(1) from None
    except click.exceptions.Exit as done:
        raise SystemExit(done.exit_code) from None
    except click.ClickException as err:
        err.show()
        raise SystemExit(err.exit_code) from None
    except click.exceptions.Abort:
        typer.echo("aborted", err=True)
        raise SystemExit(130) from None
