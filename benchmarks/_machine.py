"""What every benchmark shares: machine facts (CPU model, usable cores), one-thread numerics and --json output."""

from __future__ import annotations

import os
from pathlib import Path


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def usable_cpus() -> int | None:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count()


#: BLAS/OpenMP thread variables pinned to 1 ("one core" figures).
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_numerics() -> None:
    """Pin BLAS/OpenMP to one thread unless the caller chose; call before numpy is imported."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")


def write_json(dest: str, data: object, default=float) -> None:
    """``--json DEST``: the figures as JSON on stdout (``-``) or into the file DEST."""
    import json
    import sys

    text = json.dumps(data, indent=2, default=default)
    if dest == "-":
        sys.stdout.write(text + "\n")
    else:
        Path(dest).write_text(text + "\n")
