"""Compiled fault chain: ``u_f`` of a :class:`~heli_faults.faults.FaultSet` for one command.

A fault set travels as a table (:func:`pack`), an array of :data:`FAULT` records, one per
fault in application order, and the latched inputs of stuck faults as a ``(n, 3)`` array
``[latched?, Vp, Vy]``.  The kernel reads each record by name.  Each type
performs the operations of its ``Fault._apply`` (heli_faults/faults.py), in the same order,
so the result is the same to the last bit; test_faults pins the two together.
This module never imports rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from heli_common.jit import kernel

SIN, LOE, STUCK, BIAS, REV, DROP = range(6)
#: One fault of the chain: its ``kind`` (:data:`SIN` (eq. 9), :data:`LOE`, :data:`STUCK`,
#: :data:`BIAS`, :data:`REV`, :data:`DROP`), active for ``start_s <= t < end_s`` on the
#: actuators of ``mask_p``/``mask_y`` (1.0: faulty); ``value_p``/``value_y`` the type's vector
#: (A of eq. 9 masked, rho or -1 masked and 1 elsewhere, the bias masked, or the stuck value);
#: ``w``, ``phase`` of eq. (9); ``holds_value``: 1.0 if a stuck fault holds ``value_v``, 0.0 if
#: it latches its input at onset.
FAULT = np.dtype([(name, np.float64) for name in
                  ("kind", "start_s", "end_s", "mask_p", "mask_y", "value_p", "value_y", "w", "phase", "holds_value")])


def pack(fault_set) -> np.ndarray | None:
    """The table of ``fault_set`` (see the module docstring); None for a fault type it lacks."""
    rows = np.zeros(len(fault_set.faults), FAULT)
    for i, f in enumerate(fault_set.faults):
        r = rows[i]  # a view of the row: the types fill its fields in place
        r["start_s"], r["end_s"] = f.start_s, f.end_s
        r["mask_p"], r["mask_y"] = f.mask
        if not f.compiled_row(r):  # each type fills its own fields (heli_faults.faults)
            return None
    return rows


@kernel
def apply_into(table, latch, t, u0, u1, out):
    """``u_f`` of the chain ``table`` at ``t`` for the command ``(u0, u1)`` into ``out`` (2,)."""
    a, b = u0, u1
    for i in range(table.shape[0]):
        f = table[i]
        if not (f.start_s <= t < f.end_s):
            continue
        kind = int(f.kind)
        if kind == SIN:  # eq. (9): u_f = u + A cos(w t + phase)
            cs = math.cos(f.w * t + f.phase)
            a = a + f.value_p * cs
            b = b + f.value_y * cs
        elif kind == LOE or kind == REV:
            a = a * f.value_p
            b = b * f.value_y
        elif kind == BIAS:
            a = a + f.value_p
            b = b + f.value_y
        elif kind == STUCK:
            if f.holds_value != 0.0:
                h0, h1 = f.value_p, f.value_y
            else:
                if latch[i, 0] == 0.0:
                    latch[i, 0], latch[i, 1], latch[i, 2] = 1.0, a, b
                h0, h1 = latch[i, 1], latch[i, 2]
            if f.mask_p != 0.0:
                a = h0
            if f.mask_y != 0.0:
                b = h1
        else:  # DROP
            if f.mask_p != 0.0:
                a = 0.0
            if f.mask_y != 0.0:
                b = 0.0
    out[0] = a
    out[1] = b
