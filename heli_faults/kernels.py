"""Compiled fault chain: ``u_f`` of a :class:`~heli_faults.faults.FaultSet` for one command.

A fault set travels as a table (:func:`pack`), one row per fault in application order:

====  ===============================================================================
 col   meaning
====  ===============================================================================
 0     type: :data:`SIN` (eq. 9), :data:`LOE`, :data:`STUCK`, :data:`BIAS`, :data:`REV`,
       :data:`DROP`
 1-2   start_s, end_s (active for start_s <= t < end_s)
 3-4   actuator mask (1.0 on the faulty actuators)
 5-6   the type's vector: A (masked) of eq. (9), rho or -1 (masked, 1 elsewhere), bias
       (masked), or the stuck value
 7-8   w, phase of eq. (9)
 9     stuck: 1.0 if it holds ``value_v``, 0.0 if it latches its input at onset
====  ===============================================================================

and the latched inputs of stuck faults as a ``(n, 3)`` array ``[latched?, Vp, Vy]``.  Each type
performs the operations of its ``Fault._apply`` (heli_faults/faults.py), in the same order,
so the result is the same to the last bit; test_faults pins the two together.
This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import kernel

SIN, LOE, STUCK, BIAS, REV, DROP = range(6)
N_COLS = 10


def pack(fault_set) -> np.ndarray | None:
    """The table of ``fault_set`` (see the module docstring); None for a fault type it lacks."""
    rows = np.zeros((len(fault_set.faults), N_COLS))
    for i, f in enumerate(fault_set.faults):
        r = rows[i]
        r[1], r[2] = f.start_s, f.end_s
        r[3:5] = f.mask
        if not f.compiled_row(r):  # each type fills its own columns (heli_faults.faults)
            return None
    return rows


@kernel
def apply_into(table, latch, t, u0, u1, out):
    """``u_f`` of the chain ``table`` at ``t`` for the command ``(u0, u1)`` into ``out`` (2,)."""
    a, b = u0, u1
    for i in range(table.shape[0]):
        r = table[i]
        if not (r[1] <= t < r[2]):
            continue
        kind = int(r[0])
        if kind == SIN:  # eq. (9): u_f = u + A cos(w t + phase)
            cs = math.cos(r[7] * t + r[8])
            a = a + r[5] * cs
            b = b + r[6] * cs
        elif kind == LOE or kind == REV:
            a = a * r[5]
            b = b * r[6]
        elif kind == BIAS:
            a = a + r[5]
            b = b + r[6]
        elif kind == STUCK:
            if r[9] != 0.0:
                h0, h1 = r[5], r[6]
            else:
                if latch[i, 0] == 0.0:
                    latch[i, 0], latch[i, 1], latch[i, 2] = 1.0, a, b
                h0, h1 = latch[i, 1], latch[i, 2]
            if r[3] != 0.0:
                a = h0
            if r[4] != 0.0:
                b = h1
        else:  # DROP
            if r[3] != 0.0:
                a = 0.0
            if r[4] != 0.0:
                b = 0.0
    out[0] = a
    out[1] = b
