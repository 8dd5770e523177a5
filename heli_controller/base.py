"""The one interface every controller implements (docs/design.md section 4).

A controller is an ODE system with internal state ``c``:

* ``rhs(t, x, ref, c) -> (u, c_dot)``: the output ``u(t, x, c)`` and the state derivative
  ``c'(t, x, c)``, computed together because they share intermediate terms;
* ``step(t, x, ref, c, h) -> (u, c_next)``: the sampled-data stepper, built from ``rhs``.
  The plant state is sampled at ``t`` and held for the control period ``h`` (zero-order
  hold), so ``c`` is advanced by one explicit Euler step over the period.

The continuous-time runner integrates ``c`` together with the plant using ``rhs``; the
sampled runner and the ROS node call ``step``.  All arrays broadcast over leading batch
dimensions: ``x`` ``(..., 4)``, reference fields ``(..., 2)``, ``c`` ``(..., n_states)``.
"""

from __future__ import annotations

import functools
import weakref
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from heli_controller import kernels


@dataclass(frozen=True)
class RefSample:
    """Reference at one instant: ``yd``, ``yd'`` and ``yd''``, each ``(..., 2)`` in rad."""

    yd: np.ndarray
    yd_dot: np.ndarray
    yd_ddot: np.ndarray


class Controller(ABC):
    """Base class of all controllers."""

    #: Short name used on the command line and in bags (``adaptive``, ``lqr``, ...).
    name: str = "controller"
    #: Names of the entries of the controller state ``c``.
    state_names: tuple[str, ...] = ()
    #: True where :meth:`step` is :func:`kernel_step` (the compiled controllers):
    #: :func:`guarded_step` then calls the compiled kernel with its finiteness check.
    compiled_step: bool = False

    @property
    def n_states(self) -> int:
        """Length of the controller state ``c``."""
        return len(self.state_names)

    #: Configured initial state, or None for zeros.
    _c0: np.ndarray | None = None

    def initial_state(self, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
        """Controller state at t = 0: zeros unless :meth:`set_initial_state` was called.

        Parameters
        ----------
        batch_shape : tuple of int
            Leading shape of a batch of runs.

        Returns
        -------
        numpy.ndarray, shape batch_shape + (n_states,)
            A fresh copy.
        """
        if self._c0 is None:
            return np.zeros(batch_shape + (self.n_states,))
        return np.broadcast_to(self._c0, batch_shape + self._c0.shape).copy()

    def set_initial_state(self, c0: np.ndarray) -> None:
        """Set the state :meth:`initial_state` returns.

        Parameters
        ----------
        c0 : array_like, shape (n_states,)

        Raises
        ------
        ValueError
            ``c0`` has another shape.
        """
        c0 = np.asarray(c0, dtype=float)
        if c0.shape != (self.n_states,):
            raise ValueError(f"initial state: expected shape ({self.n_states},), got {c0.shape}")
        self._c0 = c0.copy()

    @abstractmethod
    def rhs(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The control law in continuous time.

        Parameters
        ----------
        t : float
            Time [s].
        x : numpy.ndarray, shape (..., 4)
            Measured state ``[theta, psi, theta', psi']`` [rad, rad/s].
        ref : RefSample
            Reference at ``t``.
        c : numpy.ndarray, shape (..., n_states)
            Controller state.

        Returns
        -------
        u : numpy.ndarray, shape (..., 2)
            Voltage command [pitch, yaw] [V].
        c_dot : numpy.ndarray, shape (..., n_states)
            Controller state derivative.
        """

    def step(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sampled-data step over one control period (default: an Euler step of :meth:`rhs`).

        Parameters
        ----------
        t, x, ref, c
            As :meth:`rhs`, at sample k.
        h : float
            Control period [s].

        Returns
        -------
        u : numpy.ndarray, shape (..., 2)
            Voltage command ``u_k`` [V], held over the period.
        c_next : numpy.ndarray, shape (..., n_states)
            Controller state ``c_{k+1}``.
        """
        u, c_dot = self.rhs(t, x, ref, c)
        return u, c + h * c_dot

    def diagnostics(
        self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray
    ) -> dict[str, float]:
        """Named internal signals for ``/heli/controller_state`` (single run, not batched)."""
        names, values = self.diagnostics_rows(t, x, ref, c)
        return {name: float(v) for name, v in zip(names, values[0])}

    #: The compiled controllers' diagnostics: ``((name, index), ...)`` into the vector
    #: ``[u (2), terms (kernels.N_TERMS), c (n_states), extra (1)]`` (the offsets ``DIAG_*``);
    #: None: the controller states.
    diagnostic_sources: tuple[tuple[str, int], ...] | None = None

    def diagnostic_extra(self, C: np.ndarray) -> np.ndarray:
        """The ``extra`` entry of every row of the controller states ``C`` ``(n, n_states)``."""
        return np.zeros(C.shape[0])

    def diagnostics_rows(self, t, x, ref: RefSample, c) -> tuple[list[str], np.ndarray]:
        """The signals of :meth:`diagnostics` for every row of a batch: ``(names, (n, m))``.

        Controllers with compiled kernels compute all rows in one call and pick their
        :attr:`diagnostic_sources`; without them, the controller states.
        """
        if self.diagnostic_sources is None:
            c = np.asarray(c, dtype=float).reshape(-1, self.n_states)
            return list(self.state_names), c
        u, T, C = kernel_terms(self, x, ref, c)
        return list(diagnostic_names(self)), np.concatenate([u, T, C, self.diagnostic_extra(C)[:, None]],
                                                            axis=1)[:, _layout(self.diagnostic_sources)[1]]

    def set_gains(self, **gains) -> None:
        """Change tunable gains; takes effect at the next call of ``rhs``/``step``.

        Parameters
        ----------
        **gains
            Gain name -> value, as the controller's config section names them.

        Raises
        ------
        ConfigError
            An unknown gain or a bad value (subclasses); the old gains stay in force.
        NotImplementedError
            The controller has no runtime-tunable gains.
        """
        raise NotImplementedError(f"{self.name} has no runtime-tunable gains")


#: Packed kernel arguments per controller, with the objects they were built from.  Kept out of
#: the controller's own attributes: two controllers built from equal config sections compare
#: equal attribute by attribute (heli_2dof.sim.batch), whatever each has cached.
_KERNEL_ARGS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def cached_kernel_args(ctrl: Controller, key: tuple, build):
    """``build()`` of ``ctrl``, reused while every object of ``key`` is the same (``is``)."""
    cached = _KERNEL_ARGS.get(ctrl)
    if cached is not None and len(cached[0]) == len(key) and all(a is b for a, b in zip(cached[0], key)):
        return cached[1]
    args = build()
    _KERNEL_ARGS[ctrl] = (key, args)
    return args


def _f64(a) -> np.ndarray:
    """A C-contiguous, writable float64 array (the one array type the kernels are compiled for)."""
    a = np.ascontiguousarray(a, dtype=float)
    return a if a.flags.writeable else a.copy()


def _rows(x, ref: RefSample, c):
    """``x``, ``yd``, ``yd'``, ``yd''`` and ``c`` broadcast to one batch shape, as ``(n, .)`` rows."""
    arrs = [np.asarray(a, dtype=float) for a in (x, ref.yd, ref.yd_dot, ref.yd_ddot, c)]
    batch = np.broadcast_shapes(*(a.shape[:-1] for a in arrs))
    n = int(np.prod(batch))
    rows = [_f64(np.broadcast_to(a, batch + a.shape[-1:])).reshape(n, a.shape[-1]) for a in arrs]
    return batch, rows


def kernel_rhs(ctrl: Controller, x, ref: RefSample, c) -> tuple[np.ndarray, np.ndarray]:
    """``(u, c')`` of a compiled controller (heli_controller.kernels) for one sample or a batch."""
    kind, P, A1, A2 = ctrl.kernel_args()
    if np.ndim(x) == 1 and np.ndim(ref.yd) == 1 and np.ndim(c) == 1:
        return kernels.rhs(kind, P, A1, A2, _f64(x), _f64(ref.yd), _f64(ref.yd_dot), _f64(ref.yd_ddot), _f64(c))
    batch, (xr, yd, yd1, yd2, cr) = _rows(x, ref, c)
    u, cdot = np.empty((xr.shape[0], 2)), np.empty(cr.shape)
    kernels.rhs_rows(kind, P, A1, A2, xr, yd, yd1, yd2, cr, u, cdot)
    return u.reshape(batch + (2,)), cdot.reshape(batch + cr.shape[-1:])


def kernel_step(ctrl: Controller, x, ref: RefSample, c, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``(u_k, c_{k+1})`` of a compiled controller's sampled-data step, one sample or a batch."""
    kind, P, A1, A2 = ctrl.kernel_args()
    h = float(h)
    if np.ndim(x) == 1 and np.ndim(ref.yd) == 1 and np.ndim(c) == 1:
        return kernels.step(kind, P, A1, A2, _f64(x), _f64(ref.yd), _f64(ref.yd_dot), _f64(ref.yd_ddot), _f64(c), h)
    batch, (xr, yd, yd1, yd2, cr) = _rows(x, ref, c)
    u, c_next = np.empty((xr.shape[0], 2)), np.empty(cr.shape)
    kernels.step_rows(kind, P, A1, A2, xr, yd, yd1, yd2, cr, h, u, c_next)
    return u.reshape(batch + (2,)), c_next.reshape(batch + cr.shape[-1:])


def kernel_terms(ctrl: Controller, x, ref: RefSample, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u, terms, c)`` as rows ``(n, 2)``, ``(n, N_TERMS)``, ``(n, n_states)``: the intermediate
    signals (heli_controller.kernels.N_TERMS) of one sample or a batch."""
    kind, P, A1, A2 = ctrl.kernel_args()
    _, (xr, yd, yd1, yd2, cr) = _rows(x, ref, c)
    u, terms = np.empty((xr.shape[0], 2)), np.empty((xr.shape[0], kernels.N_TERMS))
    kernels.terms_rows(kind, P, A1, A2, xr, yd, yd1, yd2, cr, u, terms)
    return u, terms, cr


#: Offsets in the vector of :attr:`Controller.diagnostic_sources`.
DIAG_U, DIAG_TERMS, DIAG_C = 0, 2, 2 + kernels.N_TERMS


@functools.lru_cache(maxsize=64)
def _layout(sources: tuple[tuple[str, int], ...]) -> tuple[tuple[str, ...], np.ndarray]:
    """``(names, index)`` of :attr:`Controller.diagnostic_sources`, built once per layout
    (:func:`diagnostic_values` runs every sample in the controller node)."""
    index = np.array([i for _, i in sources], dtype=np.intp)
    index.flags.writeable = False  # shared by every caller
    return tuple(n for n, _ in sources), index


def diagnostic_names(ctrl: Controller) -> tuple[str, ...]:
    """The names of :meth:`Controller.diagnostics_rows` (and of :func:`diagnostic_values`)."""
    if ctrl.diagnostic_sources is None:
        return tuple(ctrl.state_names)
    return _layout(ctrl.diagnostic_sources)[0]


def diagnostic_values(ctrl: Controller, x: np.ndarray, ref: RefSample, c: np.ndarray) -> np.ndarray:
    """The values of :meth:`Controller.diagnostics_rows` for one sample, as one vector: the
    same kernel and the same selection, without the batch machinery (the controller node
    publishes them every sample: it costs a tenth of the rows path there)."""
    if ctrl.diagnostic_sources is None:
        return np.array(c, dtype=float)
    kind, P, A1, A2 = ctrl.kernel_args()
    u, T = kernels.terms(kind, P, A1, A2, _f64(x), _f64(ref.yd), _f64(ref.yd_dot), _f64(ref.yd_ddot), _f64(c))
    C = np.asarray(c, dtype=float).reshape(1, -1)
    return np.concatenate((u, T, C[0], ctrl.diagnostic_extra(C)))[_layout(ctrl.diagnostic_sources)[1]]


def warm_up(ctrl: Controller, h: float = 1e-3) -> None:
    """Compile (or load from the cache) the kernels :func:`guarded_step`, :class:`BoundStep`
    and :meth:`Controller.diagnostics` call, before the first sample needs them."""
    if not hasattr(ctrl, "kernel_args"):
        return
    x, c = np.zeros(4), ctrl.initial_state()
    ref = RefSample(np.zeros(2), np.zeros(2), np.zeros(2))
    guarded_step(ctrl, 0.0, x, ref, c, h)
    BoundStep(ctrl, h)(0.0, x, ref, c)
    ctrl.diagnostics(0.0, x, ref, c)
    diagnostic_values(ctrl, x, ref, c)


def guarded_step(
    ctrl: Controller, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """One control step as the controller node takes it: ``(u_k, c_{k+1}, ok)``.

    :meth:`Controller.step` with floating-point warnings silenced; a non-finite result (or
    an arithmetic error) gives ``u = 0 V`` and keeps ``c``, with ``ok`` False
    (docs/nodes.md "Input guards").  The node and the regression replay both step this way,
    so a replayed lockstep run reproduces the recorded commands exactly (the node through
    :class:`BoundStep`, the same kernel).
    """
    if ctrl.compiled_step and np.ndim(x) == 1 and np.ndim(c) == 1:
        # Controller.step is kernel_step: the same kernel, with the check compiled in (4.4 us
        # against 10.7 us with the numpy checks below; numba raises no floating-point errors)
        kind, P, A1, A2 = ctrl.kernel_args()
        u, c_next, ok = kernels.step_checked(kind, P, A1, A2, _f64(x), _f64(ref.yd), _f64(ref.yd_dot),
                                             _f64(ref.yd_ddot), _f64(c), float(h))
        return (u, c_next, True) if ok else (np.zeros(2), c, False)
    try:
        with np.errstate(all="ignore"):
            u, c_next = ctrl.step(t, x, ref, c, h)
        ok = bool(np.all(np.isfinite(u)) and np.all(np.isfinite(c_next)))
    except (ArithmeticError, ValueError, np.linalg.LinAlgError):
        ok = False
    if not ok:
        return np.zeros(2), c, False
    return np.asarray(u, dtype=float), c_next, True


class BoundStep:
    """:func:`guarded_step` of one controller at one period, as the controller node takes it
    (docs/nodes.md, "Input guards"): the compiled kernel's arguments are looked up once and
    the result is written into arrays of its own, so a sample costs one call of the kernel,
    with no conversion, no allocation and no array built for Python.

    Measured in the node, that is what keeps the step inside its budget: between two
    samples the core's caches go cold, and a cold allocation costs more than the law itself
    (benchmarks/offline.py).  The node's inputs are what the kernel is compiled for:
    ``parse_state`` and ``parse_reference`` build float64 vectors, and ``c`` is a copy of a
    previous ``c_next`` or the controller's initial state.

    The returned ``u`` and ``c_next`` are this object's buffers, overwritten by the next
    call: copy what is kept (the node copies ``c_next`` after publishing the command).
    Call :meth:`rebind` after changing the controller's gains.  Controllers without a
    compiled step go through :func:`guarded_step`.
    """

    __slots__ = ("ctrl", "h", "_args", "_u", "_c_next", "_ws", "_zero")

    def __init__(self, ctrl: Controller, h: float) -> None:
        self.ctrl, self.h = ctrl, float(h)
        self._zero = np.zeros(2)
        self.rebind()

    def rebind(self) -> None:
        """Look up the kernel's arguments of the gains now in force."""
        ctrl = self.ctrl
        self._args = ctrl.kernel_args() if ctrl.compiled_step else None
        if self._args is not None:
            self._u, self._c_next = np.empty(2), np.empty(ctrl.n_states)
            self._ws = np.empty(kernels.scratch_size(self._args[1], ctrl.n_states))

    def __call__(self, t: float, x: np.ndarray, ref: RefSample, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        a = self._args
        if a is None:
            return guarded_step(self.ctrl, t, x, ref, c, self.h)
        if c is self._c_next:
            raise ValueError("BoundStep: pass a copy of the previous c_next (its buffer is rewritten)")
        if kernels.guarded_step_into(a[0], a[1], a[2], a[3], x, ref.yd, ref.yd_dot, ref.yd_ddot, c, self.h,
                                     self._u, self._c_next, self._ws):
            return self._u, self._c_next, True
        return self._zero, c, False
