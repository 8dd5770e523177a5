"""Compiled kernels of the plant: eqs. (1)-(4), their RK4 / Euler steps, bounds and measurement.

One definition of the plant's maths, used by :mod:`heli_sim.dynamics` (single states and
batches), :class:`heli_sim.plant.Plant` (the sampled runner, the batch engine and the
plant node) and the controllers' kernels (``F`` and ``G^-1`` of the nominal model).

Parameters travel as a float vector ``pp`` (:func:`pack_params`):

====  =======  ==============================================================
 idx   name     meaning
====  =======  ==============================================================
 0     Jp       pitch inertia
 1     Jy       yaw inertia
 2-5   Kpp..    Kpp, Kpy, Kyp, Kyy thrust gains
 6     mu_p     pitch friction
 7     mu_y     yaw friction
 8     M        mass
 9     L        centre-of-mass distance
 10    g        gravity
 11    kc       coefficient of the pitch centripetal term: M L (as printed) or M L^2
====  =======  ==============================================================

and the uncertainty of eq. (4) as ``unc = [delta_f_p, delta_f_y, delta_g, omega_p, omega_y]``.

Rig options (:class:`heli_sim.plant.Plant`): ``stops = [lo, hi]`` the pitch range of the
mechanical stops in rad (``[-inf, inf]``: none), applied after every physics substep by
:func:`advance_into`; ``rate = [order, a, gain]`` the rate estimator of :func:`estimate_rates_into`
(``order = 0``: the measurement carries the true rates) with its state ``m`` per run
(:data:`N_MEAS` entries: the previous quantised angles and the filter states).
Each expression is written in the order of the numpy code it replaced, so the results are
the same to the last bit where numpy used ``math``'s functions (single states).

This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_sim.jit import kernel

N_PARAMS = 12
N_UNC = 5
#: Fixed-step integrator codes of :func:`advance`.
RK4, EULER = 0, 1
#: Entries of the rate estimator's state: previous angles (2), first and second filter stage (2 + 2).
N_MEAS = 6
METHOD_CODES = {"rk4": RK4, "euler": EULER}


def pack_params(p) -> np.ndarray:
    """``pp`` of a :class:`~heli_sim.params.PlantParams` (see the module docstring)."""
    kc = p.M * p.L if p.centripetal == "printed" else p.M * p.L * p.L
    return np.array([p.Jp, p.Jy, p.Kpp, p.Kpy, p.Kyp, p.Kyy, p.mu_p, p.mu_y, p.M, p.L, p.g, kc], dtype=float)


@kernel
def clip(v, lo, hi):
    """``np.clip`` of one number: NaN stays NaN."""
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@kernel
def inertias(pp, th):
    """Left-hand inertias of eqs. (1) and (2): ``Jp + M L^2`` and ``Jy + M L^2 cos^2 th``."""
    ML2 = pp[8] * pp[9] * pp[9]
    c = math.cos(th)
    return pp[0] + ML2, pp[1] + ML2 * c * c


@kernel
def drift(pp, th, thd, psd):
    """Drift accelerations ``F = (f_p, f_y)`` of eqs. (1)-(3) and the inertias ``(jp, jy)``."""
    s, c = math.sin(th), math.cos(th)
    M, L = pp[8], pp[9]
    ML2 = M * L * L
    jp = pp[0] + ML2  # Jp + M L^2, eq. (1)
    jy = pp[1] + ML2 * c * c  # Jy + M L^2 cos^2(th), eq. (2)
    # eq. (1): pitch centripetal term; kc = M L as printed, or Quanser's M L^2.
    cent = pp[11] * psd * psd * s * c
    f_p = (-M * pp[10] * L * c - pp[6] * thd - cent) / jp
    f_y = (-pp[7] * psd + 2.0 * ML2 * psd * thd * s * c) / jy  # eq. (2)
    return f_p, f_y, jp, jy


@kernel
def g_inv(pp, th):
    """Closed-form ``G^-1(X1)`` of eq. (3) as ``(a00, a01, a10, a11)``."""
    jp, jy = inertias(pp, th)
    Kpp, Kpy, Kyp, Kyy = pp[2], pp[3], pp[4], pp[5]
    det = Kpp * Kyy - Kpy * Kyp  # det(G) * jp * jy
    return Kyy * jp / det, -Kpy * jy / det, -Kyp * jp / det, Kpp * jy / det


@kernel
def derivative_into(pp, unc, x, vp, vy, out):
    """``x'`` of eq. (4) into ``out``: ``X1' = X2``, ``X2' = F + dF + omega (G + dG) u_f``.

    ``dF = delta_f F`` and ``dG = delta_g G``; ``G u_f`` row by row,
    ``(Kpp Vp + Kpy Vy) / j_p`` and ``(Kyp Vp + Kyy Vy) / j_y``.  A non-finite pitch gives NaN.
    """
    th, thd, psd = x[0], x[2], x[3]
    if not math.isfinite(th):
        for i in range(4):
            out[i] = math.nan
        return
    gain = 1.0 + unc[2]
    f_p, f_y, jp, jy = drift(pp, th, thd, psd)
    out[0] = thd
    out[1] = psd
    out[2] = (1.0 + unc[0]) * f_p + unc[3] * gain * (pp[2] * vp + pp[3] * vy) / jp
    out[3] = (1.0 + unc[1]) * f_y + unc[4] * gain * (pp[4] * vp + pp[5] * vy) / jy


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
def advance_into(pp, unc, stops, x, vp, vy, h, substeps, method, out, ws):
    """Advance ``x`` over ``h`` holding ``(vp, vy)``: ``substeps`` equal RK4 or Euler steps
    (``ws``: a work array of 24 entries), each followed by the pitch stops (:func:`stop_into`)."""
    dt = h / substeps
    z = ws[0:4]
    k1 = ws[4:8]
    k2 = ws[8:12]
    k3 = ws[12:16]
    k4 = ws[16:20]
    w = ws[20:24]
    for i in range(4):
        z[i] = x[i]
    for _ in range(substeps):
        derivative_into(pp, unc, z, vp, vy, k1)
        if method == EULER:
            for i in range(4):
                z[i] = z[i] + dt * k1[i]
            stop_into(stops, z)
            continue
        hh = 0.5 * dt
        for i in range(4):
            w[i] = z[i] + hh * k1[i]
        derivative_into(pp, unc, w, vp, vy, k2)
        for i in range(4):
            w[i] = z[i] + hh * k2[i]
        derivative_into(pp, unc, w, vp, vy, k3)
        for i in range(4):
            w[i] = z[i] + dt * k3[i]
        derivative_into(pp, unc, w, vp, vy, k4)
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
    for r in range(x.shape[0]):
        derivative_into(pp, unc[r], x[r], u[r, 0], u[r, 1], out[r])


@kernel
def advance_rows(pp, unc, vlim, stops, x, u, h, substeps, method, out):
    """:func:`advance_into` of the saturated voltage for every row (shapes as :func:`derivative_rows`)."""
    ws = np.empty(24)
    for r in range(x.shape[0]):
        vp, vy = clip_voltage(vlim, u[r, 0], u[r, 1])
        advance_into(pp, unc[r], stops, x[r], vp, vy, h, substeps, method, out[r], ws)


@kernel
def drift_rows(pp, x, f_out, jinv_out):
    """``F`` of eq. (3) and ``G^-1`` for every row of ``x`` ``(n, 4)``: ``(n, 2)`` and ``(n, 4)``."""
    for r in range(x.shape[0]):
        f_p, f_y, _, _ = drift(pp, x[r, 0], x[r, 2], x[r, 3])
        f_out[r, 0] = f_p
        f_out[r, 1] = f_y
        a00, a01, a10, a11 = g_inv(pp, x[r, 0])
        jinv_out[r, 0] = a00
        jinv_out[r, 1] = a01
        jinv_out[r, 2] = a10
        jinv_out[r, 3] = a11


@kernel
def inertias_rows(pp, th, jp_out, jy_out):
    """:func:`inertias` for every entry of ``th`` ``(n,)``."""
    for r in range(th.shape[0]):
        jp, jy = inertias(pp, th[r])
        jp_out[r] = jp
        jy_out[r] = jy


@kernel
def advance(pp, unc, vlim, stops, x, u, h, substeps, method):
    """:func:`advance_into` of the saturated voltage ``u`` for one state; a new array."""
    out = np.empty(4)
    vp, vy = clip_voltage(vlim, u[0], u[1])
    advance_into(pp, unc, stops, x, vp, vy, h, substeps, method, out, np.empty(24))
    return out
