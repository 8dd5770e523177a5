"""The sampled-data closed loop of :func:`heli_2dof.sim.loop.run_sampled` as one compiled kernel.

:func:`run_block` performs, for samples ``k0 <= k < k1``, exactly the operations of
``run_sampled`` in the same order, by calling the kernels every other caller uses:

1. ``y_k``: the state, quantised (:func:`heli_sim.kernels.quantize_into`), its rates
   estimated from the angles if the plant says so (:func:`heli_sim.kernels.estimate_rates_into`,
   state ``m``), and plus the pre-drawn noise ``noise[k] * noise_std``;
2. ``u_k, c_{k+1}``: :func:`heli_controller.kernels.step_checked_into` with the reference of sample k;
   a non-finite result stops the run (sample k not recorded); with the fault-tolerance
   supervisor on, :func:`heli_controller.supervisor.supervise_into` then turns ``u_k`` into the
   command sent (a non-finite one stops the run too), and its state is recorded;
3. ``u_f,k``: :func:`heli_faults.kernels.apply_into`;
4. ``x_{k+1}``: :func:`heli_sim.kernels.advance_into` of the saturated voltage, with the
   pitch stops; leaving the state bounds stops the run (sample k recorded).

Python calls it block by block (progress, Ctrl-C between blocks).  This module never imports
rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import inline_kernel, kernel
from heli_controller.kernels import gains_record, nominal_of, rhs_into, scratch_size, step_checked_into
from heli_faults.kernels import FAULT, apply_into
from heli_controller.supervisor import N_RECORD, initial_state, record_into, supervise_into
from heli_reference.kernels import evaluate_into
from heli_sim.kernels import (advance_into, clip_voltage, derivative_into, estimate_rates_into, in_bounds,
                              plant_record, quantize_into, uncertainty_record)

RUNNING, NON_FINITE, BOUNDS = 0, 1, 2


@kernel
def run_block(k0, k1, t_all, h, substeps, method,
              kind, P, A1, A2,
              pp, unc, vlim, bounds, counts, stops, rate, m, noise, noise_std,
              faults, latch, yd, yd1, yd2,
              x, c, X, Y, U, UF, C, sup, sst, csnap, SV):
    """Samples ``k0 .. k1 - 1``; ``x``, ``c`` and the rate estimator's state ``m`` are advanced in place.

    ``sup``: the supervisor's parameters (:meth:`heli_controller.supervisor.SupervisorConfig.pack`;
    ``None``: no supervisor), ``sst`` its state and ``csnap`` its copy of the controller's state,
    advanced in place, and ``SV`` ``(n, N_RECORD)`` its recorded columns per sample (``U`` holds
    the command sent).

    Returns ``(k, status)``: the number of recorded samples and :data:`RUNNING`,
    :data:`NON_FINITE` or :data:`BOUNDS`.
    """
    nc = c.shape[0]
    y = np.empty(4)
    u = np.empty(2)
    uf = np.empty(2)
    c_next = np.empty(nc)
    x_next = np.empty(4)
    ws = np.empty(scratch_size(P, nc))
    ws_plant = np.empty(24)
    g, plant, unc_rec = gains_record(P), plant_record(pp), uncertainty_record(unc)  # the records, read once
    has_noise = noise.shape[0] > 0
    u_sent = np.empty(2)
    for k in range(k0, k1):
        t = t_all[k]
        for i in range(4):
            y[i] = x[i]
        quantize_into(counts, y)
        estimate_rates_into(rate, y, m)
        if has_noise:
            for i in range(4):
                y[i] = y[i] + noise[k, i] * noise_std[i]
        if not step_checked_into(kind, g, A1, A2, y, yd[k], yd1[k], yd2[k], c, h, u, c_next, ws):
            return k, NON_FINITE
        if sup is not None:  # None: no supervisor, none compiled in (numba prunes the branch)
            supervise_into(sup, sst, t, h, y, yd[k], yd1[k], yd2[k], u, c_next, csnap, u_sent)
            if not (math.isfinite(u_sent[0]) and math.isfinite(u_sent[1])):
                return k, NON_FINITE  # no NaN reaches a command, the supervisor's neither
            record_into(sst, u, SV[k])
            u[0], u[1] = u_sent[0], u_sent[1]
        apply_into(faults, latch, t, u[0], u[1], uf)
        for i in range(4):
            X[k, i] = x[i]
            Y[k, i] = y[i]
        U[k, 0], U[k, 1] = u[0], u[1]
        UF[k, 0], UF[k, 1] = uf[0], uf[1]
        for i in range(nc):
            C[k, i] = c[i]
        vp, vy = clip_voltage(vlim, uf[0], uf[1])
        advance_into(plant, unc_rec, stops, x, vp, vy, h, substeps, method, x_next, ws_plant)
        for i in range(4):
            x[i] = x_next[i]
        for i in range(nc):
            c[i] = c_next[i]
        if not in_bounds(bounds, x):
            return k + 1, BOUNDS
    return k1, RUNNING


def warm_up(supervised: bool = False) -> float:
    """Compile (or load from numba's cache) every kernel a run uses; returns the wall time in s.

    One short sampled run of each controller kind through :func:`run_block` and the Python
    entry points (single sample and batch), as ``heli sim``, the batch engine and the nodes
    call them.  ``supervised``: also the loop with the fault-tolerance supervisor, which is
    compiled apart (a run without it never compiles it) and the supervisor's own entry points.
    """
    import time

    from heli_controller.adaptive import AdaptiveNNFTC, ConventionalRBF
    from heli_controller.base import RefSample, warm_up as warm_controller
    from heli_controller.lqr import PaperLQR, QuanserLQRI
    from heli_controller.supervisor import SupervisorConfig
    from heli_sim.dynamics import Uncertainty
    from heli_sim.params import PAPER
    from heli_sim.plant import Plant

    t0 = time.perf_counter()
    plant = Plant(PAPER, Uncertainty())
    pp, unc, vlim, bounds, counts = plant.kernel_args()
    n, h = 2, 1e-3
    t_all = np.arange(n) * h
    z2 = np.zeros((n, 2))

    def block(ctrl, sup):
        kind, P, A1, A2 = ctrl.kernel_args()
        nc = ctrl.n_states
        run_block(0, n, t_all, h, 1, 0, kind, P, A1, A2, pp, unc, vlim, bounds, counts, plant.stops(),
                  plant.rate_args(), np.zeros(6), np.zeros((0, 4)),
                  np.zeros(4), np.zeros(0, FAULT), np.zeros((0, 3)), z2.copy(), z2.copy(), z2.copy(), np.zeros(4),
                  np.zeros(nc), np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 2)), np.empty((n, 2)),
                  np.empty((n, nc)), sup, initial_state(), np.zeros(nc), np.zeros((n, N_RECORD)))

    for ctrl in (AdaptiveNNFTC(PAPER), ConventionalRBF(PAPER), PaperLQR(PAPER), QuanserLQRI(PAPER)):
        warm_controller(ctrl, h)
        nc = ctrl.n_states
        ref = RefSample(z2, z2, z2)
        ctrl.step(0.0, np.zeros((n, 4)), ref, np.zeros((n, nc)), h)
        ctrl.rhs(0.0, np.zeros((n, 4)), ref, np.zeros((n, nc)))
        ctrl.rhs(0.0, np.zeros(4), RefSample(np.zeros(2), np.zeros(2), np.zeros(2)), np.zeros(nc))
        ctrl.diagnostics_rows(t_all, np.zeros((n, 4)), ref, np.zeros((n, nc)))
        block(ctrl, None)
    if supervised:  # the supervisor watches the adaptive law
        ctrl = AdaptiveNNFTC(PAPER)
        warm_up_supervisor()
        block(ctrl, SupervisorConfig().pack(nominal_of(ctrl.kernel_args()[1]), h))
    plant.advance(np.zeros(4), np.zeros(2), 0.0, h, 1)
    plant.advance(np.zeros((n, 4)), z2, 0.0, h, 1)
    return time.perf_counter() - t0


def warm_up_supervisor() -> None:
    """Compile (or load) the supervisor's own kernels, as the controller node calls them; they
    need none of the loop's, so this may run in a process of its own beside :func:`warm_up`."""
    from heli_controller.adaptive import AdaptiveNNFTC
    from heli_controller.supervisor import BoundSupervisor, SupervisorConfig
    from heli_sim.params import PAPER

    ctrl = AdaptiveNNFTC(PAPER)
    BoundSupervisor(SupervisorConfig(), nominal_of(ctrl.kernel_args()[1]), 1e-3, ctrl.n_states).warm_up()


# --------------------------------------------------------------------------------------
# continuous time: the paper's setting (heli_2dof.sim.loop.run_continuous)
# --------------------------------------------------------------------------------------
# scipy.integrate.RK45 (Dormand-Prince 5(4), scipy 1.17 rk.py / common.py), coefficients as
# scipy writes them.
_C = np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1])
_A = np.array([
    [0, 0, 0, 0, 0],
    [1 / 5, 0, 0, 0, 0],
    [3 / 40, 9 / 40, 0, 0, 0],
    [44 / 45, -56 / 15, 32 / 9, 0, 0],
    [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0],
    [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656]])
