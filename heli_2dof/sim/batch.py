"""The sampled-data loop of :func:`heli_2dof.sim.loop.run_sampled` over a batch of scenarios.

A batch is B scenarios that share the plant model, the controller and the run length and
differ in what a Monte Carlo campaign varies: the initial state, the plant's uncertainty (``omega``,
``delta_f``, ``delta_g``), the fault set, the reference and the noise seed.  Each row is one
run of ``run_sampled`` (the compiled loop, :mod:`heli_2dof.sim.closed_loop`, for the library's
controllers, integrators, faults and references), so a batch of one is the single run, bit
for bit; only the metrics are batched.

Metrics follow the definitions of :func:`heli_2dof.analysis.metrics.metrics`
(the time axis of a recorded bag, the ``pre`` window ``[transient_s, onset)`` and the
``post`` window ``[onset, end]`` with ``onset`` the first sample at which a fault is active),
so ``heli analyze`` on the bag of a re-run scenario gives the numbers of the batch.

This module never imports rclpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from heli_2dof.sim.conventions import AXES, TRANSIENT_S
from heli_2dof.sim.loop import run_sampled
from heli_2dof.sim.trajectory import Scenario, Trajectory
from heli_controller import supervisor
from heli_sim.grid import SampleGrid

__all__ = ["STATUSES", "BatchResult", "run_batch"]

#: Row status codes of :class:`BatchResult` (the ``Trajectory.status`` strings).
STATUSES = ("completed", "state_bounds", "non_finite")
_COMPLETED, _BOUNDS, _NON_FINITE = range(3)
#: Window of :attr:`BatchResult.rms_tail_deg`: the last 15 s of the run.
TAIL_S = 15.0
#: Window of :attr:`BatchResult.excursion_deg`: the first 5 s of the run.
SEARCH_S = 5.0


@dataclass
class BatchResult:
    """Per-scenario outcome and metrics of a batch run; arrays have one row per scenario.

    Errors are ``e = y - yd`` (measured output minus reference) in degrees, on the windows
    of :func:`heli_2dof.analysis.metrics.metrics`; NaN where a window has no sample.
    """

    status: np.ndarray  # (B,) int, index into STATUSES
    stopped_at_s: np.ndarray  # (B,) s: when a row stopped (as in the run's status message), NaN if completed
    samples: np.ndarray  # (B,) int: recorded samples
    duration_s: np.ndarray  # (B,) s: time of the last recorded sample
    onset_s: np.ndarray  # (B,) s: first recorded sample with a fault active, NaN if none
    rms_pre_deg: np.ndarray  # (B, 2)
    rms_post_deg: np.ndarray  # (B, 2)
    max_pre_deg: np.ndarray  # (B, 2)
    max_post_deg: np.ndarray  # (B, 2)
    samples_pre: np.ndarray  # (B,) int
    samples_post: np.ndarray  # (B,) int
    peak_u_v: np.ndarray  # (B, 2) max |u| of the command over the run
    #: (B, 2) RMS of e over the last ``tail_s`` of the run (the rig campaigns' "after the transients")
    rms_tail_deg: np.ndarray = None  # type: ignore[assignment]
    #: (B, 2) fraction of the recorded samples whose command is at or beyond the amplifier's
    #: limit (NaN without plant saturation)
    sat_frac: np.ndarray = None  # type: ignore[assignment]
    #: (B, 2) the excursion during the direction search: max over the first ``search_s`` of
    #: ``|e| - |e(0)|`` (how much further from the reference than at the start), at least 0
    excursion_deg: np.ndarray = None  # type: ignore[assignment]
    #: (B, 2) the applied voltage u_f at the last recorded sample (a stuck actuator's held
    #: value); NaN without a sample
    held_v: np.ndarray = None  # type: ignore[assignment]
    rate_hz: float = 0.0
    controller: str = ""
    state_names: tuple[str, ...] = ()
    #: Full trajectories (only with ``record=True``): name -> (n, B, ...) arrays.
    record: dict[str, np.ndarray] | None = None
    #: What the supervisor did in each row (a controller with the supervisor only): name of
    #: :data:`heli_controller.supervisor.OUTCOME` -> (B,) array.
    supervisor: dict[str, np.ndarray] | None = None

    @property
    def n(self) -> int:
        return int(self.status.size)

    def status_text(self, i: int) -> str:
        return STATUSES[int(self.status[i])]

    def row(self, i: int) -> dict[str, Any]:
        """Row ``i`` as plain Python values (``*_pitch``, ``*_yaw`` per axis)."""
        out: dict[str, Any] = {
            "status": self.status_text(i),
            "stopped_at_s": float(self.stopped_at_s[i]),
            "samples": int(self.samples[i]),
            "duration_s": float(self.duration_s[i]),
            "onset_s": float(self.onset_s[i]),
            "samples_pre": int(self.samples_pre[i]),
            "samples_post": int(self.samples_post[i]),
        }
        for name in ("rms_pre_deg", "rms_post_deg", "max_pre_deg", "max_post_deg", "peak_u_v", "rms_tail_deg",
                     "excursion_deg", "sat_frac"):
            stem, unit = name.rsplit("_", 1)
            for j, axis in enumerate(AXES):
                out[f"{stem}_{axis}_{unit}"] = float(getattr(self, name)[i, j])
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-scenario arrays (what a worker sends back; no trajectories)."""
        names = ("status", "stopped_at_s", "samples", "duration_s", "onset_s", "rms_pre_deg",
                 "rms_post_deg", "max_pre_deg", "max_post_deg", "samples_pre", "samples_post", "peak_u_v",
                 "rms_tail_deg", "sat_frac", "excursion_deg", "held_v")
        return {**{k: getattr(self, k) for k in names}, **(self.supervisor or {})}

    def trajectory(self, i: int) -> Trajectory:
        """Row ``i`` as a :class:`~heli_2dof.sim.loop.Trajectory` (needs ``record=True``)."""
        if self.record is None:
            raise ValueError("trajectory(): run_batch was called without record=True")
        k = int(self.samples[i])
        r = self.record
        status = self.status_text(i)
        return Trajectory(
            r["t"][:k], r["x"][:k, i], r["y"][:k, i], r["yd"][:k, i], r["yd_dot"][:k, i],
            r["yd_ddot"][:k, i], r["u"][:k, i], r["u_f"][:k, i], r["c"][:k, i], status, "", "sampled",
            self.rate_hz, self.state_names,
        )


