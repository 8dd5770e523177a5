"""A Ctrl-C that is never lost.

Python turns SIGINT into a ``KeyboardInterrupt`` raised wherever the main thread happens to
be.  Where that is inside a callback that C code calls (a ctypes callback of llvmlite while
numba loads its cached kernels, a finaliser, a weakref callback), the interpreter prints
"Exception ignored ..." and goes on: the interrupt is gone, and the command runs on.

:func:`install` replaces Python's handler with one that also remembers the interrupt.  A
long-running loop calls :func:`check` at its safe points (the campaign, once per finished
chunk), which raises the interrupt again if nothing has taken it, and whoever handles a
``KeyboardInterrupt`` calls :func:`taken`.
"""

from __future__ import annotations

import contextlib
import signal
import threading

_pending = [False]

#: The signals that stop a command or a node cleanly, as Ctrl-C does: SIGINT, SIGTERM (a
#: supervisor, ``kill``) and SIGHUP (the terminal closed, an SSH session dropped).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _on_stop_signal(signum, frame) -> None:
    interrupt()


def install() -> None:
    """Remember every SIGINT (in the main thread, while Python's own handler is in place)."""
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_stop_signal)


def install_stop_signals() -> None:
    """Every stop signal (:data:`STOP_SIGNALS`) raises ``KeyboardInterrupt`` in the main thread,
    as Ctrl-C does, and is remembered as :func:`install` remembers a SIGINT."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, _on_stop_signal)


def pending() -> bool:
    """A SIGINT came that no handler has taken yet."""
    return _pending[0]


def check() -> None:
    """Raise ``KeyboardInterrupt`` again if a SIGINT came and was lost on the way."""
    if _pending[0]:
        raise KeyboardInterrupt


def interrupt() -> None:
    """Raise ``KeyboardInterrupt`` for a stop signal that was held rather than raised where it
    came, remembered as :func:`install` remembers one, so that :func:`check` raises it again
    if it is lost on the way."""
    _pending[0] = True
    raise KeyboardInterrupt


def taken() -> None:
    """The interrupt has been handled: :func:`check` no longer raises it."""
    _pending[0] = False


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C that was handled where it came: its message says what was kept (the ``heli``
    command prints it after "interrupted")."""


@contextlib.contextmanager
def deferred():
    """Within the block a SIGINT only marks itself :func:`pending` (no ``KeyboardInterrupt``
    half-way through what the block does); the block polls :func:`pending` at its safe points
    and stops there.  Outside the main thread it does nothing (Python runs signal handlers
    there only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _mark(signum, frame) -> None:
        _pending[0] = True

    previous = signal.signal(signal.SIGINT, _mark)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
