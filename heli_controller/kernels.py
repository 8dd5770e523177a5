"""Compiled kernels of the controllers: the one definition of their per-sample maths.

:class:`~heli_controller.adaptive.AdaptiveNNFTC`, :class:`~heli_controller.adaptive.ConventionalRBF`,
:class:`~heli_controller.lqr.PaperLQR` and :class:`~heli_controller.lqr.QuanserLQRI` pack
their gains into a :class:`KernelArgs` (their ``kernel_args``) and every caller -- the sampled
runner, the continuous runner, the controller nodes, the regression replay -- evaluates them
here:

* :func:`rhs_into` -- ``u`` and ``c'`` (the continuous-time controller);
* :func:`step_into` -- the sampled-data step ``(u_k, c_{k+1})`` (Euler over the period, with
  the adaptive design's per-step limits and the LQR+I projection);
* :func:`terms_into` -- the intermediate signals the diagnostics show.

The gains are one :data:`GAINS` record, fields named as in the paper and in
:class:`heli_controller.adaptive.DesignOptions`; Python holds it as its float view ``P``
(:func:`pack_gains`; numba's dispatcher takes a float vector fastest) and the kernels read it
by name (:func:`gains_record`).  The controller state ``c``:

* proposed law (:data:`ADAPTIVE`): ``[theta_hat, eta_hat (2), kappa (1|2)]``;
* conventional law (:data:`CONVENTIONAL`, Remark 3): ``[eta_hat (2), kappa (1|2), W_hat (n x 2,
  row-major)]``;
* then, with the bounded-input options, ``zeta (2)`` (``anti_windup_aux``) and the governor's
  ``r (2), r' (2), started`` (``governor_bandwidth``);
* FF+LQR+I (:data:`LQR_I`): ``xi (2)``; the paper's LQR (:data:`LQR`): none.

The two matrices of :class:`KernelArgs`: adaptive laws, ``matrix1`` the RBF centres ``mu_i``
``(n, 10)`` and ``matrix2`` ``(n, 2)`` = ``[1 / b_i^2, |mu_i|^2]``; LQR, ``matrix1`` = ``K``
(paper) or ``K_x`` ``(2, 4)`` and ``matrix2`` ``(4, 2)`` = ``[K_i; K_i^-1]``.

Each expression keeps the order of operations of the numpy code it replaced (see
heli_controller/adaptive.py and lqr.py for the equations); sums over the RBF nodes and over
inputs follow numpy's pairwise summation (:func:`_sum`).  This module never imports rclpy.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from heli_common.jit import clip, inline_kernel, kernel, record_of
from heli_sim.kernels import PLANT, drift, g_inv, inertias

ADAPTIVE, CONVENTIONAL, LQR, LQR_I = 0, 1, 2, 3
#: The gains of every controller kind (unused fields are 0).  ``_p``/``_y``: pitch and yaw.
GAINS = np.dtype([
    ("k1_p", np.float64), ("k1_y", np.float64),  # K1 = diag, eq. (10)
    ("k2_p", np.float64), ("k2_y", np.float64),  # K2 = diag, eq. (17)
    ("lambda_", np.float64),  # lambda, eqs. (17)-(19)
    ("sigma", np.float64), ("gamma", np.float64),  # sigma, gamma of eq. (19) (conventional: of W_hat')
    ("gamma1_p", np.float64), ("gamma1_y", np.float64), ("sigma1", np.float64),  # Gamma1 = diag, sigma1, eq. (20)
    ("leak", np.float64),  # +1: the erratum's negative leakage of eqs. (19)-(20); -1: as printed
    ("nussbaum_per_axis", np.float64), ("nussbaum_scale", np.float64), ("nussbaum_limit", np.float64),
    ("kappa_rate_max", np.float64), ("kappa_deadzone", np.float64), ("eta_hat_limit", np.float64),
    ("command_limit_p", np.float64), ("anti_windup", np.float64),
    ("n_rbf", np.float64),  # the number of RBF nodes n
    ("nominal", PLANT),  # the nominal plant of F and G^-1 (heli_sim.kernels.PLANT)
    ("command_limit_y", np.float64), ("anti_windup_aux", np.float64),
    ("governor_bandwidth", np.float64),  # w (0: no governor)
    ("governor_rate_max_p", np.float64), ("governor_rate_max_y", np.float64),  # rad/s
    ("governor_accel_max_p", np.float64), ("governor_accel_max_y", np.float64),  # rad/s^2
    ("kappa_max", np.float64), ("kappa_monotone", np.float64),  # kappa_max 0: unbounded
    ("integrator_limit_v", np.float64),  # FF+LQR+I: |K_i xi| <= limit [V]
])
N_P = GAINS.itemsize // 8
#: anti_windup_aux: the smallest |N| the unmet acceleration is divided by (see _command).
AUX_N_MIN = 1.0
#: ``terms_into`` output: z1 (2), z2 (2), psi_sq, N (2), u_ff (2), v_sat (2), windup (2), xi (2)
N_TERMS = 15


class KernelArgs(NamedTuple):
    """What a controller hands its kernels (module docstring)."""

    kind: int  # ADAPTIVE, CONVENTIONAL, LQR or LQR_I
    gains: np.ndarray  # the float view of one GAINS record (pack_gains)
    matrix1: np.ndarray  # RBF centres, or K / K_x
    matrix2: np.ndarray  # [1 / b^2, |mu|^2] per node, or [K_i; K_i^-1]


def pack_gains(nominal: np.ndarray, **fields: float) -> np.ndarray:
    """``P``: a :data:`GAINS` record with ``fields`` (others 0) and the ``nominal`` plant
    (:func:`heli_sim.kernels.pack_params`), as its float view."""
    rec = np.zeros(1, GAINS)
    rec["nominal"] = nominal.view(PLANT)[0]
    for name, value in fields.items():
        rec[name] = value
    return rec.view(np.float64)


def nominal_of(P: np.ndarray) -> np.ndarray:
    """The nominal plant of the gains ``P`` as the float view of its :data:`~heli_sim.kernels.PLANT` record."""
    return np.ascontiguousarray(P.view(GAINS)[0]["nominal"]).reshape(1).view(np.float64).copy()


@inline_kernel
def gains_record(P):
    """The :data:`GAINS` record of the float vector ``P``."""
    return record_of(P, 0, GAINS)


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
    return 2 * int(gains_record(P).n_rbf) + 20 + N_TERMS + max(int(nc), 1)


@kernel
def _rbf(n, centres, rbf, x, r0, r1, r1d0, r1d1, r2d0, r2d1, psi, work, s2):
    """``Psi(phi)`` of eq. (6) into ``psi``, ``phi = [X1, X2, yd, yd', yd'']``; returns ``Psi^T Psi``.

    ``centres``: ``mu_i`` ``(n, 10)``; ``rbf``: ``[1 / b_i^2, |mu_i|^2]`` ``(n, 2)``."""
    for i in range(4):
        work[i] = x[i]
    work[4], work[5] = r0, r1
    work[6], work[7] = r1d0, r1d1
    work[8], work[9] = r2d0, r2d1
    phi = work[:10]
    sq = work[10:20]
    for i in range(10):
        sq[i] = phi[i] * phi[i]
    pp = _sum(sq, sq.shape[0])  # |phi|^2, the same signature as every other call
    for i in range(n):
        d = 0.0
        for j in range(10):
            d += phi[j] * centres[i, j]
        # |phi - mu_i|^2 = |phi|^2 - 2 phi.mu_i + |mu_i|^2
        d2 = pp - 2.0 * d + rbf[i, 1]
        d2 = d2 if not d2 < 0.0 else 0.0  # np.maximum(d2, 0): NaN stays NaN
        psi[i] = math.exp(-d2 * rbf[i, 0])
    for i in range(n):
        s2[i] = psi[i] * psi[i]
    return _sum(s2, n)


@inline_kernel
def _governor(g, c, ig, yd, yd1, yd2, cdot):
    """The reference governor (``governor_bandwidth`` w > 0): the reference ``(r, r', r'')`` the
    law tracks in place of ``yd``, and the governor's ``c'`` from ``c[ig]`` on.

    ``r'' = yd'' + 2 w (v - r')`` with ``v = yd' + w (yd - r)``, ``v`` and ``r''`` clipped to
    the governor's rate and acceleration limits (0: none)."""
    w = g.governor_bandwidth
    r0, r1, rd0, rd1 = c[ig], c[ig + 1], c[ig + 2], c[ig + 3]
    vd0 = yd1[0] + w * (yd[0] - r0)
    vd1 = yd1[1] + w * (yd[1] - r1)
    if g.governor_rate_max_p > 0.0:
        vd0 = clip(vd0, -g.governor_rate_max_p, g.governor_rate_max_p)
    if g.governor_rate_max_y > 0.0:
        vd1 = clip(vd1, -g.governor_rate_max_y, g.governor_rate_max_y)
    rdd0 = yd2[0] + 2.0 * w * (vd0 - rd0)
    rdd1 = yd2[1] + 2.0 * w * (vd1 - rd1)
    if g.governor_accel_max_p > 0.0:
        rdd0 = clip(rdd0, -g.governor_accel_max_p, g.governor_accel_max_p)
    if g.governor_accel_max_y > 0.0:
        rdd1 = clip(rdd1, -g.governor_accel_max_y, g.governor_accel_max_y)
    cdot[ig], cdot[ig + 1], cdot[ig + 2], cdot[ig + 3] = rd0, rd1, rdd0, rdd1
    cdot[ig + 4] = 0.0
    return r0, r1, rd0, rd1, rdd0, rdd1


@inline_kernel
def _xi(conv, g, c, nk, psi, s, z1p, z1y, z2p, z2y, f_p, f_y):
    """``Xi`` of eq. (18) (conventional: with ``W_hat^T Psi`` for the network term); returns
    ``(xi_p, xi_y, theta_hat, 1 / (2 lambda^2))`` (the last two 0 for the conventional law)."""
    n = psi.shape[0]
    if conv:
        eta_p, eta_y = c[0], c[1]
        w0 = 2 + nk
        nn_p = 0.0  # W_hat^T Psi
        nn_y = 0.0
        for i in range(n):
            nn_p += c[w0 + 2 * i] * psi[i]
            nn_y += c[w0 + 2 * i + 1] * psi[i]
        xip = z1p + g.k2_p * z2p + f_p + nn_p + eta_p
        xiy = z1y + g.k2_y * z2y + f_y + nn_y + eta_y
        return xip, xiy, 0.0, 0.0
    theta_hat, eta_p, eta_y = c[0], c[1], c[2]
    hl = 0.5 / (g.lambda_ * g.lambda_)  # 1 / (2 lambda^2)
    gs = hl * theta_hat * s
    xip = z1p + g.k2_p * z2p + f_p + gs * z2p + eta_p  # (18)
    xiy = z1y + g.k2_y * z2y + f_y + gs * z2y + eta_y
    return xip, xiy, theta_hat, hl


@inline_kernel
def _nussbaum_search(g, c, k0, per_axis, zap, zay, xip, xiy):
    """The Nussbaum gains ``N(kappa)`` of eq. (17) and ``kappa'`` of eq. (21) (``Z2^T Xi``, or one
    argument per axis), with ``kappa_monotone`` and ``kappa_deadzone``; ``(n_p, n_y, kd0, kd1)``."""
    n_p = nussbaum_gain(c[k0], g.nussbaum_scale, g.nussbaum_limit)
    n_y = nussbaum_gain(c[k0 + 1], g.nussbaum_scale, g.nussbaum_limit) if per_axis else n_p
    zxp, zxy = zap * xip, zay * xiy
    if per_axis:
        kd0, kd1 = zxp, zxy
    else:
        kd0, kd1 = zxp + zxy, 0.0
    if g.kappa_monotone != 0.0:  # the search only moves on (never back to a zero of N)
        kd0 = kd0 if kd0 > 0.0 else 0.0
        kd1 = kd1 if kd1 > 0.0 else 0.0
    dz = g.kappa_deadzone
    if dz > 0.0:
        if per_axis:
            if abs(zap) < dz:
                kd0 = 0.0
            if abs(zay) < dz:
                kd1 = 0.0
        elif math.sqrt(zap * zap + zay * zay) < dz:
            kd0 = 0.0
    return n_p, n_y, kd0, kd1


@inline_kernel
def _command(g, pl, x, c, nb, aux, per_axis, up, uy, n_p, n_y, kd0, kd1, cdot):
    """The command limit (``command_limit_*``) on ``u`` of eq. (17), the auxiliary system
    ``zeta'`` (``anti_windup_aux``, from ``c[nb]``) and ``anti_windup``'s freezing of ``kappa'``.

    Returns ``(u_p, u_y, clip_p, clip_y, kd0, kd1)``; ``clip_*``: the axes whose adaptive
    states the law freezes."""
    cl, cly = g.command_limit_p, g.command_limit_y
    clip_p = False
    clip_y = False
    if aux:  # zeta decays where nothing is clipped (set below where the clip acts)
        cdot[nb] = -g.k2_p * c[nb]
        cdot[nb + 1] = -g.k2_y * c[nb + 1]
    if not cl > 0.0:
        return up, uy, clip_p, clip_y, kd0, kd1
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
        dvp = (pl.Kpp * dup + pl.Kpy * duy) / jp
        dvy = (pl.Kyp * dup + pl.Kyy * duy) / jy
        np_ = n_p if abs(n_p) >= AUX_N_MIN else (AUX_N_MIN if n_p >= 0.0 else -AUX_N_MIN)
        ny_ = n_y if abs(n_y) >= AUX_N_MIN else (AUX_N_MIN if n_y >= 0.0 else -AUX_N_MIN)
        cdot[nb] = -g.k2_p * c[nb] - dvp / np_
        cdot[nb + 1] = -g.k2_y * c[nb + 1] - dvy / ny_
    if g.anti_windup != 0.0:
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
    # clipped axis; kappa goes on, driven by Z2 - zeta)
    return upc, uyc, clip_p, clip_y, kd0, kd1


@inline_kernel
def _adaptive_law(conv, g, c, nk, psi, s, hl, theta_hat, zap, zay, clip_p, clip_y, cdot):
    """``eta_hat'`` of eq. (20) and ``theta_hat'`` of eq. (19) (conventional: ``W_hat'``), with the
    sign erratum (``leak = +1``) and the freezing of the clipped axes (anti-windup)."""
    n = psi.shape[0]
    leak = g.leak
    e0 = 0 if conv else 1
    eta_p, eta_y = c[e0], c[e0 + 1]
    cdot[e0] = g.gamma1_p * (zap - leak * g.sigma1 * eta_p)  # (20)*
    cdot[e0 + 1] = g.gamma1_y * (zay - leak * g.sigma1 * eta_y)
    if clip_p:  # anti_windup: conditional integration on clipped axes
        cdot[e0] = 0.0
    if clip_y:
        cdot[e0 + 1] = 0.0
    if conv:
        w0 = 2 + nk
        gam, ls = g.gamma, leak * g.sigma
        for i in range(n):
            wp = gam * (psi[i] * zap - ls * c[w0 + 2 * i])
            wy = gam * (psi[i] * zay - ls * c[w0 + 2 * i + 1])
            cdot[w0 + 2 * i] = 0.0 if clip_p else wp
            cdot[w0 + 2 * i + 1] = 0.0 if clip_y else wy
        return
    td = g.gamma * (hl * (zap * zap + zay * zay) * s - leak * g.sigma * theta_hat)  # (19)*
    if (clip_p or clip_y) and td > 0.0:
        td = 0.0
    cdot[0] = td


@kernel
def _adaptive(kind, g, centres, rbf, x, yd, yd1, yd2, c, u, cdot, terms, ws):
    """The adaptive laws' ``u`` (eq. 17) and ``c'`` (eqs. 19-21); ``terms`` gets the
    diagnostics' signals.  Proposed law: eqs. (10), (17)-(21), with the sign erratum of
    eqs. (19)-(20) unless ``leak = -1``; conventional law: Remark 3."""
    n = int(g.n_rbf)
    per_axis = g.nussbaum_per_axis != 0.0
    nk = 2 if per_axis else 1
    conv = kind == CONVENTIONAL
    pl = g.nominal
    nb = (2 + nk + 2 * n) if conv else (3 + nk)  # the law's own states
    aux = g.anti_windup_aux != 0.0
    ig = nb + (2 if aux else 0)  # the governor's states
    # the reference the law tracks: yd itself, or the governor's r (bounded-input options)
    r0, r1, rd0, rd1, rdd0, rdd1 = yd[0], yd[1], yd1[0], yd1[1], yd2[0], yd2[1]
    if g.governor_bandwidth > 0.0:
        r0, r1, rd0, rd1, rdd0, rdd1 = _governor(g, c, ig, yd, yd1, yd2, cdot)
    # eq. (10): Z1 = X1 - yd, alpha1 = yd' - K1 Z1, Z2 = X2 - alpha1
    z1p, z1y = x[0] - r0, x[1] - r1
    a1p, a1y = rd0 - g.k1_p * z1p, rd1 - g.k1_y * z1y
    z2p, z2y = x[2] - a1p, x[3] - a1y
    psi = ws[:n]
    s = _rbf(n, centres, rbf, x, r0, r1, rd0, rd1, rdd0, rdd1, psi, ws[n:n + 20], ws[n + 20:2 * n + 20])  # Psi^T Psi
    f_p, f_y, _, _ = drift(pl, x[0], x[2], x[3])
    xip, xiy, theta_hat, hl = _xi(conv, g, c, nk, psi, s, z1p, z1y, z2p, z2y, f_p, f_y)
    # anti_windup_aux: the adaptive laws see Z2 - zeta (zeta' in _command, once the clip is known)
    zap, zay = z2p, z2y
    if aux:
        zap, zay = z2p - c[nb], z2y - c[nb + 1]
    k0 = 2 if conv else 3
    n_p, n_y, kd0, kd1 = _nussbaum_search(g, c, k0, per_axis, zap, zay, xip, xiy)
    a00, a01, a10, a11 = g_inv(pl, x[0])
    vp, vy = n_p * xip, n_y * xiy
    up = a00 * vp + a01 * vy  # (17): u = G^-1 N(kappa) Xi
    uy = a10 * vp + a11 * vy
    up, uy, clip_p, clip_y, kd0, kd1 = _command(g, pl, x, c, nb, aux, per_axis, up, uy, n_p, n_y, kd0, kd1, cdot)
    u[0] = up
    u[1] = uy
    _adaptive_law(conv, g, c, nk, psi, s, hl, theta_hat, zap, zay, clip_p, clip_y, cdot)
    cdot[k0] = kd0  # (21)
    if per_axis:
        cdot[k0 + 1] = kd1
    terms[0], terms[1], terms[2], terms[3] = z1p, z1y, z2p, z2y
    terms[4] = s
    terms[5], terms[6] = n_p, n_y
    terms[13], terms[14] = xip, xiy


@kernel
def _lqr(kind, g, K, KI, x, yd, yd1, c, u, cdot, terms):
    """The LQR baselines' ``u`` and ``c'`` (heli_controller/lqr.py): ``K`` = ``K`` or ``K_x``,
    ``KI`` = ``[K_i; K_i^-1]``."""
    pl = g.nominal
    d0, d1, d2, d3 = x[0] - yd[0], x[1] - yd[1], x[2] - yd1[0], x[3] - yd1[1]
    kx0 = K[0, 0] * d0 + K[0, 1] * d1 + K[0, 2] * d2 + K[0, 3] * d3
    kx1 = K[1, 0] * d0 + K[1, 1] * d1 + K[1, 2] * d2 + K[1, 3] * d3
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
    lim = g.integrator_limit_v
    ff0 = pl.M * pl.g * pl.L * math.cos(yd[0]) / pl.Kpp  # M g L cos(theta_d) / Kpp
    v0 = KI[0, 0] * c[0] + KI[0, 1] * c[1]
    v1 = KI[1, 0] * c[0] + KI[1, 1] * c[1]
    s0 = clip(v0, -lim, lim)
    s1 = clip(v1, -lim, lim)
    u[0] = ff0 - kx0 - s0
    u[1] = 0.0 - kx1 - s1
    e0, e1 = terms[0], terms[1]
    vd0 = KI[0, 0] * e0 + KI[0, 1] * e1
    vd1 = KI[1, 0] * e0 + KI[1, 1] * e1
    st0 = (v0 >= lim and vd0 > 0.0) or (v0 <= -lim and vd0 < 0.0)
    st1 = (v1 >= lim and vd1 > 0.0) or (v1 <= -lim and vd1 < 0.0)
    if st0:
        vd0 = 0.0
    if st1:
        vd1 = 0.0
    cdot[0] = KI[2, 0] * vd0 + KI[2, 1] * vd1
    cdot[1] = KI[3, 0] * vd0 + KI[3, 1] * vd1
    terms[7], terms[8] = ff0, 0.0
    terms[9], terms[10] = s0, s1
    terms[11], terms[12] = 1.0 if st0 else 0.0, 1.0 if st1 else 0.0


@inline_kernel
def terms_into(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, terms, ws):
    """``u`` and ``c'`` of the controller ``kind`` at one sample, and its intermediate signals.

    ``g``: the :data:`GAINS` record (:func:`gains_record` of ``KernelArgs.gains``); ``A1``,
    ``A2``: ``matrix1`` and ``matrix2`` of :class:`KernelArgs`; ``ws``: a work array of
    :func:`scratch_size` entries.  The kernels below take ``g`` as well; the entry points
    called from Python (:func:`guarded_step_into`, :func:`step`, :func:`rhs`, ...) take the
    float vector and read the record once."""
    if kind == ADAPTIVE or kind == CONVENTIONAL:
        _adaptive(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, terms, ws)
    else:
        _lqr(kind, g, A1, A2, x, yd, yd1, c, u, cdot, terms)


@inline_kernel
def rhs_into(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws):
    """``u`` and ``c'`` (the controller as an ODE system, heli_controller/base.py)."""
    m = 2 * int(g.n_rbf) + 20
    terms_into(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws[m:m + N_TERMS], ws)


@inline_kernel
def _adaptive_update(kind, g, c, cdot, h, c_next):
    """``c_{k+1} = c_k + h c'`` of the adaptive laws with the per-step limits: ``|kappa_{k+1} -
    kappa_k| <= kappa_rate_max h``, ``|eta_hat| <= eta_hat_limit`` when set, and with
    ``kappa_max`` kappa moved back by 2 pi past +-kappa_max."""
    nc = c.shape[0]
    nk = 2 if g.nussbaum_per_axis != 0.0 else 1
    k0 = 3 if kind == ADAPTIVE else 2
    e0 = 1 if kind == ADAPTIVE else 0
    rate = g.kappa_rate_max
    for i in range(nc):
        dc = h * cdot[i]
        if rate > 0.0 and k0 <= i < k0 + nk:
            lim = rate * h
            dc = clip(dc, -lim, lim)
        c_next[i] = c[i] + dc
    el = g.eta_hat_limit
    if el > 0.0:
        for i in range(e0, e0 + 2):
            c_next[i] = clip(c_next[i], -el, el)
    km = g.kappa_max
    if km > 0.0:  # the bounded search: back by 2 pi past +-kappa_max
        for i in range(k0, k0 + nk):
            if c_next[i] > km:
                c_next[i] -= 2.0 * math.pi
            elif c_next[i] < -km:
                c_next[i] += 2.0 * math.pi


@inline_kernel
def _integrator_update(g, KI, c, cdot, h, c_next):
    """FF+LQR+I: ``xi_{k+1} = xi_k + h xi'``, projected so that ``|K_i xi| <= integrator_limit_v``."""
    c_next[0] = c[0] + h * cdot[0]
    c_next[1] = c[1] + h * cdot[1]
    lim = g.integrator_limit_v
    v0 = KI[0, 0] * c_next[0] + KI[0, 1] * c_next[1]
    v1 = KI[1, 0] * c_next[0] + KI[1, 1] * c_next[1]
    if abs(v0) > lim or abs(v1) > lim:
        s0 = clip(v0, -lim, lim)
        s1 = clip(v1, -lim, lim)
        c_next[0] = KI[2, 0] * s0 + KI[2, 1] * s1
        c_next[1] = KI[3, 0] * s0 + KI[3, 1] * s1


@inline_kernel
def step_into(kind, g, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws):
    """Sampled-data step over one period ``h``: ``u_k`` and ``c_{k+1}`` (Euler of ``c'``).

    Adaptive laws: the per-step limits of :func:`_adaptive_update`; with the reference
    governor, its state is started at the first sample from the measured state (``r = X1``,
    ``r' = X2``) before the step.  FF+LQR+I: :func:`_integrator_update`.
    """
    nc = c.shape[0]
    m = 2 * int(g.n_rbf) + 20 + N_TERMS
    cdot = ws[m:m + nc]
    if (kind == ADAPTIVE or kind == CONVENTIONAL) and g.governor_bandwidth > 0.0 and c[nc - 1] == 0.0:
        # the governor starts from the measured state at its first sample: r = X1, r' = X2
        for i in range(nc):
            c_next[i] = c[i]
        ig = nc - 5
        c_next[ig], c_next[ig + 1], c_next[ig + 2], c_next[ig + 3] = x[0], x[1], x[2], x[3]
        c_next[ig + 4] = 1.0
        c = c_next
    rhs_into(kind, g, A1, A2, x, yd, yd1, yd2, c, u, cdot, ws)
    if kind == ADAPTIVE or kind == CONVENTIONAL:
        _adaptive_update(kind, g, c, cdot, h, c_next)
    elif kind == LQR_I:
        _integrator_update(g, A2, c, cdot, h, c_next)


@kernel
def step(kind, P, A1, A2, x, yd, yd1, yd2, c, h):
    """:func:`step_into` returning new arrays ``(u, c_next)`` (one sample)."""
    u, c_next, _ = step_checked(kind, P, A1, A2, x, yd, yd1, yd2, c, h)
    return u, c_next


@kernel
def step_checked(kind, P, A1, A2, x, yd, yd1, yd2, c, h):
    """:func:`step_checked_into` returning new arrays: ``(u, c_next, ok)``
    (heli_controller.base.guarded_step).  It calls :func:`guarded_step_into`, the node's step,
    rather than inlining the law a second time: one compiled copy of the law serves both."""
    u = np.empty(2)
    c_next = np.empty(c.shape[0])
    ws = np.empty(scratch_size(P, c.shape[0]))
    ok = guarded_step_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws)
    return u, c_next, ok


@inline_kernel
def step_checked_into(kind, g, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws):
    """:func:`step_into`, then whether ``u`` and ``c_next`` are all finite: the guarded step
    of the compiled loop (heli_2dof.sim.closed_loop.run_block)."""
    step_into(kind, g, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws)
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
    rhs_into(kind, gains_record(P), A1, A2, x, yd, yd1, yd2, c, u, cdot, ws)
    return u, cdot


@kernel
def terms(kind, P, A1, A2, x, yd, yd1, yd2, c):
    """:func:`terms_into` returning ``(u, terms)``."""
    u = np.empty(2)
    cdot = np.empty(max(c.shape[0], 1))
    out = np.zeros(N_TERMS)
    ws = np.empty(scratch_size(P, c.shape[0]))
    terms_into(kind, gains_record(P), A1, A2, x, yd, yd1, yd2, c, u, cdot, out, ws)
    return u, out


@kernel
def step_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next):
    """:func:`step_into` for every row of ``(n, .)`` arrays."""
    ws = np.empty(scratch_size(P, c.shape[1]))
    g = gains_record(P)
    for r in range(x.shape[0]):
        step_into(kind, g, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], h, u[r], c_next[r], ws)


