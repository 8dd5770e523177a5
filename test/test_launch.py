"""launch/heli.launch.py, started the way ``ros2 launch`` starts it.

The ``launch`` and ``launch_ros`` packages are not in the virtual environment, so minimal
stand-ins record what the launch description declares; the test then evaluates its
OpaqueFunction with the launch arguments, and starts every ``launch_ros.actions.Node`` the
way launch_ros does: ``<lib/heli_2dof/executable> <arguments> --ros-args --params-file FILE``,
all in one process group, on the worker's private domain.  The run must be recorded from
sample 0 (no start-up race), and a SIGINT to the group must end every process with 0.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from heli_2dof.contract import topics as tp
from heli_bag import BagReader
from test.helpers import poll
from test.launch_fake import EmitEvent, LaunchArg, LaunchNode, OnProcessExit, RegisterEventHandler, Shutdown, evaluate, evaluate_all

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`



























def test_launch_declares_mode_rate_and_composition(launch_description):
    args = {a.name: a for a in launch_description if isinstance(a, LaunchArg)}
    assert {"mode", "rate", "compose", "controller", "config", "bag", "duration", "rt_priority"} <= set(args)
    assert args["mode"].choices == ["lockstep", "realtime"] and args["compose"].choices == ["loop", "none", "all"]


@pytest.mark.parametrize("compose", ["loop", "none"])
def test_launch_plans_the_processes(launch_description, tmp_path, compose):
    nodes = evaluate(launch_description, bag=str(tmp_path / "b"), compose=compose)
    exes = [n.executable for n in nodes]
    assert exes[-1] == "heli_start" and nodes[-1].arguments[:2] == ["--controller", "adaptive_controller"]
    assert nodes[-1].arguments[-1] == "--wait-for-end"
    if compose == "loop":
        assert exes[:-1] == ["recorder", "heli_container"]
        assert nodes[1].arguments == ["--nodes", "plant_sim,reference,fault_injector,adaptive_controller"]
    else:
        assert sorted(exes[:-1]) == sorted(["recorder", "plant_sim", "reference", "fault_injector",
                                            "adaptive_controller"])


def test_launch_leaves_nothing_in_the_temporary_directory(launch_description, launch_log_dir, tmp_path,
                                                          monkeypatch):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", None)  # gettempdir() reads TMPDIR again
    assert tempfile.gettempdir() == str(tmp)
    for _ in range(2):  # every start
        nodes = evaluate(launch_description, bag=str(tmp_path / "b"))
    assert sorted(tmp.iterdir()) == []
    params = launch_log_dir / "heli_params.yaml"
    files = {p for n in nodes for p in n.parameters}
    assert files == {str(params)}, files  # every node reads the file in the launch's log directory
    assert "plant_sim" in params.read_text()


class _Exited:
    """launch's ProcessExited event, as the OnProcessExit handler reads it."""

    def __init__(self, action, returncode):
        self.action, self.returncode = action, returncode
        self.process_name = f"{action.executable}-1"


def _exit_handler(actions):
    handlers = [a.event_handler for a in actions if isinstance(a, RegisterEventHandler)]
    assert len(handlers) == 1 and isinstance(handlers[0], OnProcessExit) and handlers[0].target_action is None
    return handlers[0].on_exit


def test_launch_ends_with_the_run_and_fails_when_a_process_fails(launch_description, tmp_path):
    actions = evaluate_all(launch_description, bag=str(tmp_path / "b"))
    nodes = [a for a in actions if isinstance(a, LaunchNode)]
    by_exe = {n.executable: n for n in nodes}
    on_exit = _exit_handler(actions)
    # a node that exits with an error: the launch shuts down with a non-zero status (launch
    # turns an exception in a handler into a shutdown and exit status 1), naming the process
    for exe in ("recorder", "heli_container", "heli_start"):
        with pytest.raises(RuntimeError, match=f"{exe}-1 exited with status 2"):
            _exit_handler(evaluate_all(launch_description, bag=str(tmp_path / "b")))(_Exited(by_exe[exe], 2), None)
    with pytest.raises(RuntimeError, match="recorder-1 exited with status 2"):
        on_exit(_Exited(by_exe["recorder"], 2), None)
    assert on_exit(_Exited(by_exe["heli_container"], -2), None) is None  # the launch is already failing
    # heli_start waits for the end of the run (--wait-for-end); its clean exit ends the launch
    assert "--wait-for-end" in by_exe["heli_start"].arguments
    done = on_exit(_Exited(by_exe["heli_start"], 0), None)
    assert len(done) == 1 and isinstance(done[0], EmitEvent) and isinstance(done[0].event, Shutdown)
    assert on_exit(_Exited(by_exe["recorder"], 0), None) is None  # a node closing at the shutdown
    # exit_at_end:=false keeps the nodes up after the run
    kept = evaluate_all(launch_description, bag=str(tmp_path / "b"), exit_at_end="false")
    starter = [a for a in kept if isinstance(a, LaunchNode)][-1]
    assert "--wait-for-end" not in starter.arguments and _exit_handler(kept)(_Exited(starter, 0), None) is None
    with pytest.raises(ValueError, match="exit_at_end"):
        evaluate_all(launch_description, bag=str(tmp_path / "b"), exit_at_end="maybe")


def test_launch_namespace_applies_to_every_process(launch_description, tmp_path):
    args = {a.name: a for a in launch_description if isinstance(a, LaunchArg)}
    assert args["namespace"].default_value == ""
    nodes = evaluate(launch_description, bag=str(tmp_path / "b"), namespace="rig1")
    assert [n.namespace for n in nodes] == ["rig1"] * len(nodes)
    assert all("__ns:=/rig1" in n.cmd() for n in nodes)
    assert all(n.namespace is None for n in evaluate(launch_description, bag=str(tmp_path / "b")))


