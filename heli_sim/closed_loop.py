"""The sampled-data closed loop of :func:`heli_2dof.loop.run_sampled` as one compiled kernel.

:func:`run_block` performs, for samples ``k0 <= k < k1``, exactly the operations of
``run_sampled`` in the same order, by calling the kernels every other caller uses:

1. ``y_k``: the state, quantised (:func:`heli_sim.kernels.quantize_into`) and plus the
   pre-drawn noise ``noise[k] * noise_std``;
2. ``u_k, c_{k+1}``: :func:`heli_controller.kernels.step_into` with the reference of sample k;
   a non-finite result stops the run (sample k not recorded);
3. ``u_f,k``: :func:`heli_faults.kernels.apply_into`;
4. ``x_{k+1}``: :func:`heli_sim.kernels.advance_into` of the saturated voltage; leaving the
   state bounds stops the run (sample k recorded).

Python calls it block by block (progress, Ctrl-C between blocks).  This module never imports
rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_controller.kernels import step_into
from heli_faults.kernels import apply_into
from heli_sim.jit import kernel
from heli_sim.kernels import advance_into, clip_voltage, in_bounds, quantize_into

RUNNING, NON_FINITE, BOUNDS = 0, 1, 2


@kernel
def run_block(k0, k1, t_all, h, substeps, method,
              kind, P, A1, A2,
              pp, unc, vlim, bounds, counts, noise, noise_std,
              faults, latch, yd, yd1, yd2,
              x, c, X, Y, U, UF, C):
    """Samples ``k0 .. k1 - 1``; ``x`` and ``c`` are advanced in place.

    Returns ``(k, status)``: the number of recorded samples and :data:`RUNNING`,
    :data:`NON_FINITE` or :data:`BOUNDS`.
    """
    nc = c.shape[0]
    y = np.empty(4)
    u = np.empty(2)
    uf = np.empty(2)
    c_next = np.empty(nc)
    x_next = np.empty(4)
    has_noise = noise.shape[0] > 0
    for k in range(k0, k1):
        t = t_all[k]
        for i in range(4):
            y[i] = x[i]
        quantize_into(counts, y)
        if has_noise:
            for i in range(4):
                y[i] = y[i] + noise[k, i] * noise_std[i]
        step_into(kind, P, A1, A2, y, yd[k], yd1[k], yd2[k], c, h, u, c_next)
        ok = math.isfinite(u[0]) and math.isfinite(u[1])
        for i in range(nc):
            ok = ok and math.isfinite(c_next[i])
        if not ok:
            return k, NON_FINITE
        apply_into(faults, latch, t, u[0], u[1], uf)
        for i in range(4):
            X[k, i] = x[i]
            Y[k, i] = y[i]
        U[k, 0], U[k, 1] = u[0], u[1]
        UF[k, 0], UF[k, 1] = uf[0], uf[1]
        for i in range(nc):
            C[k, i] = c[i]
        vp, vy = clip_voltage(vlim, uf[0], uf[1])
        advance_into(pp, unc, x, vp, vy, h, substeps, method, x_next)
        for i in range(4):
            x[i] = x_next[i]
        for i in range(nc):
            c[i] = c_next[i]
        if not in_bounds(bounds, x):
            return k + 1, BOUNDS
    return k1, RUNNING


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel a run uses; returns the wall time in s.

    One short sampled run of each controller kind through :func:`run_block` and the Python
    entry points (single sample and batch), as ``heli sim``, the batch engine and the nodes
    call them.
    """
    import time

    from heli_controller.adaptive import AdaptiveNNFTC, ConventionalRBF
    from heli_controller.base import RefSample, warm_up as warm_controller
    from heli_controller.lqr import PaperLQR, QuanserLQRI
    from heli_sim.dynamics import Uncertainty
    from heli_sim.params import PAPER
    from heli_sim.plant import Plant

    t0 = time.perf_counter()
    plant = Plant(PAPER, Uncertainty())
    pp, unc, vlim, bounds, counts = plant.kernel_args()
    n, h = 2, 1e-3
    t_all = np.arange(n) * h
    z2 = np.zeros((n, 2))
    for ctrl in (AdaptiveNNFTC(PAPER), ConventionalRBF(PAPER), PaperLQR(PAPER), QuanserLQRI(PAPER)):
        warm_controller(ctrl, h)
        kind, P, A1, A2 = ctrl.kernel_args()
        nc = ctrl.n_states
        ref = RefSample(z2, z2, z2)
        ctrl.step(0.0, np.zeros((n, 4)), ref, np.zeros((n, nc)), h)
        ctrl.rhs(0.0, np.zeros((n, 4)), ref, np.zeros((n, nc)))
        ctrl.rhs(0.0, np.zeros(4), RefSample(np.zeros(2), np.zeros(2), np.zeros(2)), np.zeros(nc))
        ctrl.diagnostics_rows(t_all, np.zeros((n, 4)), ref, np.zeros((n, nc)))
        run_block(0, n, t_all, h, 1, 0, kind, P, A1, A2, pp, unc, vlim, bounds, counts, np.zeros((0, 4)),
                  np.zeros(4), np.zeros((0, 10)), np.zeros((0, 3)), z2.copy(), z2.copy(), z2.copy(), np.zeros(4),
                  np.zeros(nc), np.empty((n, 4)), np.empty((n, 4)), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, nc)))
    plant.advance(np.zeros(4), np.zeros(2), 0.0, h, 1)
    plant.advance(np.zeros((n, 4)), z2, 0.0, h, 1)
    return time.perf_counter() - t0
