"""The ``fault_injector`` node: ``/heli/voltage_cmd`` -> actuator faults -> ``/heli/voltage_applied``.

Each command u (stamp t_k) is answered with ``u_f = faults.apply(t_k, u)`` on
``/heli/voltage_applied`` with the same stamp, ``t_k = stamp_ns * 1e-9`` (bit-identical to
:func:`heli_2dof.sim.loop.run_sampled`).  ``/heli/fault_state`` carries
``faults.describe(t_k, u)`` (:func:`heli_2dof.contract.messages.fault_state`) every 0.1 s of sim time
and whenever the set of active faults changes, exactly as :mod:`heli_2dof.sim.record` writes it
offline; nothing is published there when no fault is configured.

Parameters: the nested fault groups ``faults.<name>.<key>`` of the params file, validated by
:func:`~heli_faults.faults.faultset_from_config` and declared read-only from the file, each
with the descriptor of its key in :data:`heli_faults.faults.FAULT_SCHEMA`.  No fault parameters means no faults.

Latched state (the value a ``stuck`` fault holds) lasts for the life of the node, which is
one run: it is never cleared by a message.  A command stamped earlier than the newest one
seen (out of order: a re-sent, delayed or foreign message) is answered with the faults
applied at its own stamp, and counted as ``out_of_order``; it does not reset anything, so a
peer cannot clear a stuck actuator by sending an old stamp.
"""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_common.errors import ConfigError
from heli_2dof.ros.nodes.inputs import GuardedInputs, voltage_wire
from heli_2dof.ros.nodes.status import StampClock, StatusReporter, serve_matched
from heli_2dof.ros.nodes.inputs import all_finite
from heli_2dof.ros.nodes.parameters import SchemaNode, given_values
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT, QOS_STATUS
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.contract.params import schema
from heli_2dof.contract.realtime import REALTIME_KEYS, settings_from
from heli_2dof.sim.record import FAULT_STATE_RATE_HZ
from heli_faults.faults import faultset_from_config

NODE_NAME = "fault_injector"
SECTION = "fault_injector"
PREFIX = "faults."
#: Nested groups faults.<name>.<key>, each typed by heli_faults.faults.FAULT_SCHEMA.
SCHEMA = schema(SECTION)
#: /heli/fault_state period in sim time (10 Hz, as heli_2dof.sim.record).
FAULT_STATE_PERIOD_NS = int(1e9 / FAULT_STATE_RATE_HZ)


def _unknown(name: str) -> str:
    return (f"{SECTION}: unknown parameter {name!r}; valid parameters are faults.<name>.<key> and "
            f"{', '.join(REALTIME_KEYS)} (docs/parameters.md)")


class FaultInjectorNode(SchemaNode):
    """Applies the configured actuator faults to every command."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        node_keys = SCHEMA.node_keys()  # rclpy's and the real-time settings: not the faults'
        given = {k: v for k, v in given_values(self).items() if k not in node_keys}
        unknown = sorted(k for k in given if not k.startswith(PREFIX))
        if unknown:
            raise ConfigError(_unknown(unknown[0]))
        # The fault groups first, as `heli sim` checks them (types, required keys, end_s > start_s).
        self.faults = faultset_from_config(given, SECTION)
        values = self.declare_schema(SECTION, SCHEMA.node, nested=SCHEMA.param, nested_prefix=PREFIX, unknown=_unknown)
        self.rt_settings = settings_from(SECTION, values)
        self._raw = m.RawSample.of(tp.VOLTAGE_APPLIED)  # CDR bytes, refilled per command
        self.faults.apply(0.0, np.zeros(2))  # compiled kernels ready before the first command,
        self.faults.reset()  # and nothing latched by that call
        self.commands = 0
        self.non_finite = 0
        self.out_of_order = 0
        self._last_ns: int | None = None
        self._next_fault_ns = 0
        self._last_active: tuple[str, ...] | None = None
        self.stamp_clock = StampClock(self)  # sim time from the commands' stamps: no /clock reader
        self.inputs = GuardedInputs(self)
        self.pub = self.create_publisher(JointState, tp.relative(tp.VOLTAGE_APPLIED), QOS_OUT)
        serve_matched(self, self.pub)
        self.fault_pub = self.create_publisher(DiagnosticArray, tp.relative(tp.FAULT_STATE), QOS_STATUS)
        self.inputs.subscribe(JointState, tp.relative(tp.VOLTAGE_CMD), voltage_wire(tp.VOLTAGE_CMD), self._on_command, QOS_LOOP)
        self.status = StatusReporter(self, self.inputs, self._counters, warn_keys=("non_finite",))
        names = ", ".join(f"{f.name} ({f.kind})" for f in self.faults.faults) or "none"
        self.get_logger().info(f"faults: {names}")

    def _counters(self) -> dict[str, object]:
        return {"commands": self.commands, "non_finite": self.non_finite, "out_of_order": self.out_of_order,
                "faults": len(self.faults)}

    def _on_command(self, value: tuple[int, np.ndarray]) -> None:
        ns, u = value
        self.stamp_clock.stamp(ns)
        if self._last_ns is not None and ns < self._last_ns:
            self.out_of_order += 1  # answered below; latched values are kept (module docstring)
        else:
            self._last_ns = ns
        t = ns * 1e-9
        u_f = self.faults.apply(t, u)
        if not all_finite(u_f):
            self.non_finite += 1
            self.get_logger().error(f"non-finite faulty command at t={t:.6f} s; applying 0 V",
                                    throttle_duration_sec=2.0)
            u_f = np.zeros(2)
        self.pub.publish(self._raw.fill(ns, (float(u_f[0]), float(u_f[1]))))
        self.commands += 1
        if len(self.faults):
            active = tuple(self.faults.active(t))
            if ns >= self._next_fault_ns or active != self._last_active:
                self.fault_pub.publish(m.fault_state(ns, self.faults.describe(t, u)))
                self._next_fault_ns, self._last_active = ns + FAULT_STATE_PERIOD_NS, active

    def close(self) -> None:
        self.status.close()


def main() -> None:
    node_main(FaultInjectorNode)


if __name__ == "__main__":
    main()
