"""The compiler of the numerical kernels: numba's ``njit`` with an on-disk cache.

Every per-sample kernel of the core packages (plant, controllers, faults, references) is
compiled with :func:`kernel`: ``nopython`` mode, no ``fastmath`` (no reassociation, no
fused multiply-add contraction: each kernel performs the floating-point operations in the
order they are written), ``cache=True``.

The cache lives in ``__pycache__`` next to each source file (numba's default), or, where that
is not writable (an installed, read-only tree), in ``NUMBA_CACHE_DIR`` or numba's per-user
directory.  numba writes each cache entry to a temporary file and renames it into place, so
two processes that compile at once (``pytest -n 2``) cannot leave a torn entry; the second
simply overwrites the first with an identical one.

This module never imports rclpy.
"""

from __future__ import annotations

import numba

#: Options of every kernel (see the module docstring).
OPTIONS = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}


def kernel(fn):
    """Compile ``fn`` lazily (at its first call) with :data:`OPTIONS`."""
    return numba.njit(**OPTIONS)(fn)


def inline_kernel(fn):
    """A kernel inlined into its callers (numba IR level): no call and no reference counting
    of its array arguments per call, which costs more than the maths of one sample."""
    return numba.njit(inline="always", **OPTIONS)(fn)