def _difference(a: Any, b: Any, path: str) -> str | None:
    """Where ``a`` and ``b`` first differ in value (``path`` extended by the attribute, key or
    index), or None when they are equal.

    Recursive: arrays and numbers compare elementwise (NaN equal to NaN), dicts by keys and
    values, lists and tuples by items, other objects with attributes by ``vars()`` (so two
    controllers built separately from equal config sections are equal), anything else by ``==``.
    """
    if type(a) is not type(b):
        return path
    if isinstance(a, (np.ndarray, np.generic, int, float, complex)):
        x, y = np.asarray(a), np.asarray(b)
        if x.shape != y.shape or x.dtype.kind != y.dtype.kind:
            return path
        return None if np.array_equal(x, y, equal_nan=x.dtype.kind in "fc") else path
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return path
        items = [(f"{path}[{k!r}]", a[k], b[k]) for k in a]
    elif isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return path
        items = [(f"{path}[{j}]", x, y) for j, (x, y) in enumerate(zip(a, b))]
    elif hasattr(a, "__dict__") and not isinstance(a, type):
        va, vb = vars(a), vars(b)
        if va.keys() != vb.keys():
            return path
        items = [(f"{path}.{k}", va[k], vb[k]) for k in va]
    else:
        return None if a == b else path
    return next((d for p, x, y in items if (d := _difference(x, y, p)) is not None), None)


