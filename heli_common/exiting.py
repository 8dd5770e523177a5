"""Ending a process at once, once its work is done and saved."""

from __future__ import annotations

import ctypes
import faulthandler
import os
import sys
from typing import NoReturn


def exit_flushed(code: int) -> NoReturn:
    """Flush stdout and stderr, then end the process with ``os._exit(code)``: no interpreter
    finalisation.  For processes that have closed what they wrote (bags, summaries) and whose
    finalisation could take long or change the exit status (docs/design.md section 8)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - e.g. a closed pipe: the status is what matters
            pass
    os._exit(code)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class _Sigevent(ctypes.Structure):
    """Linux's ``struct sigevent`` (64 bytes) with its ``SIGEV_THREAD`` members."""

    _fields_ = [("sigev_value", ctypes.c_void_p), ("sigev_signo", ctypes.c_int), ("sigev_notify", ctypes.c_int),
                ("sigev_notify_function", ctypes.c_void_p), ("sigev_notify_attributes", ctypes.c_void_p),
                ("_pad", ctypes.c_byte * 32)]


_SIGEV_THREAD, _CLOCK_MONOTONIC = 2, 1


def exit_after(code: int, seconds: float) -> bool:
    """Arm a bound on the rest of the process's life: ``seconds`` from now it ends with status
    ``code`` (``_exit``), first printing the Python stack of every thread to stderr (what was
    stuck), unless it has ended by then.

    It needs no Python thread and no GIL: a POSIX timer (``timer_create`` with
    ``SIGEV_THREAD``) calls libc's ``_exit(code)`` from a thread of its own, and
    :func:`faulthandler.dump_traceback_later` prints the stack from its C thread.  That is the
    point: a call into a C library that holds the GIL and never returns (a DDS participant's
    teardown that waits on a discovery callback, which waits on it) stops every Python thread,
    and a Python watchdog with them.  Only for a process whose work is done and saved, so that
    ``code`` is its status.  False (nothing armed) where the C library has no such timer."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        ev = _Sigevent()
        ev.sigev_value = int(code)
        ev.sigev_notify = _SIGEV_THREAD
        ev.sigev_notify_function = ctypes.cast(libc._exit, ctypes.c_void_p).value
        timer = ctypes.c_void_p()
        if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(ev), ctypes.byref(timer)) != 0:
            return False
        # the stack first (its thread), the exit a little after
        faulthandler.dump_traceback_later(max(seconds - 0.5, 0.01), exit=False, file=sys.stderr)
        spec = _Itimerspec()
        spec.it_value.tv_sec = int(seconds)
        spec.it_value.tv_nsec = int(round((seconds - int(seconds)) * 1e9))
        if libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
            faulthandler.cancel_dump_traceback_later()
            return False
    except (AttributeError, OSError, ValueError):  # no timer_create, or no stderr file descriptor
        return False
    return True  # the kernel keeps the timer armed; nothing here needs its handle again
