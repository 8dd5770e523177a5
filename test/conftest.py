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

#: Test files whose tests run whole experiments (module fixtures that simulate the paper's
#: runs, campaigns, graphs): `make test` hands whole files to its two workers in collection
#: order (--dist loadfile --no-loadscope-reorder), so these start first and the short files
#: fill in around them, instead of a long file starting last on one worker.  `make test`
#: prints the slowest tests (--durations) to keep this list honest.
LONGEST_FIRST = ("test_reproduction.py", "test_sweep.py", "test_sampled_vs_continuous.py", "test_graph.py",
                 "test_regression_replay.py", "test_cli.py", "test_replay.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order otherwise kept


def pytest_configure(config):
    """Compile the numerical kernels once, in the main process, before the xdist workers start:
    they (and the node processes the graph tests start) then load them from numba's cache."""
    if not hasattr(config, "workerinput"):
        from heli_2dof.sim.closed_loop import warm_up

        warm_up()


# ------------------------------------------------------------------ fixtures shared by the modules
import importlib.util  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from test.helpers import ROOT, child_pids, poll, proc_alive  # noqa: E402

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


@pytest.fixture
def heli_run(tmp_path: Path):
    """Start `heli run` (its own PID); teardown ends it and any process it left, by PID."""
    started: list[tuple[subprocess.Popen, Path]] = []

    def start(*args: str) -> tuple[subprocess.Popen, Path]:
        log = tmp_path / f"heli_run{len(started)}.log"
        with open(log, "wb") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "heli_2dof.cli.main", "run", *args], cwd=ROOT, env=dict(os.environ),
                                    stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        started.append((proc, log))
        return proc, log

    try:
        yield start
    finally:
        for proc, _ in started:
            kids = child_pids(proc.pid) if proc.poll() is None else {}
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)  # heli run stops its graph on SIGTERM too
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)
            for pid, st in kids.items():  # anything it left behind
                if proc_alive(pid, st):
                    os.kill(pid, signal.SIGKILL)
                    poll(lambda: not proc_alive(pid, st), 10.0, f"pid {pid} to end")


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