def _check_shared(scenarios: Sequence[Scenario]) -> None:
    """Rows of one batch must share everything but uncertainty, initial state, faults, reference and seed.

    The controller of scenario 0 steps every row, so every scenario's controller must equal
    it in value: same type, and the same values built from its config section
    (``adaptive_controller`` or ``lqr_controller``: gains, design options, RBF layout,
    initial state, nominal model, LQR weights) and from the control period.
    """
    p0, c0 = scenarios[0].plant, scenarios[0].controller
    skip = {"uncertainty", "seed", "meas_state", "x0"}  # x0: each row starts from its own state
    for i, s in enumerate(scenarios[1:], 1):
        if s.duration_s != scenarios[0].duration_s:
            raise ValueError(f"run_batch: scenario {i} has another duration than scenario 0 "
                             f"({s.duration_s:g} s vs {scenarios[0].duration_s:g} s)")
        if type(s.controller) is not type(c0):
            raise ValueError(f"run_batch: scenario {i} has another controller than scenario 0 "
                             f"({s.controller.name} vs {c0.name})")
        diff = _difference(c0, s.controller, "controller")
        if diff is not None:
            raise ValueError(f"run_batch: scenario {i}'s {c0.name} controller differs from scenario 0's in {diff}: "
                             "the scenarios of a batch share one controller, so its config section "
                             "(adaptive_controller or lqr_controller) must be the same in all of them")
        for f in p0.__dataclass_fields__:
            if f not in skip and _difference(getattr(p0, f), getattr(s.plant, f), f) is not None:
                raise ValueError(f"run_batch: scenario {i} has another plant {f} than scenario 0")


