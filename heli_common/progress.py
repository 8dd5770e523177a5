"""A minimal progress line on stderr for long runs (no dependency)."""

from __future__ import annotations

import sys
import time


class Progress:
    """Prints ``label: 42% (t=8.4/20.0 s, 3.1 s wall)`` on stderr, at most every 0.5 s.

    Silent for runs that finish within ``quiet_s`` of wall time; on a terminal the line is
    redrawn in place, elsewhere (CI logs) each update is one line.
    """

    def __init__(self, label: str, total: float, *, quiet_s: float = 2.0, stream=None):
        self.label, self.total, self.quiet_s = label, total, quiet_s
        self.stream = stream or sys.stderr
        self.t0 = time.monotonic()
        self.last = 0.0
        self.shown = False
        self.tty = getattr(self.stream, "isatty", lambda: False)()

    def __call__(self, done: float) -> None:
        now = time.monotonic()
        wall = now - self.t0
        if wall < self.quiet_s or now - self.last < (0.5 if self.tty else 5.0):
            return
        self.last = now
        self.shown = True
        pct = 100.0 * min(1.0, done / self.total) if self.total > 0 else 100.0
        text = f"{self.label}: {pct:3.0f}% (t={done:.1f}/{self.total:.1f} s, {wall:.1f} s wall)"
        self.stream.write(("\r" + text) if self.tty else text + "\n")
        self.stream.flush()

    def close(self, outcome: str = "done") -> None:
        """End the line: ``label: <outcome> in 3.1 s wall`` (e.g. "done", "interrupted")."""
        if self.shown:
            wall = time.monotonic() - self.t0
            text = f"{self.label}: {outcome} in {wall:.1f} s wall"
            self.stream.write(("\r" + text + "\n") if self.tty else text + "\n")
            self.stream.flush()
