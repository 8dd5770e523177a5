"""What every benchmark shares: machine facts (CPU model, usable cores), one-thread numerics,
--json output and a git revision's tree to measure beside this one."""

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


def export_revision(rev: str, into: str | os.PathLike) -> Path:
    """The tree of git revision ``rev`` of this repository (``git archive``), unpacked into the
    new directory ``into``; SystemExit naming ``rev`` if it is not a revision here."""
    import subprocess

    repo, tree = Path(__file__).resolve().parent.parent, Path(into)
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev], capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"--against {rev}: not a revision of this repository: {archive.stderr.decode().strip()}")
    tree.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
    return tree


def verdict(lo: float, hi: float, tolerance: float) -> str:
    """Where the interval ``[lo, hi]`` of a ratio (new over old, lower is better) lies against
    ``1 + tolerance``: ``yes`` (all of it within), ``NO`` (all of it beyond) or ``unresolved``."""
    return "yes" if hi <= 1 + tolerance else "NO" if lo > 1 + tolerance else "unresolved"


def write_json(dest: str, data: object, default=float) -> None:
    """``--json DEST``: the figures as JSON on stdout (``-``) or into the file DEST."""
    import json
    import sys

    text = json.dumps(data, indent=2, default=default)
    if dest == "-":
        sys.stdout.write(text + "\n")
    else:
        Path(dest).write_text(text + "\n")


def check_dma_latency(us: int) -> None:
    """``--cpu-dma-latency US``: ``ConfigError`` naming the option unless -1 <= US <= the
    range of the nodes' ``cpu_dma_latency_us`` setting."""
    from heli_2dof.contract.realtime import DMA_LATENCY_MAX_US
    from heli_common.validate import as_int

    as_int("--cpu-dma-latency", us, low=-1, high=DMA_LATENCY_MAX_US)


def hold_dma_latency(us: int) -> None:
    """Hold ``/dev/cpu_dma_latency`` at ``us`` (>= 0) while this benchmark runs; a refusal is
    one warning, and the figures are then measured with the system's setting."""
    import sys

    if us < 0:
        return
    from heli_2dof.ros.rt import hold_dma_latency as hold

    try:
        hold(us)
    except OSError as exc:
        print(f"warning: /dev/cpu_dma_latency {us}: {exc.strerror}; measuring with the system's setting",
              file=sys.stderr)


def hog():
    """A busy loop at normal priority on CPU 0 (``--hog``), as a ``subprocess.Popen``."""
    import subprocess
    import sys

    code = "import os\nos.sched_setaffinity(0, {0})\nwhile True:\n    pass\n"
    return subprocess.Popen([sys.executable, "-c", code])
