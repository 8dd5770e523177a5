"""The ``reference`` node: yd(t), yd'(t), yd''(t) on ``/heli/reference`` for every ``/clock``.

Each ``/clock`` message (sim time t_k, published by the plant for sample k) is answered with
one ``trajectory_msgs/JointTrajectory`` stamped t_k whose single point holds yd, yd' and yd''
(:func:`heli_2dof.contract.messages.reference`).  The reference is evaluated at the scalar
``t = stamp_ns * 1e-9``, exactly as :func:`heli_2dof.sim.loop.run_sampled` does, so lockstep
runs are bit-identical to ``heli sim --mode sampled``.

Preview (``preview``, default true; docs/nodes.md "Time and stepping").  The reference is a
function of time only, so with each ``/clock`` the node also publishes the reference of the
next sample, stamped ``t_k + step`` (``step``: the shortest positive difference seen between
two successive clocks, the sample period once the plant has stepped once).  The controller
then holds the reference of sample k+1 before the plant's state k+1 arrives, and the
reference's hop is off the loop's critical path (lockstep) and cannot make a real-time
sample wait.  A clock whose stamp went out ahead is not answered again; a repeated clock
(arming, a lockstep resend) is answered again, with its preview.

Parameters: ``type`` and the union of the keys of all reference types
(:data:`heli_reference.references.REFERENCE_SCHEMA`), all read-only.  Only the keys given
explicitly (params file or ``-p``) are passed to
:func:`~heli_reference.references.reference_from_config`, so a key that does not belong to
the chosen type is an error there, and each type keeps its own defaults (``amplitude_deg``
defaults to [10, 15] for ``sine`` but [4, 6] for ``multisine``); the keys of the chosen type
are declared with those defaults, the other types' keys with the first type's.
"""

from __future__ import annotations

from rosgraph_msgs.msg import Clock as ClockMsg
from trajectory_msgs.msg import JointTrajectory

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.ros.nodes.inputs import InputRejected, all_finite
from heli_2dof.ros.nodes.parameters import SchemaNode, given_values, plain
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.ros.nodes.inputs import GuardedInputs, Wire
from heli_2dof.ros.nodes.status import StampClock, StatusReporter, serve_matched
from heli_2dof.contract.params import schema
from heli_2dof.contract.realtime import settings_from
from heli_reference.references import REFERENCE_SCHEMA, reference_from_config

NODE_NAME = "reference"
SECTION = "reference"

#: ``type`` and every key of every reference type (heli_reference.references.REFERENCE_SCHEMA).
SCHEMA = schema(SECTION)


def parse_clock(msg: ClockMsg) -> int:
    """``/clock`` -> sim time in integer ns, or :class:`InputRejected`."""
    t = msg.clock
    if not 0 <= int(t.nanosec) < 1_000_000_000:
        raise InputRejected(f"clock: nanosec {t.nanosec} out of [0, 1e9)")
    return m.stamp_ns(t)


class ReferenceNode(SchemaNode):
    """Answers each ``/clock`` with the reference at that time and, with ``preview``, at the next sample."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        node_keys = SCHEMA.node_keys()  # rclpy's and the real-time settings: not the reference's
        given = {k: v for k, v in given_values(self).items() if k not in node_keys}
        # As `heli sim` reads the section: only the given keys, so a key of another type is an
        # error and each type keeps its own defaults (which are also the declared ones).
        self.reference = reference_from_config(given, SECTION)
        own = REFERENCE_SCHEMA.section(self.reference.kind).params
        values = self.declare_schema(SECTION, SCHEMA.flat(), defaults={p.name: p.plain(p.default) for p in own})
        self.rt_settings = settings_from(SECTION, values)
        self.reference(0.0)  # compiled kernels ready before the first /clock (as the plant and controllers)
        self.preview = bool(values["preview"])
        self.published = 0
        self.published_ahead = 0
        self.non_finite = 0
        self._clock_ns: int | None = None  # the newest /clock's stamp
        self._step_ns: int | None = None  # the shortest positive step between two successive clocks
        self._ahead_ns: int | None = None  # the stamp last published ahead of its clock
        # built once as CDR bytes, refilled per sample (heli_2dof.contract.messages.RawSample)
        self._raw = m.RawSample.of(tp.REFERENCE)
        self.stamp_clock = StampClock(self)  # sim time from the /clock it answers: no second /clock reader
        self.inputs = GuardedInputs(self)
        self.pub = self.create_publisher(JointTrajectory, tp.relative(tp.REFERENCE), QOS_OUT)
        serve_matched(self, self.pub)
        self.inputs.subscribe(ClockMsg, tp.relative(tp.CLOCK), Wire(ClockMsg, parse_clock, tp.CLOCK, lambda ns, v: ns), self._on_clock, QOS_LOOP)
        self.status = StatusReporter(self, self.inputs, self._counters, warn_keys=("non_finite",))
        self.get_logger().info(f"reference {self.reference!r}")

    def _counters(self) -> dict[str, object]:
        return {"published": self.published, "published_ahead": self.published_ahead, "non_finite": self.non_finite}

    def _on_clock(self, ns: int) -> None:
        self.stamp_clock.stamp(ns)
        repeat = ns == self._clock_ns
        if self._clock_ns is not None and ns > self._clock_ns:
            step = ns - self._clock_ns
            if self._step_ns is None or step < self._step_ns:
                self._step_ns = step
        self._clock_ns = ns
        if repeat or ns != self._ahead_ns:  # not already out as the previous clock's preview
            self._publish(ns)
        if self.preview and self._step_ns is not None:
            ahead = ns + self._step_ns
            if (repeat or ahead != self._ahead_ns) and self._publish(ahead):
                self._ahead_ns = ahead
                self.published_ahead += 1

    def _publish(self, ns: int) -> bool:
        t = ns * 1e-9  # a Python float: scalar evaluation, as run_sampled does
        yd, yd_dot, yd_ddot = self.reference(t)
        if not all_finite(yd, yd_dot, yd_ddot):
            self.non_finite += 1
            self.get_logger().error(f"non-finite reference at t={t:.6f} s; not published", throttle_duration_sec=2.0)
            return False
        self.pub.publish(self._raw.fill(ns, (float(yd[0]), float(yd[1]), float(yd_dot[0]), float(yd_dot[1]),
                                             float(yd_ddot[0]), float(yd_ddot[1]))))
        self.published += 1
        return True

    def close(self) -> None:
        self.status.close()


def main() -> None:
    node_main(ReferenceNode)


if __name__ == "__main__":
    main()

