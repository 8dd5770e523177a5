"""The compiler of the numerical kernels: numba's ``njit`` with an on-disk cache.

Every per-sample kernel of the core packages (plant, controllers, faults, references) and of
the closed loop that composes them (heli_2dof/sim/closed_loop.py) is compiled with :func:`kernel`: ``nopython`` mode, no ``fastmath`` (no reassociation, no
fused multiply-add contraction: each kernel performs the floating-point operations in the
order they are written), ``cache=True``.

Where the cache lives.  numba checks a cache entry against the modification time of the
file that defines the kernel only, not against the kernels it inlines from other files, so
after an update of one core file a checkout could run a stale compiled copy of it.  The
cache is therefore kept per version of the core's sources: in
``$XDG_CACHE_HOME/heli_2dof/numba/<digest>`` (``~/.cache`` by default), where ``<digest>``
hashes the contents of every Python file of :data:`CORE_PACKAGES` (:func:`source_digest`).  Any change to the core's code compiles afresh;
reverting it finds the old cache again.  Directories of older versions are left in place
(another checkout may use one); delete ``~/.cache/heli_2dof/numba`` to reclaim the space.  A
``NUMBA_CACHE_DIR`` set by the user is respected as it is.  numba writes each cache entry to a
temporary file and renames it into place, so two processes that compile at once
(``pytest -n 2``) cannot leave a torn entry; the second simply overwrites the first with an
identical one.

This module never imports rclpy.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numba
import numpy as np
from numba import types
from numba.extending import intrinsic


def _without_the_blas_probe() -> None:
    """Load ``numba.np.arraymath`` without its BLAS probe.

    numba imports the module with its CPU target, at the first compile or cache load, and
    the module probes for BLAS by importing ``scipy.linalg``: a share of the fixed cost of
    every ``heli sim``, for nothing, as no kernel calls numba's BLAS-backed
    functions (``np.dot``, ``@``, ``np.linalg``).  The probe is made to fail while the
    module is imported; ``scipy.linalg`` imports as usual afterwards (the LQR designs), and
    numba's ``np.dot`` would still find BLAS at its own compile time."""
    import sys

    if "numba.np.arraymath" in sys.modules or "scipy.linalg" in sys.modules:
        return
    sys.modules["scipy.linalg"] = None  # `import scipy.linalg` raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules["scipy.linalg"]


_without_the_blas_probe()

#: The packages whose sources key the kernel cache: every one that defines or inlines a kernel.
CORE_PACKAGES = ("heli_common", "heli_sim", "heli_controller", "heli_faults", "heli_reference", "heli_2dof/sim")


def source_digest(root: Path | None = None) -> str:
    """A digest of the contents of every ``.py`` file of :data:`CORE_PACKAGES` under ``root``."""
    root = root or Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in CORE_PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """The kernel cache of this version of the core (module docstring)."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "heli_2dof" / "numba" / source_digest()


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(cache_dir())

#: Options of every kernel (see the module docstring).
OPTIONS = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}


def kernel_array(a) -> np.ndarray:
    """``a`` as a writeable, C-contiguous float64 array, the one array type the kernels are
    compiled for; a copy only where ``a`` is not one already.

    A read-only view (``np.broadcast_to``'s, kept as it is by ``np.ascontiguousarray``) is a
    numba type of its own: passed to a kernel, it compiles that kernel and every kernel it
    calls once more.
    """
    return np.require(a, np.float64, ("C", "W"))


def kernel(fn):
    """Compile ``fn`` lazily (at its first call) with :data:`OPTIONS`."""
    return numba.njit(**OPTIONS)(fn)


def inline_kernel(fn):
    """A kernel inlined into its callers (numba IR level): no call and no reference counting
    of its array arguments per call, which costs more than the maths of one sample."""
    return numba.njit(inline="always", **OPTIONS)(fn)


@intrinsic
def _record_at(typingctx, vec, start, dtype):
    """The record ``dtype`` whose data start at entry ``start`` of the float vector ``vec``
    (a pointer into ``vec``'s data, as ``vec[i]`` of a structured array is; no check)."""
    if not (isinstance(vec, types.Array) and vec.ndim == 1 and vec.dtype == types.float64 and vec.layout == "C"
            and isinstance(start, types.Integer) and isinstance(dtype, types.DType)
            and isinstance(dtype.dtype, types.Record) and dtype.dtype.size % 8 == 0):
        return None
    rec = dtype.dtype

    def codegen(context, builder, sig, args):
        data = context.make_array(sig.args[0])(context, builder, args[0]).data
        return builder.bitcast(builder.gep(data, [args[1]], inbounds=True), context.get_value_type(rec))

    return rec(vec, start, dtype), codegen


@intrinsic
def _entries(typingctx, dtype):
    """The number of float64 entries of the record ``dtype``, a compile-time constant."""
    if not (isinstance(dtype, types.DType) and isinstance(dtype.dtype, types.Record)):
        return None
    n = dtype.dtype.size // 8

    def codegen(context, builder, sig, args):
        return context.get_constant(types.intp, n)

    return types.intp(dtype), codegen


@numba.njit(inline="always", **OPTIONS)
def record_of(vec, start, dtype):
    """The record ``dtype`` (of float64 fields) stored in ``vec[start:]``, read in place.

    The kernels' parameters travel as float vectors and are read by name through this, like
    ``vec[start:start + n].view(dtype)[0]``, without the per-call cost of numba's ``view`` (its
    layout checks cost more than a reference's maths); the record refers to ``vec``'s data.

    Parameters
    ----------
    vec : numpy.ndarray, float64, shape (m,), C-contiguous
    start : int
        The record's first entry.
    dtype : numpy.dtype
        A structured dtype whose fields are float64 (or records and subarrays of them).

    Raises
    ------
    IndexError
        If the record would reach past the end of ``vec``.
    """
    if start < 0 or start + _entries(dtype) > vec.shape[0]:
        raise IndexError("record_of: the vector is shorter than its record")
    return _record_at(vec, start, dtype)


@kernel
def clip(v, lo, hi):
    """``np.clip`` of one number: NaN stays NaN (the one scalar helper every kernel package uses)."""
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v
