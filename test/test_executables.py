"""The node executables' own command line: ``--help``, and a signal while a node is starting.

Each executable of :data:`heli_2dof.registry.EXECUTABLES` is started as its console script
(what ``ros2 run`` starts), through :mod:`heli_2dof.ros.entry`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import pytest

from heli_2dof.registry import EXECUTABLES
from heli_2dof.contract.params import SCHEMAS

NODES = sorted(set(EXECUTABLES) - {"heli_container"})


def script(exe: str) -> list[str]:
    return [sys.executable, "-c", f"from heli_2dof.ros.entry import {exe}; {exe}()"]


@pytest.mark.parametrize("exe", NODES)
def test_help_prints_the_nodes_parameters_and_starts_nothing(exe):
    r = subprocess.run([*script(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: ros2 run heli_2dof {exe} [--ros-args")
    for p in SCHEMAS[exe].flat():
        assert f"\n  {p.name}" in r.stdout, p.name
    assert "rclpy" not in r.stderr and r.stderr == ""


def test_help_after_ros_args_is_left_to_rcl():
    from heli_2dof.ros.entry import own_args

    assert own_args(["-h", "--ros-args", "-p", "x:=1"]) == ["-h"]
    assert own_args(["--ros-args", "--help"]) == []


def test_a_signal_while_the_node_imports_ends_it_with_one_line():
    """SIGINT during the imports (here: once rclpy's import has finished, while the rest of
    the node's modules still load): exit 130 and one line, no KeyboardInterrupt traceback."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-X", "importtime", *script("plant_sim")[1:]], stderr=subprocess.PIPE,
                         stdout=subprocess.DEVNULL, text=True, env=env)
    lines: list[str] = []
    imported = threading.Event()

    def read():
        for line in p.stderr:
            lines.append(line.rstrip("\n"))
            if line.rsplit("|", 1)[-1].strip() == "rclpy":  # the package rclpy is imported; the node is not
                imported.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert imported.wait(timeout=300), "rclpy was never imported: " + "\n".join(lines[-5:])
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=300)
        reader.join(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    errors = [s for s in lines if not s.startswith("import time:")]
    assert code == 130, (code, errors)
    assert errors == ["plant_sim: SIGINT while starting; the node was not started"], errors


@pytest.mark.parametrize("code", [0, 3])
def test_a_bounded_exit_ends_a_process_stuck_in_c_code_holding_the_gil(code):
    """The bound a node process arms once its nodes have closed (heli_common.exiting.exit_after):
    a call into C that keeps the GIL and never returns (ctypes.PyDLL keeps it) stops every Python
    thread, yet the process ends with the status it was given, after printing where it was."""
    stuck = ("import ctypes, sys; from heli_common.exiting import exit_after; "
             f"print('armed', exit_after({code}, 0.5), flush=True); ctypes.PyDLL(None).pause()")
    r = subprocess.run([sys.executable, "-c", stuck], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "armed True"
    assert r.returncode == code, r.stderr
    assert "Timeout" in r.stderr and "<module>" in r.stderr, r.stderr  # the stack of the stuck thread
