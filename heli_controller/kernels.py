"""Compiled kernels of the controllers: the one definition of their per-sample maths.

:class:`~heli_controller.adaptive.AdaptiveNNFTC`, :class:`~heli_controller.adaptive.ConventionalRBF`,
:class:`~heli_controller.lqr.PaperLQR` and :class:`~heli_controller.lqr.QuanserLQRI` pack
their gains into ``(kind, P, A1, A2)`` (their ``kernel_args``) and every caller -- the sampled
runner, the continuous runner, the batch engine, the controller nodes, the regression replay
-- evaluates them here:

* :func:`rhs_into` -- ``u`` and ``c'`` (the continuous-time controller);
* :func:`step_into` -- the sampled-data step ``(u_k, c_{k+1})`` (Euler over the period, with
  the adaptive design's per-step limits and the LQR+I projection);
* :func:`terms_into` -- the intermediate signals the diagnostics show.

``P`` layout (float vector), adaptive laws (:data:`ADAPTIVE`, :data:`CONVENTIONAL`):

======  ===========================================================================
 idx     meaning
======  ===========================================================================
 0-1     k1 (K1 = diag)        2-3   k2 (K2 = diag)
 4       lambda                5     sigma        6   Gamma       7-8  Gamma1
 9       sigma1                10    leak: +1 erratum (negative leakage), -1 printed
 11      nussbaum_per_axis     12    nussbaum_scale                14   kappa_rate_max
 13      nussbaum_limit        15    kappa_deadzone                16   eta_hat_limit
 17      command_limit_v       18    anti_windup
 19      number of RBF nodes n
 20-31   the nominal plant (:func:`heli_sim.kernels.pack_params`)
 32      command limit of the yaw motor (17: pitch)      33  anti_windup_aux
 34      governor bandwidth w (0: no governor)
 35-36   governor rate limits [rad/s]                    37-38 governor acceleration limits [rad/s^2]
 39      kappa_max (0: unbounded)                        40    kappa_monotone
======  ===========================================================================

The bounded-input options keep their states after the law's own (``nb`` entries):
``zeta`` (2, with anti_windup_aux), then the governor's ``r (2), r' (2), started`` (5).

``A1`` the RBF centres ``(n, 10)``, ``A2`` ``(n, 2)``: ``1 / b_i^2`` and ``|mu_i|^2``.

LQR (:data:`LQR`, :data:`LQR_I`): ``P[0]`` the integrator limit [V], ``P[20:32]`` the nominal
plant; ``A1`` = ``K`` (paper) or ``K_x`` ``(2, 4)``; ``A2`` ``(4, 2)`` = ``[K_i; K_i^-1]``.

Each expression keeps the order of operations of the numpy code it replaced (see
heli_controller/adaptive.py and lqr.py for the equations); sums over the RBF nodes and over
inputs follow numpy's pairwise summation (:func:`_sum`).  This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_sim.jit import inline_kernel, kernel
from heli_sim.kernels import clip, drift, g_inv, inertias

ADAPTIVE, CONVENTIONAL, LQR, LQR_I = 0, 1, 2, 3
N_P = 41
PLANT = 20  # offset of the nominal plant in P
#: anti_windup_aux: the smallest |N| the unmet acceleration is divided by (see _adaptive).
AUX_N_MIN = 1.0
#: ``terms_into`` output: z1 (2), z2 (2), psi_sq, N (2), u_ff (2), v_sat (2), windup (2), xi (2)
N_TERMS = 15


@kernel
def _sum(a, n):
    """``a[:n].sum()`` in numpy's order (pairwise: eight partial sums, then the remainder)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - (n % 8):
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@kernel
def nussbaum_gain(kappa, scale, limit):
    """``scale kappa^2 cos(kappa)``, bounded smoothly by ``limit`` (0: unbounded); eq. (17)."""
    n = kappa * kappa * math.cos(kappa)
    if scale != 1.0:
        n = scale * n
    if limit > 0.0:
        n = limit * math.tanh(n / limit)
    return n