class _Metrics:
    """The streamed metrics of :class:`BatchResult`, with the windows of
    :func:`heli_2dof.analysis.metrics.metrics` on the bag's time axis ``t_bag``."""

    def __init__(self, B: int, t_bag: np.ndarray, onset_s: np.ndarray, transient_s: float, tail_s: float,
                 search_s: float, vlim_sat) -> None:
        self.t_bag, self.onset_s, self.transient_s, self.search_s = t_bag, onset_s, transient_s, search_s
        self.vlim_sat = vlim_sat
        n = t_bag.size
        self.t_tail = (t_bag[n - 1] - tail_s) if n else 0.0
        self.samples = np.zeros(B, np.int64)
        self.sq = {w: np.zeros((B, 2)) for w in ("pre", "post")}
        self.mx = {w: np.full((B, 2), -np.inf) for w in ("pre", "post")}
        self.cnt = {w: np.zeros(B, np.int64) for w in ("pre", "post")}
        self.peak_u = np.full((B, 2), -np.inf)
        self.sq_tail, self.cnt_tail = np.zeros((B, 2)), np.zeros(B, np.int64)
        self.sat_cnt = np.zeros((B, 2), np.int64)
        self.excursion = np.zeros((B, 2))
        self.e_first = np.full((B, 2), np.nan)

    def add(self, gid: np.ndarray, k0: int, ok: np.ndarray, y: np.ndarray, yd: np.ndarray, u: np.ndarray) -> None:
        """Samples ``k0 .. k0 + m - 1`` of rows ``gid``: ``ok`` ``(m, b)`` recorded, outputs
        ``y``, references ``yd`` and commands ``u`` ``(m, b, 2)``."""
        m = ok.shape[0]
        tbag = self.t_bag[k0:k0 + m][:, None]
        e = np.rad2deg(y - yd)  # e = y - yd (Z1, eq. 10), deg
        a = np.abs(e)
        on = self.onset_s[gid][None, :]
        windows = {"pre": ok & (tbag >= self.transient_s) & (tbag < on), "post": ok & (tbag >= on)}
        for w, msk in windows.items():
            m3 = msk[..., None]
            self.sq[w][gid] += np.where(m3, e * e, 0.0).sum(axis=0)
            self.mx[w][gid] = np.maximum(self.mx[w][gid], np.where(m3, a, -np.inf).max(axis=0))
            self.cnt[w][gid] += msk.sum(axis=0)
        self.peak_u[gid] = np.maximum(self.peak_u[gid], np.where(ok[..., None], np.abs(u), -np.inf).max(axis=0))
        # the rig campaigns' metrics: last tail_s, saturated fraction, search excursion
        tail = (ok & (tbag >= self.t_tail))[..., None]
        self.sq_tail[gid] += np.where(tail, e * e, 0.0).sum(axis=0)
        self.cnt_tail[gid] += tail[..., 0].sum(axis=0)
        if self.vlim_sat is not None:
            self.sat_cnt[gid] += (ok[..., None] & (np.abs(u) >= np.asarray(self.vlim_sat))).sum(axis=0)
        if k0 == 0 and m:
            self.e_first[gid] = a[0]
        early = (ok & (tbag < self.search_s))[..., None]
        self.excursion[gid] = np.maximum(self.excursion[gid],
                                         np.where(early, a - self.e_first[gid][None], 0.0).max(axis=0))
        self.samples[gid] += ok.sum(axis=0)

    def result(self, status, stopped, onset_k, onset_s, n, rate_hz, ctrl, rec) -> BatchResult:
        samples, cnt, sq, t_bag = self.samples, self.cnt, self.sq, self.t_bag

        def rms(w: str) -> np.ndarray:
            nw = cnt[w][:, None]
            return np.where(nw > 0, np.sqrt(sq[w] / np.maximum(nw, 1)), np.nan)

        def finite_max(v: np.ndarray) -> np.ndarray:
            return np.where(np.isfinite(v), v, np.nan)

        last = np.maximum(samples - 1, 0)
        duration = np.where(samples > 0, t_bag[np.minimum(last, n - 1)] if n else 0.0, np.nan)
        onset_rec = np.where(onset_k < samples, onset_s, np.nan)  # a fault sample must be recorded
        B = samples.size
        return BatchResult(
            status=status, stopped_at_s=stopped, samples=samples, duration_s=duration, onset_s=onset_rec,
            rms_pre_deg=rms("pre"), rms_post_deg=rms("post"), max_pre_deg=finite_max(self.mx["pre"]),
            max_post_deg=finite_max(self.mx["post"]), samples_pre=cnt["pre"], samples_post=cnt["post"],
            peak_u_v=finite_max(self.peak_u), rms_tail_deg=np.where(self.cnt_tail[:, None] > 0, np.sqrt(
                self.sq_tail / np.maximum(self.cnt_tail, 1)[:, None]), np.nan),
            sat_frac=(self.sat_cnt / np.maximum(samples, 1)[:, None]) if self.vlim_sat is not None
            else np.full((B, 2), np.nan),
            excursion_deg=np.where(samples[:, None] > 0, self.excursion, np.nan), rate_hz=rate_hz,
            controller=ctrl.name, state_names=tuple(ctrl.state_names), record=rec,
        )


