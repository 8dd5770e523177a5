"""Pre-built CDR messages: one serialised message of fixed layout, patched per row in bulk.

A message whose strings and sequence lengths do not change from one sample to the next (a
``JointState`` with ``name = [pitch, yaw]`` and two positions, a reference point, a clock)
has the same CDR bytes in every sample except its stamp and its float64 values (and the
alignment padding, which rclpy leaves uninitialised and the template zeroes).
:class:`CdrTemplate` serialises it once with rclpy (sentinel values mark where the stamp and
each value sit), and :meth:`CdrTemplate.fill` writes those fields for many rows at once with
numpy: byte-identical to serialising every message (test_bag checks it).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import numpy as np

_SEC, _NSEC = 1_987_654_321, 987_654_321  # sentinel stamp (sec fits int32, nsec < 1e9)


def _sentinel(i: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", 0x7FE5_A5A5_0000_0000 + 0x1_0001 * (i + 1)))[0]


class CdrTemplate:
    """``make(ns, values) -> message`` with ``n_values`` float64 fields, as a patchable CDR byte row.

    ``length`` trims rclpy's trailing bytes (:func:`heli_bag.cdr.cdr_length_function`).
    """

    def __init__(self, make: Callable[[int, Any], Any], n_values: int, serialize: Callable[[Any], bytes],
                 length: Callable[[bytes], int] | None, padding: Callable[[bytes], list] | None):
        values = [_sentinel(i) for i in range(n_values)]
        data = serialize(make(_SEC * 1_000_000_000 + _NSEC, values))
        if length is None or padding is None:
            raise ValueError("CdrTemplate: the message type's CDR layout is not known")
        data = bytearray(data[:length(data)])
        for a, b in padding(bytes(data)):  # rclpy leaves padding uninitialised: zero it
            data[a:b] = bytes(b - a)
        if data[:2] != b"\x00\x01":
            raise ValueError("CdrTemplate: expected little-endian CDR")
        self.data = np.frombuffer(data, dtype=np.uint8).copy()
        raw = bytes(data)

        def find(pattern: bytes) -> int:
            at = raw.find(pattern)
            if at < 0 or raw.find(pattern, at + 1) >= 0:
                raise ValueError("CdrTemplate: a field is not at one fixed place")
            return at

        self.sec_at = find(struct.pack("<i", _SEC))
        self.nsec_at = find(struct.pack("<I", _NSEC))
        self.value_at = np.array([find(struct.pack("<d", v)) for v in values], dtype=np.int64)
        self.size = len(raw)

    def fill(self, out: np.ndarray, ns: np.ndarray, values: np.ndarray | None) -> None:
        """Write the rows of ``out`` (``(n, size)`` uint8, any contents): stamps ``ns`` (n,)
        and ``values`` (n, n_values)."""
        n = out.shape[0]
        out[:] = self.data
        ns = np.asarray(ns, dtype=np.int64)
        out[:, self.sec_at:self.sec_at + 4] = (ns // 1_000_000_000).astype("<i4").view(np.uint8).reshape(n, 4)
        out[:, self.nsec_at:self.nsec_at + 4] = (ns % 1_000_000_000).astype("<u4").view(np.uint8).reshape(n, 4)
        if values is not None and self.value_at.size:
            v = np.ascontiguousarray(values, dtype="<f8").view(np.uint8).reshape(n, -1, 8)
            for j, at in enumerate(self.value_at):
                out[:, at:at + 8] = v[:, j]
