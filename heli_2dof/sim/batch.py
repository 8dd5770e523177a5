"""The sampled-data loop of :func:`heli_2dof.sim.loop.run_sampled`, run on a batch of scenarios at once.

A batch is B scenarios that share the plant model, the controller and the run length and
differ in what a Monte Carlo campaign varies: the initial state, the plant's uncertainty (``omega``,
``delta_f``, ``delta_g``), the fault set, the reference and the noise seed.  Each row of
the batch performs exactly the operations of ``run_sampled``, in the same order:

1. stamp ``t_k = k * period_ns`` (integer ns, :class:`heli_sim.grid.SampleGrid`);
2. measure ``y_k = plant.measure(x_k)``;
3. reference ``yd_k, yd_k', yd_k''``;
4. ``u_k, c_{k+1} = controller.step(t_k, y_k, ref_k, c_k, h)``; a row with a non-finite
   ``u_k`` or ``c_{k+1}`` stops here (status ``non_finite``, sample k not recorded);
5. ``u_f,k`` from the row's faults (:class:`heli_faults.batch.BatchFaults`);
6. ``x_{k+1} = plant.advance(x_k, u_f,k, t_k, h, substeps)``; a row that leaves the plant's
   state bounds stops (status ``state_bounds`` at ``t_k + h``; sample k is recorded).

The maths is not written again: the controller is one object (its ``step`` broadcasts over
the leading batch dimension), the plant is a :class:`~heli_sim.plant.Plant` whose
:class:`~heli_sim.dynamics.Uncertainty` holds ``(B, 2)`` / ``(B,)`` arrays, references are
the scenarios' own :class:`~heli_reference.references.Reference` objects evaluated on blocks
of sample times, and faults are vectorised by :mod:`heli_faults.batch`.

Two paths.  When every scenario has a compiled form (:func:`heli_2dof.sim.compiled_loop.supports`:
the library's controllers, integrators, faults and references) and neither ``record`` nor
``profile`` is asked for, each row is one run of the compiled loop (``run_sampled`` itself),
and only the metrics are batched: a batch of one is the single run, bit for bit.  Otherwise
the rows are stepped together with the objects' vectorised numpy forms, which reproduce
``run_sampled`` to rounding (the tests check 1e-12); ``record=True`` and ``profile=True``
always take this path.  Measured with benchmarks/sweep.py (B = 1000, 3 s scenarios, adaptive):
the compiled rows run the loop at about 0.9 us per sample, of which the controller's step is
0.5 us, most of it the law's transcendental functions (7 RBF exponentials, the Nussbaum
gain, the model's trigonometry), evaluated one sample at a time with the C library's scalar
functions; the numpy rows evaluate them across the batch with numpy's SIMD loops but pay the
interpreter at every step.

A row that stops is frozen at its last in-bounds state, so nothing non-finite spreads to the
other rows; stopped rows are dropped from the arrays at the next block boundary.

Metrics are streamed per block with the definitions of :func:`heli_2dof.analysis.metrics.metrics`
(the time axis of a recorded bag, the ``pre`` window ``[transient_s, onset)`` and the
``post`` window ``[onset, end]`` with ``onset`` the first sample at which a fault is active),
so ``heli analyze`` on the bag of a re-run scenario gives the numbers of the batch.

This module never imports rclpy.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from heli_2dof.sim.conventions import AXES, TRANSIENT_S
from heli_2dof.sim import compiled_loop
from heli_2dof.sim.loop import Scenario, Trajectory, run_sampled
from heli_controller.base import RefSample
from heli_faults.batch import BatchFaults
from heli_sim.dynamics import Uncertainty
from heli_sim.grid import SampleGrid
from heli_sim.plant import Plant

__all__ = ["STATUSES", "BatchResult", "run_batch"]

#: Row status codes of :class:`BatchResult` (the ``Trajectory.status`` strings).
STATUSES = ("completed", "state_bounds", "non_finite")
_COMPLETED, _BOUNDS, _NON_FINITE = range(3)
#: Default number of samples per block (references and fault coefficients are evaluated
#: one block at a time).
BLOCK = 500
#: Window of :attr:`BatchResult.rms_tail_deg`: the last 15 s of the run.
TAIL_S = 15.0
#: Window of :attr:`BatchResult.excursion_deg`: the first 5 s of the run.
SEARCH_S = 5.0
#: Sections of the per-step time profile (:func:`run_batch` ``profile``).
PROFILE_KEYS = ("reference", "faults_setup", "measure", "controller", "faults", "plant", "checks", "metrics")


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
    rate_hz: float = 0.0
    controller: str = ""
    state_names: tuple[str, ...] = ()
    #: Full trajectories (only with ``record=True``): name -> (n, B, ...) arrays.
    record: dict[str, np.ndarray] | None = None
    profile: dict[str, float] | None = None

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
                 "rms_tail_deg", "sat_frac", "excursion_deg")
        return {k: getattr(self, k) for k in names}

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


@dataclass
class _Rows:
    """The live rows of a batch: everything that is indexed by scenario."""

    idx: np.ndarray  # (b,) original row numbers
    x: np.ndarray  # (b, 4)
    c: np.ndarray  # (b, n_c)
    plant: Plant
    faults: BatchFaults
    ref_group: np.ndarray  # (b,) index into the distinct references
    rngs: list[np.random.Generator] = field(default_factory=list)  # measurement noise, per row

    def take(self, keep: np.ndarray) -> _Rows:
        unc = self.plant.uncertainty
        meas = self.plant.meas_state
        plant = replace(self.plant, uncertainty=Uncertainty(
            delta_f=unc.delta_f[keep], delta_g=unc.delta_g[keep], omega=unc.omega[keep]),
            meas_state=None if meas is None else meas[keep])
        return _Rows(self.idx[keep], self.x[keep], self.c[keep], plant, self.faults.take(keep),
                     self.ref_group[keep], [self.rngs[i] for i in np.flatnonzero(keep)] if self.rngs else [])


def _value_key(obj: object) -> tuple:
    """A key equal for objects of one type with bit-identical attributes (for grouping)."""
    items = []
    for k, v in sorted(vars(obj).items()):
        a = np.asarray(v)
        items.append((k, a.dtype.str, a.shape, a.tobytes()) if a.dtype != object else (k, repr(v)))
    return (type(obj).__qualname__, tuple(items))


def _groups(labels: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``(label, row indices)`` for each distinct label (integer indices: cheap to scatter)."""
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    return [(int(labels[part[0]]), part) for part in np.split(order, cuts)]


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


