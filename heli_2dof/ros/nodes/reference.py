"""The ``reference`` node: yd(t), yd'(t), yd''(t) on ``/heli/reference`` for every ``/clock``.

Each ``/clock`` message (sim time t_k, published by the plant for sample k) is answered with
one ``trajectory_msgs/JointTrajectory`` stamped t_k whose single point holds yd, yd' and yd''
(:func:`heli_2dof.ros.messages.reference`).  The reference is evaluated at the scalar
``t = stamp_ns * 1e-9``, exactly as :func:`heli_2dof.sim.loop.run_sampled` does, so lockstep
runs are bit-identical to ``heli sim --mode sampled``.

Parameters: ``type`` and the union of the keys of all reference types
(:mod:`heli_reference.references`), all read-only.  Only ``type`` and the keys given
explicitly (params file or ``-p``) are passed to
:func:`~heli_reference.references.reference_from_config`, so a key that does not belong to
the chosen type is an error there, and each type keeps its own defaults (``amplitude_deg``
defaults to [10, 15] for ``sine`` but [4, 6] for ``multisine``).
"""

from __future__ import annotations

from rosgraph_msgs.msg import Clock as ClockMsg
from trajectory_msgs.msg import JointTrajectory

from heli_2dof.ros import messages as m
from heli_2dof.ros import topics as tp
from heli_2dof.ros.nodes.common import QOS_LOOP, QOS_OUT, InputRejected, ParamSpec, all_finite, declare, node_main
from heli_2dof.ros.nodes.common import GuardedInputs, StatusReporter, explicit_overrides
from heli_2dof.ros.rt import REALTIME_KEYS, REALTIME_SPECS, settings_from
from heli_reference.references import REFERENCE_TYPES, reference_from_config
from rclpy.node import Node

NODE_NAME = "reference"
SECTION = "reference"

_TYPES = ", ".join(REFERENCE_TYPES)
_RO = dict(read_only=True)

#: Every key of every reference type (heli_reference.references._SPECS); the defaults are
#: those of the sine type where keys are shared, and otherwise of the type that has the key.
SPECS = (
    ParamSpec("type", "sine", f"reference type: one of {_TYPES}", constraints=f"one of {_TYPES}", **_RO),
    ParamSpec("amplitude_deg", [10.0, 15.0], "amplitude [pitch, yaw] in deg (all types; default [4, 6] for multisine, "
              "per component)", constraints="2 finite numbers", **_RO),
    ParamSpec("offset_deg", [0.0, 0.0], "offset [pitch, yaw] in deg (all types)", constraints="2 finite numbers", **_RO),
    ParamSpec("frequency_rad_s", [1.0, 1.0], "sine: angular frequency [pitch, yaw] in rad/s",
              constraints="2 positive finite numbers", **_RO),
    ParamSpec("phase_rad", [0.0, 0.0], "sine: phase [pitch, yaw] in rad", constraints="2 finite numbers", **_RO),
    ParamSpec("step_time_s", 1.0, "step: time at which the blend starts, s", low=0.0, **_RO),
    ParamSpec("rise_time_s", 1.0, "step, square: duration of the quintic blend, s (square: < period_s / 2)",
              low=0.0, **_RO),
    ParamSpec("period_s", 10.0, "square: period, s", low=0.0, **_RO),
    ParamSpec("frequencies_rad_s", [0.5, 1.0, 2.0], "multisine: component frequencies in rad/s (shared by both axes)",
              constraints="a list of positive finite numbers", **_RO),
    ParamSpec("f0_hz", 0.05, "chirp: start frequency, Hz", low=0.0, **_RO),
    ParamSpec("f1_hz", 0.5, "chirp: frequency at duration_s and after, Hz", low=0.0, **_RO),
    ParamSpec("duration_s", 20.0, "chirp: sweep duration, s", low=0.0, **_RO),
)


def parse_clock(msg: ClockMsg) -> int:
    """``/clock`` -> sim time in integer ns, or :class:`InputRejected`."""
    t = msg.clock
    if not 0 <= int(t.nanosec) < 1_000_000_000:
        raise InputRejected(f"clock: nanosec {t.nanosec} out of [0, 1e9)")
    return m.stamp_ns(t)


class ReferenceNode(Node):
    """Answers each ``/clock`` with the reference at that time."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        values = declare(self, SPECS + REALTIME_SPECS)
        self.rt_settings = settings_from(SECTION, values)
        given = explicit_overrides(self)
        cfg = {k: values[k] for k in values if (k in given or k == "type") and k not in REALTIME_KEYS}
        self.reference = reference_from_config(cfg, SECTION)
        self.published = 0
        self.non_finite = 0
        self._msg = m.reference(0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
        self._point = self._msg.points[0]
        self.inputs = GuardedInputs(self)
        self.pub = self.create_publisher(JointTrajectory, tp.REFERENCE, QOS_OUT)
        self.inputs.subscribe(ClockMsg, tp.CLOCK, parse_clock, self._on_clock, QOS_LOOP)
        self.status = StatusReporter(self, self.inputs, self._counters, warn_keys=("non_finite",))
        self.get_logger().info(f"reference {self.reference!r}")

    def _counters(self) -> dict[str, object]:
        return {"published": self.published, "non_finite": self.non_finite}

    def _on_clock(self, ns: int) -> None:
        t = ns * 1e-9  # a Python float: scalar evaluation, as run_sampled does
        yd, yd_dot, yd_ddot = self.reference(t)
        if not all_finite(yd, yd_dot, yd_ddot):
            self.non_finite += 1
            self.get_logger().error(f"non-finite reference at t={t:.6f} s; not published", throttle_duration_sec=2.0)
            return
        msg, p = self._msg, self._point  # built once, refilled per sample
        m.set_stamp(msg.header.stamp, ns)
        p.positions = [float(yd[0]), float(yd[1])]
        p.velocities = [float(yd_dot[0]), float(yd_dot[1])]
        p.accelerations = [float(yd_ddot[0]), float(yd_ddot[1])]
        self.pub.publish(msg)
        self.published += 1

    def close(self) -> None:
        self.status.close()


def main() -> None:
    node_main(ReferenceNode)


if __name__ == "__main__":
    main()

