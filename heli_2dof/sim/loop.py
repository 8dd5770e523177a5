"""The one closed loop: reference(t) -> controller -> faults -> plant (docs/design.md section 4).

Two runners share it:

* :func:`run_sampled` -- the sampled-data loop at the control rate with zero-order hold.
  At sample ``t_k`` the controller sees the measured state ``y_k``, commands ``u_k`` and
  advances its state over the period; the fault injector maps ``u_k`` to ``u_f,k``; the
  plant integrates eq. (4) over the period with ``u_f,k`` held, in physics substeps.  The
  lockstep node graph performs exactly these operations in the same order.
* :func:`run_continuous` -- the paper's setting: the controller states are integrated
  inside the ODE together with the plant (scipy ``solve_ivp``, adaptive step).  The
  integration is split at fault onsets/ends, and a terminal event stops it at the plant's
  state bounds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from heli_2dof.sim import compiled_loop
from heli_2dof.sim.trajectory import Scenario, Trajectory, continuous_trajectory
from heli_controller.base import RefSample
from heli_sim.grid import SampleGrid

__all__ = ["Progress", "Scenario", "Trajectory", "continuous_trajectory", "run_continuous", "run_sampled"]

Progress = Callable[[float], None]


def _ref(reference, t) -> RefSample:
    yd, yd_dot, yd_ddot = reference(t)
    return RefSample(np.asarray(yd), np.asarray(yd_dot), np.asarray(yd_ddot))


def run_sampled(
    scn: Scenario, rate_hz: float, substeps: int | None = None, progress: Progress | None = None
) -> Trajectory:
    """Sampled-data run at ``rate_hz`` with zero-order hold (see module docstring).

    The samples, the period ``h`` and the substeps are those of :class:`heli_sim.grid.SampleGrid`.

    Parameters
    ----------
    scn : Scenario
        From :func:`heli_2dof.sim.scenario.build_scenario` (mode ``sampled``).
    rate_hz : float
        Control rate [Hz].
    substeps : int, optional
        Physics substeps per period; from the plant's ``physics_rate_hz`` when None.
    progress : callable, optional
        ``progress(t)`` with the run time [s], about a hundred times per run.

    Returns
    -------
    Trajectory
        The samples up to the end or the stop; ``status`` ``completed``, ``state_bounds``,
        ``non_finite`` (the controller's command or state) or ``interrupted``, and a
        one-line ``message`` for every status but ``completed``.
    """
    plant, ctrl, faults = scn.plant, scn.controller, scn.faults
    grid = SampleGrid.for_run(rate_hz, scn.duration_s, plant.physics_rate_hz, substeps)
    h, n, substeps = grid.h, grid.n, grid.substeps
    t_all = grid.times()
    plant.reset_measurement()  # the rate estimator starts afresh with the run, as in a new plant node
    if compiled_loop.supports(scn):  # the same operations, as one compiled kernel
        return compiled_loop.run(scn, rate_hz, h, n, substeps, t_all, progress)
    yd, yd_dot, yd_ddot = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    X = np.empty((n, 4)); Y = np.empty((n, 4)); U = np.empty((n, 2)); UF = np.empty((n, 2))
    C = np.empty((n, ctrl.n_states))
    faults.reset()
    x = plant.x0.copy()
    c = ctrl.initial_state()
    sup = _bound_supervisor(ctrl, h)  # the compiled loop's supervisor, called from Python
    SV = np.empty((n, sup.row.shape[0])) if sup is not None else None
    status, message, k = "completed", "", 0
    every = max(1, n // 100)
    try:
        for k in range(n):
            t = t_all[k]
            y = plant.measure(x)
            ref = _ref(scn.reference, t)  # scalar evaluation, as the reference node does
            yd[k], yd_dot[k], yd_ddot[k] = ref.yd, ref.yd_dot, ref.yd_ddot
            u, c_next = ctrl.step(t, y, ref, c, h)
            if not (np.all(np.isfinite(u)) and np.all(np.isfinite(c_next))):
                status, message = "non_finite", f"controller {ctrl.name} produced a non-finite command at t={t:.4f} s"
                break
            if sup is not None:
                c_next = np.array(c_next, dtype=float)  # set back in place at a reversal
                u = _supervised(sup, t, y, ref, u, c_next, SV[k])
                if u is None:
                    status, message = "non_finite", f"controller {ctrl.name}'s supervisor produced a non-finite " \
                                                    f"command at t={t:.4f} s"
                    break
            u_f = faults.apply(t, u)
            X[k], Y[k], U[k], UF[k], C[k] = x, y, u, u_f, c
            x = plant.advance(x, u_f, t, h, substeps)
            c = c_next
            if not plant.in_bounds(x):
                k += 1
                status, message = "state_bounds", plant.bounds_message(t + h, x)
                break
            if progress is not None and k % every == 0:
                progress(t)
        else:
            k = n
    except KeyboardInterrupt:
        status, message = "interrupted", f"interrupted at t={k * h:.3f} s"
    return Trajectory(
        t_all[:k], X[:k], Y[:k], yd[:k], yd_dot[:k], yd_ddot[:k], U[:k], UF[:k], C[:k],
        status, message, "sampled", rate_hz, ctrl.state_names,
        supervisor=SV[:k] if sup is not None else None,
    )


def run_continuous(
    scn: Scenario, record_rate_hz: float = 1000.0, progress: Progress | None = None
) -> Trajectory:
    """Continuous-time run: plant and controller states in one ODE (the paper's setting).

    Parameters
    ----------
    scn : Scenario
        From :func:`heli_2dof.sim.scenario.build_scenario` (mode ``continuous``).
    record_rate_hz : float
        Rate of the recorded samples [Hz].
    progress : callable, optional
        ``progress(t)`` with the solver's time [s].

    Returns
    -------
    Trajectory
        Samples on the record grid up to the end or the stop; ``status`` ``completed``,
        ``state_bounds``, ``solver_failed`` or ``interrupted``, and a one-line ``message``
        for every status but ``completed``.
    """
    if compiled_loop.supports_continuous(scn):  # scipy's RK45, compiled with the right-hand side
        return compiled_loop.run_continuous(scn, record_rate_hz, progress)
    from scipy.integrate import solve_ivp  # only here: heli sim does not import scipy otherwise

    plant, ctrl, faults = scn.plant, scn.controller, scn.faults
    faults.reset()
    # Faults switch on at t = start (inclusive).  Runge-Kutta stages of the last step of a
    # segment [a, b) are evaluated at t = b itself, so faults are evaluated at times clamped
    # to just below b: each segment sees only its own side of the discontinuity.
    fault_t_max = [np.inf]

    report = progress or (lambda _t: None)

    def fun(t, z):
        x, c = z[:4], z[4:]
        report(t)
        u, c_dot = ctrl.rhs(t, x, _ref(scn.reference, t), c)
        return np.concatenate([plant.derivative(x, faults.apply(min(t, fault_t_max[0]), u)), c_dot])

    def leave_bounds(t, z):
        return plant.bounds_margin(z[:4])

    leave_bounds.terminal = True
    leave_bounds.direction = -1

    n = int(round(scn.duration_s * record_rate_hz))
    t_rec = np.arange(n) / record_rate_hz
    edges = [0.0] + [b for b in faults.breakpoints() if 0.0 < b < scn.duration_s] + [scn.duration_s]
    z = np.concatenate([plant.x0, ctrl.initial_state()])
    ts, zs = [], []
    status, message = "completed", ""
    try:
        for a, b in zip(edges[:-1], edges[1:]):
            fault_t_max[0] = np.nextafter(b, a)
            sel = t_rec[(t_rec >= a) & (t_rec < b)]
            # t_eval ends with b itself: the segment's end state starts the next segment.
            sol = solve_ivp(
                fun, (a, b), z, method=plant.continuous_method, t_eval=np.append(sel, b),
                events=leave_bounds, rtol=plant.rtol, atol=plant.atol,
            )
            keep = sol.t < b
            ts.append(sol.t[keep]); zs.append(sol.y.T[keep])
            if sol.status == 1:  # terminal event: bounds
                te, ze = sol.t_events[0][0], sol.y_events[0][0]
                status, message = "state_bounds", plant.bounds_message(te, ze[:4])
                break
            if sol.status < 0 or not np.all(np.isfinite(sol.y)):
                status, message = "solver_failed", f"solve_ivp failed at t={sol.t[-1]:.4f} s: {sol.message}"
                break
            z = sol.y[:, -1]
    except KeyboardInterrupt:
        status, message = "interrupted", "interrupted"
    return continuous_trajectory(scn, ts, zs, status, message, record_rate_hz)


def _bound_supervisor(ctrl, h: float):
    """The controller's fault-tolerance supervisor at period ``h`` (as the controller node
    binds it), or None when it has none."""
    cfg = getattr(ctrl, "supervisor", None)
    if cfg is None:
        return None
    from heli_controller.kernels import nominal_of
    from heli_controller.supervisor import BoundSupervisor

    return BoundSupervisor(cfg, nominal_of(ctrl.kernel_args().gains), h, ctrl.n_states)


def _supervised(sup, t: float, y, ref: RefSample, u, c_next: np.ndarray, row: np.ndarray):
    """The supervisor's command for the controller's ``u`` (a new array; its columns into
    ``row``), or None if it is not finite."""
    u_sent = sup(t, *(np.ascontiguousarray(a, dtype=float) for a in (y, ref.yd, ref.yd_dot, ref.yd_ddot, u)), c_next)
    if not np.all(np.isfinite(u_sent)):
        return None
    row[:] = sup.row
    return u_sent.copy()
