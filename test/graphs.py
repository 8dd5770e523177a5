"""An in-test rclpy probe node and the node processes of a graph test, started as `heli run`
starts them (heli_2dof.ros.launcher.Graph) on the session's private domain."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from diagnostic_msgs.msg import DiagnosticArray

from heli_2dof.contract import topics as tp
from heli_2dof.ros.launcher import Child, Graph
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_STATUS

#: Deadline for a graph to come up and connect on a loaded machine.
UP_TIMEOUT_S = 30.0


@dataclass
class Status:
    rx: float  # time.monotonic() when the probe received it
    name: str
    level: int
    message: str
    values: dict[str, str]

    def num(self, key: str) -> float:
        v = self.values.get(key, "n/a")
        return float(v) if v not in ("n/a", "") else math.nan


class Probe:
    """An in-test rclpy node (own context), spun in a background thread.

    Collects ``/diagnostics`` statuses and whatever topics :meth:`watch` subscribes to, and
    the node names on the domain (``names_seen``: the most of each seen at once), so that a
    failure caused by another session's nodes on the same ROS_DOMAIN_ID can be recognised.
    """

    def __init__(self, name: str):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.statuses: list[Status] = []
        self.messages: dict[str, list[tuple[float, Any]]] = {}
        self.names_seen: dict[str, int] = {}
        self.node.create_subscription(DiagnosticArray, tp.DIAGNOSTICS, self._on_diag, QOS_STATUS)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{name}-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        next_scan = 0.0
        while not self._stop.is_set() and self.context.ok():
            try:
                self._executor.spin_once(timeout_sec=0.05)
                if time.monotonic() >= next_scan:
                    next_scan = time.monotonic() + 0.5
                    names = self.node.get_node_names()
                    for n in set(names):
                        self.names_seen[n] = max(self.names_seen.get(n, 0), names.count(n))
            except Exception:  # noqa: BLE001 - shutting down
                if self._stop.is_set():
                    return
                raise

    def _on_diag(self, msg: DiagnosticArray) -> None:
        now = time.monotonic()
        for st in msg.status:
            self.statuses.append(Status(now, st.name, int.from_bytes(st.level, "little") if isinstance(st.level, bytes)
                                        else int(st.level), st.message, {kv.key: kv.value for kv in st.values}))

    def watch(self, topic: str, msg_type, qos=QOS_LOOP):
        store = self.messages.setdefault(topic, [])
        return self.node.create_subscription(msg_type, topic, lambda msg: store.append((time.monotonic(), msg)), qos)

    def latest(self, name: str, since: float = -math.inf) -> Status | None:
        for st in reversed(list(self.statuses)):
            if st.name == name and st.rx >= since:
                return st
        return None

    def history(self, name: str, since: float = -math.inf) -> list[Status]:
        return [st for st in list(self.statuses) if st.name == name and st.rx >= since]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        try:
            self._executor.shutdown(timeout_sec=5)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()


KNOWN_NODES = {"plant_sim", "reference", "fault_injector", "adaptive_controller", "lqr_controller", "recorder",
               "heli_run_supervisor"}


@dataclass
class Nodes:
    """Node processes of one test, started as ``heli run`` starts them (launcher.Graph)."""

    tmp: Path
    env: dict[str, str]
    graph: Graph = field(default_factory=Graph)

    def params_file(self, params: dict, name: str = "params.yaml") -> Path:
        path = self.tmp / name
        path.write_text(yaml.safe_dump(params, sort_keys=False))
        return path

    def start(self, name: str, params_file: Path, log_dir: Path | None = None) -> Child:
        log_dir = log_dir or self.tmp / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        return self.graph.start(name, params_file, self.env, log_dir)

    def check_alive(self, *allowed_dead: Child) -> None:
        for c in self.graph.children:
            if c not in allowed_dead and c.proc.poll() is not None:
                raise AssertionError(f"{c.name} (pid {c.proc.pid}) exited with {c.proc.returncode}:\n{c.tail(20)}")

    def logs(self) -> str:
        return "\n".join(f"--- {c.name} (pid {c.proc.pid}, rc {c.proc.poll()}):\n{c.tail(15)}" for c in self.graph.children)