def run_batch(
    scenarios: Sequence[Scenario],
    rate_hz: float,
    *,
    substeps: int | None = None,
    transient_s: float = TRANSIENT_S,
    record: bool = False,
    tail_s: float = TAIL_S,
    search_s: float = SEARCH_S,
) -> BatchResult:
    """Run every scenario of ``scenarios`` through the sampled loop at ``rate_hz`` (see module doc).

    Parameters
    ----------
    scenarios
        Scenarios that share plant model, controller (in value) and duration.
    rate_hz
        The control rate.
    substeps
        Physics substeps per period (default: :class:`heli_sim.grid.SampleGrid`'s).
    transient_s, tail_s, search_s
        The windows of the metrics (:class:`BatchResult`).
    record
        Keep the full trajectories (memory n x B), for :meth:`BatchResult.trajectory`.

    Returns
    -------
    BatchResult

    Raises
    ------
    ValueError
        No scenarios, or scenarios that do not share what a batch shares.
    KeyboardInterrupt
        A run was interrupted.
    """
    if not scenarios:
        raise ValueError("run_batch: no scenarios")
    _check_shared(scenarios)
    B = len(scenarios)
    ctrl = scenarios[0].controller
    plant0 = scenarios[0].plant
    grid = SampleGrid.for_run(rate_hz, scenarios[0].duration_s, plant0.physics_rate_hz, substeps)
    h, n = grid.h, grid.n
    t_all = grid.times()  # as run_sampled
    t_bag = grid.stamps_ns() / 1e9  # the time axis of a recorded bag (heli_2dof.analysis.metrics.load_run)

    for s in scenarios:
        s.faults.reset()
    onset_k = np.array([s.faults.onset_index(t_all) for s in scenarios], dtype=np.int64)
    onset_s = np.where(onset_k < n, t_bag[np.minimum(onset_k, n - 1)], np.inf) if n else np.full(B, np.inf)

    status = np.zeros(B, np.int64)
    stopped = np.full(B, np.nan)
    met = _Metrics(B, t_bag, onset_s, transient_s, tail_s, search_s, plant0.voltage_limit_v)
    rec = _empty_record(t_all, B, ctrl.n_states) if record else None
    outcome = _Outcome(B)
    for i, scn in enumerate(scenarios):
        traj = run_sampled(scn, rate_hz, substeps)
        outcome.add(i, traj)
        if traj.status == "interrupted":
            raise KeyboardInterrupt
        k = traj.t.size
        if traj.status == "state_bounds":
            status[i], stopped[i] = _BOUNDS, t_all[k - 1] + h
        elif traj.status == "non_finite":
            status[i], stopped[i] = _NON_FINITE, t_all[k]
        if k:
            met.add(np.array([i]), 0, np.ones((k, 1), bool), traj.y[:, None, :2], traj.yd[:, None], traj.u[:, None])
        if rec is not None:
            for name in RECORDED:
                rec[name][:k, i] = getattr(traj, name)
    result = met.result(status, stopped, onset_k, onset_s, n, rate_hz, ctrl, rec)
    result.supervisor, result.held_v = outcome.supervisor, outcome.held
    return result


class _Outcome:
    """What :class:`BatchResult` keeps of each run beyond its metrics: the applied voltage at
    its last sample, and the supervisor's outcome (:func:`heli_controller.supervisor.run_outcome`)."""

    def __init__(self, B: int) -> None:
        self.held = np.full((B, 2), np.nan)
        self.supervisor: dict[str, np.ndarray] | None = None

    def add(self, i: int, traj: Trajectory) -> None:
        if traj.t.size:
            self.held[i] = traj.u_f[-1]
        if traj.supervisor is not None:
            if self.supervisor is None:
                self.supervisor = {name: np.zeros(self.held.shape[0]) for name in supervisor.OUTCOME}
            for name, value in supervisor.run_outcome(traj.supervisor).items():
                self.supervisor[name][i] = value


#: The :class:`~heli_2dof.sim.trajectory.Trajectory` arrays that ``record=True`` keeps, per row.
RECORDED = ("x", "y", "yd", "yd_dot", "yd_ddot", "u", "u_f", "c")


def _empty_record(t_all: np.ndarray, B: int, nc: int) -> dict[str, np.ndarray]:
    """NaN-filled ``(n, B, ...)`` arrays of :data:`RECORDED`, and the sample times ``t``."""
    n = t_all.size
    widths = {"x": 4, "y": 4, "c": nc}
    rec = {name: np.full((n, B, widths.get(name, 2)), np.nan) for name in RECORDED}
    rec["t"] = t_all.copy()
    return rec
