"""The compiled path of :func:`heli_2dof.sim.loop.run_sampled` (:func:`heli_2dof.sim.closed_loop.run_block`).

Used when every part of the scenario has a compiled form: a controller with ``kernel_args``
(the adaptive laws, the LQR baselines), the plant's fixed-step integrator, a fault set of the
library's types and a library reference.  Otherwise run_sampled steps the objects in Python;
test_sampled_design pins the two paths together bit for bit.
"""

from __future__ import annotations

import numpy as np

from heli_2dof.sim import closed_loop
from heli_2dof.sim.trajectory import Trajectory, continuous_trajectory
from heli_controller import supervisor
from heli_controller.kernels import nominal_of
from heli_faults import kernels as fault_kernels
from heli_reference.references import Reference
from heli_sim import kernels as sim_kernels


def supports(scn) -> bool:
    ctrl, plant = scn.controller, scn.plant
    return (hasattr(ctrl, "kernel_args") and plant.integrator in sim_kernels.METHOD_CODES
            and isinstance(scn.reference, Reference) and fault_kernels.pack(scn.faults) is not None)


def run(scn, rate_hz: float, h: float, n: int, substeps: int, t_all: np.ndarray, progress):
    plant, ctrl, faults = scn.plant, scn.controller, scn.faults
    kind, P, A1, A2 = ctrl.kernel_args()
    pp, unc, vlim, bounds, counts = plant.kernel_args()
    if unc.ndim != 1:
        raise ValueError("run_sampled: the plant of a single run has one uncertainty (use run_batch for a batch)")
    table = fault_kernels.pack(faults)
    latch = np.zeros((table.shape[0], 3))
    faults.reset()
    yd, yd_dot, yd_ddot = (np.ascontiguousarray(np.reshape(a, (n, 2)), dtype=float) for a in scn.reference(t_all))
    noise_std = np.zeros(4) if plant.noise_std is None else np.asarray(plant.noise_std, dtype=float)
    noise = np.zeros((0, 4))
    if plant.noise_std is not None:
        state = plant.rng.bit_generator.state
        noise = plant.rng.standard_normal((n, 4))  # the draws of n measure() calls, in order
    nc = ctrl.n_states
    X, Y, U, UF, C = np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, nc))
    x = np.array(plant.x0, dtype=float)
    c = np.ascontiguousarray(ctrl.initial_state(), dtype=float)
    stops, rate = plant.stops(), plant.rate_args()
    m = np.zeros(sim_kernels.N_MEAS)
    sim_kernels.init_measurement_into(counts, x, m)
    method = plant.method_code()
    sup_cfg = getattr(ctrl, "supervisor", None)
    sup = None if sup_cfg is None else sup_cfg.pack(nominal_of(P), h)
    sst, csnap = supervisor.initial_state(), np.zeros(ctrl.n_states)
    SV = np.empty((n if sup_cfg is not None else 0, supervisor.N_RECORD))
    status, message, k, code = "completed", "", 0, closed_loop.RUNNING
    every = max(1, n // 100) if progress is not None else max(n, 1)  # blocks only to show progress
    try:
        while k < n:
            k1 = min(n, k + every)
            k, code = closed_loop.run_block(k, k1, t_all, h, substeps, method, kind, P, A1, A2, pp, unc, vlim,
                                            bounds, counts, stops, rate, m, noise, noise_std, table, latch, yd,
                                            yd_dot, yd_ddot,
                                            x, c, X, Y, U, UF, C, sup, sst, csnap, SV)
            if code != closed_loop.RUNNING:
                break
            if progress is not None:
                progress(t_all[k - 1])
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at t={k * h:.3f} s"
    if code == closed_loop.NON_FINITE:
        status, message = "non_finite", f"controller {ctrl.name} produced a non-finite command at t={t_all[k]:.4f} s"
    elif code == closed_loop.BOUNDS:
        status, message = "state_bounds", plant.bounds_message(t_all[k - 1] + h, x)
    if rate[0] > 0.0:  # the estimator where the measure() calls of the Python loop leave it
        plant.meas_state = m.reshape(1, -1)
    if plant.noise_std is not None:  # leave the generator where n_measured measure() calls leave it
        plant.rng.bit_generator.state = state
        plant.rng.standard_normal((min(n, k + (code == closed_loop.NON_FINITE)), 4))
    return Trajectory(
        t_all[:k], X[:k], Y[:k], yd[:k], yd_dot[:k], yd_ddot[:k], U[:k], UF[:k], C[:k],
        status, message, "sampled", rate_hz, ctrl.state_names,
        supervisor=SV[:k] if sup_cfg is not None else None,
    )


def supports_continuous(scn) -> bool:
    """The compiled RK45 replaces scipy's for the method it replicates (RK45)."""
    ctrl = scn.controller
    return (hasattr(ctrl, "kernel_args") and scn.plant.continuous_method == "RK45"
            and isinstance(scn.reference, Reference) and fault_kernels.pack(scn.faults) is not None)


#: RK45 steps per call of the compiled integrator (progress and Ctrl-C between calls).
STEPS_PER_CALL = 2000


def run_continuous(scn, record_rate_hz: float, progress):
    """:func:`heli_2dof.sim.loop.run_continuous` with scipy's RK45 compiled (:func:`heli_2dof.sim.closed_loop.rk45_segment`):
    the same segments at the fault breakpoints, the same recorded instants and bounds event."""
    plant, ctrl, faults = scn.plant, scn.controller, scn.faults
    kind, P, A1, A2 = ctrl.kernel_args()
    pp, unc, vlim, bounds, _ = plant.kernel_args()
    R = scn.reference.kernel_args()
    table = fault_kernels.pack(faults)
    latch = np.zeros((table.shape[0], 3))
    faults.reset()
    n = int(round(scn.duration_s * record_rate_hz))
    t_rec = np.arange(n) / record_rate_hz
    edges = [0.0] + [b for b in faults.breakpoints() if 0.0 < b < scn.duration_s] + [scn.duration_s]
    z = np.ascontiguousarray(np.concatenate([plant.x0, ctrl.initial_state()]), dtype=float)
    ts, zs = [], []
    status, message = "completed", ""
    try:
        for a, b in zip(edges[:-1], edges[1:]):
            fault_t_max = float(np.nextafter(b, a))
            sel = t_rec[(t_rec >= a) & (t_rec < b)]
            t_eval = np.ascontiguousarray(np.append(sel, b))  # ends with b: the next segment's start
            Z = np.full((t_eval.size, z.size), np.nan)
            y, f, state, ze = z.copy(), np.empty(z.size), np.zeros(5), np.empty(z.size)
            while True:
                code, te = closed_loop.rk45_segment(a, b, y, f, state, STEPS_PER_CALL, t_eval, plant.rtol, plant.atol,
                                                    fault_t_max, bounds, kind, P, A1, A2, R, pp, unc, vlim, table,
                                                    latch, Z, ze)
                if code != closed_loop.PAUSED:
                    break
                if progress is not None:
                    progress(state[0])
            k = int(state[4])
            sol_t, sol_y = t_eval[:k], Z[:k]
            keep = sol_t < b
            ts.append(sol_t[keep]); zs.append(sol_y[keep])
            if code == closed_loop.EVENT:
                status, message = "state_bounds", plant.bounds_message(te, ze[:4])
                break
            if code == closed_loop.FAILED or not np.all(np.isfinite(sol_y)):
                t_last = sol_t[-1] if k else a
                why = ("Required step size is less than spacing between numbers." if code == closed_loop.FAILED
                       else "The solver successfully reached the end of the integration interval.")
                status, message = "solver_failed", f"solve_ivp failed at t={t_last:.4f} s: {why}"
                break
            z = np.ascontiguousarray(sol_y[-1])
            if progress is not None:
                progress(b)
    except KeyboardInterrupt:
        status, message = "interrupted", "interrupted"
    return continuous_trajectory(scn, ts, zs, status, message, record_rate_hz)
