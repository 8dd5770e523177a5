"""Compiled kernels of the plant: eqs. (1)-(4), their RK4 / Euler steps, bounds and measurement.

One definition of the plant's maths, used by :mod:`heli_sim.dynamics` (single states and
batches), :class:`heli_sim.plant.Plant` (the sampled runner and the plant node), the closed
loop (heli_2dof/sim/closed_loop.py) and the controllers' kernels (``F`` and ``G^-1`` of the
nominal model).

The parameters are the record :data:`PLANT` (fields named as in eqs. 1-3) and the
uncertainty of eq. (4) the record :data:`UNCERTAINTY`.  Python holds them as the float
vectors ``pp`` (:func:`pack_params`) and ``unc`` (numba's dispatcher takes a float vector
fastest); a kernel reads them by name through :func:`plant_record` and
:func:`uncertainty_record`.

Rig options (:class:`heli_sim.plant.Plant`): ``stops = [lo, hi]`` the pitch range of the
mechanical stops in rad (``[-inf, inf]``: none), applied after every physics substep by
:func:`advance_into`; ``rate = [order, a, gain]`` the rate estimator of :func:`estimate_rates_into`
(``order = 0``: the measurement carries the true rates) with its state ``m`` per run
(:data:`N_MEAS` entries: the previous quantised angles and the filter states).
Each expression keeps the order of operations of the numpy code it replaced, so the results
are the same to the last bit where numpy used ``math``'s functions (single states).

This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import clip, inline_kernel, kernel, record_of

#: The plant's parameters (eqs. 1-3): inertias ``Jp``, ``Jy``; thrust gains ``Kpp``, ``Kpy``,
#: ``Kyp``, ``Kyy``; frictions ``mu_p``, ``mu_y``; mass ``M``; centre-of-mass distance ``L``;
#: gravity ``g``; ``kc`` the coefficient of the pitch centripetal term, ``M L`` as printed or
#: ``M L^2`` (heli_sim.params.PlantParams.centripetal).
PLANT = np.dtype([(name, np.float64) for name in
                  ("Jp", "Jy", "Kpp", "Kpy", "Kyp", "Kyy", "mu_p", "mu_y", "M", "L", "g", "kc")])
#: The uncertainty of eq. (4): ``dF = delta_f F``, ``dG = delta_g G`` and the control
#: direction ``omega = diag(omega_p, omega_y)``.
UNCERTAINTY = np.dtype([(name, np.float64) for name in ("delta_f_p", "delta_f_y", "delta_g", "omega_p", "omega_y")])
N_PARAMS = PLANT.itemsize // 8
N_UNC = UNCERTAINTY.itemsize // 8
#: Fixed-step integrator codes of :func:`advance`.
RK4, EULER = 0, 1
#: Entries of the rate estimator's state: previous angles (2), first and second filter stage (2 + 2).
N_MEAS = 6
METHOD_CODES = {"rk4": RK4, "euler": EULER}


def pack_params(p) -> np.ndarray:
    """``pp`` of a :class:`~heli_sim.params.PlantParams`: the float view of one :data:`PLANT` record."""
    rec = np.zeros(1, PLANT)
    for name in PLANT.names[:-1]:
        rec[name] = getattr(p, name)
    rec["kc"] = p.M * p.L if p.centripetal == "printed" else p.M * p.L * p.L
    return rec.view(np.float64)


@inline_kernel
def plant_record(pp):
    """The :data:`PLANT` record of the float vector ``pp``."""
    return record_of(pp, 0, PLANT)


@inline_kernel
def uncertainty_record(unc):
    """The :data:`UNCERTAINTY` record of the float vector ``unc``."""
    return record_of(unc, 0, UNCERTAINTY)


@kernel
def inertias(p, th):
    """Left-hand inertias of eqs. (1) and (2): ``Jp + M L^2`` and ``Jy + M L^2 cos^2 th``."""
    ML2 = p.M * p.L * p.L
    c = math.cos(th)
    return p.Jp + ML2, p.Jy + ML2 * c * c


@kernel
def drift(p, th, thd, psd):
    """Drift accelerations ``F = (f_p, f_y)`` of eqs. (1)-(3) and the inertias ``(jp, jy)``."""
    s, c = math.sin(th), math.cos(th)
    M, L = p.M, p.L
    ML2 = M * L * L
    jp = p.Jp + ML2  # Jp + M L^2, eq. (1)
    jy = p.Jy + ML2 * c * c  # Jy + M L^2 cos^2(th), eq. (2)
    cent = p.kc * psd * psd * s * c  # eq. (1): the pitch centripetal term
    f_p = (-M * p.g * L * c - p.mu_p * thd - cent) / jp  # eq. (1)
    f_y = (-p.mu_y * psd + 2.0 * ML2 * psd * thd * s * c) / jy  # eq. (2)
    return f_p, f_y, jp, jy


@kernel
def g_inv(p, th):
    """Closed-form ``G^-1(X1)`` of eq. (3) as ``(a00, a01, a10, a11)``."""
    jp, jy = inertias(p, th)
    det = p.Kpp * p.Kyy - p.Kpy * p.Kyp  # det(G) * jp * jy
    return p.Kyy * jp / det, -p.Kpy * jy / det, -p.Kyp * jp / det, p.Kpp * jy / det


@inline_kernel
def derivative_into(p, w, x, vp, vy, out):
    """``x'`` of eq. (4) into ``out``: ``X1' = X2``, ``X2' = (1 + delta_f) F + omega (1 + delta_g) G u_f``.

    ``p``: a :data:`PLANT` record, ``w``: an :data:`UNCERTAINTY` record.  ``G u_f`` row by
    row (eq. 3), ``(Kpp Vp + Kpy Vy) / j_p`` and ``(Kyp Vp + Kyy Vy) / j_y``.  A non-finite
    pitch gives NaN.
    """
    th, thd, psd = x[0], x[2], x[3]
    if not math.isfinite(th):
        for i in range(4):
            out[i] = math.nan
        return
    gain = 1.0 + w.delta_g
    f_p, f_y, jp, jy = drift(p, th, thd, psd)
    out[0] = thd
    out[1] = psd
    out[2] = (1.0 + w.delta_f_p) * f_p + w.omega_p * gain * (p.Kpp * vp + p.Kpy * vy) / jp
    out[3] = (1.0 + w.delta_f_y) * f_y + w.omega_y * gain * (p.Kyp * vp + p.Kyy * vy) / jy


@kernel
def stop_into(stops, z):
    """The inelastic pitch stops: outside ``[stops[0], stops[1]]`` the pitch is clamped to the
    stop and its velocity into the stop is zeroed (no bounce).  ``[-inf, inf]``: no stops."""
    if z[0] < stops[0]:
        z[0] = stops[0]
        if z[2] < 0.0:
            z[2] = 0.0
    elif z[0] > stops[1]:
        z[0] = stops[1]
        if z[2] > 0.0:
            z[2] = 0.0


@kernel
def advance_into(p, w, stops, x, vp, vy, h, substeps, method, out, ws):
    """Advance ``x`` over ``h`` holding ``(vp, vy)``: ``substeps`` equal RK4 or Euler steps of
    eq. (4) (``p``, ``w`` as :func:`derivative_into`; ``ws``: a work array of 24 entries), each
    followed by the pitch stops (:func:`stop_into`)."""
    dt = h / substeps
    z = ws[0:4]
    k1 = ws[4:8]
    k2 = ws[8:12]
    k3 = ws[12:16]
    k4 = ws[16:20]
    zs = ws[20:24]  # the stage's state
    for i in range(4):
        z[i] = x[i]
    for _ in range(substeps):
        derivative_into(p, w, z, vp, vy, k1)
        if method == EULER:
            for i in range(4):
                z[i] = z[i] + dt * k1[i]
            stop_into(stops, z)
            continue
        hh = 0.5 * dt
        for i in range(4):
            zs[i] = z[i] + hh * k1[i]
        derivative_into(p, w, zs, vp, vy, k2)
        for i in range(4):
            zs[i] = z[i] + hh * k2[i]
        derivative_into(p, w, zs, vp, vy, k3)
        for i in range(4):
            zs[i] = z[i] + dt * k3[i]
        derivative_into(p, w, zs, vp, vy, k4)
        for i in range(4):
            z[i] = z[i] + (dt / 6.0) * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
        stop_into(stops, z)
    for i in range(4):
        out[i] = z[i]


@kernel
def clip_voltage(vlim, u0, u1):
    """The amplifier's saturation (``vlim[0] <= 0``: none): ``(u0, u1)`` clipped to +-vlim."""
    if vlim[0] <= 0.0:
        return u0, u1
    return clip(u0, -vlim[0], vlim[0]), clip(u1, -vlim[1], vlim[1])


