"""``live_view``: serve the graph's topics over the Foxglove WebSocket protocol (docs/nodes.md).

``ros2 run heli_2dof live_view [--ros-args -p port:=8765]`` and ``heli run --live [PORT]``.
Foxglove (app or browser) connects to ``ws://127.0.0.1:PORT`` and sees one channel per topic
of :data:`LIVE_TOPICS`, each with its ``ros2msg`` schema (the definition a bag carries,
:func:`heli_bag.schema.message_definition`) and its CDR payload as received: the
subscriptions are ``raw=True`` like the recorder's, so the bytes on the WebSocket are the
bytes on DDS.  A message's log time is its sample time (the stamp at the start of the CDR,
:func:`heli_2dof.ros.nodes.recorder.cdr_stamp_ns`), so a panel's time axis is the run's.

Off the loop's path: the node is its own process (``nice`` 10: on a machine with few cores the
loop's processes get the CPU first; ``scheduling: idle``: SCHED_IDLE, the CPU only when no
other process wants it) and only reads.  Its subscriptions are
reliable keep-last (the writers' keep-last history is never blocked by a slow reader); a
message goes to the SDK's per-client queue (``message_backlog``) without waiting, and a
client that reads too slowly loses the oldest messages of its own queue, never the loop's
time.  What was dropped is counted: ``client_overflows`` (the SDK's reports of a client queue
that filled: from then on its oldest messages are dropped; the SDK reports the overflow, not
how many messages it dropped), ``overflowed_clients`` (how many clients overflowed) and
``gaps_total`` (samples missing between consecutive stamps of a per-sample topic: what this
node itself missed).  They are in its ``heli/live_view`` status on ``/diagnostics`` and in its
last log line.

Binding: ``host`` is a loopback address unless ``allow_remote`` is true; the protocol has
no authentication (docs/security.md, "The live view").
"""

from __future__ import annotations

import errno
import logging
import os
import re
import threading
from collections import Counter
from typing import Any

from heli_2dof.contract import topics as tp
from heli_2dof.contract.live import LIVE_CLOSED, check_bind
from heli_2dof.ros.nodes.qos import QOS_RECORD
from heli_2dof.ros.nodes.inputs import GuardedInputs
from heli_2dof.ros.nodes.parameters import SchemaNode
from heli_2dof.ros.nodes.status import StatusReporter
from heli_2dof.ros.nodes.spin import drain, node_main
from heli_2dof.ros.nodes.recorder import cdr_stamp_ns
from heli_2dof.contract.params import LIVE_TOPICS, schema
from heli_bag.schema import message_class, message_definition
from heli_common.errors import ConfigError

NAME = "live_view"
SCHEMA = schema(NAME)
#: The topics with one message per sample of the loop (gaps are counted on them).
_PER_SAMPLE = frozenset({tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED, tp.CONTROLLER_STATE})
#: The live view's process yields the CPU to the loop's on a machine with few cores: ``nice`` 10.
NICENESS = 10
#: How long :meth:`LiveView.close` waits for the server to stop (its clients to take their queues).
STOP_WAIT_S = 2.0
#: How the SDK reports that a client's queue is full and its oldest messages are being dropped
#: (its log, logger ``foxglove``); it reports each overflow once, not each message dropped.
_FULL_RE = re.compile(r"outbox for client (\S+) full")
#: The SDK's log filter (``FOXGLOVE_LOG_LEVEL``, read when its logging starts): errors, and the
#: overflow reports.  The SDK logs through Python's ``logging``, so a record from one of its own
#: threads waits for the GIL, which the executor's thread holds while it calls into the SDK
#: (``Channel.log``): a wait that can deadlock the process.  The overflow reports come on the
#: thread that logs a message; the SDK's own threads log its errors only.
SDK_LOG_FILTER = "error,foxglove::websocket::connected_client::send_lossy=info"