def _batch_plant(scenarios: Sequence[Scenario]) -> Plant:
    """Scenario 0's plant with the stacked uncertainties of all rows and no noise (added per row)."""
    unc = [s.plant.uncertainty for s in scenarios]
    stacked = Uncertainty(
        delta_f=np.array([np.asarray(u.delta_f, float) for u in unc]),
        delta_g=np.array([float(np.asarray(u.delta_g)) for u in unc]),
        omega=np.array([np.asarray(u.omega, float) for u in unc]),
    )
    return replace(scenarios[0].plant, uncertainty=stacked, noise_std=None, meas_state=None)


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

    def result(self, status, stopped, onset_k, onset_s, n, rate_hz, ctrl, rec, prof) -> BatchResult:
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
            controller=ctrl.name, state_names=tuple(ctrl.state_names), record=rec, profile=prof,
        )


def run_batch(
    scenarios: Sequence[Scenario],
    rate_hz: float,
    *,
    substeps: int | None = None,
    block: int = BLOCK,
    transient_s: float = TRANSIENT_S,
    record: bool = False,
    profile: bool = False,
    tail_s: float = TAIL_S,
    search_s: float = SEARCH_S,
) -> BatchResult:
    """Run every scenario of ``scenarios`` through the sampled loop at ``rate_hz`` (see module doc).

    The controller of scenario 0 steps the whole batch (its state is
    ``initial_state((B,))``); all scenarios must share plant model, controller type and
    duration.  ``tail_s`` and ``search_s``: the windows of ``rms_tail_deg`` and
    ``excursion_deg`` (:class:`BatchResult`).  ``record=True`` keeps the full trajectories (tests; memory n x B),
    ``profile=True`` the wall time of each step section (:data:`PROFILE_KEYS`).
    """
    if not scenarios:
        raise ValueError("run_batch: no scenarios")
    _check_shared(scenarios)
    B = len(scenarios)
    ctrl = scenarios[0].controller
    plant0 = scenarios[0].plant
    grid = SampleGrid.for_run(rate_hz, scenarios[0].duration_s, plant0.physics_rate_hz, substeps)
    h, n, substeps = grid.h, grid.n, grid.substeps
    ns_all = grid.stamps_ns()
    t_all = grid.times()  # as run_sampled
    t_bag = ns_all / 1e9  # the time axis of a recorded bag (heli_2dof.analysis.metrics.load_run)

    for s in scenarios:
        s.faults.reset()
    faults = BatchFaults([s.faults for s in scenarios])
    onset_k = faults.onset_index(t_all)
    onset_s = np.where(onset_k < n, t_bag[np.minimum(onset_k, n - 1)], np.inf) if n else np.full(B, np.inf)

    status = np.zeros(B, np.int64)
    stopped = np.full(B, np.nan)
    met = _Metrics(B, t_bag, onset_s, transient_s, tail_s, search_s, plant0.voltage_limit_v)
    if not record and not profile and all(compiled_loop.supports(s) for s in scenarios):
        # Each row is a single run of the compiled loop (heli_sim.closed_loop): the same
        # operations as the rows below, faster (1.64x the numpy engine of 8d7d097^ on 20 s
        # scenarios, benchmarks/sweep.py --against), and a batch of one is the single run.
        for i, scn in enumerate(scenarios):
            traj = run_sampled(scn, rate_hz, substeps)
            if traj.status == "interrupted":
                raise KeyboardInterrupt
            k = traj.t.size
            if traj.status == "state_bounds":
                status[i], stopped[i] = _BOUNDS, t_all[k - 1] + h
            elif traj.status == "non_finite":
                status[i], stopped[i] = _NON_FINITE, t_all[k]
            if k:
                met.add(np.array([i]), 0, np.ones((k, 1), bool), traj.y[:, None, :2], traj.yd[:, None],
                        traj.u[:, None])
        return met.result(status, stopped, onset_k, onset_s, n, rate_hz, ctrl, None, None)
    refs, groups, keys = [], [], {}
    for s in scenarios:
        key = _value_key(s.reference)
        if key not in keys:
            keys[key] = len(refs)
            refs.append(s.reference)
        groups.append(keys[key])
    noise_std = plant0.noise_std
    rows = _Rows(
        idx=np.arange(B), x=np.array([s.plant.x0 for s in scenarios], dtype=float),
        c=ctrl.initial_state((B,)), plant=_batch_plant(scenarios), faults=faults,
        ref_group=np.array(groups), rngs=[np.random.default_rng(s.plant.seed) for s in scenarios] if noise_std is not None else [],
    )
    rec = None
    if record:
        rec = {"t": t_all.copy(), "x": np.full((n, B, 4), np.nan), "y": np.full((n, B, 4), np.nan),
               "yd": np.full((n, B, 2), np.nan), "yd_dot": np.full((n, B, 2), np.nan),
               "yd_ddot": np.full((n, B, 2), np.nan), "u": np.full((n, B, 2), np.nan),
               "u_f": np.full((n, B, 2), np.nan), "c": np.full((n, B, ctrl.n_states), np.nan)}
    prof = dict.fromkeys(PROFILE_KEYS, 0.0) if profile else None
    clock = time.perf_counter

    with np.errstate(all="ignore"):  # frozen rows may compute inf/NaN; they are masked out
        for k0 in range(0, n, block):
            if rows.idx.size == 0:
                break
            m = min(block, n - k0)
            b = rows.idx.size
            tb = t_all[k0:k0 + m]
            t0 = clock()
            # 3. references of this block, one vectorised call per distinct reference
            yd, yd1, yd2 = (np.empty((m, b, 2)) for _ in range(3))
            for g, sel in _groups(rows.ref_group):
                r0, r1, r2 = refs[g](tb)
                yd[:, sel], yd1[:, sel], yd2[:, sel] = r0[:, None], r1[:, None], r2[:, None]
            noise = None
            if rows.rngs:
                noise = np.stack([g.standard_normal((m, 4)) for g in rows.rngs], axis=1) * noise_std
            t1 = clock()
            coeffs = rows.faults.coefficients(tb)
            t2 = clock()
            y_buf = np.empty((m, b, 2))
            u_buf = np.empty((m, b, 2))
            ok = np.zeros((m, b), bool)  # sample recorded
            alive = np.ones(b, bool)
            x, c = rows.x, rows.c
            plant = rows.plant
            tm = dict.fromkeys(PROFILE_KEYS, 0.0) if profile else None
            for j in range(m):
                t = float(tb[j])
                if profile:
                    a0 = clock()
                y = plant.measure(x)  # 2. (quantisation, rate estimator; noise below, per row as Plant.measure)
                if noise is not None:
                    y = y + noise[j]
                if profile:
                    a1 = clock()
                u, c_next = ctrl.step(t, y, RefSample(yd[j], yd1[j], yd2[j]), c, h)  # 4.
                if profile:
                    a2 = clock()
                u_f = rows.faults.apply_step(coeffs, j, u)  # 5.
                if profile:
                    a3 = clock()
                x_next = plant.advance(x, u_f, t, h, substeps)  # 6.
                if profile:
                    a4 = clock()
                if np.isfinite(u).all() and np.isfinite(c_next).all():  # the usual case: one test each
                    nf, good = None, alive
                else:
                    finite = np.isfinite(u).all(axis=-1) & np.isfinite(c_next).all(axis=-1)
                    nf, good = alive & ~finite, alive & finite
                ok[j] = good
                y_buf[j] = y[:, :2]
                u_buf[j] = u
                if rec is not None:
                    r = rows.idx
                    kk = k0 + j
                    gi = good
                    rec["x"][kk, r[gi]] = x[gi]; rec["y"][kk, r[gi]] = y[gi]
                    rec["yd"][kk, r[gi]] = yd[j][gi]; rec["yd_dot"][kk, r[gi]] = yd1[j][gi]
                    rec["yd_ddot"][kk, r[gi]] = yd2[j][gi]; rec["u"][kk, r[gi]] = u[gi]
                    rec["u_f"][kk, r[gi]] = u_f[gi]; rec["c"][kk, r[gi]] = c[gi]
                inb = plant.in_bounds(x_next)
                step_ok = good & inb
                if not step_ok.all():
                    ob = good & ~inb
                    gid = rows.idx
                    if nf is not None:
                        status[gid[nf]], stopped[gid[nf]] = _NON_FINITE, t
                    status[gid[ob]], stopped[gid[ob]] = _BOUNDS, t + h
                    alive = step_ok
                    x = np.where(step_ok[:, None], x_next, x)
                    c = np.where(step_ok[:, None], c_next, c)
                else:
                    x, c = x_next, c_next
                if profile:
                    a5 = clock()
                    tm["measure"] += a1 - a0; tm["controller"] += a2 - a1; tm["faults"] += a3 - a2
                    tm["plant"] += a4 - a3; tm["checks"] += a5 - a4
            t3 = clock()
            met.add(rows.idx, k0, ok, y_buf, yd, u_buf)
            rows.x, rows.c = x, c
            if not alive.all():
                rows = rows.take(alive)
            if profile:
                t4 = clock()
                prof["reference"] += t1 - t0
                prof["faults_setup"] += t2 - t1
                for key, v in tm.items():
                    prof[key] += v
                prof["metrics"] += t4 - t3

    return met.result(status, stopped, onset_k, onset_s, n, rate_hz, ctrl, rec, prof)
