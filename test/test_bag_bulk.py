"""Bulk bag writing (heli_bag.template, BagWriter.write_rows) against one message at a time."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader
from rclpy.serialization import serialize_message

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.runs import simulate
from heli_controller.supervisor import RECORD
from heli_bag import QOS_RELIABLE, BagReader, BagWriter
from heli_bag.cdr import cdr_padding_function
from test.helpers import ROOT

REALTIME = ROOT / "config" / "realtime.yaml"


def _messages(path):
    (mcap,) = path.glob("*.mcap")
    with open(mcap, "rb") as f:
        out = []
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            data = bytearray(msg.data)
            for a, b in cdr_padding_function(schema.name)(bytes(data)):
                data[a:b] = bytes(b - a)  # rclpy leaves padding uninitialised
            out.append((channel.topic, msg.log_time, msg.publish_time, msg.sequence, bytes(data)))
    return out


def _write_one_by_one(traj, scn, path):
    """The bag of heli_2dof.sim.record.write_trajectory, one serialize_message per message."""
    ctrl, faults = scn.controller, scn.faults
    t_ns = np.round(traj.t * 1e9).astype(np.int64)
    with BagWriter(path) as bag:
        for topic in (tp.CLOCK, tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED,
                      tp.CONTROLLER_STATE, tp.FAULT_STATE, tp.DIAGNOSTICS):
            bag.add_topic(topic, tp.TYPES[topic], qos=QOS_RELIABLE)
        faults.reset()
        next_fault_ns, last_active = 0, None
        for k in range(len(t_ns)):
            ns = int(t_ns[k])
            y, u = traj.y[k], traj.u[k]
            bag.write(tp.CLOCK, m.clock(ns), ns)
            bag.write(tp.JOINT_STATES, m.joint_state(ns, y[:2], y[2:]), ns)
            bag.write(tp.REFERENCE, m.reference(ns, traj.yd[k], traj.yd_dot[k], traj.yd_ddot[k]), ns)
            bag.write(tp.VOLTAGE_CMD, m.voltage(ns, u), ns)
            bag.write(tp.VOLTAGE_APPLIED, m.voltage(ns, traj.u_f[k]), ns)
            diag = ctrl.diagnostics(traj.t[k], traj.y[k], traj.ref(k), traj.c[k])
            if traj.supervisor is not None:  # the supervisor's columns after the controller's
                diag = {**diag, **{name: float(v) for (name, _), v in zip(RECORD, traj.supervisor[k])}}
            bag.write(tp.CONTROLLER_STATE, m.named_values(ns, diag), ns)
            active = tuple(faults.active(traj.t[k]))
            if ns >= next_fault_ns or active != last_active:
                faults.apply(traj.t[k], u)
                bag.write(tp.FAULT_STATE, m.fault_state(ns, faults.describe(traj.t[k], u)), ns)
                next_fault_ns, last_active = ns + 100_000_000, active
        from heli_2dof.sim.record import run_status

        bag.write(tp.DIAGNOSTICS, run_status(int(t_ns[-1]), traj, scn), int(t_ns[-1]))


def test_bulk_bag_equals_message_by_message(tmp_path):
    for controller in ("adaptive", "lqr"):
        cfg = apply_overrides(load_config(REALTIME), ["fault_injector.faults.paper_bias.start_s=0.25"])
        scn, traj = simulate(cfg, controller, mode="sampled", duration_s=0.6)
        bulk = write_trajectory(traj, scn, tmp_path / f"bulk_{controller}")
        _write_one_by_one(traj, scn, tmp_path / f"ref_{controller}")
        a, b = _messages(bulk), _messages(tmp_path / f"ref_{controller}")
        assert len(a) == len(b) == 6 * len(traj.t) + 8
        assert a == b
        run = BagReader(bulk)
        assert run is not None


def test_template_zeroes_padding_and_matches_rclpy():
    from heli_bag.cdr import cdr_length_function
    from heli_bag.template import CdrTemplate

    make = lambda ns, v: m.joint_state(ns, v[:2], v[2:])  # noqa: E731
    tpl = CdrTemplate(make, 4, serialize_message, cdr_length_function("sensor_msgs/msg/JointState"),
                      cdr_padding_function("sensor_msgs/msg/JointState"))
    ns = np.array([0, 1_500_000_000, 123_456_789_012], dtype=np.int64)
    vals = np.array([[0.1, -0.2, 3.0, np.nan], [1e-300, 0.0, -0.0, np.inf], [1.0, 2.0, 3.0, 4.0]])
    out = np.empty((3, tpl.size), dtype=np.uint8)
    tpl.fill(out, ns, vals)
    pads = cdr_padding_function("sensor_msgs/msg/JointState")(out[0].tobytes())
    assert pads  # JointState has padding after the frame id and the names
    for i in range(3):
        want = bytearray(serialize_message(make(int(ns[i]), vals[i])))[:tpl.size]
        for a, b in pads:
            assert not out[i, a:b].any()
            want[a:b] = bytes(b - a)
        assert out[i].tobytes() == bytes(want)
