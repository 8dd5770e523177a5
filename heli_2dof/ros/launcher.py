"""``heli run``: the node graph, each node its own OS process, as ``ros2 launch`` starts it.

1. The config is validated in-process first (the same checks as ``heli sim``), so bad input
   exits 2 before any process starts.
2. A merged params file is written; every node gets its section plus what the run decides
   (mode, rate, duration, ``use_sim_time``, the bag path).
3. The processes are started with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
   ``ROS_DOMAIN_ID`` (unless told otherwise), and a supervisor node waits until the whole
   graph is discovered, then calls ``/plant_sim/start``.
4. When the plant reports the end of the run (``heli/run`` on ``/diagnostics``), every
   process is stopped with SIGINT (then SIGTERM, then SIGKILL, each by PID, with a wait), the
   recorder closes the bag, and the bag's metrics are printed.

Exit status: 0 if the run completed and every node exited cleanly; 1 if a node failed or the
run did not complete; 2 for bad input.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from heli_2dof.registry import CONTROLLERS, EXECUTABLES
from heli_2dof.ros import topics as tp
from heli_2dof.sim.config import Config
from heli_common.errors import HeliRunError
from heli_common.progress import Progress
from heli_2dof.sim.runs import check_bag_target
from heli_2dof.sim.scenario import build_scenario

#: The controller node of each controller name (:data:`heli_2dof.registry.CONTROLLERS`).
CONTROLLER_NODE = {name: c.node for name, c in CONTROLLERS.items()}
GRAPH_TIMEOUT_S = 30.0
#: A started run fails when its sim time has not advanced for this long (wall s).
NO_PROGRESS_S = 30.0
LOCKSTEP_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 30.0


_DOMAIN_LOCKS: dict[int, object] = {}
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / "heli_2dof_domains"


def reserve_domain(low: int = 1, high: int = 101) -> int:
    """A ``ROS_DOMAIN_ID`` in [low, high] that no other heli_2dof process on this machine holds.

    Each reservation is an exclusive ``flock`` on a file per domain, held until this process
    exits, so concurrent ``heli run`` invocations and test sessions never share a domain.
    """
    import fcntl

    DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
    ids = list(range(low, high + 1))
    start = os.getpid() % len(ids)
    for d in ids[start:] + ids[:start]:
        if d in _DOMAIN_LOCKS:
            return d
        fh = open(DOMAIN_LOCK_DIR / f"{d}.lock", "w")  # noqa: SIM115 - held for the process's life
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS[d] = fh
        return d
    raise HeliRunError(f"no free ROS_DOMAIN_ID in [{low}, {high}]: every one is held by a heli_2dof process")


def graph_env(domain_id: int | None = None, keep_env: bool = False) -> dict[str, str]:
    """Environment for the graph's processes: loopback-only discovery, a private domain."""
    env = dict(os.environ)
    if not keep_env:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else reserve_domain())
    return env


def node_params(cfg: Config, controller: str, *, mode: str, rate_hz: float, duration_s: float, bag: Path,
                overwrite: bool) -> dict:
    """The merged ``--params-file`` content for one run."""
    ctrl_node = CONTROLLER_NODE[controller]
    plant = dict(cfg.get("plant_sim", {}))
    # Start when the controller and the recorder both receive the state (wait_for_subscribers).
    plant.update(mode=mode, control_rate_hz=float(rate_hz), duration_s=float(duration_s), autostart=False,
                 run_label=controller, wait_for_subscribers=2)
    ctrl = dict(cfg.get(ctrl_node, {}))
    ctrl.update(control_rate_hz=float(rate_hz), use_sim_time=True)
    # heli sim's rule (scenario.build_controller): the controller knows the plant's nominal
    # model unless its section names another.  The node's own default is "paper".
    ctrl.setdefault("param_set", plant.get("param_set", "paper"))
    if mode == "lockstep":
        # Lockstep must not depend on CPU load: the wall-time timeouts are only a last resort.
        plant["command_timeout_s"] = max(float(plant.get("command_timeout_s", 0.5)), LOCKSTEP_TIMEOUT_S)
        ctrl["state_timeout_s"] = max(float(ctrl.get("state_timeout_s", 0.5)), LOCKSTEP_TIMEOUT_S)
    choice = CONTROLLERS[controller]
    ctrl[choice.option] = choice.value
    out = {
        "plant_sim": plant,
        "reference": dict(cfg.get("reference", {}), use_sim_time=True),
        "fault_injector": dict(cfg.get("fault_injector", {}), use_sim_time=True),
        ctrl_node: ctrl,
        "recorder": dict(cfg.get("recorder", {}), bag=str(bag), overwrite=bool(overwrite), use_sim_time=True),
    }
    faults = out["fault_injector"].get("faults")
    if not faults:  # an empty mapping is not a valid ROS parameter
        out["fault_injector"].pop("faults", None)
    return {node: {"ros__parameters": _ros_values(sec)} for node, sec in out.items()}


