"""Ending a process at once, once its work is done and saved."""

from __future__ import annotations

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
