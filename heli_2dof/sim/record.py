"""Writing a closed-loop :class:`~heli_2dof.sim.loop.Trajectory` to a bag.

The bag has the topics and types of the node graph (docs/design.md section 5), so
``heli analyze`` treats an offline run and a recorded ROS run alike.  Log times are the
run's sim time in integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from heli_2dof import RECORDER
from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.sim.loop import Scenario, Trajectory
from heli_controller import supervisor
from heli_controller.base import RefSample
from heli_bag import QOS_RELIABLE, BagWriter
from heli_common import interrupts

FAULT_STATE_RATE_HZ = 10.0
#: Samples per bulk write: a Ctrl-C stops the writing at the end of a block.
WRITE_BLOCK = 4096


def run_status(ns: int, traj: Trajectory, scn: Scenario, extra: dict | None = None):
    """The ``/diagnostics`` message with the ``heli/run`` status of ``traj`` (:func:`heli_2dof.contract.messages.run_status`);
    with the supervisor, its values and, if it reconfigured, its warning (level WARN)."""
    warnings = ""
    if traj.supervisor is not None and len(traj.supervisor):
        values, warnings = supervisor.status_values(traj.supervisor[-1])
        extra = {**values, **(extra or {})}
    st = m.run_status(traj.status, traj.message, controller=scn.controller.name, mode=traj.mode,
                      rate_hz=traj.rate_hz, plant=scn.plant, extra=extra, warnings=warnings)
    return m.diagnostic_array(ns, [st])


def fault_state_rows(faults, t: np.ndarray, t_ns: np.ndarray, period_ns: int) -> list[int]:
    """The samples after which ``/heli/fault_state`` is written: the first, then each one
    ``period_ns`` or more after the last written, and each where the set of active faults
    changes (``start_s <= t < end_s`` of each fault, as ``Fault.is_active``)."""
    n = len(t)
    if n == 0:
        return []
    act = np.array([(f.start_s <= t) & (t < f.end_s) for f in faults.faults])
    change = np.flatnonzero((act[:, 1:] != act[:, :-1]).any(axis=0)) + 1
    rows, k = [], 0
    while k < n:
        rows.append(k)
        due = int(np.searchsorted(t_ns, int(t_ns[k]) + period_ns, side="left"))
        c = int(np.searchsorted(change, k, side="right"))
        k = min(due, int(change[c]) if c < change.size else n)
    return rows


def _controller_columns(traj: Trajectory, ctrl) -> tuple[list[str], np.ndarray]:
    """The names and rows of /heli/controller_state: the controller's, then the supervisor's."""
    if not len(traj.t):
        return [], np.zeros((0, 0))
    names, diag = ctrl.diagnostics_rows(traj.t, traj.y, RefSample(traj.yd, traj.yd_dot, traj.yd_ddot), traj.c)
    if traj.supervisor is not None:
        names = list(names) + [name for name, _ in supervisor.RECORD]
        diag = np.hstack([diag, traj.supervisor])
    return names, diag


def write_trajectory(traj: Trajectory, scn: Scenario, path: str | Path, *, overwrite: bool = False,
                     extra: dict | None = None, keep: list | None = None, progress=None) -> Path:
    """Write ``traj`` of ``scn`` as a rosbag2 MCAP bag at ``path`` (a directory); return ``path``.

    Parameters
    ----------
    overwrite, extra, keep, progress : bool, dict, list, heli_common.progress.Progress
        Replace an existing bag; more ``heli/run`` status values; ``keep`` gets, once the bag is closed, the
        :class:`~heli_2dof.analysis.bagdata.BagSignals` that reading it back gives; ``progress`` the time written.

    Raises
    ------
    BagError, heli_common.interrupts.Interrupted
        As :class:`heli_bag.BagWriter`; a Ctrl-C, taken at the end of a block of :data:`WRITE_BLOCK` samples (or
        once the bag is closed): the bag holds every sample written, status "interrupted"; the message says so.
    """
    ctrl, faults = scn.controller, scn.faults
    t_ns = np.round(traj.t * 1e9).astype(np.int64)
    n = len(t_ns)
    stopped = None  # the samples written when a Ctrl-C stopped the writing
    with interrupts.deferred(), BagWriter(path, overwrite=overwrite, recorder=RECORDER) as bag:
        for topic in (tp.CLOCK, tp.JOINT_STATES, tp.REFERENCE, tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED,
                      tp.CONTROLLER_STATE, tp.FAULT_STATE, tp.DIAGNOSTICS):
            bag.add_topic(topic, tp.TYPES[topic], qos=QOS_RELIABLE)
        faults.reset()
        period = int(1e9 / FAULT_STATE_RATE_HZ)
        # The per-sample topics, built in bulk from pre-serialised messages (heli_bag.template);
        # the bag is the same as writing each message.
        names, diag = _controller_columns(traj, ctrl)
        rows = [(topic, *m.sample_layout(topic, names), v) for topic, v in (
            (tp.CLOCK, None), (tp.JOINT_STATES, traj.y), (tp.REFERENCE, np.hstack([traj.yd, traj.yd_dot, traj.yd_ddot])),
            (tp.VOLTAGE_CMD, traj.u), (tp.VOLTAGE_APPLIED, traj.u_f), (tp.CONTROLLER_STATE, diag))]
        topics = [r[0] for r in rows]
        templates = [bag.template(topic, make, k) for topic, make, k, _ in rows]
        values = [r[3] for r in rows]
        # /heli/fault_state at FAULT_STATE_RATE_HZ and whenever the set of active faults changes,
        # after the sample's other messages.
        fault_rows = fault_state_rows(faults, traj.t, t_ns, period) if len(faults) else []
        fault_msgs = []
        a = 0
        for k in fault_rows + [n]:
            b = min(n, k + 1)
            for lo in range(a, b, WRITE_BLOCK):
                if interrupts.pending():
                    stopped = lo
                    break
                hi = min(b, lo + WRITE_BLOCK)
                bag.write_rows(topics, templates, t_ns[lo:hi], [None if v is None else v[lo:hi] for v in values])
                if progress is not None:
                    progress(traj.t[hi - 1])
            if stopped is not None:
                break
            a = b
            if k < n:
                u = traj.u[k]
                faults.apply(traj.t[k], u)  # keeps latched values (stuck) consistent
                fault_msgs.append(m.fault_state(int(t_ns[k]), faults.describe(traj.t[k], u)))
                bag.write(tp.FAULT_STATE, fault_msgs[-1], int(t_ns[k]))
        if stopped is not None:
            held = f"the first {stopped} of {n} samples" + (f" (t <= {traj.t[stopped - 1]:.3f} s)" if stopped else "")
            ended = f"the run had ended {traj.status}{': ' + traj.message if traj.message else ''}"
            traj = replace(traj, status="interrupted",
                           message=f"interrupted while writing the bag, which holds {held}; {ended}")
        written = n if stopped is None else stopped
        end_ns = int(t_ns[written - 1]) if written else 0
        status = run_status(end_ns, traj, scn, extra)
        bag.write(tp.DIAGNOSTICS, status, end_ns)
    if stopped is not None:
        raise interrupts.Interrupted(f"while writing the bag {str(path)!r}: it holds {held}, and its metadata counts "
                                     f"what the file holds ({ended})")
    if interrupts.pending():  # came while the bag was being closed: it was finished first
        raise interrupts.Interrupted(f"the bag {str(path)!r} was finished first and holds all {n} samples of the run")
    if keep is not None and n:  # a run of no sample has no signals
        from heli_2dof.analysis.bagdata import written_signals

        keep.append(written_signals(path, {t: tp.TYPES[t] for t in (*topics, tp.FAULT_STATE, tp.DIAGNOSTICS)},
                                    t_ns, {t: v for t, v in zip(topics, values) if v is not None},
                                    (list(names), diag), fault_msgs, [status]))
    return Path(path)