@pytest.mark.parametrize("compose", ["loop", "none", "all"])
def test_the_rig_driver_takes_plant_sims_place_and_name_in_any_composition(launch_description, tmp_path, compose):
    nodes = evaluate(launch_description, bag=str(tmp_path / "b"), plant="rig", compose=compose)
    hosted = [n for n in nodes if n.executable == "heli_container" and "rig_driver" in n.arguments[1].split(",")]
    alone = [n for n in nodes if n.executable == "rig_driver"]
    assert not any(n.executable == "plant_sim" or "plant_sim" in n.arguments[1:2] for n in nodes)
    if compose == "none":
        assert not hosted and len(alone) == 1 and "__node:=plant_sim" in alone[0].cmd()
    else:  # composed as plant_sim would be; only the driver is renamed
        assert not alone and len(hosted) == 1 and "rig_driver:__node:=plant_sim" in hosted[0].cmd()
        assert "__node:=plant_sim" not in hosted[0].cmd()


def _start(nodes, tmp_path):
    """The processes of ``nodes`` in one process group, as launch starts them."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    procs: list[tuple[LaunchNode, subprocess.Popen, Path]] = []
    first = None
    for i, n in enumerate(nodes):
        log = tmp_path / f"{i}_{n.executable}.log"
        with open(log, "wb") as fh:
            p = subprocess.Popen(n.cmd(), env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 process_group=0 if first is None else first)
        first = first or p.pid
        procs.append((n, p, log))
    return procs, first


def _stop(procs) -> None:
    for _, p, _ in procs:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def test_heli_start_names_the_node_that_died(launch_description, tmp_path):
    """The recorder refuses an existing bag (exit 2): heli_start fails naming it, not only
    'the node graph did not connect'."""
    bag = tmp_path / "taken"
    bag.mkdir()
    (bag / "other.txt").write_text("not a bag")
    nodes = evaluate(launch_description, bag=str(bag), mode="lockstep", rate="250", duration="2")
    nodes[-1].arguments += ["--timeout", "8"]  # the last --timeout counts; the recorder is gone by then
    procs, _first = _start(nodes, tmp_path)
    try:
        logs = lambda: "\n".join(f"--- {n.executable}\n{log.read_text(errors='replace')}" for n, _, log in procs)
        recorder, starter = procs[0][1], procs[-1][1]
        assert procs[0][0].executable == "recorder"
        assert recorder.wait(timeout=120) == 2, logs()
        assert starter.wait(timeout=120) == 1, logs()
        said = procs[-1][2].read_text(errors="replace")
        assert "heli_start: error:" in said and "recorder" in said.split("heli_start: error:", 1)[1], said
    finally:
        _stop(procs)


@pytest.mark.parametrize("namespace", ["", "rig1"])
def test_launched_graph_records_from_sample_0_and_stops_cleanly(launch_description, tmp_path, namespace):
    bag = tmp_path / "launched"
    nodes = evaluate(launch_description, bag=str(bag), mode="lockstep", rate="250", duration="2", namespace=namespace)
    procs, first = _start(nodes, tmp_path)
    try:
        logs = lambda: "\n".join(f"--- {n.executable}\n{log.read_text(errors='replace')}" for n, _, log in procs)
        starter = procs[-1][1]
        assert starter.wait(timeout=120) == 0, logs()
        container_log = procs[1][2]
        poll(lambda: "run completed" in container_log.read_text(errors="replace"), 120, lambda: logs())
        time.sleep(1.5)  # the plant's final status repeats each second; the recorder has it
        os.killpg(first, signal.SIGINT)  # Ctrl-C at the terminal of `ros2 launch`
        time.sleep(0.2)
        os.killpg(first, signal.SIGINT)  # and the one launch forwards
        codes = {n.executable: p.wait(timeout=60) for n, p, _ in procs[:-1]}
    finally:
        _stop(procs)
    assert codes == {"recorder": 0, "heli_container": 0}, logs()
    with BagReader(bag) as reader:
        stamps = [t for _topic, t, _msg in reader.messages(tp.JOINT_STATES)]
        runs = [st for _topic, _t, msg in reader.messages(tp.DIAGNOSTICS) for st in msg.status if st.name == "heli/run"]
    assert stamps == [k * 4_000_000 for k in range(500)], (len(stamps), stamps[:3])
    if namespace:  # the graph ran under /rig1, and its bag has the contract's topic names
        from heli_bag.info import bag_info

        assert bag_info(bag, verify=False)["custom_data"].get("namespace") == f"/{namespace}"
    assert {kv.key: kv.value for kv in runs[-1].values}["status"] == "completed"


@pytest.mark.parametrize(("given", "message"), [
    ({"rate": "abc"}, "rate:=abc: expected a number"),
    ({"duration": "nan"}, "duration:=nan: expected a number"),
    ({"rt_priority": "1.5"}, "rt_priority:=1.5: expected an integer >= 0"),
    ({"rt_priority": "-1"}, "rt_priority:=-1: expected an integer >= 0"),
])
def test_a_bad_number_argument_is_named(launch_description, tmp_path, given, message):
    """launch prints an exception of the description as one line: it names the argument."""
    with pytest.raises(ValueError) as err:
        evaluate_all(launch_description, bag=str(tmp_path / "b"), **given)
    assert str(err.value) == message