@kernel
def scratch_size(P, nc):
    """Length of the work array ``ws`` of the ``*_into`` kernels for ``nc`` controller states
    (no allocation per sample)."""
    return 2 * int(P[19]) + 20 + N_TERMS + max(int(nc), 1)


@kernel
def _rbf(P, A1, A2, x, r0, r1, r1d0, r1d1, r2d0, r2d1, psi, work, s2):
    """``Psi(phi)`` of eq. (6) into ``psi``, ``phi = [X1, X2, yd, yd', yd'']``; returns ``Psi^T Psi``."""
    n = int(P[19])
    for i in range(4):
        work[i] = x[i]
    work[4], work[5] = r0, r1
    work[6], work[7] = r1d0, r1d1
    work[8], work[9] = r2d0, r2d1
    phi = work[:10]
    sq = work[10:20]
    for i in range(10):
        sq[i] = phi[i] * phi[i]
    pp = _sum(sq, 10)  # |phi|^2
    for i in range(n):
        d = 0.0
        for j in range(10):
            d += phi[j] * A1[i, j]
        # |phi - mu_i|^2 = |phi|^2 - 2 phi.mu_i + |mu_i|^2
        d2 = pp - 2.0 * d + A2[i, 1]
        d2 = d2 if not d2 < 0.0 else 0.0  # np.maximum(d2, 0): NaN stays NaN
        psi[i] = math.exp(-d2 * A2[i, 0])
    for i in range(n):
        s2[i] = psi[i] * psi[i]
    return _sum(s2, n)


