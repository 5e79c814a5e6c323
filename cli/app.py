"""The one typer app. Each concern registers its commands from its own module."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="snare-feat",
    help="Extract CLIP features for SNARE once, then train and evaluate MAGiC from the feature store.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Modules that add commands to `app` when imported (heavy imports stay inside the commands).
COMMAND_MODULES = ("cli.store_cmds", "cli.train_cmds", "cli.render_cmds")


def get_app() -> typer.Typer:
    """The app with every command registered (for the console script and for tests)."""
    for name in COMMAND_MODULES:
        importlib.import_module(name)
    return app


def main() -> None:
    """Console-script entry point."""
    get_app()()


if __name__ == "__main__":
    main()
