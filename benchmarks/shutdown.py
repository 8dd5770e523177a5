"""How long a node process takes to exit after Ctrl-C, idle and beside busy processes.

Each node executable is started on its own (loopback-only discovery, a private domain), and
once it has logged that it is up it gets one SIGINT; printed is the median wall time from the
signal to the process's exit over ``--repeat`` starts, first with nothing else running, then
beside ``--load`` busy-looping processes (a loaded machine).  ``heli run`` waits
``STOP_TIMEOUT_S`` (heli_2dof/ros/launcher.py) for this before it sends SIGTERM.

    .venv/bin/python benchmarks/shutdown.py [--repeat 5] [--load 4] [--json -]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import cpu_model, usable_cpus, write_json

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from heli_2dof.ros.launcher import STOP_TIMEOUT_S, _command, graph_env  # noqa: E402

NODES = ("plant_sim", "adaptive_controller", "fault_injector", "reference")
BUSY = "while True:\n    pass\n"


def stop_time(exe: str, env: dict, workdir: Path) -> tuple[float, int]:
    """(seconds from SIGINT to exit, exit status) of one start of ``exe``."""
    log = workdir / f"{exe}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(_command(exe), env=env, stdout=out, stderr=out, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while b"INFO" not in log.read_bytes():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"{exe} did not come up: {log.read_text(errors='replace')[-400:]}")
            time.sleep(0.02)
        time.sleep(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=120)
        return time.monotonic() - t0, rc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--load", type=int, default=4, help="busy processes beside the second series (default 4)")
    ap.add_argument("--json", metavar="DEST")
    args = ap.parse_args()
    env = graph_env()
    print(f"# {cpu_model()}, {usable_cpus()} usable cores; load average {os.getloadavg()[0]:.2f}; "
          f"heli run's STOP_TIMEOUT_S = {STOP_TIMEOUT_S:g} s")
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="heli_shutdown_") as tmp:
        for label, n_busy in (("idle", 0), (f"{args.load} busy", args.load)):
            busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(n_busy)]
            try:
                for exe in NODES:
                    runs = [stop_time(exe, env, Path(tmp)) for _ in range(args.repeat)]
                    bad = [rc for _, rc in runs if rc != 0]
                    med = statistics.median(t for t, _ in runs)
                    results.setdefault(exe, {})[label] = med
                    print(f"{exe:20s} {label:8s} median {med * 1e3:8.1f} ms  max {max(t for t, _ in runs) * 1e3:8.1f} ms"
                          + (f"  NON-ZERO EXIT {bad}" if bad else ""))
            finally:
                for p in busy:
                    p.kill()
                    p.wait()
    print(f"# load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