@kernel
def _adaptive(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, terms, ws):
    """The adaptive laws' ``u`` and ``c'``; ``terms`` gets the diagnostics' signals.

    Proposed (eqs. 10, 17-21, with the sign erratum of eqs. 19-20 unless ``leak = -1``),
    ``c = [theta_hat, eta_hat (2), kappa (1|2)]``; conventional (Remark 3),
    ``c = [eta_hat (2), kappa (1|2), W_hat (n x 2, row-major)]``.
    """
    n = int(P[19])
    per_axis = P[11] != 0.0
    nk = 2 if per_axis else 1
    conv = kind == CONVENTIONAL
    pl = P[PLANT:PLANT + 12]
    nb = (2 + nk + 2 * n) if conv else (3 + nk)  # the law's own states
    aux = P[33] != 0.0
    ig = nb + (2 if aux else 0)  # the governor's states
    # the reference the law tracks: yd itself, or the governor's r (bounded-input options)
    r0, r1, rd0, rd1, rdd0, rdd1 = yd[0], yd[1], yd1[0], yd1[1], yd2[0], yd2[1]
    w = P[34]
    if w > 0.0:
        r0, r1, rd0, rd1 = c[ig], c[ig + 1], c[ig + 2], c[ig + 3]
        vd0 = yd1[0] + w * (yd[0] - r0)
        vd1 = yd1[1] + w * (yd[1] - r1)
        if P[35] > 0.0:
            vd0 = clip(vd0, -P[35], P[35])
        if P[36] > 0.0:
            vd1 = clip(vd1, -P[36], P[36])
        rdd0 = yd2[0] + 2.0 * w * (vd0 - rd0)
        rdd1 = yd2[1] + 2.0 * w * (vd1 - rd1)
        if P[37] > 0.0:
            rdd0 = clip(rdd0, -P[37], P[37])
        if P[38] > 0.0:
            rdd1 = clip(rdd1, -P[38], P[38])
        cdot[ig], cdot[ig + 1], cdot[ig + 2], cdot[ig + 3] = rd0, rd1, rdd0, rdd1
        cdot[ig + 4] = 0.0
    # eq. (10)
    z1p, z1y = x[0] - r0, x[1] - r1
    a1p, a1y = rd0 - P[0] * z1p, rd1 - P[1] * z1y
    z2p, z2y = x[2] - a1p, x[3] - a1y
    psi = ws[:n]
    s = _rbf(P, A1, A2, x, r0, r1, rd0, rd1, rdd0, rdd1, psi, ws[n:n + 20], ws[n + 20:2 * n + 20])  # Psi^T Psi
    f_p, f_y, _, _ = drift(pl, x[0], x[2], x[3])
    if conv:
        eta_p, eta_y, k0 = c[0], c[1], 2
        w0 = 2 + nk
        # W_hat^T Psi
        nn_p = 0.0
        nn_y = 0.0
        for i in range(n):
            nn_p += c[w0 + 2 * i] * psi[i]
            nn_y += c[w0 + 2 * i + 1] * psi[i]
        xip = z1p + P[2] * z2p + f_p + nn_p + eta_p
        xiy = z1y + P[3] * z2y + f_y + nn_y + eta_y
        theta_hat = 0.0
        hl = 0.0
    else:
        theta_hat, eta_p, eta_y, k0 = c[0], c[1], c[2], 3
        hl = 0.5 / (P[4] * P[4])  # 1 / (2 lambda^2)
        g = hl * theta_hat * s
        xip = z1p + P[2] * z2p + f_p + g * z2p + eta_p  # (18)
        xiy = z1y + P[3] * z2y + f_y + g * z2y + eta_y
    # Nussbaum gain (17) and kappa' (21), with the design options
    scale, limit = P[12], P[13]
    n_p = nussbaum_gain(c[k0], scale, limit)
    n_y = nussbaum_gain(c[k0 + 1], scale, limit) if per_axis else n_p
    a00, a01, a10, a11 = g_inv(pl, x[0])
    vp, vy = n_p * xip, n_y * xiy
    up = a00 * vp + a01 * vy  # (17)
    uy = a10 * vp + a11 * vy
    # anti_windup_aux: the adaptive laws see Z2 - zeta (zeta' below, once the clip is known)
    zap, zay = z2p, z2y
    if aux:
        zap, zay = z2p - c[nb], z2y - c[nb + 1]
    zxp, zxy = zap * xip, zay * xiy
    if per_axis:
        kd0, kd1 = zxp, zxy
    else:
        kd0, kd1 = zxp + zxy, 0.0
    if P[40] != 0.0:  # kappa_monotone: the search only moves on (never back to a zero of N)
        kd0 = kd0 if kd0 > 0.0 else 0.0
        kd1 = kd1 if kd1 > 0.0 else 0.0
    dz = P[15]
    if dz > 0.0:
        if per_axis:
            if abs(zap) < dz:
                kd0 = 0.0
            if abs(zay) < dz:
                kd1 = 0.0
        elif math.sqrt(zap * zap + zay * zay) < dz:
            kd0 = 0.0
    cl = P[17]
    cly = P[32]
    clip_p = False
    clip_y = False
    if aux:  # zeta decays where nothing is clipped (set below where the clip acts)
        cdot[nb] = -P[2] * c[nb]
        cdot[nb + 1] = -P[3] * c[nb + 1]
    if cl > 0.0:
        clip_p = abs(up) > cl
        clip_y = abs(uy) > cly
        upc = clip(up, -cl, cl)
        uyc = clip(uy, -cly, cly)
        if aux:
            # zeta' = -K2 zeta + (Xi - Xi_c), Xi - Xi_c = -(G (u_c - u)) / N: the unmet demand
            # as the loop would feel it if the current sign region is the right one
            # (omega N ~ -1); |N| >= AUX_N_MIN in the division (between sign regions)
            jp, jy = inertias(pl, x[0])
            dup, duy = upc - up, uyc - uy
            dvp = (pl[2] * dup + pl[3] * duy) / jp
            dvy = (pl[4] * dup + pl[5] * duy) / jy
            np_ = n_p if abs(n_p) >= AUX_N_MIN else (AUX_N_MIN if n_p >= 0.0 else -AUX_N_MIN)
            ny_ = n_y if abs(n_y) >= AUX_N_MIN else (AUX_N_MIN if n_y >= 0.0 else -AUX_N_MIN)
            cdot[nb] = -P[2] * c[nb] - dvp / np_
            cdot[nb + 1] = -P[3] * c[nb + 1] - dvy / ny_
        up = upc
        uy = uyc
        if P[18] != 0.0:
            if per_axis:
                if clip_p:
                    kd0 = 0.0
                if clip_y:
                    kd1 = 0.0
            elif clip_p or clip_y:
                kd0 = 0.0
        elif not aux:
            clip_p = False
            clip_y = False
        # (anti_windup_aux without anti_windup: eta_hat and theta_hat are still frozen on a
        # clipped axis below; kappa goes on, driven by Z2 - zeta)
    u[0] = up
    u[1] = uy
    leak = P[10]
    e0 = 0 if conv else 1
    cdot[e0] = P[7] * (zap - leak * P[9] * eta_p)  # (20)*
    cdot[e0 + 1] = P[8] * (zay - leak * P[9] * eta_y)
    if clip_p:  # anti_windup: conditional integration on clipped axes
        cdot[e0] = 0.0
    if clip_y:
        cdot[e0 + 1] = 0.0
    cdot[k0] = kd0
    if per_axis:
        cdot[k0 + 1] = kd1
    if conv:
        w0 = 2 + nk
        gam, ls = P[6], leak * P[5]
        for i in range(n):
            wp = gam * (psi[i] * zap - ls * c[w0 + 2 * i])
            wy = gam * (psi[i] * zay - ls * c[w0 + 2 * i + 1])
            cdot[w0 + 2 * i] = 0.0 if clip_p else wp
            cdot[w0 + 2 * i + 1] = 0.0 if clip_y else wy
    else:
        td = P[6] * (hl * (zap * zap + zay * zay) * s - leak * P[5] * theta_hat)  # (19)*
        if (clip_p or clip_y) and td > 0.0:
            td = 0.0
        cdot[0] = td
    terms[0], terms[1], terms[2], terms[3] = z1p, z1y, z2p, z2y
    if conv:
        terms[4] = s
    else:
        terms[4] = s
    terms[5], terms[6] = n_p, n_y
    terms[13], terms[14] = xip, xiy


