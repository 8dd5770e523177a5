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
from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import Config
from heli_common.domains import reserve_domain
from heli_common.errors import HeliInputError, HeliRunError
from heli_common import interrupts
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
#: How long a node process may take to exit after SIGINT before it gets SIGTERM: far more
#: than a clean exit takes (benchmarks/shutdown.py measures it), for a loaded machine.
STOP_TIMEOUT_S = 30.0
RECORDER_STOP_TIMEOUT_S = 60.0
#: The processes that only read the loop, stopped once its writers have exited: they take
#: what the writers sent last (the recorder into the bag, the live view to its clients).
STOPPED_LAST = ("recorder", "live_view")
#: ``live_view.forward_hz`` of ``heli run --realtime --live`` unless the configuration gives one.
LIVE_REALTIME_FORWARD_HZ = 100.0
#: ``live_view.scheduling`` of ``heli run --realtime --live`` unless the configuration gives one.
LIVE_REALTIME_SCHEDULING = "idle"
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
#: loop's writers keep (``nodes.qos.QOS_RECORD``, ``QOS_OUT``: 1000 samples), so that
#: neither overflows however long the recorder is starved.
RECORDER_WINDOW = 500
#: How the graph is split into processes (heli run --compose).
COMPOSE_MODES = ("loop", "none", "all")
DEFAULT_COMPOSE = "loop"


class UntrustedRun(HeliRunError):
    """A run that a participant outside the graph may have shaped (docs/security.md)."""


#: The rig driver's executable; in heli run's graph it runs under plant_sim's name (its
#: role, statuses, services and trust checks), with plant_sim's section.
RIG_DRIVER = "rig_driver"
#: Executables that heli run starts under another node name.
RENAMED = {RIG_DRIVER: "plant_sim"}


def rename_args(name: str, nodes: Sequence[str] | None = None) -> list[str]:
    """The remapping arguments (after ``--ros-args``) that give the renamed executables
    (:data:`RENAMED`) their name in the graph: ``__node:=`` for a process of its own, the
    node-specific ``<node>:__node:=`` in a container (``nodes``), which leaves the other
    composed nodes' names alone."""
    if nodes:
        return [a for n in nodes if n in RENAMED for a in ("-r", f"{n}:__node:={RENAMED[n]}")]
    return ["-r", f"__node:={RENAMED[name]}"] if name in RENAMED else []


def graph_env(domain_id: int | None = None, keep_env: bool = False) -> dict[str, str]:
    """Environment for the graph's processes: loopback-only discovery, a private domain."""
    env = dict(os.environ)
    if not keep_env:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else reserve_domain())
    return env


def node_params(cfg: Config, controller: str, *, mode: str, rate_hz: float, duration_s: float, bag: Path,
                overwrite: bool, realtime: dict | None = None, run_id: str = "", frozen_params: bool = False,
                live: dict | None = None, rig: bool = False) -> dict:
    """The merged ``--params-file`` content for one run.

    ``realtime``: real-time settings (:data:`heli_2dof.contract.realtime.REALTIME_KEYS`) for the
    critical-path nodes (plant_sim, reference, fault_injector, the controller);
    ``frozen_params``: every node refuses runtime parameter changes (``frozen_params``);
    ``live``: the live view's section (``host``, ``port``, ``allow_remote``, ``parameters``: heli run
    --live); it serves the parameters of the run's own nodes;
    ``rig``: the plant is the rig driver (:data:`RIG_DRIVER`), its section ``plant_sim``'s with
    the config's ``rig_driver`` keys."""
    ctrl_node = CONTROLLER_NODE[controller]
    plant = dict(cfg.get("plant_sim", {}), **(cfg.get(RIG_DRIVER, {}) if rig else {}))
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
        if rig:  # so is the card's watchdog (lockstep is the emulated card's: it waits between reads)
            plant["watchdog_period_s"] = max(float(plant.get("watchdog_period_s", 0.5)), LOCKSTEP_TIMEOUT_S)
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
    if live is not None:  # off the loop: no real-time settings, the normal scheduler; the run's nodes' parameters
        out["live_view"] = dict(cfg.get("live_view", {}), **live, use_sim_time=True, control_rate_hz=float(rate_hz),
                                parameter_nodes=list(out))
        if mode == "realtime":  # a display's rate and the idle class, so that a reading client costs the loop little
            out["live_view"].setdefault("forward_hz", LIVE_REALTIME_FORWARD_HZ)
            out["live_view"].setdefault("scheduling", LIVE_REALTIME_SCHEDULING)
    for name in ("plant_sim", "reference", "fault_injector", ctrl_node):
        out[name].update(realtime or {})
    if frozen_params:
        for section in out.values():
            section["frozen_params"] = True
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


