"""Test session settings: loopback-only DDS and a private ROS domain per xdist worker.

docs/design.md section 8: every process that starts DDS runs with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, and each test session / pytest-xdist worker uses
its own ROS_DOMAIN_ID so parallel runs never see each other's nodes.
"""

from __future__ import annotations

import os

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")
# One domain per test process (each xdist worker), reserved with the same machine-wide lock
# that `heli run` uses, so parallel workers, sessions and graphs never share a domain.
from heli_common.domains import reserve_domain  # noqa: E402

os.environ["ROS_DOMAIN_ID"] = str(reserve_domain())


def pytest_configure(config):
    """Compile the numerical kernels once, before the xdist workers start: they (and the node
    processes the graph tests start) then load them from numba's cache, the supervised loop's
    included.  The supervisor's own kernels compile in a second process meanwhile (two cores)."""
    if not hasattr(config, "workerinput"):
        from heli_2dof.sim.closed_loop import warm_up

        beside = subprocess.Popen([sys.executable, "-c", "from heli_2dof.sim.closed_loop import warm_up_supervisor; "
                                   "warm_up_supervisor()"])
        warm_up()
        if beside.wait() != 0:
            raise RuntimeError(f"compiling the supervisor's kernels failed (exit {beside.returncode})")
        warm_up(supervised=True)


# ------------------------------------------------------------------ fixtures shared by the modules
import contextlib  # noqa: E402
import importlib.util  # noqa: E402
import itertools  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from test.helpers import ROOT, child_pids, poll, proc_alive, ros_env, stop_process  # noqa: E402

@pytest.fixture
def probe():
    from test.graphs import KNOWN_NODES, Probe

    p = Probe(f"heli_test_probe_{os.getpid()}")
    me = p.node.get_name()
    try:
        yield p
    finally:
        p.close()
        odd = {n: k for n, k in p.names_seen.items() if n != me and (n not in KNOWN_NODES or k > 1)}
        if odd:  # shown with the captured output of a failing test
            print(f"note: ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} also had these nodes (name: most at once): "
                  f"{odd}; a killed node stays in the graph until its lease expires, anything else is not ours",
                  file=sys.stderr)


@pytest.fixture
def nodes(tmp_path: Path):
    """Start node processes; teardown ends every one of them by PID and waits, test failed or not."""
    from heli_2dof.ros.launcher import graph_env
    from test.graphs import Nodes

    env = graph_env(domain_id=int(os.environ["ROS_DOMAIN_ID"]))  # loopback + this worker's domain
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    n = Nodes(tmp_path, env)
    try:
        yield n
    finally:
        try:
            n.graph.stop()  # SIGINT, then SIGTERM, then SIGKILL, each by PID, with waits
        finally:
            for c in n.graph.children:
                if c.proc.poll() is None:
                    c.proc.kill()
                c.proc.wait(timeout=10)


@contextlib.contextmanager
def _processes(tmp_path: Path, stop_signal: int, wait_s: float, reap_children: bool):
    """``start(args, name, env)`` starts a process (its output in ``tmp_path/<name>.log``); at
    the end each is sent ``stop_signal`` by PID, waited for ``wait_s`` and killed if it has
    not ended, and (``reap_children``) any process it left behind is killed by PID."""
    started: list[subprocess.Popen] = []

    def start(args: list[str], name: str, env: dict[str, str]) -> tuple[subprocess.Popen, Path]:
        log = tmp_path / f"{name}.log"
        with open(log, "wb") as fh:  # a file, not a pipe: a full pipe would block the process
            proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
        started.append(proc)
        return proc, log

    try:
        yield start
    finally:
        for proc in started:
            kids = child_pids(proc.pid) if reap_children and proc.poll() is None else {}
            try:
                stop_process(proc, stop_signal, wait_s)
            except subprocess.TimeoutExpired:
                pass  # killed
            for pid, st in kids.items():  # anything it left behind
                if proc_alive(pid, st):
                    os.kill(pid, signal.SIGKILL)
                    poll(lambda: not proc_alive(pid, st), 10.0, f"pid {pid} to end")


@pytest.fixture
def heli_run(tmp_path: Path):
    """``start(*args)``: `heli run ARGS` (its own PID); teardown SIGTERMs it (heli run stops
    its graph on SIGTERM too) and ends any process it left, by PID."""
    with _processes(tmp_path, signal.SIGTERM, 30.0, reap_children=True) as start:
        count = itertools.count()
        yield lambda *args: start([sys.executable, "-m", "heli_2dof.cli.main", "run", *args],
                                  f"heli_run{next(count)}", dict(os.environ))


@pytest.fixture
def procs(tmp_path: Path):
    """``start(args, name)``: a process on the worker's domain (loopback only); teardown
    SIGINTs each by PID and waits (killed if it does not end)."""
    with _processes(tmp_path, signal.SIGINT, 10.0, reap_children=False) as start:
        yield lambda args, name: start(args, name, ros_env())


@pytest.fixture
def ros_node():
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("test_recorder_publisher", context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.fixture
def launch_log_dir(tmp_path):
    """The launch's own log directory (launch.logging.launch_config.log_dir under ros2 launch)."""
    d = tmp_path / "ros_log" / "launch-1"
    d.mkdir(parents=True)
    return d


@pytest.fixture
def launch_description(monkeypatch, launch_log_dir):
    from test.launch_fake import (LAUNCH_FILE, EmitEvent, LaunchArg, LaunchNode, OnProcessExit, Opaque,
                                  RegisterEventHandler, Share, Shutdown)

    mods = {
        "launch": types.SimpleNamespace(LaunchDescription=list),
        "launch.actions": types.SimpleNamespace(DeclareLaunchArgument=LaunchArg, OpaqueFunction=Opaque, EmitEvent=EmitEvent,
                                                RegisterEventHandler=RegisterEventHandler),
        "launch.logging": types.SimpleNamespace(launch_config=types.SimpleNamespace(log_dir=str(launch_log_dir))),
        "launch.event_handlers": types.SimpleNamespace(OnProcessExit=OnProcessExit),
        "launch.events": types.SimpleNamespace(Shutdown=Shutdown),
        "launch_ros": types.SimpleNamespace(),
        "launch_ros.actions": types.SimpleNamespace(Node=LaunchNode),
        "launch_ros.substitutions": types.SimpleNamespace(FindPackageShare=Share),
    }
    for name, mod in mods.items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("heli_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()