@kernel
def _lqr(kind, P, A1, A2, x, yd, yd1, c, u, cdot, terms):
    """The LQR baselines' ``u`` and ``c'`` (heli_controller/lqr.py)."""
    pl = P[PLANT:PLANT + 12]
    d0, d1, d2, d3 = x[0] - yd[0], x[1] - yd[1], x[2] - yd1[0], x[3] - yd1[1]
    kx0 = A1[0, 0] * d0 + A1[0, 1] * d1 + A1[0, 2] * d2 + A1[0, 3] * d3
    kx1 = A1[1, 0] * d0 + A1[1, 1] * d1 + A1[1, 2] * d2 + A1[1, 3] * d3
    terms[0], terms[1] = x[0] - yd[0], x[1] - yd[1]
    if kind == LQR:
        # u_ff = -G^-1(x_d) F(x_d), x_d = [yd, 0, 0]: the equilibrium feedforward
        f_p, f_y, _, _ = drift(pl, yd[0], 0.0, 0.0)
        a00, a01, a10, a11 = g_inv(pl, yd[0])
        ff0 = -(a00 * f_p + a01 * f_y)
        ff1 = -(a10 * f_p + a11 * f_y)
        u[0] = ff0 - kx0
        u[1] = ff1 - kx1
        terms[7], terms[8] = ff0, ff1
        return
    # FF+LQR+I: u = u_ff - K_x dev - sat(K_i xi), conditional integration of v = K_i xi
    lim = P[0]
    ff0 = pl[8] * pl[10] * pl[9] * math.cos(yd[0]) / pl[2]  # M g L cos(theta_d) / Kpp
    v0 = A2[0, 0] * c[0] + A2[0, 1] * c[1]
    v1 = A2[1, 0] * c[0] + A2[1, 1] * c[1]
    s0 = clip(v0, -lim, lim)
    s1 = clip(v1, -lim, lim)
    u[0] = ff0 - kx0 - s0
    u[1] = 0.0 - kx1 - s1
    e0, e1 = terms[0], terms[1]
    vd0 = A2[0, 0] * e0 + A2[0, 1] * e1
    vd1 = A2[1, 0] * e0 + A2[1, 1] * e1
    st0 = (v0 >= lim and vd0 > 0.0) or (v0 <= -lim and vd0 < 0.0)
    st1 = (v1 >= lim and vd1 > 0.0) or (v1 <= -lim and vd1 < 0.0)
    if st0:
        vd0 = 0.0
    if st1:
        vd1 = 0.0
    cdot[0] = A2[2, 0] * vd0 + A2[2, 1] * vd1
    cdot[1] = A2[3, 0] * vd0 + A2[3, 1] * vd1
    terms[7], terms[8] = ff0, 0.0
    terms[9], terms[10] = s0, s1
    terms[11], terms[12] = 1.0 if st0 else 0.0, 1.0 if st1 else 0.0


