"""Compiled references: yd, yd', yd'' of every type of heli_reference.references at one time.

A reference travels as a float vector ``R`` (:meth:`Reference.kernel_args`): a
:data:`HEADER` record (``kind``, ``amplitude (2)``, ``offset (2)``, in rad) followed by its
type's record: :data:`SINE_PARAMS`, :data:`STEP_PARAMS`, :data:`SQUARE_PARAMS`,
:data:`CHIRP_PARAMS`, or for a multisine ``n_tones``, then ``w (n_tones)`` and ``phase
(n_tones)``.  The kernel reads the records by name.  The expressions are those of the
``_evaluate`` methods they replace (heli_reference/references.py), in the same order.
This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import clip, inline_kernel, kernel, record_of

SINE, STEP, SQUARE, MULTISINE, CHIRP = range(5)
_F = np.float64
HEADER = np.dtype([("kind", _F), ("amplitude", _F, (2,)), ("offset", _F, (2,))])
SINE_PARAMS = np.dtype([("w", _F, (2,)), ("phase", _F, (2,))])  # yd = offset + A sin(w t + phase)
STEP_PARAMS = np.dtype([("step_time", _F), ("rise", _F)])
SQUARE_PARAMS = np.dtype([("period", _F), ("rise", _F)])
CHIRP_PARAMS = np.dtype([("f0", _F), ("f1", _F), ("duration", _F)])
#: The entries of :data:`HEADER`; the type's parameters start there.
N_HEADER = HEADER.itemsize // 8


@kernel
def quintic(tau):
    """Minimum-jerk blend s = 10 tau^3 - 15 tau^4 + 6 tau^5, s' and s'' (tau clipped to [0, 1])."""
    tau = clip(tau, 0.0, 1.0)
    t2 = tau * tau
    s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    s1 = 30.0 * t2 * ((1.0 - tau) * (1.0 - tau))
    s2 = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, s1, s2


@inline_kernel
def _params(R, dtype):
    """The record ``dtype`` after the header of ``R``."""
    return record_of(R, N_HEADER, dtype)


@kernel
def evaluate_into(R, t, yd, yd1, yd2):
    """yd, yd', yd'' of the reference ``R`` at time ``t`` into three (2,) arrays."""
    head = record_of(R, 0, HEADER)
    kind = int(head.kind)
    if kind == SINE:
        _sine(head, _params(R, SINE_PARAMS), t, yd, yd1, yd2)
    elif kind == STEP:
        _step(head, _params(R, STEP_PARAMS), t, yd, yd1, yd2)
    elif kind == SQUARE:
        _square(head, _params(R, SQUARE_PARAMS), t, yd, yd1, yd2)
    elif kind == MULTISINE:
        k = int(R[N_HEADER])  # n_tones
        _multisine(head, R[N_HEADER + 1:N_HEADER + 1 + k], R[N_HEADER + 1 + k:N_HEADER + 1 + 2 * k], t, yd, yd1, yd2)
    else:
        _chirp(head, _params(R, CHIRP_PARAMS), t, yd, yd1, yd2)


@inline_kernel
def _sine(head, q, t, yd, yd1, yd2):
    """yd = offset + A sin(w t + phase)."""
    for j in range(2):
        a, off = head.amplitude[j], head.offset[j]
        w = q.w[j]
        arg = w * t + q.phase[j]
        s, c = math.sin(arg), math.cos(arg)
        yd[j], yd1[j], yd2[j] = off + a * s, a * w * c, -a * w * w * s


@inline_kernel
def _step(head, st, t, yd, yd1, yd2):
    """A minimum-jerk step of rise time ``rise`` from ``step_time``."""
    rise = st.rise
    for j in range(2):
        a, off = head.amplitude[j], head.offset[j]
        s, s1, s2 = quintic((t - st.step_time) / rise)
        yd[j], yd1[j], yd2[j] = off + a * s, a * (s1 / rise), a * (s2 / (rise * rise))


@inline_kernel
def _square(head, sq, t, yd, yd1, yd2):
    """A square wave of ``period`` with minimum-jerk edges of rise time ``rise``."""
    period, rise = sq.period, sq.rise
    for j in range(2):
        a, off = head.amplitude[j], head.offset[j]
        half = 0.5 * period
        tau = np.mod(t, period)
        rising = tau < half
        sign = 1.0 if rising else -1.0
        s, s1, s2 = quintic((tau if rising else tau - half) / rise)
        a2 = 2.0 * a * sign
        yd[j], yd1[j], yd2[j] = off + a2 * (s - 0.5), a2 * (s1 / rise), a2 * (s2 / (rise * rise))


@inline_kernel
def _multisine(head, tones, phases, t, yd, yd1, yd2):
    """yd = offset + A sum_i sin(w_i t + phase_i)."""
    for j in range(2):
        a, off = head.amplitude[j], head.offset[j]
        ss, sc, ss2 = 0.0, 0.0, 0.0
        for i in range(tones.shape[0]):
            w = tones[i]
            arg = t * w + phases[i]
            s, c = math.sin(arg), math.cos(arg)
            ss += s
            sc += w * c
            ss2 += w * w * s
        yd[j], yd1[j], yd2[j] = off + a * ss, a * sc, -a * ss2


@inline_kernel
def _chirp(head, ch, t, yd, yd1, yd2):
    """A linear chirp from ``f0`` to ``f1`` Hz over ``duration``."""
    f0, f1, dur = ch.f0, ch.f1, ch.duration
    for j in range(2):
        a, off = head.amplitude[j], head.offset[j]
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