@kernel
def in_bounds(bounds, x):
    """True if ``x`` is finite and ``|angles| <= bounds[:2]``, ``|rates| <= bounds[2:]``."""
    ok = True
    for i in range(4):
        if not (abs(x[i]) <= bounds[i]):  # NaN fails
            ok = False
    return ok


@kernel
def quantize_into(counts, y):
    """Encoder quantisation of the angles of ``y`` in place (``counts[0] <= 0``: none)."""
    if counts[0] <= 0.0:
        return
    for i in range(2):
        q = 2.0 * np.pi / counts[i]
        y[i] = np.round(y[i] / q) * q


@kernel
def estimate_rates_into(rate, y, m):
    """Rates estimated from the quantised angles ``y[:2]`` into ``y[2:]``; ``m`` the estimator's
    state (:data:`N_MEAS`), updated in place.  ``rate[0] = 0``: nothing to do (true rates).

    As Quanser's courseware does it: a filtered derivative of the encoder angle,
    ``s wc / (s + wc)`` (``rate[0] = 1``) or ``s wc^2 / (s + wc)^2`` (``rate[0] = 2``),
    discretised at the control rate as the backward difference ``(th_k - th_{k-1}) / h``
    followed by one or two first-order low passes with the matched pole ``a = exp(-wc h)``:
    ``v_k = a v_{k-1} + (1 - a) d_k``, i.e. ``rate = [order, a, 1 - a]`` with the ``1 / h`` of
    the difference folded into ``rate[2] = (1 - a) / h``.  ``m = [th_{k-1} (2), v1 (2), v2 (2)]``;
    a fresh state (:func:`heli_sim.plant.Plant.reset_measurement`) is set from the first angles
    with zero rates (a rig at rest).
    """
    order = rate[0]
    if order <= 0.0:
        return
    a, b = rate[1], rate[2]
    for i in range(2):
        d = y[i] - m[i]
        m[i] = y[i]
        v = a * m[2 + i] + b * d
        m[2 + i] = v
        if order >= 2.0:
            v = a * m[4 + i] + (1.0 - a) * v
            m[4 + i] = v
        y[2 + i] = v


