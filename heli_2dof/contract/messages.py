"""Conversions between numpy values and the ROS messages of the topic contract.

Shared by the in-process runner (which writes bags) and the nodes, so a bag written
offline has exactly the layout of one recorded from the node graph.

* ``/heli/joint_states``, ``/heli/voltage_cmd``, ``/heli/voltage_applied``:
  ``sensor_msgs/JointState`` with ``name = [pitch, yaw]``; positions in rad, velocities in
  rad/s, efforts in V.
* ``/heli/controller_state``: ``sensor_msgs/JointState`` used as a named vector: each
  internal signal (theta_hat, eta_hat_pitch, kappa, n_kappa, psi_sq, z1_pitch, ...) is one
  ``name`` with its value in ``position``, so plotting tools find each by name.
* ``/heli/reference``: ``trajectory_msgs/JointTrajectory`` with one point holding yd, yd',
  yd''.
* ``/heli/fault_state`` and ``/diagnostics``: ``diagnostic_msgs/DiagnosticArray``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from heli_2dof.contract import topics as tp
from heli_2dof.contract.topics import FAULT_STATUS_PREFIX, JOINT_NAMES, RUN_STATUS

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


def stamp(ns: int) -> Time:
    """``builtin_interfaces/Time`` from integer nanoseconds."""
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def set_stamp(t: Time, ns: int) -> None:
    """Refill a message's ``builtin_interfaces/Time`` in place (hot path: no new objects)."""
    t.sec, t.nanosec = divmod(int(ns), 1_000_000_000)


def stamp_ns(t: Time) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def joint_state(ns: int, position: Sequence[float], velocity: Sequence[float]) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp(ns)
    msg.name = list(JOINT_NAMES)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    return msg


def voltage(ns: int, effort: Sequence[float]) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp(ns)
    msg.name = list(JOINT_NAMES)
    msg.effort = [float(v) for v in effort]
    return msg


def named_values(ns: int, values: Mapping[str, float]) -> JointState:
    """A named vector (``/heli/controller_state``): names in ``name``, values in ``position``."""
    msg = JointState()
    msg.header.stamp = stamp(ns)
    msg.name = list(values)
    msg.position = [float(v) for v in values.values()]
    return msg


def reference(ns: int, yd: Sequence[float], yd_dot: Sequence[float], yd_ddot: Sequence[float]) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp = stamp(ns)
    msg.joint_names = list(JOINT_NAMES)
    point = JointTrajectoryPoint()
    point.positions = [float(v) for v in yd]
    point.velocities = [float(v) for v in yd_dot]
    point.accelerations = [float(v) for v in yd_ddot]
    msg.points = [point]
    return msg


def clock(ns: int) -> Clock:
    return Clock(clock=stamp(ns))


def diagnostic_status(name: str, level: int, message: str, values: Mapping[str, object], hardware_id: str = "heli_2dof") -> DiagnosticStatus:
    st = DiagnosticStatus()
    st.level = bytes([level]) if isinstance(level, int) else level
    st.name = name
    st.message = message
    st.hardware_id = hardware_id
    st.values = [KeyValue(key=str(k), value=str(v)) for k, v in values.items()]
    return st