@kernel
def rhs_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, u, cdot):
    """:func:`rhs_into` for every row of ``(n, .)`` arrays."""
    ws = np.empty(scratch_size(P, c.shape[1]))
    g = gains_record(P)
    for r in range(x.shape[0]):
        rhs_into(kind, g, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], u[r], cdot[r], ws)


@kernel
def terms_rows(kind, P, A1, A2, x, yd, yd1, yd2, c, u, out):
    """:func:`terms_into` for every row of ``(n, .)`` arrays; ``out`` ``(n, N_TERMS)``."""
    cdot = np.empty(max(c.shape[1], 1))
    ws = np.empty(scratch_size(P, c.shape[1]))
    g = gains_record(P)
    for r in range(x.shape[0]):
        for i in range(N_TERMS):
            out[r, i] = 0.0
        terms_into(kind, g, A1, A2, x[r], yd[r], yd1[r], yd2[r], c[r], u[r], cdot, out[r], ws)


@kernel
def guarded_step_into(kind, P, A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws):
    """:func:`step_checked_into` of the float vector ``P``: the guarded step of the node
    (heli_controller.base.BoundStep: no allocation and no array returned)."""
    return step_checked_into(kind, gains_record(P), A1, A2, x, yd, yd1, yd2, c, h, u, c_next, ws)