def params_text(params: dict) -> str:
    """The params file of :func:`node_params`' content, each section named ``/**/<node>``: it
    applies to its node under any namespace (heli run --namespace, the launch file's
    ``namespace``, an enclosing PushRosNamespace)."""
    return yaml.safe_dump({f"/**/{node}": sec for node, sec in params.items()}, sort_keys=False)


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

    #: The namespace of the graph's nodes (``-r __ns:=``); "/" is the root.
    namespace: str = "/"

    def start(self, name: str, params_file: Path, env: dict, log_dir: Path,
              nodes: Sequence[str] | None = None) -> Child:
        """Start node ``name`` alone, or (``nodes``) a container ``name`` hosting ``nodes``."""
        log = log_dir / f"{name}.log"
        ns = ["-r", f"__ns:={self.namespace}"] if self.namespace != "/" else []
        with open(log, "wb") as fh:
            proc = subprocess.Popen(node_command(name, nodes) + ["--ros-args", "--params-file", str(params_file), *ns,
                                                                 *rename_args(name, nodes)],
                                    env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        hosts = tuple(RENAMED.get(n, n) for n in nodes or ())
        child = Child(name, proc, log, nodes=hosts or ((RENAMED[name],) if name in RENAMED else ()))
        self.children.append(child)
        return child

    def failed(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def stop(self) -> None:
        """SIGINT every process, the readers (:data:`STOPPED_LAST`) after the writers, then
        SIGTERM / SIGKILL the stragglers."""
        for sig, wait in ((signal.SIGINT, STOP_TIMEOUT_S), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            alive = [c for c in self.children if c.proc.poll() is None]
            if not alive:
                break
            writers = [c for c in alive if c.name not in STOPPED_LAST]
            readers = [c for c in alive if c.name in STOPPED_LAST]
            first = writers if sig == signal.SIGINT and writers else alive
            for c in first:
                c.proc.send_signal(sig)
            _wait_all(first, wait)
            if first is writers and readers:
                for c in readers:
                    c.proc.send_signal(sig)
                # A recorder behind a loaded machine writes its backlog before it closes.
                _wait_all(readers, RECORDER_STOP_TIMEOUT_S)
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

    #: The graph's namespace: its nodes, topics and services are in it.
    namespace = "/"
    #: The graph's nodes seen so far (a node that leaves the graph before the run starts has died).
    seen: frozenset[str] = frozenset()
    #: heli run --live: the live view is part of the graph, and the plant starts once it is matched.
    live = False

    def __init__(self, ctrl_node: str, run_id: str = "", namespace: str = "/", args: list[str] | None = None):
        """``namespace``: the graph's (``args``, a command line with ``--ros-args``, may set it
        with ``-r __ns:=``, as ``ros2 launch`` does for heli_start)."""
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from heli_2dof.ros.nodes.qos import QOS_STATUS

        from rclpy.signals import SignalHandlerOptions

        # heli run handles Ctrl-C itself (it must stop the graph), so rclpy installs no handler.
        rclpy.init(args=args or [], signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node("heli_run_supervisor", **({"namespace": namespace} if namespace != "/" else {}))
        self.namespace = self.node.get_namespace()
        self.ctrl_node = ctrl_node
        #: The run's id (plant_sim's ``run_id``): a heli/run status without it is not this run's.
        self.run_id = run_id
        self.run_status: dict | None = None
        #: heli/run statuses refused for a wrong run id, and the first of them.
        self.foreign_statuses = 0
        self.first_foreign: dict | None = None
        #: The subscriptions outside the graph named on stderr so far.
        self.readers_named: set[str] = set()
        self.sim_time = 0.0
        self.h: float | None = None
        #: The newest /diagnostics status of each node: name -> (wall time received, values).
        self.statuses: dict[str, tuple[float, dict[str, str]]] = {}
        self._progress: tuple | None = None
        self._progress_wall = time.monotonic()
        #: Runtime parameter changes (and frozen refusals) the nodes reported, in arrival order
        #: (the values of their tp.PARAMETER_CHANGE statuses), once each.
        self.parameter_changes: list[dict[str, str]] = []
        self._change_keys: set[tuple[str, str]] = set()
        #: The controller's description of its first non-finite output (its status's
        #: ``first_non_finite``), once it has reported one.
        self.controller_failure: str | None = None
        #: The plant's first report of a command beyond its ``command_limit_v`` (never applied).
        self.limit_failure: str | None = None
        #: True once /plant_sim/start has answered (the watchdog's account joins trust errors).
        self.started = False
        #: Statuses received while a /diagnostics writer outside the graph was matched: not
        #: believed (which writer sent a message is unknown), and the run is untrusted.
        self.unattributed = 0
        #: The handshake checks the graph for publishers and nodes outside it (_check_trusted);
        #: a test that publishes beside the graph on purpose turns it off.
        self.check_trust = True
        #: The DDS participants seen holding the graph's nodes (trust.participants): their
        #: endpoints are the graph's own while the domain relearns their node names.
        self.graph_participants: set[bytes] = set()
        # /diagnostics only (1 Hz per node): this process stays off the loop's topics, so it
        # costs the loop no CPU.  Progress (sim time) comes from the plant's step count.
        self._diag_sub = self.node.create_subscription(DiagnosticArray, tp.relative(tp.DIAGNOSTICS), self._on_diag, QOS_STATUS)

    def _attributable(self) -> bool | None:
        """True while every /diagnostics writer matched with this node is one of the graph's
        own nodes (docs/security.md, "Trusted sources"): a status is then from the node it
        names.  With a writer outside the graph matched (False), any status may be forged;
        None while some writers' node names are not known yet."""
        from heli_2dof.ros.trust import attribution, graph_nodes

        return attribution(self._diag_sub.get_publisher_count(),
                           self.node.get_publishers_info_by_topic(self.topic(tp.DIAGNOSTICS)),
                           graph_nodes(self.ctrl_node, self.live), self.namespace, self.graph_participants)

    def _on_diag(self, msg) -> None:
        now = time.monotonic()
        attributable = self._attributable()
        if attributable is not True:  # not believed; the next status comes within a second
            self.unattributed += len(msg.status) if attributable is False else 0
            return
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if st.name == tp.RUN_STATUS:
                if values.get("run_id", "") != self.run_id:
                    self.foreign_statuses += 1
                    self.first_foreign = self.first_foreign or values | {"message": st.message}
                    continue
                self.run_status = values | {"message": st.message}
            elif st.name == tp.PARAMETER_CHANGE:
                key = (values.get("node", ""), values.get("seq", ""))
                if key not in self._change_keys:
                    self._change_keys.add(key)
                    self.parameter_changes.append(values)
            elif st.name.startswith("heli/"):
                self.statuses[st.name[5:]] = (now, values)
                if (st.name[5:] == self.ctrl_node and self.controller_failure is None
                        and values.get("non_finite", "0") not in ("0", "")):
                    self.controller_failure = values.get("first_non_finite") or (
                        f"{self.ctrl_node}: non_finite={values['non_finite']}")
                if st.name == "heli/plant_sim":
                    if self.limit_failure is None and values.get("commands_over_limit", "0") not in ("0", ""):
                        self.limit_failure = (f"plant_sim refused {values['commands_over_limit']} command(s) beyond "
                                              f"its limit, never applied (the newest: {values.get('over_limit_last', 'n/a')})")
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
        """Spin once; first raise a stop signal that was lost on the way (:func:`stop_on_signals`).
        A stop signal whose ``KeyboardInterrupt`` was raised inside rclpy's C++ (while a taken
        message is turned into Python) comes out as pybind11's ``RuntimeError``: it is the
        interrupt, raised again as one."""
        interrupts.check()
        try:
            self.rclpy.spin_once(self.node, timeout_sec=timeout)
        except RuntimeError:
            interrupts.check()
            raise

    def graph_ready(self) -> bool:
        """True when every node's endpoint on every loop topic has been discovered.

        Counting endpoints is not enough: a node's rclpy TimeSource subscribes to ``/clock``
        until the node has replaced it (``status.StampClock``), so a count can be met before
        the reference node's own ``/clock`` subscription exists.  Endpoints are therefore
        checked by node name.
        """
        return not self.missing()

    def graph_nodes(self) -> set[str]:
        """The names of the nodes of the graph (``recorder``, ``plant_sim``, ...) now in its namespace."""
        names = {"recorder", "plant_sim", "reference", "fault_injector", self.ctrl_node}
        if self.live:
            names.add("live_view")
        return {n for n, ns in self.node.get_node_names_and_namespaces() if ns == self.namespace and n in names}

    def missing(self) -> str:
        """'' when every node's endpoint on every loop topic has been discovered; else which
        are not, by node, and which nodes have left the graph since they were seen (died)."""
        n = self.node
        c = self.ctrl_node
        subs = {tp.CLOCK: {"reference", "recorder"}, tp.JOINT_STATES: {c, "recorder"},
                tp.REFERENCE: {c, "recorder"}, tp.VOLTAGE_CMD: {"fault_injector", "recorder"},
                tp.VOLTAGE_APPLIED: {"plant_sim", "recorder"}}
        if self.live:  # it serves the loop's topics from sample 0
            for topic in (tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED):
                subs[topic] = subs[topic] | {"live_view"}
        absent: dict[str, list[str]] = {}
        for kind, table, info in (("subscription", subs, n.get_subscriptions_info_by_topic),
                                  ("publisher", self.publishers(), n.get_publishers_info_by_topic)):
            for topic, want in table.items():
                have = {i.node_name for i in info(self.topic(topic)) if i.node_namespace == self.namespace}
                for name in sorted(want - have):
                    absent.setdefault(name, []).append(f"{kind} {self.topic(topic)}")
        present = self.graph_nodes()
        self.seen = self.seen | present
        gone = sorted(self.seen - present)
        parts = [f"{name} left the graph (its process exited)" for name in gone]
        for name, what in sorted(absent.items()):
            if name in present:
                parts.append(f"{name}'s {', '.join(what)} not discovered")
            elif name not in gone:
                parts.append(f"{name} is not in the graph ({self.namespace}): not started, still starting, "
                             "or exited before it was seen")
        return "; ".join(parts)

    def left(self) -> list[str]:
        """The graph's nodes that were seen and are gone."""
        return sorted(self.seen - self.graph_nodes())

    def service(self, name: str) -> str:
        """The fully qualified name of a graph node's service ``<node>/<name>`` in this
        supervisor's namespace."""
        return self.namespace.rstrip("/") + "/" + name

    def topic(self, contract: str) -> str:
        """The name of a contract topic in the graph's namespace (what the graph API reports)."""
        return tp.resolved(contract, self.namespace)

    def publishers(self) -> dict[str, set[str]]:
        """The one node that publishes on each loop topic."""
        c = self.ctrl_node
        return {tp.CLOCK: {"plant_sim"}, tp.JOINT_STATES: {"plant_sim"}, tp.REFERENCE: {"reference"},
                tp.VOLTAGE_CMD: {c}, tp.VOLTAGE_APPLIED: {"fault_injector"}}

    def intruders(self) -> str:
        """'' while every topic that shapes the result has only the graph's own publishers;
        else what is foreign (docs/security.md, "Trusted sources").

        DDS without security plugins has no authentication, and rclpy does not tell a
        subscriber which publisher sent a message, so the graph itself is checked: another
        participant's publisher on a topic of the graph (a second /heli/joint_states stream,
        commands, fault states or controller states from elsewhere) makes the run untrusted,
        and so does a writer on /diagnostics that is not a graph node's (it could forge any
        node's status) and a second node under a graph node's name (it could publish or
        answer as that node)."""
        from heli_2dof.ros.trust import foreign, full_name, graph_nodes, own, participants, single_writers, taken_names

        names = graph_nodes(self.ctrl_node, self.live)
        ns = self.namespace
        found = taken_names(self.node.get_node_names_and_namespaces(), names, ns)
        diagnostics = self.topic(tp.DIAGNOSTICS)
        infos_of = {topic: self.node.get_publishers_info_by_topic(topic)
                    for topic in [*map(self.topic, single_writers(self.ctrl_node)), diagnostics]}
        for contract, node in single_writers(self.ctrl_node).items():
            topic = self.topic(contract)
            found += [f"{name} on {topic}" for name in foreign(infos_of[topic], {node}, ns, self.graph_participants)]
            mine = [i for i in infos_of[topic] if own(i, {node}, ns)]
            if len(mine) > 1:
                found.append(f"{len(mine)} publishers named {full_name(mine[0])} on {topic}")
        found += [f"{name} on {diagnostics}"
                  for name in foreign(infos_of[diagnostics], names, ns, self.graph_participants)]
        if not found:  # a clean check: these participants hold only the graph's nodes
            for infos in infos_of.values():
                self.graph_participants |= participants(infos, names, ns)
        return "; ".join(dict.fromkeys(found))

    def foreign_servers(self, service: str) -> str | None:
        """'' while the only server of ``service`` (``/<node>/<name>``) is that graph node;
        None while a server's node is not known to the graph yet; else the servers outside
        it.  Their replies' writers tell the servers apart: a client takes the first answer,
        whoever sends it."""
        from heli_2dof.ros.trust import UNKNOWN_NAME, foreign, full_name, own, service_servers_topic

        node = service.rsplit("/", 2)[-2]
        infos = self.node.get_publishers_info_by_topic(service_servers_topic(service), no_mangle=True)
        found = foreign([i for i in infos if i.node_name != UNKNOWN_NAME], {node}, self.namespace)
        mine = [i for i in infos if own(i, {node}, self.namespace)]
        if len(mine) > 1:
            found.append(f"{len(mine)} servers named {full_name(mine[0])}")
        if not found and any(i.node_name == UNKNOWN_NAME for i in infos):
            return None
        return ", ".join(found)

    def _servers(self, service: str) -> bool | None:
        """True while ``service``'s only server is its graph node, None while a server's node
        is not known yet; HeliRunError naming the servers outside the graph."""
        servers = self.foreign_servers(service)
        if servers:  # an answer may be theirs
            raise UntrustedRun(f"untrusted run: a server outside the graph answers {service} ({servers}); "
                               "the run is not started")
        return None if servers is None else True

    def foreign_readers(self) -> list[str]:
        """The subscriptions outside the graph on the graph's topics, ``'/peer on /clock'``
        (they receive the run's data and change nothing it reports)."""
        from heli_2dof.ros.trust import foreign, graph_nodes

        names = graph_nodes(self.ctrl_node, self.live) | {self.node.get_name()}
        return [f"{name} on {self.topic(topic)}" for topic in tp.TYPES
                for name in foreign(self.node.get_subscriptions_info_by_topic(self.topic(topic)), names,
                                    self.namespace)]

    def note_foreign_readers(self) -> None:
        """Name on stderr the subscriptions outside the graph not named yet: asked when the
        run starts and again when it ends, so that a reader the graph learnt late, or one that
        joined during the run, is named too."""
        new = [r for r in self.foreign_readers() if r not in self.readers_named]
        self.readers_named.update(new)
        if new:
            print(f"heli run: note: subscriptions outside the graph (they receive the run's data): {'; '.join(new)}",
                  file=sys.stderr)

    def start_plant(self, timeout: float = GRAPH_TIMEOUT_S) -> None:
        """Wait until the recorder is matched on every loop topic (``/recorder/ready``) and
        every writer of the loop has matched every subscriber of the graph on its topic
        (``/<node>/matched``, :func:`heli_2dof.ros.nodes.status.serve_matched`), then call
        ``/plant_sim/start`` until the plant says its endpoints have matched."""
        deadline = time.monotonic() + timeout
        self._trigger(self.service("recorder/ready"), "the recorder is not ready", deadline)
        for name in self.writers():
            self._trigger(self.service(f"{name}/matched"), f"{name} has not matched every subscriber", deadline,
                          accept=lambda message, name=name: self._unmatched(name, message))
        self._trigger(self.service("plant_sim/start"), "plant_sim did not start", deadline)
        self.started = True

    def arm_plant(self, timeout: float = GRAPH_TIMEOUT_S) -> None:
        """Call the rig driver's ``/plant_sim/arm`` until it arms: it refuses until the
        controller's commands for the published sample come in (docs/rig.md)."""
        self._trigger(self.service("plant_sim/arm"), "the rig driver did not arm", time.monotonic() + timeout)

    def writers(self) -> dict[str, tuple[str, ...]]:
        """The loop's per-sample topics that each node of the graph publishes."""
        return {"plant_sim": (tp.CLOCK, tp.JOINT_STATES), "reference": (tp.REFERENCE,),
                self.ctrl_node: (tp.VOLTAGE_CMD, tp.CONTROLLER_STATE), "fault_injector": (tp.VOLTAGE_APPLIED,)}

    def _unmatched(self, name: str, message: str) -> str:
        """'' once the writers of node ``name`` (its ``~/matched`` answer, JSON ``{topic:
        count}``) have each matched every subscription that this node sees on their topic
        from the graph's nodes; else what is missing."""
        import json

        from heli_2dof.ros.trust import graph_nodes, own

        try:
            answer = json.loads(message)
        except ValueError:
            answer = None
        if not isinstance(answer, dict) or not all(isinstance(k, str) and isinstance(v, int)
                                                   for k, v in answer.items()):
            raise HeliRunError(f"/{name}/matched answered {message[:80]!r}: expected a JSON map of topic to "
                               "matched count")
        graph = graph_nodes(self.ctrl_node, self.live)
        missing = []
        for topic, count in answer.items():
            want = sum(1 for i in self.node.get_subscriptions_info_by_topic(topic) if own(i, graph, self.namespace))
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
                if self.check_trust:  # a node under a graph node's name, a forged status, ...
                    _check_trusted(self)
                if self._servers(service) is None:  # asked once the graph knows who answers
                    reason = f"the node of a server of {service} is not known yet"
                    self.spin_once(0.05)
                    continue
                future = client.call_async(Trigger.Request())
                self.rclpy.spin_until_future_complete(self.node, future,
                                                      timeout_sec=max(0.1, deadline - time.monotonic()))
                if self._servers(service) is None:  # a server came between
                    raise UntrustedRun(f"untrusted run: a server the graph does not know yet answers {service}; "
                                       "the run is not started")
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

    def mark_bag_untrusted(self, timeout: float = 5.0) -> None:
        """Tell the recorder (``/recorder/untrusted``) that the run is untrusted, so that its
        bag says so even when the recorder itself saw no writer outside the graph.  Best
        effort: a recorder that does not answer in ``timeout`` is left as it is."""
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, self.service("recorder/untrusted"))
        try:
            if client.wait_for_service(timeout_sec=timeout):
                future = client.call_async(Trigger.Request())
                self.rclpy.spin_until_future_complete(self.node, future, timeout_sec=timeout)
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def process_plan(ctrl_node: str, compose: str, rig: bool = False) -> list[tuple[str, tuple[str, ...]]]:
    """``[(process name, nodes it hosts)]``; a single node's process hosts ``()`` (itself).

    ``loop``: the critical path plant_sim -> controller -> fault_injector -> plant_sim and the
    reference in one container (``loop``), the recorder alone, off the loop's thread;
    ``none``: one process per node; ``all``: every node in one container."""
    if compose not in COMPOSE_MODES:
        raise HeliInputError(f"--compose: expected one of {'|'.join(COMPOSE_MODES)}, got {compose!r}")
    # The rig driver takes plant_sim's place, composed as plant_sim would be: in the loop's
    # process, the loop closes within its step (a dead or hung process leaves the card's
    # watchdog to write 0 V, docs/rig.md).
    loop = (RIG_DRIVER if rig else "plant_sim", "reference", "fault_injector", ctrl_node)
    if compose == "none":
        return [("recorder", ())] + [(n, ()) for n in loop]
    if compose == "all":
        return [("container", ("recorder", *loop))]
    return [("recorder", ()), ("loop", loop)]


def run_graph(cfg: Config, controller: str, *, mode: str, rate_hz: float | None, duration_s: float | None,
              bag: str | Path, overwrite: bool = False, domain_id: int | None = None, keep_env: bool = False,
              compose: str = DEFAULT_COMPOSE, realtime: dict | None = None, no_progress_s: float = NO_PROGRESS_S,
              frozen_params: bool = False, namespace: str = "/", live: dict | None = None, rig: bool = False,
              arm: bool = False):
    """Run the node graph once; returns ``(run_status dict, metrics dict, {process: returncode})``.

    ``live``: also start the live view (``{"port": P, "host": H, "allow_remote": bool, "parameters":
    bool}``, all but the port optional), its own process off the loop; the plant starts once its
    subscriptions are matched, and the run status's ``live_view`` is its closing line (what it
    forwarded and what slow clients dropped).  ``rig``: the rig driver in the plant's place
    (docs/rig.md); ``arm``: arm it once started.

    ``namespace``: every node, topic and service of the graph in it (``-r __ns:=``), so that
    several graphs share a domain; the bag has the contract's topic names all the same.

    There is no budget on the total wall time (a slower or busier machine only takes
    longer): the run fails when the plant shows no progress for ``no_progress_s``, with the
    name of the node that stopped answering, and at the controller's first non-finite output.

    The run status has ``parameter_changes``: the runtime parameter changes the nodes
    reported (each a dict of :func:`heli_2dof.contract.topics.describe_parameter_change`), refused
    ones included (``frozen_params``: every node refuses them); :func:`verdict` words it."""
    from heli_2dof.contract.realtime import REALTIME_KEYS, settings_from

    scn = build_scenario(cfg, controller, mode="sampled", rate_hz=rate_hz, duration_s=duration_s)  # validates
    rate, duration = scn.plant.control_rate_hz, scn.duration_s
    if rig:  # the driver's own keys, checked before any process starts
        from heli_2dof.contract.params import schema

        rig_schema = schema(RIG_DRIVER)
        for key, value in (cfg.get(RIG_DRIVER) or {}).items():
            p = rig_schema.param(key)
            if p is None:
                raise HeliInputError(f"{RIG_DRIVER}.{key}: unknown parameter; valid parameters are: "
                                     f"{', '.join(q.name for q in rig_schema.flat())}")
            p.parse(f"{RIG_DRIVER}.{key}", value)
    ctrl_node = CONTROLLER_NODE[controller]
    plan = process_plan(ctrl_node, compose, rig)
    try:
        namespace = tp.normalize_namespace(namespace)
    except ValueError as exc:
        raise HeliInputError(f"--{exc}") from None
    realtime = dict(realtime or {})
    unknown = sorted(set(realtime) - set(REALTIME_KEYS))
    if unknown:
        raise HeliInputError(f"real-time setting {unknown[0]!r}: expected one of {', '.join(REALTIME_KEYS)}")
    settings_from("heli run", realtime)  # validates (one-line error naming the setting)
    if live is not None:
        live = check_live(live)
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
                       overwrite=overwrite, env=env, realtime=realtime, no_progress_s=no_progress_s,
                       frozen_params=frozen_params, namespace=namespace, live=live, rig=rig, arm=arm)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def check_live(live: dict) -> dict:
    """The live view's section for ``live`` (heli run --live, --live-host, --live-allow-remote),
    validated before any process starts: HeliInputError naming the option."""
    from heli_2dof.contract.live import DEFAULT_HOST, check_bind

    port = live.get("port")
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise HeliInputError(f"--live: expected a TCP port in [0, 65535], got {port!r}")
    allow = bool(live.get("allow_remote", False))
    host = check_bind(live.get("host") or DEFAULT_HOST, allow, key="--live-host", option="--live-allow-remote")
    return {"host": host, "port": port, "allow_remote": allow, "parameters": bool(live.get("parameters", False))}


def _run_in(workdir: Path, cfg: Config, controller: str, ctrl_node: str, plan, *, mode: str, rate: float,
            duration: float, bag: Path, overwrite: bool, env: dict, realtime: dict, no_progress_s: float,
            frozen_params: bool = False, namespace: str = "/", live: dict | None = None, rig: bool = False,
            arm: bool = False):
    from heli_2dof.analysis.metrics import load_run, metrics

    import secrets

    run_id = secrets.token_hex(8)  # this run's heli/run status carries it (docs/security.md)
    params_file = workdir / "params.yaml"
    params_file.write_text(params_text(node_params(cfg, controller, mode=mode, rate_hz=rate, duration_s=duration,
                                                   bag=bag, overwrite=overwrite, realtime=realtime, run_id=run_id,
                                                   frozen_params=frozen_params, live=live, rig=rig)))
    graph, sup = Graph(namespace=namespace), None
    interrupted = False
    early: dict[str, int | None] = {}  # exit status of each process when the plant reported an interruption
    progress = Progress(f"{controller} {mode}", duration)
    try:
        sup = Supervisor(ctrl_node, run_id, namespace=namespace)
        sup.h = round(1e9 / rate) * 1e-9
        sup.live = live is not None
        for name, nodes in plan:
            graph.start(name, params_file, env, workdir, nodes=nodes or None)
        if live is not None:
            graph.start("live_view", params_file, env, workdir)
        _await_graph(sup, graph)
        sup.start_plant()
        if arm:
            sup.arm_plant()
        sup._progress_wall = time.monotonic()
        sup.note_foreign_readers()
        _watch_run(sup, graph, no_progress_s, progress)
        early = _finish_run(sup, graph)
    except UntrustedRun:
        sup.mark_bag_untrusted()
        raise
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        progress.close()
        _stop_graph(graph, sup, interrupted)
    status = _run_result(graph, sup, frozen_params, interrupted, early)
    if live is not None:
        from heli_2dof.contract.live import LIVE_CLOSED

        status["live_view"] = _closing_line(graph, "live_view", LIVE_CLOSED)
    check_bag_trusted(bag)
    try:
        check_bag_complete(bag, sup.run_status, mode, cfg.get("recorder", {}).get("topics"))
    except HeliRunError as exc:
        changed = changes_text(status)
        raise HeliRunError(f"{exc}{'; after ' + changed if changed else ''}") from None
    run = load_run(bag)
    reconfigured = _supervisor_text(run)
    if reconfigured is not None:  # the bag's record of the supervisor, which no status can have missed
        status.pop("supervisor", None)
        if reconfigured:
            status["supervisor"] = reconfigured
    return status, metrics(run), {c.name: c.returncode for c in graph.children}


def _supervisor_text(run) -> str | None:
    """What the controller's fault-tolerance supervisor did, from the recorded
    ``/heli/controller_state`` (its columns' last sample): '' if it never reconfigured, None
    without its columns (off, or not recorded)."""
    from heli_controller.supervisor import RECORD, status_values

    cs = run.controller_state
    if not all(name in cs and len(cs[name]) for name, _ in RECORD):
        return None
    return status_values([cs[name][-1] for name, _ in RECORD])[1]


def _await_graph(sup: "Supervisor", graph: "Graph") -> None:
    """Wait until the graph is connected (:meth:`Supervisor.graph_ready`), or fail.

    The connect timeout runs once every process has built its nodes (each logs then):
    starting Python and loading the kernels only takes longer on a loaded machine."""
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


def _watch_run(sup: "Supervisor", graph: "Graph", no_progress_s: float, progress: Progress) -> None:
    """Spin until the plant's heli/run status arrives; fail on a dead process, a refused
    command, a foreign publisher (:class:`UntrustedRun`) or ``no_progress_s`` without progress."""
    next_check = 0.0
    while sup.run_status is None:
        _check_children(graph)
        _check_commands(sup)
        if time.monotonic() >= next_check:  # a foreign publisher makes the run untrusted
            _check_trusted(sup)
            next_check = time.monotonic() + TRUST_CHECK_S
        if sup.stalled_s() > no_progress_s:
            raise HeliRunError(f"no progress for {sup.stalled_s():.0f} s at t={sup.sim_time:.3f} s: "
                               f"{sup.who_stopped()} (last log lines: {_log_tails(graph)})")
        sup.spin_once(0.05)
        progress(sup.sim_time)


def _finish_run(sup: "Supervisor", graph: "Graph") -> dict[str, int | None]:
    """After the run's status: the last checks and statuses; for a run interrupted not by
    heli run, the exit status of each process once the plant's has exited (who got the signal)."""
    _check_trusted(sup)
    early: dict[str, int | None] = {}
    if sup.run_status.get("status") == "interrupted":  # not by heli run: which process got it?
        plant = next(c for c in graph.children if "plant_sim" in c.hosts)
        try:
            plant.proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pass
        early = {c.name: c.proc.poll() for c in graph.children}
    end = time.monotonic() + 0.5  # the recorder drains its queues; the last statuses come in
    while time.monotonic() < end:
        sup.spin_once(0.05)
    _check_commands(sup)
    sup.note_foreign_readers()
    return early


def _stop_graph(graph: "Graph", sup: "Supervisor | None", interrupted: bool) -> None:
    """Stop every process and close the supervisor.  Ctrl-C at a terminal reaches the whole
    process group, and it may come twice: the graph is stopped to the end regardless (every
    node closes, the bag is complete)."""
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


def _run_result(graph: "Graph", sup: "Supervisor", frozen_params: bool, interrupted: bool,
                early: dict[str, int | None]) -> dict:
    """The run's status as heli run reports it; :class:`HeliRunError` if a process failed."""
    bad = {c.name for c in graph.children if c.returncode not in (0, -signal.SIGINT)}
    if bad:
        details = "; ".join(f"{c.name} exited {c.returncode}: {c.tail(2)}" for c in graph.children if c.name in bad)
        raise HeliRunError(f"node(s) failed: {details}")
    changes = list(sup.parameter_changes) + unreported_changes(sup.statuses, sup.parameter_changes)
    status = dict(sup.run_status, parameter_changes=changes, frozen_params=frozen_params)
    from heli_controller.supervisor import status_text  # the controller's fault-tolerance supervisor

    reconfigured = status_text(sup.statuses.get(sup.ctrl_node, (0.0, {}))[1])  # the bag's, once read, replaces it
    if reconfigured:
        status["supervisor"] = reconfigured
    if status.get("status") == "interrupted" and not interrupted:
        status["message"] = f"{status.get('message', 'interrupted')}: {_stopped_from_outside(graph, early)}"
    return status


def _closing_line(graph: Graph, name: str, marker: str) -> str:
    """The text after ``marker`` in the log of process ``name`` ('' if it logged none)."""
    child = next((c for c in graph.children if c.name == name), None)
    try:
        text = child.log.read_text(errors="replace") if child is not None else ""
    except OSError:
        return ""
    lines = [line[line.index(marker) + len(marker):] for line in text.splitlines() if marker in line]
    return lines[-1].strip() if lines else ""


def unreported_changes(statuses: dict[str, tuple[float, dict[str, str]]], changes: list[dict]) -> list[dict]:
    """The runtime parameter changes (and frozen refusals) that a node's newest status counts
    (``parameter_changes``, ``parameter_changes_frozen``) beyond those whose own status reached
    heli run (one published before heli run's reader was matched is lost): one entry per node
    and kind, so that the run's result still says so; the node's log names each change."""
    out = []
    for node, (_t, values) in sorted(statuses.items()):
        for flag, key in (("true", "parameter_changes"), ("false", "parameter_changes_frozen")):
            counted = values.get(key, "")
            seen = sum(1 for c in changes if c.get("node") == node and c.get("accepted", "true") == flag)
            if counted.isdigit() and int(counted) > seen:
                out.append({"node": node, "parameter": f"({int(counted) - seen} change(s) not reported to heli run: "
                            "the node's log names them)", "old": "?", "new": "?", "t_s": "n/a", "accepted": flag})
    return out


def changes_text(status: dict) -> str:
    """The runtime parameter changes of a run's status, on one line ('' if there were none)."""
    changes = status.get("parameter_changes") or []
    if not changes:
        return ""
    accepted = [c for c in changes if c.get("accepted", "true") == "true"]
    what = "; ".join(tp.describe_parameter_change(c) for c in changes)
    if accepted:
        return f"{len(accepted)} runtime parameter change(s): {what}"
    return f"{len(changes)} runtime parameter change(s) refused: {what}"


def verdict(status: dict) -> tuple[bool, str]:
    """``(ok, line)``: whether ``heli run`` exits 0, and the run's final status in words.

    A completed run whose parameters were changed while it ran is ``completed with runtime
    parameter changes``, naming each (its result is not that of its config); under
    ``--frozen-params`` a refused change fails the run (the parameters stayed as configured,
    and the attempt is reported).  A run that did not complete names the changes that
    preceded its end.  A completed run the controller's fault-tolerance supervisor
    reconfigured says so (``supervisor``: what it did)."""
    changed = changes_text(status)
    refused = [c for c in status.get("parameter_changes") or [] if c.get("accepted", "true") != "true"]
    if status.get("status") != "completed":
        return False, f"run did not complete: {status.get('message', '')}" + (f"; after {changed}" if changed else "")
    if refused:
        return False, (f"run failed: parameters were frozen (--frozen-params) and {changed}; the run's parameters "
                       "stayed as configured")
    reconfigured = f"; {status['supervisor']}" if status.get("supervisor") else ""
    if changed:
        return True, f"completed with {changed}; its result is not that of its config{reconfigured}"
    if reconfigured:
        return True, f"completed{reconfigured}"
    return True, "completed"


def check_bag_trusted(bag: Path) -> None:
    """HeliRunError if the recorder stopped recording at a publisher outside the graph (the
    bag's ``custom_data`` ``trust``, docs/bags.md): the run is untrusted even if the peer left
    before the supervisor's graph check saw it."""
    from heli_bag.info import bag_info, trust_line

    custom = bag_info(bag, verify=False)["custom_data"]
    if custom.get("trust") == "untrusted":
        raise HeliRunError(f"untrusted run: {trust_line(custom)}; the run's result is not reported; {bag}")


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
    # A run cut short (interrupted, an arming timeout) ends with sample `steps` published and
    # maybe answered, but not stepped: one message more per topic is that sample, not a repeat.
    ahead = 0 if run_status.get("status") in ("completed", "state_bounds") else 1
    info = bag_info(bag, verify=False)
    counts = {t["name"]: int(t["count"]) for t in info["topics"]}
    recorded = set(topics) if topics else set(tp.TYPES)
    short = [t for t in PER_STEP_TOPICS[mode] if t in recorded and counts.get(t, 0) < steps]
    if short:
        counted = losses(info["custom_data"])
        what = ", ".join(f"{t} {counts.get(t, 0)} of {steps} (stamp gaps {counted.get(t, {}).get('gaps', 'n/a')}, "
                         f"lost {counted.get(t, {}).get('lost', 'n/a')})" for t in short)
        raise HeliRunError(f"the bag is incomplete, the recorder missed samples: {what}; {bag}")
    extra = [t for t in PER_STEP_TOPICS[mode]
             if t in recorded and counts.get(t, 0) > steps + ahead + PER_STEP_AHEAD.get(t, 0)]
    if extra:
        what = ", ".join(f"{t} {counts[t]} for {steps} steps" for t in extra)
        raise HeliRunError(f"the bag holds samples more than once: {what}; {bag}")


def _log_tails(graph: Graph, limit: int = 600) -> str:
    """The last log line of every node, on one line (for errors; the logs are removed)."""
    text = " | ".join(f"{c.name}: {c.tail(1) or '(nothing logged)'}" for c in graph.children) or "none"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check_trusted(sup: Supervisor) -> None:
    """HeliRunError ``untrusted run: ...`` naming what is foreign, if anything is: a publisher
    or node outside the graph (:meth:`Supervisor.intruders`), statuses that could not be
    attributed, a heli/run status of another run, or what the recorder refused to record.
    Once the run has started, the graph's own account of its progress is added when it shows
    no progress (a peer may hide a stall)."""
    found = sup.intruders()
    if not found and sup.unattributed:
        found = f"{sup.unattributed} status(es) on {tp.DIAGNOSTICS} while a writer outside the graph was matched"
    rec = sup.statuses.get("recorder")
    if not found and rec is not None and rec[1].get("trust") == "untrusted":
        found = f"the recorder stopped recording: {rec[1].get('trust_reason', rec[1]['trust'])}"
    if found:
        stall = ""
        if sup.started and sup.stalled_s() > STATUS_STALE_S:
            stall = (f"; the graph's own statuses show no progress for {sup.stalled_s():.0f} s at "
                     f"t={sup.sim_time:.3f} s: {sup.who_stopped()}")
        raise UntrustedRun(f"untrusted run: a participant outside the graph ({found}){stall}; "
                           "the run's result is not reported")
    if sup.foreign_statuses:
        raise UntrustedRun(f"untrusted run: {sup.foreign_statuses} heli/run status(es) not from this run "
                           f"(run_id {sup.first_foreign.get('run_id', 'missing')!r}, status "
                           f"{sup.first_foreign.get('status')!r}); the run's result is not reported")


def _check_commands(sup: Supervisor) -> None:
    """The run fails at the controller's first non-finite output and at the first command
    beyond the plant's limit (docs/nodes.md, "Watchdog"), naming the change of parameters
    that preceded it, if any.  A publisher outside the graph is named first: its commands
    are not the controller's."""
    if sup.controller_failure is None and sup.limit_failure is None:
        return
    _check_trusted(sup)
    changed = changes_text({"parameter_changes": sup.parameter_changes})
    after = f"; after {changed}" if changed else ""
    if sup.controller_failure is not None:
        raise HeliRunError(f"the controller gave no finite command: {sup.controller_failure}{after}")
    raise HeliRunError(f"a command exceeds the plant's limit: {sup.limit_failure}{after}")


def _what(c: Child) -> str:
    return f"process {c.name}" + (f" ({', '.join(c.nodes)})" if c.nodes else "") + f", pid {c.proc.pid}"


#: Exit statuses of a node process that a signal stopped: its nodes close and it exits 0
#: (run_nodes), or the signal's default action ended it.
STOPPED_STATUSES = (0, -signal.SIGINT, -signal.SIGTERM, -signal.SIGHUP, -signal.SIGKILL)


def _stopped_from_outside(graph: Graph, early: dict[str, int | None]) -> str:
    """Which process ended the run by exiting (the plant reported the run interrupted), as
    ``early`` found them: by name, nodes, pid and exit status."""
    gone = [c for c in graph.children if early.get(c.name) is not None]
    if not gone:
        plant = next(c for c in graph.children if "plant_sim" in c.hosts)
        return f"the {_what(plant)} was stopped by a signal that heli run did not send"
    return "; ".join(f"the {_what(c)} was stopped by a signal that heli run did not send (exit status "
                     f"{early[c.name]})" for c in gone)


def _check_children(graph: Graph) -> None:
    dead = graph.failed()
    if dead:
        c = dead[0]
        rc = c.proc.returncode
        if rc in STOPPED_STATUSES:
            raise HeliRunError(f"run interrupted: the {_what(c)} was stopped by a signal that heli run did not "
                               f"send (exit status {rc}): {c.tail(3)}")
        what = c.name if not c.nodes else f"{c.name} ({', '.join(c.nodes)})"
        raise HeliRunError(f"{what} exited early with status {rc}: {c.tail(3)}")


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
    raise ``KeyboardInterrupt`` in the main thread, so the same clean-up runs for each.  Each
    is remembered (:func:`heli_common.interrupts.install_stop_signals`): one that came where
    Python could not raise it (an import's module-lock callback, a finaliser) is raised again
    at the next :meth:`Supervisor.spin_once`."""
    interrupts.install_stop_signals()


def start_main(argv: list[str] | None = None) -> int:
    """Console script ``heli_start``: the start-up handshake of ``heli run`` for ``ros2 launch``.

    Waits until every node of the graph is discovered on every loop topic (by node name, in
    heli_start's own namespace: ``--ros-args -r __ns:=/rig1``), then calls ``plant_sim/start``
    until the plant reports its endpoints matched.  The plant is launched with ``autostart:
    false``, so no sample is published before the controller, the fault injector, the
    reference and the recorder are all there.  Exit 1 with one line naming the nodes that
    are missing if the graph does not connect within ``--timeout`` s, at once if a node that
    was seen leaves the graph (its process died).

    With ``--wait-for-end`` it then waits for the run's final ``heli/run`` status and exits
    0 if the run completed, 1 otherwise or if the plant makes no progress for
    :data:`NO_PROGRESS_S` (naming the node that stopped answering): the launch file ends the
    launch when heli_start exits."""
    import argparse

    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    ap = argparse.ArgumentParser(prog="heli_start", description=start_main.__doc__.splitlines()[0])
    ap.add_argument("--controller", default="adaptive_controller", choices=("adaptive_controller", "lqr_controller"))
    ap.add_argument("--timeout", type=float, default=GRAPH_TIMEOUT_S)
    ap.add_argument("--wait-for-end", action="store_true",
                    help="after the start, wait for the end of the run; exit 0 only if it completed")
    ap.add_argument("--arm", action="store_true", help="the rig driver: arm it after the start (docs/rig.md)")
    args, _ros = ap.parse_known_args(argv[:len(argv) - len(ros_args)])
    stop_on_signals()
    sup = None
    try:
        sup = Supervisor(args.controller, args=["heli_start", *ros_args])
        deadline = time.monotonic() + args.timeout
        while True:
            missing = sup.missing()
            if not missing:
                break
            if sup.left() or time.monotonic() > deadline:
                what = "a node of the graph died" if sup.left() else \
                    f"the node graph did not connect within {args.timeout:g} s"
                print(f"heli_start: error: {what}: {missing}", file=sys.stderr)
                return 1
            sup.spin_once(0.1)
        sup.start_plant(max(1.0, deadline - time.monotonic()))
        print("heli_start: graph connected; plant_sim/start called", file=sys.stderr)
        if args.arm:
            sup.arm_plant(max(1.0, deadline - time.monotonic()))
            print("heli_start: plant_sim/arm called: the rig driver is armed", file=sys.stderr)
        if not args.wait_for_end:
            return 0
        sup._progress_wall = time.monotonic()
        while sup.run_status is None:
            if sup.stalled_s() > NO_PROGRESS_S:
                print(f"heli_start: error: no progress for {sup.stalled_s():.0f} s: {sup.who_stopped()}",
                      file=sys.stderr)
                return 1
            sup.spin_once(0.1)
        status, message = sup.run_status.get("status", ""), sup.run_status.get("message", "")
        print(f"heli_start: run {status or 'ended'}" + (f": {message}" if message and message != status else ""),
              file=sys.stderr)
        return 0 if status == "completed" else 1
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