def diagnostic_array(ns: int, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = stamp(ns)
    msg.status = list(statuses)
    return msg


def fault_state(ns: int, descriptions: Iterable[Mapping]) -> DiagnosticArray:
    """``/heli/fault_state`` from :meth:`heli_faults.FaultSet.describe` entries.

    One status per fault, named ``heli/faults/<name>``: level WARN while active, OK
    otherwise; values hold the type, the actuators and the fault's current values.
    """
    statuses = []
    for d in descriptions:
        values = {"type": d["type"], "active": str(bool(d["active"])).lower(), "actuators": ",".join(d["actuators"])}
        values.update({k: repr(float(v)) if isinstance(v, float) else str(v) for k, v in d.get("values", {}).items()})
        statuses.append(diagnostic_status(f"{FAULT_STATUS_PREFIX}{d['name']}", WARN if d["active"] else OK, "active" if d["active"] else "inactive", values))
    return diagnostic_array(ns, statuses)


def run_status(status: str, message: str, *, controller: str | None, mode: str, rate_hz: float, plant,
               extra: Mapping[str, object] | None = None, warnings: str = "") -> DiagnosticStatus:
    """The ``heli/run`` status on ``/diagnostics``: how the run ended, and what it was.

    The one builder of it: ``heli sim`` writes it at the end of its bags
    (:func:`heli_2dof.sim.record.write_trajectory`) and ``plant_sim`` publishes it when a graph
    run ends.  ``plant`` is the run's :class:`heli_sim.plant.Plant` (its uncertainty and
    parameter set are reported); ``controller`` is left out when empty; ``extra`` values come last.
    ``warnings``: what a completed run did beyond its bounds (value ``warnings``, level WARN).
    """
    unc = plant.uncertainty
    values: dict[str, object] = {"status": status}
    if controller:
        values["controller"] = controller
    values.update({
        "mode": mode,
        "rate_hz": f"{rate_hz:g}",
        "omega": str(np.asarray(unc.omega).tolist()),
        "delta_f": str(np.asarray(unc.delta_f).tolist()),
        "delta_g": f"{float(unc.delta_g):g}",
        "param_set": plant.params.name,
    })
    values.update(extra or {})
    level = ERROR if status != "completed" else WARN if warnings else OK
    if warnings:
        values["warnings"] = warnings
    return diagnostic_status(RUN_STATUS, level, message or warnings or status, values)


def sample_layout(topic: str, names: Sequence[str] = ()) -> tuple:
    """``(make, n_values)`` of a per-sample topic of the contract: ``make(ns, values)`` builds
    its message from the stamp and its float64 values, in order (``/heli/controller_state``:
    one value per name of ``names``).  One definition for the bags (heli_2dof.sim.record) and
    for the nodes' raw messages (:class:`RawSample`, :class:`RawReader`)."""
    if topic == tp.CONTROLLER_STATE:
        names = list(names)
        return (lambda ns, v: named_values(ns, dict(zip(names, v)))), len(names)
    return _LAYOUTS[topic]


_LAYOUTS = {
    tp.CLOCK: ((lambda ns, v: clock(ns)), 0),
    tp.JOINT_STATES: ((lambda ns, v: joint_state(ns, v[:2], v[2:])), 4),
    tp.REFERENCE: ((lambda ns, v: reference(ns, v[:2], v[2:4], v[4:])), 6),
    tp.VOLTAGE_CMD: (voltage, 2),
    tp.VOLTAGE_APPLIED: (voltage, 2),
}


class RawSample:
    """A per-sample message of fixed layout, kept as its CDR bytes and published as such.

    ``make(ns, values)`` builds the message (:func:`sample_layout`); its bytes come from
    :func:`heli_bag.cdr.cdr_serializer`, byte for byte what rclpy serialises, and
    :class:`heli_bag.template.CdrTemplate` finds where the stamp and each of the ``n_values``
    float64 values sit.  :meth:`fill` writes a sample's stamp and values there and returns
    the bytes, which ``Publisher.publish`` sends as they are: a sample costs neither the
    conversion of a Python message to C nor its serialisation (7.5 of the 15 us of a
    JointState publish here).  Subscribers receive the same message.
    """

    def __init__(self, type_name: str, make, n_values: int):
        import struct

        from heli_bag.cdr import cdr_length_function, cdr_padding_function, cdr_serializer
        from heli_bag.template import CdrTemplate

        tpl = CdrTemplate(make, n_values, cdr_serializer(type_name), cdr_length_function(type_name),
                          cdr_padding_function(type_name))
        self.buf = bytearray(tpl.data.tobytes())
        if tpl.nsec_at != tpl.sec_at + 4:
            raise ValueError(f"RawSample: {type_name}'s stamp is not one builtin_interfaces/Time")
        self._stamp = struct.Struct("<iI").pack_into
        self._sec_at = int(tpl.sec_at)
        # runs of consecutive float64 values: one pack_into per run
        self._runs: list[tuple[int, int, int, object]] = []
        at = [int(a) for a in tpl.value_at]
        i = 0
        while i < len(at):
            j = i + 1
            while j < len(at) and at[j] == at[j - 1] + 8:
                j += 1
            self._runs.append((at[i], i, j, struct.Struct(f"<{j - i}d").pack_into))
            i = j
        self.data = bytes(self.buf)

    @classmethod
    def of(cls, topic: str, names: Sequence[str] = ()) -> "RawSample":
        """The raw message of a per-sample topic of the contract (:func:`sample_layout`)."""
        return cls(tp.TYPES[topic], *sample_layout(topic, names))

    def fill(self, ns: int, values: Sequence[float] = ()) -> bytes:
        """The message's bytes with stamp ``ns`` and ``values`` (``n_values`` floats)."""
        buf = self.buf
        sec, nsec = divmod(ns, 1_000_000_000)
        self._stamp(buf, self._sec_at, sec, nsec)
        for at, i, j, pack in self._runs:
            pack(buf, at, *values[i:j])
        self.data = bytes(buf)
        return self.data


class RawReader:
    """The stamp and float64 values of CDR bytes that have the layout of a :class:`RawSample`
    of the same ``(type_name, make, n_values)``, read in place.

    :meth:`read` returns ``(stamp ns, values)``, or None for bytes of any other layout (other
    names, lengths or encoding, a nanosec field out of [0, 1e9)): the caller deserialises
    those as usual, so a message is accepted or refused exactly as before, only without
    building a message object."""

    def __init__(self, type_name: str, make, n_values: int):
        import struct

        sample = RawSample(type_name, make, n_values)
        self.template = bytes(sample.buf)
        self.size = len(self.template)
        self._sec_at = sample._sec_at
        self._stamp = struct.Struct("<iI").unpack_from
        self._runs = [(at, struct.Struct(f"<{j - i}d").unpack_from) for at, i, j, _ in sample._runs]
        variable = sorted([(self._sec_at, self._sec_at + 8)] +
                          [(at, at + 8 * (j - i)) for at, i, j, _ in sample._runs])
        fixed, pos = [], 0
        for a, b in variable:
            if a > pos:
                fixed.append((pos, a, self.template[pos:a]))
            pos = b
        if pos < self.size:
            fixed.append((pos, self.size, self.template[pos:]))
        self._fixed = fixed

    @classmethod
    def of(cls, topic: str) -> "RawReader":
        """The reader of a per-sample topic of the contract (:func:`sample_layout`)."""
        return cls(tp.TYPES[topic], *sample_layout(topic))

    def read(self, data: bytes) -> tuple[int, list[float]] | None:
        # at most 3 bytes of alignment padding may follow the message in a DDS payload
        if not self.size <= len(data) <= self.size + 3:
            return None
        for a, b, want in self._fixed:
            if data[a:b] != want:
                return None
        sec, nsec = self._stamp(data, self._sec_at)
        if nsec >= 1_000_000_000:
            return None
        values: list[float] = []
        for at, unpack in self._runs:
            values.extend(unpack(data, at))
        return sec * 1_000_000_000 + nsec, values
