"""Ctrl-C that is never lost.

Python raises KeyboardInterrupt wherever the main thread happens to be when SIGINT lands, and a library can
turn it into something else or swallow it: a C extension interrupted while it imports reports
`ImportError: initialization failed`, a `__del__` or a fallback `except` drops it. Measured on `train`:
of ~190 Ctrl-Cs sent right after epoch 1 (when matplotlib is first imported, on a loaded machine), 2 became
that ImportError (a traceback, then a hang or an abort at interpreter exit); of 250 sent at random during
that import and plot alone, 1 was swallowed (training would have gone on for all its epochs).

So the console script remembers a SIGINT (`install`), long loops call `check()` at safe points (which
raises the interrupt again if a library swallowed it), and any error that ends a command after a SIGINT is
reported as the interrupt (`received`). Without `install` (a notebook, a dask worker) nothing changes.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

_received = False


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    global _received
    _received = True
    raise KeyboardInterrupt


def install() -> None:
    """Remember SIGINTs and raise KeyboardInterrupt as Python does. A SIGINT that is ignored (the process was
    started by `nohup` or `cmd &` without job control) or handled by someone else stays so."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)


def received() -> bool:
    """Whether a SIGINT has come since `install`."""
    return _received


def check() -> None:
    """Raise KeyboardInterrupt if a SIGINT came and this code still runs: a library swallowed it. Call it
    from the main thread's loops, between units of work (a worker thread's call does nothing)."""
    if _received and threading.current_thread() is threading.main_thread():
        raise KeyboardInterrupt
