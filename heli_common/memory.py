"""How much memory a command may still allocate, for refusing up front what cannot fit.

:func:`available` is the smallest of the limits that apply to this process: the kernel's
estimate of the memory available without swapping (``MemAvailable`` of /proc/meminfo), the
address space left under ``RLIMIT_AS`` (``ulimit -v``) and what is left under the cgroup's
``memory.max``.  Each comes with the words that name it in a message.
"""

from __future__ import annotations

import resource
from pathlib import Path


def _proc_bytes(path: str, key: str) -> int | None:
    """The ``key: N kB`` line of a /proc file in bytes (None if absent or unreadable)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _address_space_left() -> int | None:
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    return max(0, soft - (_proc_bytes("/proc/self/status", "VmSize") or 0))


def _cgroup_left() -> int | None:
    try:
        cgroup = Path("/proc/self/cgroup").read_text().strip().splitlines()
        rel = next(line.split(":", 2)[2] for line in cgroup if line.startswith("0::"))
        base = Path("/sys/fs/cgroup") / rel.lstrip("/")
        limit = (base / "memory.max").read_text().strip()
        if limit == "max":
            return None
        return max(0, int(limit) - int((base / "memory.current").read_text()))
    except (OSError, ValueError, StopIteration, IndexError):
        return None


def available(*, this_process: bool = True) -> tuple[int | None, str]:
    """``(bytes, what)``: the memory this process may still allocate and the limit that sets
    it, e.g. ``(3.2e9, "MemAvailable in /proc/meminfo")``; ``(None, "")`` when no limit is
    known.  ``this_process=False``: what new processes may share (``RLIMIT_AS`` bounds each
    process on its own, so it is left out)."""
    limits = [(n, what) for n, what in (
        (_proc_bytes("/proc/meminfo", "MemAvailable"), "MemAvailable in /proc/meminfo"),
        (_address_space_left() if this_process else None, "the address space left under RLIMIT_AS (ulimit -v)"),
        (_cgroup_left(), "the cgroup's memory.max")) if n is not None]
    return min(limits) if limits else (None, "")


def gib(n: float) -> str:
    """``n`` bytes in GiB, e.g. ``"3.2 GiB"``."""
    return f"{n / 2**30:.1f} GiB"
