"""``heli run``: the node graph, each node its own OS process, as ``ros2 launch`` starts it.

1. The config is validated in-process first (the same checks as ``heli sim``), so bad input
   exits 2 before any process starts.
2. A merged params file is written; every node gets its section plus what the run decides
   (mode, rate, duration, ``use_sim_time``, the bag path).
3. The processes are started with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private
   ``ROS_DOMAIN_ID`` (unless told otherwise), and a supervisor node waits until the whole
   graph is discovered and the recorder matched on every loop topic (``/recorder/ready``),
   then calls ``/plant_sim/start``.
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from heli_2dof.registry import CONTROLLERS, EXECUTABLES
from heli_2dof.ros import topics as tp
from heli_2dof.sim.config import Config
from heli_common.errors import HeliInputError, HeliRunError
from heli_common.interrupts import STOP_SIGNALS
from heli_common.progress import Progress
from heli_2dof.sim.runs import check_bag_target
from heli_2dof.sim.scenario import build_scenario

#: The controller node of each controller name (:data:`heli_2dof.registry.CONTROLLERS`).
CONTROLLER_NODE = {name: c.node for name, c in CONTROLLERS.items()}
GRAPH_TIMEOUT_S = 30.0
#: heli run: the longest start-up of the graph's processes before they have all logged.
START_TIMEOUT_S = 300.0
LOCKSTEP_TIMEOUT_S = 30.0
#: How long a node process may take to exit after SIGINT before it gets SIGTERM.  A clean
#: exit takes about 0.1 s (benchmarks/shutdown.py); the margin is for a loaded machine.
STOP_TIMEOUT_S = 30.0
RECORDER_STOP_TIMEOUT_S = 60.0
#: No-progress watchdog: the run fails when the plant's status shows no new step (nor an
#: arming ping) for this long, naming the node that stopped answering.  Below
#: LOCKSTEP_TIMEOUT_S, so a stalled lockstep loop is reported before the plant steps on 0 V.
NO_PROGRESS_S = 20.0
#: A node whose /diagnostics status is older than this is reported as hung or dead.
STATUS_STALE_S = 5.0
#: Wall period of the check for publishers outside the graph (Supervisor.intruders).
TRUST_CHECK_S = 0.5
#: Lockstep: how many samples the plant may run ahead of the recorder's progress
#: (``plant_sim.recorder_window``): half the history that the recorder's readers and the
#: loop's writers keep (``nodes.common.QOS_RECORD``, ``QOS_OUT``: 1000 samples), so that
#: neither overflows however long the recorder is starved.
RECORDER_WINDOW = 500
#: How the graph is split into processes (heli run --compose).
COMPOSE_MODES = ("loop", "none", "all")
DEFAULT_COMPOSE = "loop"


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
                overwrite: bool, realtime: dict | None = None, run_id: str = "") -> dict:
    """The merged ``--params-file`` content for one run.

    ``realtime``: real-time settings (:data:`heli_2dof.ros.rt.REALTIME_KEYS`) for the
    critical-path nodes (plant_sim, reference, fault_injector, the controller)."""
    ctrl_node = CONTROLLER_NODE[controller]
    plant = dict(cfg.get("plant_sim", {}))
    # Start when the controller and the recorder both receive the state (wait_for_subscribers).
    plant.update(mode=mode, control_rate_hz=float(rate_hz), duration_s=float(duration_s), autostart=False,
                 run_label=controller, wait_for_subscribers=2)
    if run_id:
        plant["run_id"] = run_id
    ctrl = dict(cfg.get(ctrl_node, {}))
    ctrl.update(control_rate_hz=float(rate_hz), use_sim_time=True)
    # heli sim's rule (scenario.build_controller): the controller knows the plant's nominal
    # model unless its section names another.  The node's own default is "paper".
    ctrl.setdefault("param_set", plant.get("param_set", "paper"))
    if mode == "lockstep":
        # The loop never outruns its recorder: nothing is dropped from the bag at any load.
        plant.setdefault("recorder_window", RECORDER_WINDOW)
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
        "recorder": dict(cfg.get("recorder", {}), bag=str(bag), overwrite=bool(overwrite), use_sim_time=True,
                         control_rate_hz=float(rate_hz)),
    }
    for name in ("plant_sim", "reference", "fault_injector", ctrl_node):
        out[name].update(realtime or {})
    priority = int((realtime or {}).get("rt_priority", 0))
    if priority:
        # Below the loop, above every normal process: the recorder keeps up on a loaded
        # machine (it is off the critical path, and the loop preempts it).
        out["recorder"].update(rt_priority=max(1, priority - 10),
                               rt_strict=bool((realtime or {}).get("rt_strict", False)))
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


def node_command(exe: str, nodes: Sequence[str] | None = None) -> list[str]:
    """The console script next to this interpreter, else the module run by this interpreter.

    ``nodes``: a component container (:mod:`heli_2dof.ros.container`) hosting these nodes."""
    if nodes:
        from heli_2dof.ros.container import EXECUTABLE

        script = Path(sys.executable).parent / EXECUTABLE
        args = ["--nodes", ",".join(nodes)]
        if script.is_file() and os.access(script, os.X_OK):
            return [str(script), *args]
        return [sys.executable, "-m", "heli_2dof.ros.container", *args]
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
    nodes: tuple[str, ...] = ()  # the nodes a container hosts (empty: the node ``name`` alone)

    @property
    def hosts(self) -> tuple[str, ...]:
        return self.nodes or (self.name,)

    def tail(self, n: int = 5) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").strip().splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Graph:
    """The processes of one run; stopped by PID, always waited for."""

    children: list[Child] = field(default_factory=list)

    def start(self, name: str, params_file: Path, env: dict, log_dir: Path,
              nodes: Sequence[str] | None = None) -> Child:
        """Start node ``name`` alone, or (``nodes``) a container ``name`` hosting ``nodes``."""
        log = log_dir / f"{name}.log"
        with open(log, "wb") as fh:
            proc = subprocess.Popen(node_command(name, nodes) + ["--ros-args", "--params-file", str(params_file)],
                                    env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        child = Child(name, proc, log, nodes=tuple(nodes or ()))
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
                # A recorder behind a loaded machine writes its backlog before it closes.
                _wait_all(rec, RECORDER_STOP_TIMEOUT_S)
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

    def __init__(self, ctrl_node: str, run_id: str = ""):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from heli_2dof.ros.nodes.common import QOS_STATUS

        from rclpy.signals import SignalHandlerOptions

        # heli run handles Ctrl-C itself (it must stop the graph), so rclpy installs no handler.
        rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node("heli_run_supervisor")
        self.ctrl_node = ctrl_node
        #: The run's id (plant_sim's ``run_id``): a heli/run status without it is not this run's.
        self.run_id = run_id
        self.run_status: dict | None = None
        #: heli/run statuses refused for a wrong run id, and the first of them.
        self.foreign_statuses = 0
        self.first_foreign: dict | None = None
        self.sim_time = 0.0
        self.h: float | None = None
        #: The newest /diagnostics status of each node: name -> (wall time received, values).
        self.statuses: dict[str, tuple[float, dict[str, str]]] = {}
        self._progress: tuple | None = None
        self._progress_wall = time.monotonic()
        # /diagnostics only (1 Hz per node): this process stays off the loop's topics, so it
        # costs the loop no CPU.  Progress (sim time) comes from the plant's step count.
        self.node.create_subscription(DiagnosticArray, tp.DIAGNOSTICS, self._on_diag, QOS_STATUS)

    def _on_diag(self, msg) -> None:
        now = time.monotonic()
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if st.name == tp.RUN_STATUS:
                if values.get("run_id", "") != self.run_id:
                    self.foreign_statuses += 1
                    self.first_foreign = self.first_foreign or values | {"message": st.message}
                    continue
                self.run_status = values | {"message": st.message}
            elif st.name.startswith("heli/"):
                self.statuses[st.name[5:]] = (now, values)
                if st.name == "heli/plant_sim":
                    key = (values.get("steps"), values.get("arm_pings"))
                    if key != self._progress:
                        self._progress, self._progress_wall = key, now
                    if self.h and values.get("steps", "").isdigit():
                        self.sim_time = int(values["steps"]) * self.h

    def stalled_s(self) -> float:
        """Wall time since the plant's status last showed a new step or arming ping."""
        return time.monotonic() - self._progress_wall

    def who_stopped(self) -> str:
        """The node that stopped answering, from the newest statuses (docs/nodes.md, "Watchdog").

        The plant waits for the command of sample k = steps; every node of the chain
        reference -> controller -> fault_injector should have answered k + 1 samples.  The
        first that has not (or whose status is stale) is named."""
        now = time.monotonic()
        plant = self.statuses.get("plant_sim")
        if plant is None:
            return "plant_sim has published no status"
        if now - plant[0] > STATUS_STALE_S:
            return f"plant_sim has published no status for {now - plant[0]:.0f} s (hung or dead)"
        k = int(plant[1].get("steps", "0") or 0)

        def answered(values: dict, *keys: str) -> int:
            return sum(int(values.get(key, "0")) for key in keys if values.get(key, "0").isdigit())

        chain = (("reference", ("published",)), (self.ctrl_node, ("steps", "state_timeouts")),
                 ("fault_injector", ("commands",)))
        for name, keys in chain:
            st = self.statuses.get(name)
            if st is None:
                return f"{name} has published no status"
            if now - st[0] > STATUS_STALE_S:
                return f"{name} has published no status for {now - st[0]:.0f} s (hung or dead)"
            if answered(st[1], *keys) <= k:
                return (f"{name} stopped answering: {answered(st[1], *keys)} samples answered, the plant waits "
                        f"for the command of sample {k}")
        return f"plant_sim stopped stepping at sample {k} although every node answered it"

    def spin_once(self, timeout: float = 0.05) -> None:
        self.rclpy.spin_once(self.node, timeout_sec=timeout)

    def graph_ready(self) -> bool:
        """True when every node's endpoint on every loop topic has been discovered.

        Counting endpoints is not enough: a node's rclpy TimeSource subscribes to ``/clock``
        until the node has replaced it (``common.StampClock``), so a count can be met before
        the reference node's own ``/clock`` subscription exists.  Endpoints are therefore
        checked by node name.
        """
        n = self.node
        c = self.ctrl_node
        subs = {tp.CLOCK: {"reference", "recorder"}, tp.JOINT_STATES: {c, "recorder"},
                tp.REFERENCE: {c, "recorder"}, tp.VOLTAGE_CMD: {"fault_injector", "recorder"},
                tp.VOLTAGE_APPLIED: {"plant_sim", "recorder"}}
        for topic, want in subs.items():
            if not want <= {i.node_name for i in n.get_subscriptions_info_by_topic(topic)}:
                return False
        for topic, want in self.publishers().items():
            if not want <= {i.node_name for i in n.get_publishers_info_by_topic(topic)}:
                return False
        return True

    def publishers(self) -> dict[str, set[str]]:
        """The one node that publishes on each loop topic."""
        c = self.ctrl_node
        return {tp.CLOCK: {"plant_sim"}, tp.JOINT_STATES: {"plant_sim"}, tp.REFERENCE: {"reference"},
                tp.VOLTAGE_CMD: {c}, tp.VOLTAGE_APPLIED: {"fault_injector"}}

    def intruders(self) -> str:
        """'' while each loop topic has only its one publisher of the graph; else what is
        foreign (docs/security.md, "Trusted sources").

        DDS without security plugins has no authentication, and rclpy does not tell a
        subscriber which publisher sent a message, so the graph itself is checked: another
        participant's publisher on a loop topic (a second /heli/joint_states stream, commands
        from elsewhere) makes the run untrusted.  A node that takes a graph node's name shows
        as a second endpoint of that name.  /diagnostics is shared by convention (other
        drivers publish there): there the run id of the heli/run status tells this run's."""
        found = []
        for topic, want in self.publishers().items():
            infos = self.node.get_publishers_info_by_topic(topic)
            names = [i.node_name for i in infos]
            for i in infos:
                full = f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                if i.node_name not in want or i.node_namespace != "/":
                    found.append(f"{full} on {topic}")
                elif names.count(i.node_name) > 1:
                    found.append(f"{names.count(i.node_name)} publishers named {full} on {topic}")
        return "; ".join(dict.fromkeys(found))

    def start_plant(self, timeout: float = GRAPH_TIMEOUT_S) -> None:
        """Wait until the recorder is matched on every loop topic (``/recorder/ready``) and
        every writer of the loop has matched every subscriber of the graph on its topic
        (``/<node>/matched``, :func:`heli_2dof.ros.nodes.common.serve_matched`), then call
        ``/plant_sim/start`` until the plant says its endpoints have matched."""
        deadline = time.monotonic() + timeout
        self._trigger("/recorder/ready", "the recorder is not ready", deadline)
        for name in self.writers():
            self._trigger(f"/{name}/matched", f"{name} has not matched every subscriber", deadline,
                          accept=lambda message, name=name: self._unmatched(name, message))
        self._trigger("/plant_sim/start", "plant_sim did not start", deadline)

    def writers(self) -> dict[str, tuple[str, ...]]:
        """The loop's per-sample topics that each node of the graph publishes."""
        return {"plant_sim": (tp.CLOCK, tp.JOINT_STATES), "reference": (tp.REFERENCE,),
                self.ctrl_node: (tp.VOLTAGE_CMD, tp.CONTROLLER_STATE), "fault_injector": (tp.VOLTAGE_APPLIED,)}

    def _unmatched(self, name: str, message: str) -> str:
        """'' once the writers of node ``name`` (its ``~/matched`` answer, JSON ``{topic:
        count}``) have each matched every subscription that this node sees on their topic
        from the graph's nodes; else what is missing."""
        import json

        graph = {"recorder", "plant_sim", "reference", "fault_injector", self.ctrl_node}
        missing = []
        for topic, count in json.loads(message).items():
            want = sum(1 for i in self.node.get_subscriptions_info_by_topic(topic)
                       if i.node_name in graph and i.node_namespace == "/")
            if int(count) < want:
                missing.append(f"{topic}: {count} of {want} subscriptions matched")
        return "; ".join(missing)

    def _trigger(self, service: str, failure: str, deadline: float, accept=None) -> None:
        """Call the std_srvs/Trigger ``service`` until it answers success (and ``accept`` of
        its message returns ''), or HeliRunError with the last reason."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, service)
        try:
            if not client.wait_for_service(timeout_sec=max(0.1, deadline - time.monotonic())):
                raise HeliRunError(f"{failure}: service {service} not available")
            reason = "timeout"
            while time.monotonic() < deadline:
                future = client.call_async(Trigger.Request())
                self.rclpy.spin_until_future_complete(self.node, future,
                                                      timeout_sec=max(0.1, deadline - time.monotonic()))
                if future.done():
                    result = future.result()
                    reason = result.message
                    if result.success:
                        reason = accept(reason) if accept is not None else ""
                        if not reason:
                            return
                time.sleep(0.05)
            raise HeliRunError(f"{failure}: {reason}")
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def process_plan(ctrl_node: str, compose: str) -> list[tuple[str, tuple[str, ...]]]:
    """``[(process name, nodes it hosts)]``; a single node's process hosts ``()`` (itself).

    ``loop``: the critical path plant_sim -> controller -> fault_injector -> plant_sim and the
    reference in one container (``loop``), the recorder alone, off the loop's thread;
    ``none``: one process per node; ``all``: every node in one container."""
    if compose not in COMPOSE_MODES:
        raise HeliInputError(f"--compose: expected one of {'|'.join(COMPOSE_MODES)}, got {compose!r}")
    loop = ("plant_sim", "reference", "fault_injector", ctrl_node)
    if compose == "none":
        return [("recorder", ())] + [(n, ()) for n in loop]
    if compose == "all":
        return [("container", ("recorder", *loop))]
    return [("recorder", ()), ("loop", loop)]


def run_graph(cfg: Config, controller: str, *, mode: str, rate_hz: float | None, duration_s: float | None,
              bag: str | Path, overwrite: bool = False, domain_id: int | None = None, keep_env: bool = False,
              compose: str = DEFAULT_COMPOSE, realtime: dict | None = None, no_progress_s: float = NO_PROGRESS_S):
    """Run the node graph once; returns ``(run_status dict, metrics dict, {process: returncode})``.

    There is no budget on the total wall time (a slower or busier machine only takes
    longer): the run fails when the plant shows no progress for ``no_progress_s``, with the
    name of the node that stopped answering."""
    from heli_2dof.ros.rt import REALTIME_KEYS, settings_from

    scn = build_scenario(cfg, controller, mode="sampled", rate_hz=rate_hz, duration_s=duration_s)  # validates
    rate, duration = scn.plant.control_rate_hz, scn.duration_s
    ctrl_node = CONTROLLER_NODE[controller]
    plan = process_plan(ctrl_node, compose)
    realtime = dict(realtime or {})
    unknown = sorted(set(realtime) - set(REALTIME_KEYS))
    if unknown:
        raise HeliInputError(f"real-time setting {unknown[0]!r}: expected one of {', '.join(REALTIME_KEYS)}")
    settings_from("heli run", realtime)  # validates (one-line error naming the setting)
    bag = check_bag_target(bag, overwrite).resolve()
    env = graph_env(domain_id, keep_env)
    if not keep_env:  # the supervisor joins the same private, loopback-only domain
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = env["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    # The params file and the nodes' logs; removed when the run ends, however it ends (errors
    # quote the last log lines of the nodes instead of pointing into it).
    workdir = Path(tempfile.mkdtemp(prefix="heli_run_"))
    try:
        return _run_in(workdir, cfg, controller, ctrl_node, plan, mode=mode, rate=rate, duration=duration, bag=bag,
                       overwrite=overwrite, env=env, realtime=realtime, no_progress_s=no_progress_s)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _run_in(workdir: Path, cfg: Config, controller: str, ctrl_node: str, plan, *, mode: str, rate: float,
            duration: float, bag: Path, overwrite: bool, env: dict, realtime: dict, no_progress_s: float):
    from heli_2dof.analysis.metrics import load_run, metrics

    import secrets

    run_id = secrets.token_hex(8)  # this run's heli/run status carries it (docs/security.md)
    params_file = workdir / "params.yaml"
    params_file.write_text(yaml.safe_dump(node_params(cfg, controller, mode=mode, rate_hz=rate, duration_s=duration,
                                                      bag=bag, overwrite=overwrite, realtime=realtime, run_id=run_id),
                                          sort_keys=False))
    graph, sup = Graph(), None
    interrupted = False
    progress = Progress(f"{controller} {mode}", duration)
    try:
        sup = Supervisor(ctrl_node, run_id)
        sup.h = round(1e9 / rate) * 1e-9
        for name, nodes in plan:
            graph.start(name, params_file, env, workdir, nodes=nodes or None)
        # The connect timeout runs once every process has built its nodes (each logs then):
        # starting Python and loading the kernels only takes longer on a loaded machine.
        started, deadline = time.monotonic(), None
        while not sup.graph_ready():
            _check_children(graph)
            now = time.monotonic()
            if deadline is None and all(c.tail(1) for c in graph.children):
                deadline = now + GRAPH_TIMEOUT_S
            if (deadline is not None and now > deadline) or now - started > START_TIMEOUT_S:
                raise HeliRunError(f"the node graph did not connect within {GRAPH_TIMEOUT_S:.0f} s of its "
                                   f"processes' start-up ({now - started:.0f} s in all; last log lines: "
                                   f"{_log_tails(graph)})")
            sup.spin_once(0.1)
        sup.start_plant()
        sup._progress_wall = time.monotonic()
        next_check = 0.0
        while sup.run_status is None:
            _check_children(graph)
            if time.monotonic() >= next_check:  # a foreign publisher makes the run untrusted
                _check_trusted(sup)
                next_check = time.monotonic() + TRUST_CHECK_S
            if sup.stalled_s() > no_progress_s:
                raise HeliRunError(f"no progress for {sup.stalled_s():.0f} s at t={sup.sim_time:.3f} s: "
                                   f"{sup.who_stopped()} (last log lines: {_log_tails(graph)})")
            sup.spin_once(0.05)
            progress(sup.sim_time)
        _check_trusted(sup)
        time.sleep(0.5)  # the recorder drains its queues
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        progress.close()
        # Ctrl-C at a terminal reaches the whole process group, and it may come twice: the
        # graph is stopped to the end regardless (every node closes, the bag is complete).
        held = {sig: signal.signal(sig, signal.SIG_IGN) for sig in STOP_SIGNALS}
        try:
            graph.stop()
            if sup is not None:
                sup.close()
        finally:
            for sig, handler in held.items():
                signal.signal(sig, handler)
        if interrupted:
            print("heli run: stopped; exit status of each process: "
                  + ", ".join(f"{c.name} {c.returncode}" for c in graph.children), file=sys.stderr)
    codes = {c.name: c.returncode for c in graph.children}
    bad = {k: v for k, v in codes.items() if v not in (0, -signal.SIGINT)}
    if bad:
        details = "; ".join(f"{c.name} exited {c.returncode}: {c.tail(2)}" for c in graph.children if c.name in bad)
        raise HeliRunError(f"node(s) failed: {details}")
    check_bag_complete(bag, sup.run_status, mode, cfg.get("recorder", {}).get("topics"))
    return sup.run_status, metrics(load_run(bag)), codes


#: Topics with one message per step of the plant: in lockstep all of the loop's, in real time
#: the plant's own (the controller may skip a superseded state there).
PER_STEP_TOPICS = {
    "lockstep": (tp.CLOCK, tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED, tp.CONTROLLER_STATE),
    "realtime": (tp.CLOCK, tp.JOINT_STATES),
}
#: Messages a per-step topic may hold beyond one per step: the reference node's preview of the
#: sample after the last step (heli_2dof.ros.nodes.reference), which no state answers.
PER_STEP_AHEAD = {tp.REFERENCE: 1}


def check_bag_complete(bag: Path, run_status: dict, mode: str, topics=None) -> None:
    """Recorder accountability: the bag holds every step of the run, or the run fails.

    The recorder is outside the loop (a stalled or starved recorder does not stop it), so its
    losses show only in the bag: each per-step topic it records (:data:`PER_STEP_TOPICS`) must
    have one message per step of the plant's final ``heli/run`` status (``steps``), the
    reference one more at most (:data:`PER_STEP_AHEAD`).  A shortfall raises
    :class:`HeliRunError` naming the topics and the recorder's own loss counters
    (docs/bags.md, "Losses"); so does a surplus (a sample written twice)."""
    from heli_bag.info import bag_info, losses

    steps = int(run_status.get("steps", "0") or 0)
    info = bag_info(bag, verify=False)
    counts = {t["name"]: int(t["count"]) for t in info["topics"]}
    recorded = set(topics) if topics else set(tp.TYPES)
    short = [t for t in PER_STEP_TOPICS[mode] if t in recorded and counts.get(t, 0) < steps]
    if short:
        counted = losses(info["custom_data"])
        what = ", ".join(f"{t} {counts.get(t, 0)} of {steps} (stamp gaps {counted.get(t, {}).get('gaps', 'n/a')}, "
                         f"lost {counted.get(t, {}).get('lost', 'n/a')})" for t in short)
        raise HeliRunError(f"the bag is incomplete, the recorder missed samples: {what}; {bag}")
    # A stalled run ends at its first step after the stall: the sample published last was never stepped.
    awaiting = 1 if run_status.get("status") == "stalled" else 0
    extra = [t for t in PER_STEP_TOPICS[mode]
             if t in recorded and counts.get(t, 0) > steps + awaiting + PER_STEP_AHEAD.get(t, 0)]
    if extra:
        what = ", ".join(f"{t} {counts[t]} for {steps} steps" for t in extra)
        raise HeliRunError(f"the bag holds samples more than once: {what}; {bag}")


def _log_tails(graph: Graph, limit: int = 600) -> str:
    """The last log line of every node, on one line (for errors; the logs are removed)."""
    text = " | ".join(f"{c.name}: {c.tail(1) or '(nothing logged)'}" for c in graph.children) or "none"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_trusted(sup: Supervisor) -> None:
    found = sup.intruders()
    if found:
        raise HeliRunError(f"untrusted run: a publisher outside the graph on its topics ({found}); "
                           "the run's result is not reported")
    if sup.foreign_statuses:
        raise HeliRunError(f"untrusted run: {sup.foreign_statuses} heli/run status(es) not from this run "
                           f"(run_id {sup.first_foreign.get('run_id', 'missing')!r}, status "
                           f"{sup.first_foreign.get('status')!r}); the run's result is not reported")


def _check_children(graph: Graph) -> None:
    dead = graph.failed()
    if dead:
        c = dead[0]
        what = c.name if not c.nodes else f"{c.name} ({', '.join(c.nodes)})"
        raise HeliRunError(f"{what} exited early with status {c.proc.returncode}: {c.tail(3)}")


def controller_of(cfg: Config, ctrl_node: str) -> str:
    """The ``heli run --controller`` name that a config's controller section describes (the
    node's first controller of :data:`heli_2dof.registry.CONTROLLERS` unless its option says
    otherwise)."""
    choices = [c for c in CONTROLLERS.values() if c.node == ctrl_node]
    if not choices:
        raise HeliInputError(f"controller: expected one of {'|'.join(dict.fromkeys(CONTROLLER_NODE.values()))}, "
                             f"got {ctrl_node!r}")
    section = cfg.get(ctrl_node, {})
    for c in choices:
        if section.get(c.option) == c.value:
            return c.name
    return choices[0].name


def stop_on_signals() -> None:
    """SIGTERM and SIGHUP (a closed terminal, a dropped SSH session) stop like Ctrl-C: they
    raise ``KeyboardInterrupt`` in the main thread, so the same clean-up runs for each."""

    def _stop(signum, frame):
        raise KeyboardInterrupt

    for sig in STOP_SIGNALS:
        if sig != signal.SIGINT:
            signal.signal(sig, _stop)


def start_main(argv: list[str] | None = None) -> int:
    """Console script ``heli_start``: the start-up handshake of ``heli run`` for ``ros2 launch``.

    Waits until every node of the graph is discovered on every loop topic (by node name),
    then calls ``/plant_sim/start`` until the plant reports its endpoints matched, and exits
    0; exit 1 with one line if the graph does not connect within ``--timeout`` s.  The plant
    is launched with ``autostart: false``, so no sample is published before the controller,
    the fault injector, the reference and the recorder are all there."""
    import argparse

    ap = argparse.ArgumentParser(prog="heli_start", description=start_main.__doc__.splitlines()[0])
    ap.add_argument("--controller", default="adaptive_controller", choices=("adaptive_controller", "lqr_controller"))
    ap.add_argument("--timeout", type=float, default=GRAPH_TIMEOUT_S)
    args, _ros = ap.parse_known_args(argv)
    stop_on_signals()
    sup = None
    try:
        sup = Supervisor(args.controller)
        deadline = time.monotonic() + args.timeout
        while not sup.graph_ready():
            if time.monotonic() > deadline:
                print(f"heli_start: error: the node graph did not connect within {args.timeout:g} s", file=sys.stderr)
                return 1
            sup.spin_once(0.1)
        sup.start_plant(max(1.0, deadline - time.monotonic()))
        print("heli_start: graph connected; /plant_sim/start called", file=sys.stderr)
        return 0
    except HeliRunError as exc:
        print(f"heli_start: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    finally:
        if sup is not None:
            sup.close()


def start_console() -> None:
    sys.exit(start_main())