def _ros_values(d: dict) -> dict:
    """ROS 2 params files are typed: lists of numbers become float lists."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _ros_values(v)
        elif isinstance(v, list) and v and all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v):
            out[k] = [float(e) for e in v]
        else:
            out[k] = v
    return out


def _command(exe: str) -> list[str]:
    """The console script next to this interpreter, else the module run by this interpreter."""
    script = Path(sys.executable).parent / exe
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    module, entry = EXECUTABLES[exe].split(":")
    return [sys.executable, "-c", f"from {module} import {entry}; {entry}()"]


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    returncode: int | None = None

    def tail(self, n: int = 5) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").strip().splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Graph:
    """The processes of one run; stopped by PID, always waited for."""

    children: list[Child] = field(default_factory=list)

    def start(self, name: str, params_file: Path, env: dict, log_dir: Path) -> Child:
        log = log_dir / f"{name}.log"
        with open(log, "wb") as fh:
            proc = subprocess.Popen(_command(name) + ["--ros-args", "--params-file", str(params_file)],
                                    env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def failed(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def stop(self) -> None:
        """SIGINT every process (the recorder last), then SIGTERM / SIGKILL the stragglers."""
        order = sorted(self.children, key=lambda c: c.name == "recorder")
        for sig, wait in ((signal.SIGINT, STOP_TIMEOUT_S), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            alive = [c for c in order if c.proc.poll() is None]
            if not alive:
                break
            for c in alive:
                if c.name == "recorder" and sig == signal.SIGINT and len(alive) > 1:
                    continue  # stop the recorder after the others, so it sees their last messages
                c.proc.send_signal(sig)
            _wait_all([c for c in alive if c.name != "recorder" or len(alive) == 1], wait)
            rec = [c for c in alive if c.name == "recorder" and c.proc.poll() is None]
            if rec and sig == signal.SIGINT:
                rec[0].proc.send_signal(signal.SIGINT)
                _wait_all(rec, wait)
        for c in self.children:
            c.returncode = c.proc.wait()


def _wait_all(children: list[Child], timeout: float) -> None:
    end = time.monotonic() + timeout
    for c in children:
        try:
            c.proc.wait(timeout=max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass


class Supervisor:
    """An rclpy node in the ``heli run`` process: waits for the graph, starts and watches the run."""

    def __init__(self, ctrl_node: str):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rosgraph_msgs.msg import Clock

        from heli_2dof.ros.nodes.common import QOS_LOOP, QOS_STATUS

        from rclpy.signals import SignalHandlerOptions

        # heli run handles Ctrl-C itself (it must stop the graph), so rclpy installs no handler.
        rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node("heli_run_supervisor")
        self.ctrl_node = ctrl_node
        self.run_status: dict | None = None
        self.sim_time = 0.0
        self.node.create_subscription(DiagnosticArray, tp.DIAGNOSTICS, self._on_diag, QOS_STATUS)
        self.node.create_subscription(Clock, tp.CLOCK, self._on_clock, QOS_LOOP)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name == tp.RUN_STATUS:
                self.run_status = {kv.key: kv.value for kv in st.values} | {"message": st.message}

    def _on_clock(self, msg) -> None:
        self.sim_time = msg.clock.sec + msg.clock.nanosec * 1e-9

    def spin_once(self, timeout: float = 0.05) -> None:
        self.rclpy.spin_once(self.node, timeout_sec=timeout)

    def graph_ready(self) -> bool:
        """True when every node's endpoint on every loop topic has been discovered.

        Counting endpoints is not enough: the ``use_sim_time`` nodes all subscribe to
        ``/clock`` for their clocks, so a count can be met before the reference node's own
        ``/clock`` subscription exists.  Endpoints are therefore checked by node name.
        """
        n = self.node
        c = self.ctrl_node
        subs = {tp.CLOCK: {"reference", "recorder"}, tp.JOINT_STATES: {c, "recorder"},
                tp.REFERENCE: {c, "recorder"}, tp.VOLTAGE_CMD: {"fault_injector", "recorder"},
                tp.VOLTAGE_APPLIED: {"plant_sim", "recorder"}}
        pubs = {tp.CLOCK: {"plant_sim"}, tp.JOINT_STATES: {"plant_sim"}, tp.REFERENCE: {"reference"},
                tp.VOLTAGE_CMD: {c}, tp.VOLTAGE_APPLIED: {"fault_injector"}}
        for topic, want in subs.items():
            if not want <= {i.node_name for i in n.get_subscriptions_info_by_topic(topic)}:
                return False
        for topic, want in pubs.items():
            if not want <= {i.node_name for i in n.get_publishers_info_by_topic(topic)}:
                return False
        return True

    def start_plant(self, timeout: float = GRAPH_TIMEOUT_S) -> None:
        """Call ``/plant_sim/start`` until the plant says its endpoints have matched."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, "/plant_sim/start")
        deadline = time.monotonic() + timeout
        if not client.wait_for_service(timeout_sec=timeout):
            raise HeliRunError("plant_sim: /plant_sim/start service not available")
        reason = "timeout"
        while time.monotonic() < deadline:
            future = client.call_async(Trigger.Request())
            self.rclpy.spin_until_future_complete(self.node, future, timeout_sec=max(0.1, deadline - time.monotonic()))
            if future.done():
                result = future.result()
                if result.success:
                    return
                reason = result.message
            time.sleep(0.2)
        raise HeliRunError(f"plant_sim did not start: {reason}")

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def run_graph(cfg: Config, controller: str, *, mode: str, rate_hz: float | None, duration_s: float | None,
              bag: str | Path, overwrite: bool = False, domain_id: int | None = None, keep_env: bool = False):
    """Run the node graph once; returns ``(run_status dict, metrics dict, {node: returncode})``."""
    scn = build_scenario(cfg, controller, mode="sampled", rate_hz=rate_hz, duration_s=duration_s)  # validates
    rate, duration = scn.plant.control_rate_hz, scn.duration_s
    bag = check_bag_target(bag, overwrite).resolve()
    env = graph_env(domain_id, keep_env)
    if not keep_env:  # the supervisor joins the same private, loopback-only domain
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    ctrl_node = CONTROLLER_NODE[controller]
    # The params file and the nodes' logs; removed when the run ends, however it ends (errors
    # quote the last log lines of the nodes instead of pointing into it).
    workdir = Path(tempfile.mkdtemp(prefix="heli_run_"))
    try:
        return _run_in(workdir, cfg, controller, ctrl_node, mode=mode, rate=rate, duration=duration, bag=bag,
                       overwrite=overwrite, env=env)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _run_in(workdir: Path, cfg: Config, controller: str, ctrl_node: str, *, mode: str, rate: float,
            duration: float, bag: Path, overwrite: bool, env: dict):
    from heli_2dof.analysis.metrics import load_run, metrics

    params_file = workdir / "params.yaml"
    params_file.write_text(yaml.safe_dump(node_params(cfg, controller, mode=mode, rate_hz=rate, duration_s=duration,
                                                      bag=bag, overwrite=overwrite), sort_keys=False))
    graph, sup = Graph(), None
    progress = Progress(f"{controller} {mode}", duration)
    try:
        sup = Supervisor(ctrl_node)
        for name in ("recorder", "plant_sim", "reference", "fault_injector", ctrl_node):
            graph.start(name, params_file, env, workdir)
        deadline = time.monotonic() + GRAPH_TIMEOUT_S
        while not sup.graph_ready():
            _check_children(graph)
            if time.monotonic() > deadline:
                raise HeliRunError(f"the node graph did not connect within {GRAPH_TIMEOUT_S:.0f} s "
                                   f"(last log lines: {_log_tails(graph)})")
            sup.spin_once(0.1)
        time.sleep(0.5)  # let the discovered endpoints finish matching
        sup.start_plant()
        # No budget on the total wall time (a lockstep run takes as long as the machine needs):
        # the run fails only when its sim time stops advancing for NO_PROGRESS_S.
        last_t, last_change = sup.sim_time, time.monotonic()
        while sup.run_status is None:
            _check_children(graph)
            now = time.monotonic()
            if sup.sim_time != last_t:
                last_t, last_change = sup.sim_time, now
            elif now - last_change > NO_PROGRESS_S:
                raise HeliRunError(f"the run made no progress for {NO_PROGRESS_S:.0f} s of wall time (sim time "
                                   f"stuck at t={last_t:.3f} s; last log lines: {_log_tails(graph)})")
            sup.spin_once(0.05)
            progress(sup.sim_time)
        time.sleep(0.5)  # the recorder drains its queues
    finally:
        progress.close()
        graph.stop()
        if sup is not None:
            sup.close()
    codes = {c.name: c.returncode for c in graph.children}
    bad = {k: v for k, v in codes.items() if v not in (0, -signal.SIGINT)}
    if bad:
        details = "; ".join(f"{c.name} exited {c.returncode}: {c.tail(2)}" for c in graph.children if c.name in bad)
        raise HeliRunError(f"node(s) failed: {details}")
    return sup.run_status, metrics(load_run(bag)), codes


def _log_tails(graph: Graph, limit: int = 600) -> str:
    """The last log line of every node, on one line (for errors; the logs are removed)."""
    text = " | ".join(f"{c.name}: {c.tail(1) or '(nothing logged)'}" for c in graph.children) or "none"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_children(graph: Graph) -> None:
    dead = graph.failed()
    if dead:
        c = dead[0]
        raise HeliRunError(f"{c.name} exited early with status {c.proc.returncode}: {c.tail(3)}")