@inline_kernel
def terms_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, terms, ws):
    """``u`` and ``c'`` of the controller ``kind`` at one sample, and its intermediate signals.

    ``ws``: a work array of :func:`scratch_size` entries."""
    if kind == ADAPTIVE or kind == CONVENTIONAL:
        _adaptive(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, terms, ws)
    else:
        _lqr(kind, P, A1, A2, x, yd, yd1, c, u, cdot, terms)


@inline_kernel
def rhs_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws):
    """``u`` and ``c'`` (the controller as an ODE system, heli_controller/base.py)."""
    m = 2 * int(P[19]) + 20
    terms_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws[m:m + N_TERMS], ws)


@inline_kernel
def step_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws):
    """Sampled-data step over one period ``h``: ``u_k`` and ``c_{k+1}`` (Euler of ``c'``).

    Adaptive laws: ``|kappa_{k+1} - kappa_k| <= kappa_rate_max h`` and ``|eta_hat| <=
    eta_hat_limit`` when set; with ``kappa_max``, kappa moved back by 2 pi past +-kappa_max;
    with the reference governor, its state is started at the first sample from the measured
    state (``r = X1``, ``r' = X2``) before the step.  FF+LQR+I: ``xi_{k+1}`` projected so that
    ``|K_i xi| <= limit``.
    """
    nc = c.shape[0]
    m = 2 * int(P[19]) + 20 + N_TERMS
    cdot = ws[m:m + nc]
    if (kind == ADAPTIVE or kind == CONVENTIONAL) and P[34] > 0.0 and c[nc - 1] == 0.0:
        # the governor starts from the measured state at its first sample: r = X1, r' = X2
        for i in range(nc):
            c_next[i] = c[i]
        ig = nc - 5
        c_next[ig], c_next[ig + 1], c_next[ig + 2], c_next[ig + 3] = x[0], x[1], x[2], x[3]
        c_next[ig + 4] = 1.0
        c = c_next
    rhs_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws)
    if kind == ADAPTIVE or kind == CONVENTIONAL:
        nk = 2 if P[11] != 0.0 else 1
        k0 = 3 if kind == ADAPTIVE else 2
        e0 = 1 if kind == ADAPTIVE else 0
        rate = P[14]
        for i in range(nc):
            dc = h * cdot[i]
            if rate > 0.0 and k0 <= i < k0 + nk:
                lim = rate * h
                dc = clip(dc, -lim, lim)
            c_next[i] = c[i] + dc
        el = P[16]
        if el > 0.0:
            for i in range(e0, e0 + 2):
                c_next[i] = clip(c_next[i], -el, el)
        km = P[39]
        if km > 0.0:  # the bounded search: back by 2 pi past +-kappa_max
            for i in range(k0, k0 + nk):
                if c_next[i] > km:
                    c_next[i] -= 2.0 * math.pi
                elif c_next[i] < -km:
                    c_next[i] += 2.0 * math.pi
    elif kind == LQR_I:
        c_next[0] = c[0] + h * cdot[0]
        c_next[1] = c[1] + h * cdot[1]
        lim = P[0]
        v0 = A2[0, 0] * c_next[0] + A2[0, 1] * c_next[1]
        v1 = A2[1, 0] * c_next[0] + A2[1, 1] * c_next[1]
        if abs(v0) > lim or abs(v1) > lim:
            s0 = clip(v0, -lim, lim)
            s1 = clip(v1, -lim, lim)
            c_next[0] = A2[2, 0] * s0 + A2[2, 1] * s1
            c_next[1] = A2[3, 0] * s0 + A2[3, 1] * s1


