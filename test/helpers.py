"""Helpers shared by the test modules: the repository's paths, the `heli` command, polling for
a condition, the processes a test started (by PID, from /proc), and a node process's
environment on the session's private domain (conftest.py)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: A reference to the project's history ("issue 12", "Issue #3"): in no source or generated
#: summary (test_sources).
ISSUE_REF = re.compile(r"\bissues? #?\d+", re.IGNORECASE)


PAPER = str(ROOT / "config" / "paper.yaml")
REALTIME = ROOT / "config" / "realtime.yaml"
#: The fields of a trajectory that :func:`assert_same_trajectory` compares.
TRAJECTORY_FIELDS = ("t", "x", "y", "yd", "yd_dot", "yd_ddot", "u", "u_f", "c")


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


def private_topic() -> str:
    """A topic no other test or graph on this domain publishes (the domain may be shared)."""
    return f"/test_recorder_{os.getpid()}_{uuid.uuid4().hex[:8]}/joint_states"


def plant_status(bag: Path) -> dict[str, str]:
    """The values of the last ``heli/plant_sim`` status in ``bag``."""
    from heli_2dof.analysis.bagdata import last_statuses

    return last_statuses(bag, ["heli/plant_sim"]).get("heli/plant_sim", ({}, ""))[0]


def assert_same_trajectory(a, b, tol=0.0):
    """Two runs' trajectories agree field by field within ``tol`` (relative, at least absolute)."""
    assert a.status == b.status, (a.status, b.status, a.message)
    assert len(a.t) == len(b.t)
    for f in TRAJECTORY_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        scale = np.maximum(1.0, np.abs(x))
        err = np.max(np.abs(x - y) / scale) if x.size else 0.0
        assert err <= tol, f"{f}: relative difference {err:.3g}"


def duplicated_key_config(tmp_path, kind):
    """config/realtime.yaml with a key given twice; returns (file, key, first line, second line)."""
    lines = REALTIME.read_text().splitlines()
    section = "/**/plant_sim"
    first_section = lines.index(f"{section}:") + 1
    first_key = next(i for i, line in enumerate(lines) if line.strip().startswith("delta_g:")) + 1
    if kind == "section":  # a second plant_sim section: last-wins would replace the first whole
        lines += [f"{section}:", "  ros__parameters:", "    delta_g: 0.0"]
        where = (section, first_section, len(lines) - 2)
    else:  # delta_g twice in the same section: last-wins would run with 5.0
        lines.insert(first_key, "    delta_g: 5.0")
        where = (f"{section}.ros__parameters.delta_g", first_key, first_key + 1)
    path = tmp_path / f"dup_{kind}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return (path, *where)


@contextlib.contextmanager
def loopback_server(reply: bytes | None, lifetime_s: float = 60.0):
    """A TCP server on 127.0.0.1 (an ephemeral port) that answers each connection with
    ``reply`` once something arrives (None: never answers) and holds it open until the peer
    closes it; it stops when the block ends, or by itself after ``lifetime_s``."""
    import socket

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    srv.settimeout(0.2)
    stop = threading.Event()
    deadline = time.monotonic() + lifetime_s
    accepted: list[int] = []

    def serve() -> None:
        conns = []
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            accepted.append(1)
            conns.append(conn)
            conn.settimeout(5.0)
            try:
                conn.recv(65536)
                if reply is not None:
                    conn.sendall(reply)
            except OSError:
                pass
        for conn in conns:
            conn.close()
        srv.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1], accepted
    finally:
        stop.set()
        t.join(timeout=10)
