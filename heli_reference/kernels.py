"""Compiled references: yd, yd', yd'' of every type of heli_reference.references at one time.

A reference travels as a float vector ``R`` (:meth:`Reference.kernel_args`):
``[type, A (2), offset (2), ...]`` with, per type, sine ``w (2), phase (2)``; step
``step_time, rise``; square ``period, rise``; chirp ``f0, f1, duration``; multisine
``K, w (K), phase (K)``.  Amplitudes and offsets in rad.  The expressions are those of the
``_evaluate`` methods they replace (heli_reference/references.py), in the same order.
This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import kernel
from heli_sim.kernels import clip

SINE, STEP, SQUARE, MULTISINE, CHIRP = range(5)


@kernel
def quintic(tau):
    """Minimum-jerk blend s = 10 tau^3 - 15 tau^4 + 6 tau^5, s' and s'' (tau clipped to [0, 1])."""
    tau = clip(tau, 0.0, 1.0)
    t2 = tau * tau
    s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    s1 = 30.0 * t2 * ((1.0 - tau) * (1.0 - tau))
    s2 = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, s1, s2


@kernel
def evaluate_into(R, t, yd, yd1, yd2):
    """yd, yd', yd'' of the reference ``R`` at time ``t`` into three (2,) arrays."""
    kind = int(R[0])
    for j in range(2):
        a, off = R[1 + j], R[3 + j]
        if kind == SINE:
            w = R[5 + j]
            arg = w * t + R[7 + j]
            s, c = math.sin(arg), math.cos(arg)
            yd[j], yd1[j], yd2[j] = off + a * s, a * w * c, -a * w * w * s
        elif kind == STEP:
            rise = R[6]
            s, s1, s2 = quintic((t - R[5]) / rise)
            yd[j], yd1[j], yd2[j] = off + a * s, a * (s1 / rise), a * (s2 / (rise * rise))
        elif kind == SQUARE:
            period, rise = R[5], R[6]
            half = 0.5 * period
            tau = np.mod(t, period)
            rising = tau < half
            sign = 1.0 if rising else -1.0
            s, s1, s2 = quintic((tau if rising else tau - half) / rise)
            a2 = 2.0 * a * sign
            yd[j], yd1[j], yd2[j] = off + a2 * (s - 0.5), a2 * (s1 / rise), a2 * (s2 / (rise * rise))
        elif kind == MULTISINE:
            k = int(R[5])
            ss, sc, ss2 = 0.0, 0.0, 0.0
            for i in range(k):
                w = R[6 + i]
                arg = t * w + R[6 + k + i]
                s, c = math.sin(arg), math.cos(arg)
                ss += s
                sc += w * c
                ss2 += w * w * s
            yd[j], yd1[j], yd2[j] = off + a * ss, a * sc, -a * ss2
        else:  # CHIRP
            f0, f1, dur = R[5], R[6], R[7]
            rate = (f1 - f0) / dur
            tc = clip(t, 0.0, dur)
            two_pi = 2.0 * math.pi
            phi = two_pi * (f0 * tc + 0.5 * rate * tc * tc + f0 * min(t, 0.0) + f1 * max(t - dur, 0.0))
            dphi = two_pi * (f0 + rate * tc)
            ddphi = two_pi * rate if (t > 0.0 and t < dur) else 0.0
            s, c = math.sin(phi), math.cos(phi)
            yd[j], yd1[j], yd2[j] = off + a * s, a * c * dphi, a * (c * ddphi - s * dphi * dphi)


@kernel
def evaluate_rows(R, t, yd, yd1, yd2):
    """:func:`evaluate_into` for every time of ``t`` (n,) into ``(n, 2)`` arrays."""
    for r in range(t.shape[0]):
        evaluate_into(R, t[r], yd[r], yd1[r], yd2[r])