def first_of_interval(t: int, last: int | None, interval_ns: int, period_ns: int) -> bool:
    """Stamp ``t`` [ns] is the first of its ``interval_ns`` interval (``forward_hz``): on the
    loop's sample grid (``period_ns`` > 0), the sample whose stamp is, so that every topic
    forwards the same samples and one that was missed is not replaced by the next; without
    the grid, the first received after ``last`` (None: nothing received yet)."""
    if period_ns:
        return t // interval_ns != (t - period_ns) // interval_ns
    return last is None or t // interval_ns != last // interval_ns


class _OverflowCounter(logging.Handler):
    """Counts the SDK's reports of a full client queue, and the clients they name.

    The SDK logs from the thread that logs a message (the executor's, inside ``Channel.log``)
    and from its own threads: no lock is taken here (``handle`` without the handler's lock,
    a list append under the GIL), so a report never waits for another thread."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.reports: list[str] = []

    def handle(self, record: logging.LogRecord) -> bool:
        self.emit(record)
        return True

    def emit(self, record: logging.LogRecord) -> None:
        match = _FULL_RE.search(record.getMessage())
        if match is not None:
            self.reports.append(match.group(1))


class LiveView(SchemaNode):
    """Raw subscriptions to the graph's topics, each logged to a Foxglove channel."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NAME, **kwargs)
        import foxglove
        from foxglove import Channel, Schema

        p = self.declare_schema(NAME, SCHEMA.flat())
        for param in SCHEMA.node:
            p[param.name] = param.parse(f"{NAME}.{param.name}", p[param.name])
        host = check_bind(p["host"], p["allow_remote"])
        rate = p["control_rate_hz"]
        self.period_ns = int(round(1e9 / rate)) if rate > 0 else 0
        self.interval_ns = int(round(1e9 / p["forward_hz"])) if p["forward_hz"] > 0 else 0
        self.counts: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.thinned: Counter[str] = Counter()
        self._last: dict[str, int] = {}
        self.overflows = _OverflowCounter()
        sdk_log = logging.getLogger("foxglove")
        sdk_log.addHandler(self.overflows)
        sdk_log.setLevel(logging.INFO)
        sdk_log.propagate = False
        os.environ["FOXGLOVE_LOG_LEVEL"] = SDK_LOG_FILTER
        foxglove.set_log_level(logging.INFO)
        self.inputs = GuardedInputs(self)
        self.guard = self.inputs.guard
        self._channels: dict[str, Any] = {}
        self._subs = []
        for topic in p["topics"]:
            name = tp.contract_name(self.resolve_topic_name(tp.relative(topic)), self.get_namespace())
            if name in self._channels:
                continue
            type_name = tp.TYPES[topic]
            self._channels[name] = Channel(name, message_encoding="cdr", schema=Schema(
                name=type_name, encoding="ros2msg", data=message_definition(type_name).encode()))
            self.inputs.topics.append(name)
            self._subs.append((self.create_subscription(message_class(type_name), tp.relative(topic),
                                                        self._callback_for(name, topic in _PER_SAMPLE), QOS_RECORD,
                                                        raw=True), name))
        self.parameters = None
        served: dict[str, Any] = {}
        if p["parameters"]:
            from foxglove.websocket import Capability

            from heli_2dof.ros.nodes.live_params import ParameterBridge

            self.parameters = ParameterBridge(self, p["parameter_nodes"])
            served = {"capabilities": [Capability.Parameters], "server_listener": self.parameters}
        try:
            self.server = foxglove.start_server(name="heli_2dof", host=host, port=p["port"],
                                                message_backlog_size=p["message_backlog"], **served)
        except Exception as exc:  # noqa: BLE001 - the SDK's error (port taken, address not local)
            raise ConfigError(f"{NAME}.port: cannot serve on {host}:{p['port']}: {exc}") from None
        self.port = self.server.port
        if p["scheduling"] == "idle":
            idle_threads()  # the SDK's threads exist now; threads they start later inherit the class
        if self.parameters is not None:
            self.parameters.server = self.server
        self.status = StatusReporter(self, self.inputs, self.counters, warn_keys=("client_overflows", "gaps_total"))
        self.get_logger().info(f"serving {len(self._channels)} topics on ws://{host}:{self.port} "
                               f"(Foxglove WebSocket): {', '.join(self._channels)}"
                               + (f"; the parameters of {', '.join(self.parameters.clients)}" if self.parameters else ""))

    def _callback_for(self, name: str, per_sample: bool):
        channel = self._channels[name]

        def on_message(data: bytes) -> None:
            try:
                t = cdr_stamp_ns(data)
            except ValueError as exc:
                self.guard.reject(name, str(exc))
                return
            if per_sample:
                last = self._last.get(name)
                if last is not None and t <= last:
                    return  # a lockstep resend (or an arming ping) of a sample already served
                if last is not None and self.period_ns and t > last + self.period_ns:
                    self.gaps[name] += (t - last) // self.period_ns - 1
                self._last[name] = t
                if self.interval_ns and not first_of_interval(t, last, self.interval_ns, self.period_ns):
                    self.thinned[name] += 1
                    return
            channel.log(data, log_time=t)
            self.counts[name] += 1

        return on_message

    def counters(self) -> dict[str, str]:
        reports = list(self.overflows.reports)
        return {"port": str(self.port), "forwarded": str(sum(self.counts.values())),
                "client_overflows": str(len(reports)), "overflowed_clients": str(len(set(reports))),
                "gaps_total": str(sum(self.gaps.values())) if self.period_ns else "n/a",
                "thinned": str(sum(self.thinned.values())) if self.interval_ns else "n/a",
                "parameter_sets": str(self.parameters.sets) if self.parameters else "n/a",
                "parameter_sets_refused": str(self.parameters.refused) if self.parameters else "n/a"}

    def close(self) -> None:
        """Forward what the subscriptions hold (a live view at a lower priority stops behind
        the graph: the run's last samples reach the clients too), stop serving (clients are
        disconnected); the final status and one log line."""
        server = getattr(self, "server", None)
        if server is None:
            return
        drain(self, self._subs)
        self.server = None
        self.status.close()
        # The SDK's stop waits for every client to take what it has queued: a client that
        # never reads would hold the node for ever.  It gets STOP_WAIT_S; the process exits anyway.
        stopper = threading.Thread(target=server.stop, name="live_view stop", daemon=True)
        stopper.start()
        stopper.join(STOP_WAIT_S)
        c = self.counters()
        text = (f"{LIVE_CLOSED}{c['forwarded']} messages forwarded; {c['client_overflows']} client queue "
                f"overflow(s) in {c['overflowed_clients']} client(s) (their oldest messages dropped); "
                f"{c['gaps_total']} samples missed"
                + (f"; {c['thinned']} thinned out (forward_hz {1e9 / self.interval_ns:g})" if self.interval_ns else "")
                + (f"; {c['parameter_sets']} parameter change(s) set, {c['parameter_sets_refused']} refused "
                   f"(the parameter panel)" if self.parameters else "")
                + ("; a client that does not read was left connected at exit" if stopper.is_alive() else ""))
        if self.context.ok():
            self.get_logger().info(text)
        else:
            import sys

            print(f"[INFO] [{self.get_name()}]: {text}", file=sys.stderr, flush=True)


def idle_threads() -> None:
    """Every thread of this process in the SCHED_IDLE class: it runs only when no thread of the
    normal class wants the CPU (threads created later inherit the class of their creator)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_IDLE, os.sched_param(0))
        except OSError as exc:  # a thread that ended meanwhile; lowering the class needs no privilege
            if exc.errno != errno.ESRCH:
                raise ConfigError(f"{NAME}.scheduling: idle: cannot set SCHED_IDLE: {exc.strerror}") from None


def main() -> None:
    """Console script ``live_view`` (``ros2 run heli_2dof live_view``): the node in its own
    process, at a lower scheduling priority (:data:`NICENESS`) than the loop's processes."""
    try:
        os.nice(NICENESS)
    except OSError:  # a priority the OS refuses: the process runs at the one it has
        pass
    node_main(LiveView)


if __name__ == "__main__":
    main()
