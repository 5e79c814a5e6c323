"""The one typer app. Each concern registers its commands from its own module."""

from __future__ import annotations

import importlib
import os
import sys
import warnings
from collections.abc import Callable

import typer

app = typer.Typer(
    name="snare-feat",
    help="Extract CLIP features for SNARE once, then train and evaluate MAGiC from the feature store.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click help: "[default: ViT-B-32]" is not taken for markup, metavars are click's
)

# Options that take several values after one flag (`--annotations a.json b.json`), as well as repeated.
MULTI_VALUE_OPTIONS = frozenset({"--annotations"})

# Modules that add commands to `app` when imported (heavy imports stay inside the commands).
COMMAND_MODULES = ("cli.store_cmds", "cli.train_cmds", "cli.study_cmds", "cli.render_cmds", "cli.demo_cmds",
                   "cli.ask_cmds")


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


_INTERRUPT_HINT: list[str | Callable[[], str]] = ["nothing was written"]


def on_interrupt(hint: str | Callable[[], str]) -> None:
    """What a command keeps when Ctrl-C stops it, and how to resume: printed with exit code 130. A callable is
    asked at the interrupt (what is kept depends on how far the command got)."""
    _INTERRUPT_HINT[0] = hint


def main() -> None:
    """Console-script entry point. Every failure exits non-zero with one line and no traceback: our own
    errors and OS errors (disk full, read-only store) 1, usage errors 2, Ctrl-C 130 with what was kept."""
    from snare_features import interrupts, runtime

    runtime.quiet_openmp()  # before any command imports torch: its OpenMP threads then sleep while they wait
    # Ctrl-C stops zarr's event loop mid-read; the abandoned coroutines' warnings say nothing to a user.
    warnings.filterwarnings("ignore", message=r"coroutine .* was never awaited", category=RuntimeWarning)
    warnings.showwarning = _one_line_warning
    interrupts.install()
    try:
        code = get_app()(args=expand_multi_values(sys.argv[1:]), prog_name="snare-feat", standalone_mode=False)
    except typer.Exit as done:
        code = done.exit_code
    except (typer.Abort, KeyboardInterrupt):
        code = 130
    except BaseException as err:
        if not interrupts.received():
            _fail(err)
        code = 130  # a library turned the interrupt into another error (an extension's ImportError)
    if code == 130:  # typer turns KeyboardInterrupt into exit code 130
        hint = _INTERRUPT_HINT[0]
        typer.echo(f"interrupted: {hint() if callable(hint) else hint}", err=True)
        sys.stdout.flush()
        sys.stderr.flush()
        # Skip interpreter shutdown: the threads Ctrl-C cut short (zarr's loop, decoding) would print their
        # own tracebacks after this line. What is on disk is consistent at any instant (markers, atomic files).
        os._exit(130)
    raise SystemExit(code if isinstance(code, int) else 0)


def _fail(err: BaseException) -> None:
    """Exit for an error that is not an interrupt: one line (1 ours or the OS's, 2 usage), else re-raise."""
    from snare_features.errors import SnareFeatError

    if isinstance(err, SnareFeatError):
        typer.echo(f"error: {err}", err=True)
        raise SystemExit(1) from None
    if isinstance(err, typer.TyperException):  # usage errors: typer's (vendored) click exceptions
        show = getattr(err, "show", None)
        if show is not None:
            show()
        else:
            typer.echo(f"error: {err}", err=True)
        raise SystemExit(getattr(err, "exit_code", 2)) from None
    if isinstance(err, OSError):
        typer.echo(f"error: {describe_os_error(err)}", err=True)
        raise SystemExit(1) from None
    raise err


def _one_line_warning(message: Warning | str, category: type[Warning], *_: object, **__: object) -> None:
    """Warnings on the command line as one `warning:` line each (not Python's two-line format)."""
    typer.echo(f"warning: {message}", err=True)


def describe_os_error(err: OSError) -> str:
    """One line for an OS error: the file, what went wrong, and what it means here."""
    import errno

    where = f"{err.filename}: " if err.filename else ""
    what = err.strerror or str(err)
    advice = {
        errno.ENOSPC: "the disk is full; finished work is kept: free space and run the same command again",
        errno.EROFS: "the file system is read-only; choose a writable --store / --out",
        errno.EACCES: "permission denied; choose a location you can write",
        errno.EDQUOT: "over the disk quota; finished work is kept: free space and run the same command again",
    }.get(err.errno, "")
    return f"{where}{what}" + (f" ({advice})" if advice else "")
