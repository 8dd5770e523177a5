"""Offline analysis of recorded runs: load a bag, compute tracking metrics, tabulate them.

This module reads bags in the layout of :mod:`heli_2dof.contract.messages` (docs/design.md sections 5
and 7) and never imports rclpy itself; decoding is done by :class:`heli_bag.BagReader`.

* :func:`load_run` turns one bag (read by :func:`heli_2dof.analysis.bagdata.read_signals`) into a :class:`Run`: numpy arrays aligned on the
  ``/heli/joint_states`` stamps, the fault onset, and the run status from ``/diagnostics``.
* :func:`metrics` computes, per axis and in degrees, the RMSE, the maximum absolute error
  and the IAE of e = y - yd before and after the fault onset (the paper's section 4
  compares exactly these two phases, Figs. 2-3), plus voltage RMS/peak and the final
  adaptive estimates theta_hat, eta_hat and kappa (Fig. 4).
* :func:`format_table` and :func:`to_json` present a list of metrics for ``heli analyze``.

Time conventions: ``Run.t`` is the sample time (``header.stamp``) in seconds relative to
the first joint-state sample; every other time in a :class:`Run` or a metrics dict
(fault onset, windows, stop time) is on that same axis.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from heli_2dof.analysis.bagdata import read_signals
from heli_2dof.contract import topics as T
from heli_2dof.sim.conventions import AXES, CHANNELS, TRANSIENT_S
from heli_bag.errors import BagError
from heli_common.formats import jsonable, markdown_table

#: Name of the run-status entry on ``/diagnostics`` (the topic contract's).
RUN_STATUS_NAME = T.RUN_STATUS
#: Prefix of the per-fault entries on ``/heli/fault_state``.
FAULT_PREFIX = T.FAULT_STATUS_PREFIX

_ADAPTIVE_CONTROLLERS = ("adaptive", "conventional")
_STOP_TIME = re.compile(r"\bt=([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)\s*s\b")


# ----------------------------------------------------------------------------- the run
@dataclass
class Run:
    """One recorded run, aligned on the ``/heli/joint_states`` samples.

    Arrays have one row per joint-state sample (N rows); columns are (pitch, yaw).
    Signals missing at a sample (e.g. no command with that stamp) are NaN there.
    """

    name: str  # the bag's name (its directory name)
    path: Path
    stamp_ns: np.ndarray  # (N,) int64, header.stamp of each joint-state sample
    t: np.ndarray  # (N,) s, relative to the first sample
    theta: np.ndarray  # (N,) rad, pitch
    psi: np.ndarray  # (N,) rad, yaw
    theta_dot: np.ndarray  # (N,) rad/s
    psi_dot: np.ndarray  # (N,) rad/s
    yd: np.ndarray  # (N, 2) rad, reference [theta_d, psi_d]
    yd_dot: np.ndarray  # (N, 2) rad/s
    u: np.ndarray  # (N, 2) V, commanded [Vp, Vy]
    u_f: np.ndarray  # (N, 2) V, applied after faults
    controller_state: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (N,)
    fault_onset_s: float | None = None  # first time any fault is active
    fault_end_s: float | None = None  # first time after onset with no fault active
    fault_names: tuple[str, ...] = ()  # faults that were active at some time
    status: str | None = None  # completed | state_bounds | non_finite | interrupted | solver_failed
    controller: str | None = None  # adaptive | conventional | lqr | lqr_i
    mode: str | None = None
    omega: str | None = None  # as recorded, e.g. "[1.0, -1.0]"
    message: str = ""
    #: Runtime parameter changes during the run (heli/parameter_change values; refused ones
    #: have ``accepted`` false), with ``t_run_s``: their time on this run's axis ``t``.
    parameter_changes: tuple[dict[str, str], ...] = ()

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if self.t.size else 0.0

    @property
    def y(self) -> np.ndarray:
        """(N, 2) rad, measured output [theta, psi]."""
        return np.column_stack([self.theta, self.psi])

    @property
    def error(self) -> np.ndarray:
        """(N, 2) rad, tracking error e = y - yd (paper eq. 10, Z1)."""
        return self.y - self.yd

    @property
    def is_adaptive(self) -> bool:
        """True for the adaptive controllers (the paper's Figs. 3-4), False for LQR (Fig. 2)."""
        if self.controller is not None:
            return self.controller in _ADAPTIVE_CONTROLLERS
        return any(k in self.controller_state for k in ("theta_hat", "eta_hat_pitch", "eta_hat_yaw"))

    @property
    def fault_window_s(self) -> tuple[float, float] | None:
        """(start, end) of the fault window in s, or None if no fault was active."""
        if self.fault_onset_s is None:
            return None
        end = self.fault_end_s if self.fault_end_s is not None else self.duration_s
        return (self.fault_onset_s, end)


def _bag_name(path: Path) -> str:
    if path.is_dir():
        return path.resolve().name
    stem = path.stem
    return stem[:-2] if stem.endswith("_0") else stem


def _sorted(stamps: list[int], values: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(stamps, dtype=np.int64)
    v = np.asarray(values, dtype=float)
    if s.size > 1 and np.any(np.diff(s) < 0):
        order = np.argsort(s, kind="stable")
        s, v = s[order], v[order]
    return s, v


def _align_exact(src: np.ndarray, values: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """values at the src stamps equal to each dst stamp; NaN where there is none."""
    shape = (dst.size,) + values.shape[1:]
    if src.size == 0:
        return np.full(shape, np.nan)
    idx = np.clip(np.searchsorted(src, dst), 0, src.size - 1)
    hit = src[idx] == dst
    out = values[idx].astype(float, copy=True)
    out[~hit] = np.nan
    return out


def _align_nearest(src: np.ndarray, values: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """values at the src stamp nearest to each dst stamp (ties go to the earlier one)."""
    if src.size == 0:
        return np.full((dst.size,) + values.shape[1:], np.nan)
    right = np.clip(np.searchsorted(src, dst), 0, src.size - 1)
    left = np.clip(right - 1, 0, src.size - 1)
    use_left = np.abs(dst - src[left]) <= np.abs(src[right] - dst)
    return values[np.where(use_left, left, right)].astype(float, copy=False)


def load_run(path: str | os.PathLike[str], *, limit: Any = None, progress: Any = None) -> Run:
    """Load one bag into a :class:`Run`.

    Parameters
    ----------
    path : str or os.PathLike
        A rosbag2 directory or its ``.mcap`` file.
    limit, progress
        As :func:`heli_2dof.analysis.bagdata.read_signals` takes them.

    Returns
    -------
    Run

    Raises
    ------
    BagError
        An unreadable bag, or one without ``/heli/joint_states``, ``/heli/reference`` or
        any joint-state sample.
    """
    path = Path(path)

    def check(topics: dict[str, str]) -> None:
        missing = [tp for tp in (T.JOINT_STATES, T.REFERENCE) if tp not in topics]
        if missing:
            raise BagError(f"bag {path}: missing topic {', '.join(missing)} "
                           f"(it has: {', '.join(sorted(topics)) or 'no topics'})")

    return run_from_signals(read_signals(path, RUN_TOPICS, check, limit=limit, progress=progress))


#: The topics a :class:`Run` is built from.
RUN_TOPICS = (T.JOINT_STATES, T.REFERENCE, T.VOLTAGE_CMD, T.VOLTAGE_APPLIED, T.CONTROLLER_STATE, T.FAULT_STATE,
              T.DIAGNOSTICS)


def run_from_signals(bag) -> Run:
    """The :class:`Run` of ``bag``, a :class:`~heli_2dof.analysis.bagdata.BagSignals` (read by
    :func:`load_run`, or kept by heli_2dof.sim.record's writer), sampled on the joint states' stamps.

    Returns
    -------
    Run
        Times from the first joint state [s]; reference and voltages aligned exactly on the
        stamps (NaN where absent), controller states to the nearest stamp.

    Raises
    ------
    BagError
        No joint-state sample.
    """
    path = Path(bag.path)
    name = _bag_name(path)
    js_s, js_v = bag.states.stamps, bag.states.rows
    ref_s, ref_v = bag.references.stamps, bag.references.rows[:, :4]
    volt = {T.VOLTAGE_CMD: (bag.commands.stamps, bag.commands.rows),
            T.VOLTAGE_APPLIED: (bag.applied.stamps, bag.applied.rows)}
    cs, fault_events, run_status = bag.controller_state, bag.fault_events, bag.run_status
    if js_s.size == 0:
        raise BagError(f"bag {path}: no messages on {T.JOINT_STATES}")

    stamps, js = _sorted(js_s, js_v)
    rs, rv = _sorted(ref_s, ref_v) if ref_s.size else (np.empty(0, np.int64), np.empty((0, 4)))
    ref = _align_exact(rs, rv, stamps) if rs.size else np.full((stamps.size, 4), np.nan)
    aligned_volt = {}
    for topic, (s, v) in volt.items():
        if s.size:
            vs, vv = _sorted(s, v)
            aligned_volt[topic] = _align_exact(vs, vv, stamps)
        else:
            aligned_volt[topic] = np.full((stamps.size, 2), np.nan)
    state = {}
    for key, (s, v) in cs.items():
        ks, kv = _sorted(s, v)
        state[key] = _align_nearest(ks, kv, stamps)

    t0 = int(stamps[0])
    onset_s = end_s = None
    names: list[str] = []
    for ns, any_active, active in sorted(fault_events, key=lambda e: e[0]):
        names.extend(n for n in active if n not in names)
        if any_active and onset_s is None:
            onset_s = (ns - t0) / 1e9
        elif not any_active and onset_s is not None and end_s is None:
            end_s = (ns - t0) / 1e9
        elif any_active and end_s is not None:
            end_s = None  # active again: the window runs on (the first onset still counts)

    values = bag.run_status_values()
    return Run(
        name=name,
        path=path,
        stamp_ns=stamps,
        t=(stamps - t0) / 1e9,  # division: whole-ns multiples of 1 s are exact
        theta=js[:, 0].copy(),
        psi=js[:, 1].copy(),
        theta_dot=js[:, 2].copy(),
        psi_dot=js[:, 3].copy(),
        yd=ref[:, 0:2].copy(),
        yd_dot=ref[:, 2:4].copy(),
        u=aligned_volt[T.VOLTAGE_CMD],
        u_f=aligned_volt[T.VOLTAGE_APPLIED],
        controller_state=state,
        fault_onset_s=onset_s,
        fault_end_s=end_s,
        fault_names=tuple(names),
        status=values.get("status"),
        controller=values.get("controller"),
        mode=values.get("mode"),
        omega=values.get("omega"),
        message=str(run_status.message) if run_status is not None else "",
        parameter_changes=tuple(dict(c, t_run_s=_on_axis(c.get("t_s", "n/a"), t0))
                                for c in bag.parameter_changes),
    )


def _on_axis(t_s: str, t0_ns: int) -> str:
    """A change's sim time (``t_s``) on the run's axis (seconds after the first state)."""
    try:
        return f"{float(t_s) - t0_ns * 1e-9:.6f}"
    except ValueError:
        return "n/a"


# ----------------------------------------------------------------------------- metrics
def _window_stats(t: np.ndarray, e_deg: np.ndarray, lo: float, hi: float, closed: bool) -> dict[str, Any]:
    """RMSE, max |e| and IAE of e_deg over the samples with lo <= t < hi (<= hi if closed).

    The IAE is the trapezoid integral over the samples inside the window (from the first to
    the last of them); non-finite samples are dropped.
    """
    inside = (t >= lo) & ((t <= hi) if closed else (t < hi)) & np.isfinite(e_deg)
    n = int(np.count_nonzero(inside))
    if n == 0:
        return {"rmse_deg": math.nan, "max_abs_deg": math.nan, "iae_deg_s": math.nan, "samples": 0}
    a = np.abs(e_deg[inside])
    return {
        "rmse_deg": float(np.sqrt(np.mean(a * a))),
        "max_abs_deg": float(np.max(a)),
        "iae_deg_s": float(np.trapezoid(a, t[inside])) if n > 1 else 0.0,
        "samples": n,
    }


def _last_finite(x: np.ndarray | None) -> float | None:
    if x is None:
        return None
    finite = x[np.isfinite(x)]
    return float(finite[-1]) if finite.size else None


def stop_time_s(run: Run) -> float:
    """When the run stopped [s]: the ``t=... s`` in the status message if there is one, else
    the last sample's time."""
    m = _STOP_TIME.search(run.message or "")
    return float(m.group(1)) if m else run.duration_s


def metrics(run: Run, transient_s: float = TRANSIENT_S) -> dict[str, Any]:
    """Tracking and effort metrics of one run (see the module docstring).

    Windows: ``pre`` is [transient_s, fault onset) and ``post`` [fault onset, end]; without
    a fault ``pre`` is [transient_s, end] and ``post`` is None.

    Parameters
    ----------
    run : Run
    transient_s : float
        Start of the ``pre`` window [s].

    Returns
    -------
    dict
        JSON-able (:func:`to_json`): the run's identity and status, ``stopped_at_s``,
        ``windows``, per axis and window ``rmse_deg``, ``max_abs_deg``, ``iae_deg_s``
        (deg*s) and ``samples`` of e = y - yd (NaN for an empty window), ``rms_v`` and
        ``peak_v`` of the commanded and applied voltages over the whole run [V], and the
        estimates' last finite values (None when the controller does not publish them, LQR),
        and for a run with the supervisor its events (``supervisor``, :func:`supervisor_timeline`).
    """
    t = run.t
    e_deg = np.rad2deg(run.error)
    end = run.duration_s
    onset = run.fault_onset_s
    axes: dict[str, dict[str, Any]] = {}
    for i, axis in enumerate(AXES):
        if onset is None:
            pre = _window_stats(t, e_deg[:, i], transient_s, end, closed=True)
            post = None
        else:
            pre = _window_stats(t, e_deg[:, i], transient_s, onset, closed=False)
            post = _window_stats(t, e_deg[:, i], onset, end, closed=True)
        axes[axis] = {"pre": pre, "post": post}

    def volt_stats(u: np.ndarray) -> dict[str, dict[str, float]]:
        out = {}
        for i, ch in enumerate(CHANNELS):
            v = u[:, i][np.isfinite(u[:, i])]
            out[ch] = ({"rms_v": float(np.sqrt(np.mean(v * v))), "peak_v": float(np.max(np.abs(v)))}
                       if v.size else {"rms_v": math.nan, "peak_v": math.nan})
        return out

    cs = run.controller_state
    return {
        "run": run.name,
        "path": str(run.path),
        "controller": run.controller,
        "mode": run.mode,
        "omega": run.omega,
        "status": run.status,
        "message": run.message,
        "parameter_changes": [dict(c) for c in run.parameter_changes],
        "stopped_at_s": stop_time_s(run),
        "duration_s": end,
        "samples": run.n,
        "fault_onset_s": onset,
        "windows": {
            "pre": [transient_s, end if onset is None else onset],
            "post": None if onset is None else [onset, end],
        },
        "axes": axes,
        "voltage_cmd": volt_stats(run.u),
        "voltage_applied": volt_stats(run.u_f),
        "theta_hat": _last_finite(cs.get("theta_hat")),
        "eta_hat": {"pitch": _last_finite(cs.get("eta_hat_pitch")), "yaw": _last_finite(cs.get("eta_hat_yaw"))},
        "kappa": _last_finite(cs.get("kappa")),  # shared Nussbaum argument (eq. 21)
        # per-axis Nussbaum arguments (adaptive_controller.nussbaum_per_axis), else None
        "kappa_axis": {"pitch": _last_finite(cs.get("kappa_pitch")), "yaw": _last_finite(cs.get("kappa_yaw"))},
        **({"supervisor": supervisor_timeline(run)} if has_supervisor(run) else {}),
    }


#: The supervisor's recorded columns whose changes make its timeline (docs/fault_tolerance.md).
SUPERVISOR_EVENT_KEYS = ("sup_mode", "sup_hypothesis", "sup_actuator", "sup_lost_axis", "sup_reconfigurations")


def has_supervisor(run: Run) -> bool:
    """True for a run whose controller recorded the supervisor's columns."""
    return all(k in run.controller_state for k in SUPERVISOR_EVENT_KEYS)


def supervisor_timeline(run: Run) -> list[dict[str, Any]]:
    """The supervisor's events in a run: one per sample at which its mode, hypothesis,
    actuator, lost axis or count of reconfigurations changed, in time order; [] for a run
    without the supervisor or one it never reconfigured.

    Each event: ``t_s`` on the run's axis, ``mode``, ``hypothesis``, ``actuator`` and
    ``lost_axis`` as names ('' for none) and ``reconfigurations`` so far.  Samples without a
    controller state (NaN) are skipped."""
    from heli_controller import supervisor as sup

    if not has_supervisor(run):
        return []
    cols = np.column_stack([run.controller_state[k] for k in SUPERVISOR_EVENT_KEYS])
    rows = np.flatnonzero(np.isfinite(cols).all(axis=1))
    if rows.size == 0:
        return []
    v = cols[rows]
    changed = np.flatnonzero(np.any(v[1:] != v[:-1], axis=1)) + 1
    if np.any(v[0] != (sup.NOMINAL, sup.NONE, -1, -1, 0)):
        changed = np.concatenate([[0], changed])
    name = sup.code_name
    return [{"t_s": float(run.t[rows[k]]), "mode": name(sup.MODE_NAMES, v[k, 0]),
             "hypothesis": name(sup.HYPOTHESIS_NAMES, v[k, 1]), "actuator": name(sup.AXES, v[k, 2]),
             "lost_axis": name(sup.AXES, v[k, 3]), "reconfigurations": int(v[k, 4])} for k in changed]


def event_text(event: Mapping[str, Any]) -> str:
    """One supervisor event (:func:`supervisor_timeline`) as a line: ``t=5.021 s: accommodated
    (pitch actuator reversed); 1 reconfiguration(s)``."""
    what = f"{event['actuator']} actuator {event['hypothesis']}" if event["actuator"] else "no hypothesis"
    lost = f", {event['lost_axis']} axis lost" if event["lost_axis"] else ""
    return f"t={event['t_s']:.3f} s: {event['mode']} ({what}{lost}); {event['reconfigurations']} reconfiguration(s)"


# ----------------------------------------------------------------------------- output
def status_text(m: Mapping[str, Any]) -> str:
    """One short, unmistakable phrase for a run's status.

    Parameters
    ----------
    m : mapping
        A run's :func:`metrics`.

    Returns
    -------
    str
        ``completed`` (``completed, WARN`` with a warning message), else ``UNSTABLE``,
        ``FAILED``, ``INTERRUPTED``, ``UNKNOWN`` or the status in upper case, with the
        reason and the stop time.
    """
    status = m.get("status")
    at = m.get("stopped_at_s")
    when = f" at t={at:.2f} s" if isinstance(at, (int, float)) and math.isfinite(at) else ""
    if status == "completed":  # a message other than the status: warnings (heli/run at level WARN)
        return "completed, WARN" if str(m.get("message") or "") not in ("", "completed") else "completed"
    if status == "state_bounds":
        from heli_sim.plant import NON_FINITE_STATE  # here: the plant's kernels load slowly

        if str(m.get("message", "")).startswith(NON_FINITE_STATE):
            return f"UNSTABLE: non-finite state{when}"
        return f"UNSTABLE: state bounds{when}"
    if status == "non_finite":
        return f"FAILED: non-finite command{when}"
    if status == "solver_failed":
        return f"FAILED: solver{when}"
    if status == "interrupted":
        return f"INTERRUPTED{when}"
    if status is None:
        return "UNKNOWN: no heli/run status"
    return f"{str(status).upper()}{when}"


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-"
        return f"{x:.4g}"
    return str(x)


#: The columns of :func:`format_table` (and of the report's metrics tables).
METRIC_COLUMNS = ("run", "axis", "RMSE pre [deg]", "RMSE post [deg]", "max pre [deg]", "max post [deg]",
            "IAE pre [deg*s]", "IAE post [deg*s]", "V rms [V]", "V peak [V]", "theta_hat", "eta_hat",
            "kappa", "status")
#: The right-aligned (numeric) columns of :data:`METRIC_COLUMNS`.
NUMERIC_COLUMNS = frozenset(METRIC_COLUMNS[2:13])


def _kappa_cell(m: Mapping[str, Any], axis: str, row: int) -> str:
    """The shared kappa on a run's first row, or each axis's own kappa on its row."""
    per_axis = (m.get("kappa_axis") or {}).get(axis)
    if m["kappa"] is None and per_axis is not None:
        return _fmt(per_axis)
    return _fmt(m["kappa"]) if row == 0 else ""


def metric_rows(list_of_metrics: Iterable[Mapping[str, Any]]) -> list[list[str]]:
    """The cells of :func:`format_table`: one row of text per run and axis (:data:`METRIC_COLUMNS`)."""
    rows = []
    for m in list_of_metrics:
        for i, (axis, ch) in enumerate(zip(AXES, CHANNELS)):
            a = m["axes"][axis]
            pre, post = a["pre"], a["post"] or {}
            v = m["voltage_cmd"][ch]
            rows.append([
                str(m["run"]), axis,
                _fmt(pre["rmse_deg"]), _fmt(post.get("rmse_deg")),
                _fmt(pre["max_abs_deg"]), _fmt(post.get("max_abs_deg")),
                _fmt(pre["iae_deg_s"]), _fmt(post.get("iae_deg_s")),
                _fmt(v["rms_v"]), _fmt(v["peak_v"]),
                _fmt(m["theta_hat"]) if i == 0 else "",  # run-level scalars on the first row
                _fmt(m["eta_hat"][axis]),
                _kappa_cell(m, axis, i),
                status_text(m),
            ])
    return rows


def format_table(list_of_metrics: Sequence[Mapping[str, Any]], markdown: bool = False) -> str:
    """A table with one row per run and axis (:data:`METRIC_COLUMNS`).

    "pre"/"post" are the windows before and after the fault onset (see :func:`metrics`);
    a run without a fault has "-" in the post columns.

    Parameters
    ----------
    list_of_metrics : sequence of mapping
        :func:`metrics` of each run.
    markdown : bool
        A Markdown table instead of fixed-width text.

    Returns
    -------
    str
        Ending with a newline.
    """
    rows = metric_rows(list_of_metrics)
    if markdown:
        return markdown_table(METRIC_COLUMNS, rows, NUMERIC_COLUMNS)
    widths = [max([len(c)] + [len(r[j]) for r in rows]) for j, c in enumerate(METRIC_COLUMNS)]

    def line(cells: Sequence[str]) -> str:
        parts = [c.rjust(w) if name in NUMERIC_COLUMNS else c.ljust(w)
                 for c, w, name in zip(cells, widths, METRIC_COLUMNS)]
        return "  ".join(parts).rstrip()

    out = [line(METRIC_COLUMNS), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    return "\n".join(out) + "\n"


def to_json(list_of_metrics: Sequence[Mapping[str, Any]]) -> str:
    """The metrics as a JSON list (NaN and infinities become null)."""
    return json.dumps(jsonable(list(list_of_metrics)), indent=2, allow_nan=False)
