"""Helpers shared by the test modules: the repository's paths, the `heli` command, polling for
a condition, the processes a test started (by PID, from /proc), and a node process's
environment on the session's private domain (conftest.py)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: A reference to the project's history ("issue 12", "Issue #3"): in no source or generated
#: summary (test_sources).
ISSUE_REF = re.compile(r"\bissues? #?\d+", re.IGNORECASE)


PAPER = str(ROOT / "config" / "paper.yaml")


def heli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def lockstep_and_sim(tmp_path, common: list[str], timeout=600):
    """``heli run --lockstep`` and ``heli sim --mode sampled`` of the same arguments, each
    checked to exit 0: ``(graph run, sim run, graph's result, sim's result)`` (load_run)."""
    from heli_2dof.analysis.metrics import load_run

    r = heli("run", *common, "--lockstep", "--bag", str(tmp_path / "graph"), timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    s = heli("sim", *common, "--mode", "sampled", "--bag", str(tmp_path / "sim"), timeout=timeout)
    assert s.returncode == 0, s.stdout + s.stderr
    return load_run(tmp_path / "graph"), load_run(tmp_path / "sim"), r, s


def poll(pred: Callable[[], Any], timeout: float, what: str | Callable[[], str], *,
         alive: Callable[[], None] | None = None, interval: float = 0.02):
    """``pred()`` once it is truthy; AssertionError after ``timeout`` s (``what`` says what)."""
    deadline = time.monotonic() + timeout
    while True:
        value = pred()
        if value:
            return value
        if alive is not None:
            alive()
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what() if callable(what) else what}")
        time.sleep(interval)


def proc_ident(pid: int) -> tuple[str, str] | None:
    """(state, start time) of a live process from /proc/<pid>/stat; None if there is none."""
    try:
        rest = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return rest[0], rest[19]  # fields 3 (state) and 22 (starttime)


def child_pids(pid: int) -> dict[int, str]:
    """{pid: start time} of the children of ``pid`` (``ps --ppid``)."""
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True, timeout=10).stdout
    kids = {}
    for tok in out.split():
        ident = proc_ident(int(tok))
        if ident is not None:
            kids[int(tok)] = ident[1]
    return kids


def proc_alive(pid: int, start: str) -> bool:
    ident = proc_ident(pid)
    return ident is not None and ident[1] == start and ident[0] != "Z"


def proc_cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def recorder_command() -> list[str]:
    exe = shutil.which("recorder", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "heli_2dof.ros.nodes.recorder"]


def ros_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = os.environ["ROS_DOMAIN_ID"]  # the worker's private domain (conftest.py)
    return env


def stop_process(proc: subprocess.Popen, sig: int, timeout: float = 10.0) -> int:
    """Send ``sig`` to ``proc`` (by PID) and wait; kill it if it does not end."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
        raise