@kernel
def step(kind, P, A1, A2, x, yd, yd1, yd2, c, h):
    """:func:`step_into` returning new arrays ``(u, c_next)`` (one sample)."""
    u, c_next, _ = step_checked(kind, P, A1, A2, x, yd, yd1, yd2, c, h)
    return u, c_next


@kernel
def step_checked(kind, P, A1, A2, x, yd, yd1, yd2, c, h):
    """:func:`step_checked_into` returning new arrays: ``(u, c_next, ok)``
    (heli_controller.base.guarded_step)."""
    u = np.empty(2)
    c_next = np.empty(c.shape[0])
    ws = np.empty(scratch_size(P, c.shape[0]))
    ok = step_checked_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws)
    return u, c_next, ok


@inline_kernel
def step_checked_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws):
    """:func:`step_into`, then whether ``u`` and ``c_next`` are all finite: the guarded step
    of the node (heli_controller.base.BoundStep: no allocation and no array returned) and of
    the compiled loop (heli_sim.closed_loop.run_block)."""
    step_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws)
    ok = np.isfinite(u[0]) and np.isfinite(u[1])
    for i in range(c_next.shape[0]):
        ok = ok and np.isfinite(c_next[i])
    return ok


@kernel
def rhs(kind, P, A1, A2, x, yd, yd1, yd2, c):
    """:func:`rhs_into` returning new arrays ``(u, c_dot)``."""
    u = np.empty(2)
    cdot = np.empty(c.shape[0])
    ws = np.empty(scratch_size(P, c.shape[0]))
    rhs_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws)
    return u, cdot


@kernel
def terms(kind, P, A1, A2, x, yd, yd1, yd2, c):
    """:func:`terms_into` returning ``(u, terms)``."""
    u = np.empty(2)
    cdot = np.empty(max(c.shape[0], 1))
    out = np.zeros(N_TERMS)
    ws = np.empty(scratch_size(P, c.shape[0]))
    terms_into(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot, out, ws)
    return u, out


@kernel
def step_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next):
    """:func:`step_into` for every row of ``(n, .)`` arrays."""
    ws = np.empty(scratch_size(P, c.shape[1]))
    for r in range(x.shape[0]):
        step_into(kind, P, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], h, u[r], c_next[r], ws)


@kernel
def rhs_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot):
    """:func:`rhs_into` for every row of ``(n, .)`` arrays."""
    ws = np.empty(scratch_size(P, c.shape[1]))
    for r in range(x.shape[0]):
        rhs_into(kind, P, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], u[r], cdot[r], ws)


@kernel
def terms_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, u, out):
    """:func:`terms_into` for every row of ``(n, .)`` arrays; ``out`` ``(n, N_TERMS)``."""
    cdot = np.empty(max(c.shape[1], 1))
    ws = np.empty(scratch_size(P, c.shape[1]))
    for r in range(x.shape[0]):
        for i in range(N_TERMS):
            out[r, i] = 0.0
        terms_into(kind, P, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], u[r], cdot, out[r], ws)