_B = np.array([35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84])
_E = np.array([-71 / 57600, 0, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40])
_P = np.array([
    [1, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
    [0, 0, 0, 0],
    [0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
    [0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
    [0, 127303824393 / 49829197408, -318862633887 / 49829197408, 701980252875 / 199316789632],
    [0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
    [0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423]])
_EPS = float(np.finfo(float).eps)
SOLVED, EVENT, FAILED, PAUSED = 0, 1, -1, -2


@inline_kernel
def _ode_rhs(t, z, out, fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws):
    """``z' = [x', c']``: the controller (eqs. 17-21 or the LQR) and eq. (4) in one ODE."""
    x = z[:4]
    c = z[4:]
    yd, yd1, yd2, u, uf = work[0], work[1], work[2], work[3], work[4]
    evaluate_into(R, t, yd, yd1, yd2)
    cdot = out[4:]
    rhs_into(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws)
    apply_into(faults, latch, min(t, fault_t_max), u[0], u[1], uf)
    vp, vy = clip_voltage(vlim, uf[0], uf[1])
    derivative_into(p, w, x, vp, vy, out)  # eq. (4)


@kernel
def _norm(v):
    """scipy's RMS norm, ``|v| / sqrt(n)``."""
    s = 0.0
    for i in range(v.shape[0]):
        s += v[i] * v[i]
    return math.sqrt(s) / v.shape[0] ** 0.5


@kernel
def _margin(bounds, z):
    """The bounds event: the smallest normalised distance to a state bound (Plant.bounds_margin)."""
    m = 1.0 - abs(z[0]) / bounds[0]
    for i in range(1, 4):
        v = 1.0 - abs(z[i]) / bounds[i]
        if v < m:
            m = v
    return m


@kernel
def _dense(t, t_old, h, y_old, Q, out):
    """scipy's RkDenseOutput at ``t``: ``y_old + h Q [x, x^2, x^3, x^4]``, ``x = (t - t_old) / h``."""
    x = (t - t_old) / h
    p0 = x
    p1 = p0 * x
    p2 = p1 * x
    p3 = p2 * x
    for i in range(out.shape[0]):
        out[i] = y_old[i] + h * (Q[i, 0] * p0 + Q[i, 1] * p1 + Q[i, 2] * p2 + Q[i, 3] * p3)


@kernel
def _initial_step(a, b, y, f, rtol, atol, fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work,
                  ws):
    """scipy's ``select_initial_step`` (error estimator order 4): the first ``h_abs``."""
    n = y.shape[0]
    scale = np.empty(n)
    interval = abs(b - a)
    tmp = np.empty(n)
    for i in range(n):
        scale[i] = atol + abs(y[i]) * rtol
    for i in range(n):
        tmp[i] = y[i] / scale[i]
    d0 = _norm(tmp)
    for i in range(n):
        tmp[i] = f[i] / scale[i]
    d1 = _norm(tmp)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    y1 = np.empty(n)
    for i in range(n):
        y1[i] = y[i] + h0 * 1.0 * f[i]
    f1 = np.empty(n)
    _ode_rhs(a + h0 * 1.0, y1, f1, fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws)
    for i in range(n):
        tmp[i] = (f1[i] - f[i]) / scale[i]
    d2 = _norm(tmp) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** (1 / (4 + 1))
    return min(100 * h0, h1, interval)


@inline_kernel
def _rk_step(t, h, y, f, K, ys, y_new, scale, err, rtol, atol, fault_t_max, kind, g, A1, A2, R, p, w, vlim,
             faults, latch, work, ws):
    """scipy's ``rk_step`` of Dormand-Prince 5(4) from ``(t, y)``, ``f = y'``: the stages ``K``,
    ``y_new``; returns the RMS norm of the scaled error estimate."""
    n = y.shape[0]
    for i in range(n):
        K[0, i] = f[i]
    for s in range(1, 6):
        for i in range(n):
            dy = 0.0
            for j in range(s):
                dy += K[j, i] * _A[s, j]
            ys[i] = y[i] + dy * h
        _ode_rhs(t + _C[s] * h, ys, K[s], fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws)
    for i in range(n):
        acc = 0.0
        for j in range(6):
            acc += K[j, i] * _B[j]
        y_new[i] = y[i] + h * acc
    _ode_rhs(t + h, y_new, K[6], fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws)
    for i in range(n):
        scale[i] = atol + max(abs(y[i]), abs(y_new[i])) * rtol
        e = 0.0
        for j in range(7):
            e += K[j, i] * _E[j]
        err[i] = e * h / scale[i]
    return _norm(err)


@inline_kernel
def _dense_coefficients(K, Q):
    """scipy's ``RkDenseOutput`` coefficients ``Q = K^T P`` of the last step."""
    n = Q.shape[0]
    for i in range(n):
        for k in range(4):
            acc = 0.0
            for j in range(7):
                acc += K[j, i] * _P[j, k]
            Q[i, k] = acc


@inline_kernel
def _accepted_step(t, b, h_abs, min_step, y, f, K, ys, y_new, scale, err, rtol, atol,
                   fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws):
    """scipy's ``RungeKutta._step_impl``: trial steps from ``(t, y)`` until one is accepted
    (:func:`_rk_step` leaves its stages in ``K`` and its state in ``y_new``).  Returns
    ``(ok, t_new, h_abs)``, ``ok`` False once ``h_abs`` falls below ``min_step``."""
    t_new = t
    accepted = False
    rejected = False
    while not accepted:
        if h_abs < min_step:
            return False, t, h_abs
        h = h_abs
        t_new = t + h
        if t_new - b > 0:
            t_new = b
        h = t_new - t
        h_abs = abs(h)
        error_norm = _rk_step(t, h, y, f, K, ys, y_new, scale, err, rtol, atol,
                              fault_t_max, kind, g, A1, A2, R, p, w, vlim, faults, latch, work, ws)
        if error_norm < 1:
            if error_norm == 0:
                factor = 10.0
            else:
                factor = min(10.0, 0.9 * error_norm ** (-1 / (4 + 1)))
            if rejected:
                factor = min(1.0, factor)
            h_abs *= factor
            accepted = True
        else:
            shrink = 0.9 * error_norm ** (-1 / (4 + 1))
            h_abs *= shrink if shrink > 0.2 else 0.2  # Python's max(0.2, shrink): NaN gives 0.2
            rejected = True
    return True, t_new, h_abs


@kernel
def rk45_segment(a, b, y, f, state, max_steps, t_eval, rtol, atol, fault_t_max, bounds,
                 kind, P, A1, A2, R, pp, unc, vlim, faults, latch, Z, ze):
    """``solve_ivp(fun, (a, b), y, method="RK45", t_eval=t_eval, events=bounds event)``, compiled.

    The step-size control, the first step, the dense output at ``t_eval`` and the terminal
    event (found with Brent's method on the dense output) are scipy's.  Writes ``Z[i]`` for
    each ``t_eval[i]`` reached.  Resumable: after ``max_steps`` steps it returns
    :data:`PAUSED` with ``y``, ``f`` and ``state = [t, h_abs, g, started, n_written]`` kept;
    call again to continue.  Returns ``(status, t_event)``; ``ze`` gets the event state.
    """
    n = y.shape[0]
    work = np.empty((5, 2))
    ws = np.empty(scratch_size(P, n - 4))  # y = [x (4), c]
    gains, plant, unc_rec = gains_record(P), plant_record(pp), uncertainty_record(unc)  # the records, read once
    K = np.empty((7, n))
    scale = np.empty(n)
    if state[3] == 0.0:
        _ode_rhs(a, y, f, fault_t_max, kind, gains, A1, A2, R, plant, unc_rec, vlim, faults, latch, work, ws)
        state[0] = a
        state[1] = _initial_step(a, b, y, f, rtol, atol, fault_t_max, kind, gains, A1, A2, R, plant, unc_rec, vlim, faults,
                                 latch, work, ws)
        state[2] = _margin(bounds, y)
        state[3] = 1.0
        state[4] = 0.0
    t = state[0]
    h_abs = state[1]
    g = state[2]
    ie = int(state[4])
    steps = 0
    n_eval = t_eval.shape[0]
    y_new = np.empty(n)
    ys = np.empty(n)
    Q = np.empty((n, 4))
    y_old = np.empty(n)
    err = np.empty(n)
    while True:
        if t == b:
            state[4] = ie
            return SOLVED, math.nan
        if steps == max_steps:
            state[0], state[1], state[2], state[4] = t, h_abs, g, ie
            return PAUSED, math.nan
        steps += 1
        # RungeKutta._step_impl
        min_step = 10 * abs(np.nextafter(t, np.inf) - t)
        if h_abs < min_step:
            h_abs = min_step
        ok, t_new, h_abs = _accepted_step(t, b, h_abs, min_step, y, f, K, ys, y_new, scale, err, rtol, atol,
                                          fault_t_max, kind, gains, A1, A2, R, plant, unc_rec, vlim, faults, latch, work, ws)
        if not ok:
            state[0], state[4] = t, ie
            return FAILED, math.nan
        t_old = t
        for i in range(n):
            y_old[i] = y[i]
            y[i] = y_new[i]
            f[i] = K[6, i]
        t = t_new
        hd = t - t_old
        _dense_coefficients(K, Q)
        status = SOLVED if t - b >= 0 else PAUSED  # PAUSED here: not finished
        # the terminal bounds event (direction -1): g >= 0 before, g_new <= 0 after
        g_new = _margin(bounds, y)
        t_stop = t
        if g >= 0 and g_new <= 0:
            t_stop = _brentq_event(t_old, t, hd, y_old, Q, bounds, ze)
            _dense(t_stop, t_old, hd, y_old, Q, ze)
            status = EVENT
        g = g_new
        while ie < n_eval and t_eval[ie] <= t_stop:
            _dense(t_eval[ie], t_old, hd, y_old, Q, Z[ie])
            ie += 1
        if status == EVENT or status == SOLVED:
            state[0], state[4] = t_stop, ie
            return status, (t_stop if status == EVENT else math.nan)


@kernel
def _event_at(t, t_old, h, y_old, Q, bounds, buf):
    _dense(t, t_old, h, y_old, Q, buf)
    return _margin(bounds, buf)


@kernel
def _brentq_event(xa, xb, h, y_old, Q, bounds, buf):
    """scipy.optimize.brentq (xtol = rtol = 4 eps) of the bounds event on the dense output."""
    xtol = 4 * _EPS
    rtol = 4 * _EPS
    xpre, xcur = xa, xb
    xblk, fblk, spre, scur = 0.0, 0.0, 0.0, 0.0
    fpre = _event_at(xpre, xa, h, y_old, Q, bounds, buf)
    fcur = _event_at(xcur, xa, h, y_old, Q, bounds, buf)
    if fpre == 0:
        return xpre
    if fcur == 0:
        return xcur
    for _ in range(100):
        if fpre != 0 and fcur != 0 and (fpre < 0) != (fcur < 0):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (xtol + rtol * abs(xcur)) / 2
        sbis = (xblk - xcur) / 2
        if fcur == 0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)
            else:
                dpre = (fpre - fcur) / (xpre - xcur)
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2 * abs(stry) < min(abs(spre), 3 * abs(sbis) - delta):
                spre, scur = scur, stry
            else:
                spre, scur = sbis, sbis
        else:
            spre, scur = sbis, sbis
        xpre, fpre = xcur, fcur
        if abs(scur) > delta:
            xcur += scur
        else:
            xcur += delta if sbis > 0 else -delta
        fcur = _event_at(xcur, xa, h, y_old, Q, bounds, buf)
    return xcur
