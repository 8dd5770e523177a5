"""Writing a closed-loop :class:`~heli_2dof.sim.loop.Trajectory` to a bag.

The bag has the topics and types of the node graph (docs/design.md section 5), so
``heli analyze`` treats an offline run and a recorded ROS run alike.  Log times are the
run's sim time in integer nanoseconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from heli_2dof import RECORDER
from heli_2dof.ros import messages as m
from heli_2dof.ros import topics as tp
from heli_2dof.sim.loop import Scenario, Trajectory
from heli_bag import QOS_RELIABLE, BagWriter

FAULT_STATE_RATE_HZ = 10.0


def run_status(ns: int, traj: Trajectory, scn: Scenario, extra: dict | None = None):
    """The ``/diagnostics`` message with the ``heli/run`` status of ``traj`` (:func:`heli_2dof.ros.messages.run_status`)."""
    st = m.run_status(traj.status, traj.message, controller=scn.controller.name, mode=traj.mode,
                      rate_hz=traj.rate_hz, plant=scn.plant, extra=extra)
    return m.diagnostic_array(ns, [st])


def write_trajectory(traj: Trajectory, scn: Scenario, path: str | Path, *, overwrite: bool = False, extra: dict | None = None) -> Path:
    """Write ``traj`` as a rosbag2 MCAP bag at ``path`` and return the path."""
    ctrl, faults = scn.controller, scn.faults
    t_ns = np.round(traj.t * 1e9).astype(np.int64)
    with BagWriter(path, overwrite=overwrite, recorder=RECORDER) as bag:
        for topic in (tp.CLOCK, tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED,
                      tp.CONTROLLER_STATE, tp.FAULT_STATE, tp.DIAGNOSTICS):
            bag.add_topic(topic, tp.TYPES[topic], qos=QOS_RELIABLE)
        faults.reset()
        period = int(1e9 / FAULT_STATE_RATE_HZ)
        next_fault_ns, last_active = 0, None
        write = bag.write
        for k in range(len(t_ns)):
            ns = int(t_ns[k])
            y, u, uf = traj.y[k], traj.u[k], traj.u_f[k]
            write(tp.CLOCK, m.clock(ns), ns)
            write(tp.JOINT_STATES, m.joint_state(ns, y[:2], y[2:]), ns)
            write(tp.REFERENCE, m.reference(ns, traj.yd[k], traj.yd_dot[k], traj.yd_ddot[k]), ns)
            write(tp.VOLTAGE_CMD, m.voltage(ns, u), ns)
            write(tp.VOLTAGE_APPLIED, m.voltage(ns, uf), ns)
            write(tp.CONTROLLER_STATE, m.named_values(ns, ctrl.diagnostics(traj.t[k], traj.y[k], traj.ref(k), traj.c[k])), ns)
            if len(faults):
                active = tuple(faults.active(traj.t[k]))
                if ns >= next_fault_ns or active != last_active:
                    faults.apply(traj.t[k], u)  # keeps latched values (stuck) consistent
                    write(tp.FAULT_STATE, m.fault_state(ns, faults.describe(traj.t[k], u)), ns)
                    next_fault_ns, last_active = ns + period, active
        end_ns = int(t_ns[-1]) if len(t_ns) else 0
        write(tp.DIAGNOSTICS, run_status(end_ns, traj, scn, extra), end_ns)
    return Path(path)