@kernel
def init_measurement_into(counts, x, m):
    """A fresh rate estimator state for the first sample ``x``: its quantised angles, zero rates."""
    m[0], m[1] = x[0], x[1]
    quantize_into(counts, m)
    for i in range(2, 6):
        m[i] = 0.0


@kernel
def measure_rows(counts, rate, x, m, y):
    """Quantised angles and estimated rates of every row (``m`` ``(n, N_MEAS)``, ``y`` ``(n, 4)``)."""
    for r in range(x.shape[0]):
        for i in range(4):
            y[r, i] = x[r, i]
        quantize_into(counts, y[r])
        estimate_rates_into(rate, y[r], m[r])


@kernel
def derivative_rows(pp, unc, x, u, out):
    """:func:`derivative_into` for every row: ``x`` ``(n, 4)``, ``u`` ``(n, 2)``, ``unc`` ``(n, 5)``."""
    p = plant_record(pp)
    for r in range(x.shape[0]):
        derivative_into(p, uncertainty_record(unc[r]), x[r], u[r, 0], u[r, 1], out[r])


@kernel
def advance_rows(pp, unc, vlim, stops, x, u, h, substeps, method, out):
    """:func:`advance_into` of the saturated voltage for every row (shapes as :func:`derivative_rows`)."""
    ws = np.empty(24)
    p = plant_record(pp)
    for r in range(x.shape[0]):
        vp, vy = clip_voltage(vlim, u[r, 0], u[r, 1])
        advance_into(p, uncertainty_record(unc[r]), stops, x[r], vp, vy, h, substeps, method, out[r], ws)


@kernel
def drift_rows(pp, x, f_out, jinv_out):
    """``F`` of eq. (3) and ``G^-1`` for every row of ``x`` ``(n, 4)``: ``(n, 2)`` and ``(n, 4)``."""
    p = plant_record(pp)
    for r in range(x.shape[0]):
        f_p, f_y, _, _ = drift(p, x[r, 0], x[r, 2], x[r, 3])
        f_out[r, 0] = f_p
        f_out[r, 1] = f_y
        a00, a01, a10, a11 = g_inv(p, x[r, 0])
        jinv_out[r, 0] = a00
        jinv_out[r, 1] = a01
        jinv_out[r, 2] = a10
        jinv_out[r, 3] = a11


@kernel
def inertias_rows(pp, th, jp_out, jy_out):
    """:func:`inertias` for every entry of ``th`` ``(n,)``."""
    p = plant_record(pp)
    for r in range(th.shape[0]):
        jp, jy = inertias(p, th[r])
        jp_out[r] = jp
        jy_out[r] = jy


@kernel
def advance(pp, unc, vlim, stops, x, u, h, substeps, method):
    """:func:`advance_into` of the saturated voltage ``u`` for one state; a new array."""
    out = np.empty(4)
    vp, vy = clip_voltage(vlim, u[0], u[1])
    advance_into(plant_record(pp), uncertainty_record(unc), stops, x, vp, vy, h, substeps, method, out, np.empty(24))
    return out
