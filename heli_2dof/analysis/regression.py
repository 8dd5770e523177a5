"""Controller regression replay: a bag's recorded inputs through a controller, in process.

``heli replay BAG --through adaptive|conventional|lqr|lqr_i --config FILE [--set ...]``
feeds the recorded states (``/heli/joint_states``) and references (``/heli/reference``) of a
sampled-data run into a controller built from ``--config``, open loop: the controller's
commands do not act on anything, each sample gets the state that was recorded.  Its
commands are compared with the recorded ones (``/heli/voltage_cmd``), per channel Vp / Vy.
That is how to check that a change to a controller keeps its behaviour on recorded runs: a
lockstep run (``heli run --lockstep``) or an in-process sampled run (``heli sim --mode
sampled``) replayed through the same controller and config gives a difference of exactly 0.

The controller is stepped exactly as the controller node does it
(:mod:`heli_2dof.ros.nodes.controllers`) and as :func:`heli_2dof.sim.loop.run_sampled` does:

* the control period is ``h = period_ns * 1e-9``, where ``period_ns`` is the spacing of the
  recorded state stamps (the most frequent one; they lie on the grid ``k * period_ns``,
  docs/nodes.md "Time and stepping"); a bag with a single state uses the ``rate_hz`` of its
  ``heli/run`` status and :func:`heli_2dof.sim.loop.control_period_ns`.  The LQR designs are
  discretised with this ``h`` (:func:`heli_2dof.sim.scenario.build_controller`);
* sample k: ``t_k = stamp_ns * 1e-9``, ``y_k`` = [position, velocity] of the state, the
  reference of the same stamp, then ``u_k, c_{k+1} = ctrl.step(t_k, y_k, ref_k, c_k, h)``
  (:func:`heli_controller.base.guarded_step`);
* a non-finite ``u_k`` or ``c_{k+1}`` gives 0 V and keeps ``c_k``, as the node does.

Which samples.  Only states that the recorded controller answered (a command with the same
stamp is in the bag) are stepped and compared; a state without one was never seen by the
controller (a real-time run that dropped it) and is skipped and counted
(``skipped_states``).  A state whose reference of the same stamp is missing (real time: the
reference stream lagged) gets the newest earlier reference, as the node's "newest
reference" rule, and is counted too (``approx_refs``): such a bag replays only
approximately.  An answered state with no reference at or before its stamp (a recording that
began before the reference stream) cannot be stepped: it is skipped and counted on its own
(``no_reference_states``).  The report notes each count that is not 0.

Refused, with a one-line :class:`BagError`: a bag without the three topics, one recorded in
continuous mode (``heli sim --mode continuous``: its commands are samples of the continuous
law, not sampled-data steps), and one without any answered state.  Replaying through another
controller than the recorded one (the ``controller`` of its ``heli/run`` status) is allowed
-- comparing lqr with adaptive on purpose is a use -- and the report says so.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from heli_2dof.contract import topics as T
from heli_2dof.analysis.bagdata import read_signals
from heli_2dof.analysis.metrics import CHANNELS
from heli_2dof.sim.config import Config
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_sim.grid import control_period_ns, period_s
from heli_2dof.sim.scenario import CONTROLLERS, build_controller, build_scenario
from heli_common.validate import as_float
from heli_controller.base import RefSample, guarded_step

__all__ = [
    "DEFAULT_TOLERANCE_V",
    "REQUIRED_TOPICS",
    "ChannelDiff",
    "Recording",
    "RegressionReport",
    "format_report",
    "load_recording",
    "replay_through",
]

#: Default ``--tolerance``: the largest accepted |u_new - u_recorded| per sample, V.
DEFAULT_TOLERANCE_V = 1e-9
REQUIRED_TOPICS = (T.JOINT_STATES, T.REFERENCE, T.VOLTAGE_CMD)


# ----------------------------------------------------------------------------- the bag
@dataclass
class Recording:
    """The recorded inputs and commands of one sampled run, one row per answered state.

    ``stamp_ns`` (N,) int64 sorted; ``y`` (N, 4) [theta, psi, theta', psi'] rad, rad/s;
    ``yd``, ``yd_dot``, ``yd_ddot`` (N, 2); ``u`` (N, 2) V, the recorded command.
    """

    path: Path
    stamp_ns: np.ndarray
    y: np.ndarray
    yd: np.ndarray
    yd_dot: np.ndarray
    yd_ddot: np.ndarray
    u: np.ndarray
    period_ns: int
    controller: str | None = None  # from the heli/run status
    mode: str | None = None
    skipped_states: int = 0  # states without a recorded command: not stepped
    no_reference_states: int = 0  # answered states with no reference at or before their stamp: not stepped
    approx_refs: int = 0  # states without a reference of the same stamp: newest earlier one used
    status: dict[str, str] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.stamp_ns.size)


def _first_by_stamp(stamps: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique stamps and, for each, the first row recorded with it (a lockstep resend
    repeats a stamp with the same values)."""
    s = np.asarray(stamps, dtype=np.int64)
    v = np.asarray(rows, dtype=float)
    s_u, first = np.unique(s, return_index=True)  # np.unique's index is the first occurrence
    return s_u, v[first]


def _period_ns(stamps: np.ndarray, status: dict[str, str], path: Path) -> int:
    """The control period: the most frequent spacing of the state stamps, else the ``rate_hz``
    of the ``heli/run`` status (a bag with a single state)."""
    if stamps.size >= 2:
        d = np.diff(stamps)
        values, counts = np.unique(d[d > 0], return_counts=True)
        if values.size:
            return int(values[np.argmax(counts)])
    why = f"bag {path}: cannot tell the control rate: fewer than 2 state samples"
    rate = status.get("rate_hz")
    if rate is None:
        raise BagError(f"{why} and no rate_hz in its heli/run status")
    try:
        value: Any = float(rate)
    except (TypeError, ValueError):
        value = rate  # not a number: as_float says so, with the value
    try:
        return control_period_ns(as_float("rate_hz", value, positive=True))
    except ConfigError as exc:
        raise BagError(f"{why}, and the rate_hz of its heli/run status is invalid: {exc}") from None


def load_recording(path: str | os.PathLike[str], *, limit: Any = None) -> Recording:
    """Read what a regression replay needs from a bag (see the module docstring); ``limit``:
    the reader's :class:`heli_bag.reader.ChunkLimit`."""
    path = Path(path)

    def check(topics: dict[str, str]) -> None:
        missing = [t for t in REQUIRED_TOPICS if t not in topics]
        if missing:
            raise BagError(f"bag {path}: missing topic {missing[0]}; a regression replay needs "
                           f"{', '.join(REQUIRED_TOPICS)}")

    bag = read_signals(path, REQUIRED_TOPICS + (T.DIAGNOSTICS,), check, limit=limit)
    status = bag.run_status_values()
    # Only messages with exactly the contract's fields are stepped.
    states, refs, cmds = bag.states.exact_only(), bag.references.exact_only(), bag.commands.exact_only()
    if status.get("mode") == "continuous":
        raise BagError(f"bag {path}: recorded in continuous mode (heli sim --mode continuous), whose commands are "
                       "not sampled-data steps; replay a bag of heli sim --mode sampled or heli run --lockstep")
    if states[0].size == 0:
        raise BagError(f"bag {path}: no joint-state samples on {T.JOINT_STATES}")
    s_stamps, s_rows = _first_by_stamp(*states)
    period = _period_ns(s_stamps, status, path)
    if refs[0].size == 0 or cmds[0].size == 0:
        raise BagError(f"bag {path}: no {'reference' if refs[0].size == 0 else 'command'} messages on "
                       f"{T.REFERENCE if refs[0].size == 0 else T.VOLTAGE_CMD}")
    r_stamps, r_rows = _first_by_stamp(*refs)
    c_stamps, c_rows = _first_by_stamp(*cmds)
    # The states the controller answered: a recorded command with the same stamp.
    ci = np.clip(np.searchsorted(c_stamps, s_stamps), 0, c_stamps.size - 1)
    answered = c_stamps[ci] == s_stamps
    # The reference of the same stamp, else the newest earlier one (none: the state is skipped).
    ri = np.searchsorted(r_stamps, s_stamps, side="right") - 1
    has_ref = ri >= 0
    exact = has_ref & (r_stamps[np.clip(ri, 0, None)] == s_stamps)
    keep = answered & has_ref
    if not np.any(keep):
        raise BagError(f"bag {path}: no joint-state sample has both a command and a reference recorded")
    ref = r_rows[ri[keep]]
    return Recording(
        path=path, stamp_ns=s_stamps[keep], y=s_rows[keep], yd=ref[:, 0:2], yd_dot=ref[:, 2:4],
        yd_ddot=ref[:, 4:6], u=c_rows[ci[keep]], period_ns=period, controller=status.get("controller"),
        mode=status.get("mode"), skipped_states=int(np.count_nonzero(~answered)),
        no_reference_states=int(np.count_nonzero(answered & ~has_ref)),
        approx_refs=int(np.count_nonzero(keep & ~exact)), status=status)


# ----------------------------------------------------------------------------- stepping
# ----------------------------------------------------------------------------- the report
@dataclass(frozen=True)
class ChannelDiff:
    """|u_new - u_recorded| of one channel over the compared samples, V."""

    channel: str  # Vp | Vy
    max_abs_v: float
    rms_v: float
    max_at_s: float | None  # t of the largest difference (None when it is 0)


@dataclass(frozen=True)
class RegressionReport:
    """What :func:`replay_through` found; ``passed`` when no difference exceeds the tolerance."""

    bag: Path
    controller: str  # replayed through
    recorded_controller: str | None
    mode: str | None
    period_ns: int
    samples: int
    channels: tuple[ChannelDiff, ...]
    tolerance_v: float
    #: (sample index, t in s, channel, |du| in V) of the first sample above the tolerance.
    first_exceed: tuple[int, float, str, float] | None
    skipped_states: int = 0
    no_reference_states: int = 0
    approx_refs: int = 0
    non_finite: int = 0

    @property
    def passed(self) -> bool:
        return self.first_exceed is None

    @property
    def rate_hz(self) -> float:
        return 1e9 / self.period_ns

    @property
    def max_abs_v(self) -> float:
        return max(c.max_abs_v for c in self.channels)


def replay_through(bag: str | os.PathLike[str], cfg: Config, controller_name: str,
                   tolerance: float = DEFAULT_TOLERANCE_V, *, limit: Any = None) -> RegressionReport:
    """Replay ``bag``'s states and references through ``controller_name`` built from ``cfg``.

    ``cfg`` is a loaded config (:func:`heli_2dof.sim.config.load_config`, ``--set`` applied); it
    is validated as ``heli sim`` validates it; ``limit`` is the bag reader's
    :class:`heli_bag.reader.ChunkLimit`.  Raises :class:`ConfigError` for an unknown
    controller, a bad config or a bad tolerance, :class:`BagError` for an unusable bag.
    """
    if controller_name not in CONTROLLERS:
        raise ConfigError(f"--through: expected one of {', '.join(CONTROLLERS)}, got {controller_name!r}")
    tol = as_float("--tolerance", tolerance, nonnegative=True)
    build_scenario(cfg, controller_name, mode="sampled")  # the whole config, as heli sim checks it
    rec = load_recording(bag, limit=limit)
    h = period_s(rec.period_ns)  # the node's h
    ctrl = build_controller(cfg, controller_name, h)
    c = ctrl.initial_state()
    u_new = np.empty_like(rec.u)
    non_finite = 0
    for k in range(rec.n):
        t = int(rec.stamp_ns[k]) * 1e-9
        ref = RefSample(rec.yd[k], rec.yd_dot[k], rec.yd_ddot[k])
        u_new[k], c, ok = guarded_step(ctrl, t, rec.y[k], ref, c, h)
        non_finite += not ok
    diff = np.abs(u_new - rec.u)
    t_s = rec.stamp_ns * 1e-9
    channels = []
    for j, name in enumerate(CHANNELS):
        d = diff[:, j]
        i = int(np.argmax(d))
        channels.append(ChannelDiff(name, float(d[i]), float(np.sqrt(np.mean(d * d))),
                                    float(t_s[i]) if d[i] > 0 else None))
    over = diff > tol
    first = None
    if np.any(over):
        k = int(np.argmax(np.any(over, axis=1)))
        j = int(np.argmax(over[k]))
        first = (k, float(t_s[k]), CHANNELS[j], float(diff[k, j]))
    return RegressionReport(
        bag=rec.path, controller=controller_name, recorded_controller=rec.controller, mode=rec.mode,
        period_ns=rec.period_ns, samples=rec.n, channels=tuple(channels), tolerance_v=tol, first_exceed=first,
        skipped_states=rec.skipped_states, no_reference_states=rec.no_reference_states, approx_refs=rec.approx_refs,
        non_finite=non_finite)


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    return "0" if x == 0 else f"{x:.3g}"


def format_report(r: RegressionReport) -> str:
    """The per-channel table and the verdict, as ``heli replay --through`` prints it."""
    recorded = r.recorded_controller or "unknown"
    lines = [f"regression replay of {r.bag} through {r.controller} (recorded: {recorded}, mode "
             f"{r.mode or 'unknown'}, {r.rate_hz:g} Hz): {r.samples} samples"]
    if r.recorded_controller is not None and r.recorded_controller != r.controller:
        lines.append(f"note: the bag was recorded with {r.recorded_controller}, replayed through {r.controller}")
    notes = ((r.skipped_states, "states without a recorded command (skipped)"),
             (r.no_reference_states, "states without any reference at or before their stamp (skipped)"),
             (r.approx_refs, "states without a reference of their stamp (newest earlier used)"),
             (r.non_finite, "non-finite steps (0 V, as the node)"))
    lines += [f"note: {n} {what}" for n, what in notes if n]
    header = ("channel", "max |du| [V]", "RMS |du| [V]", "max at t [s]")
    rows = [(c.channel, _num(c.max_abs_v), _num(c.rms_v), "-" if c.max_at_s is None else f"{c.max_at_s:.6g}")
            for c in r.channels]
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    lines.append("  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(header, widths))))
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
              for row in rows]
    if r.passed:
        lines.append(f"PASS: every difference is within the tolerance {r.tolerance_v:g} V")
    else:
        k, t, ch, d = r.first_exceed  # type: ignore[misc]
        worst = [c.channel for c in r.channels if c.max_abs_v > r.tolerance_v]
        lines.append(f"FAIL: {', '.join(worst)} exceed{'s' if len(worst) == 1 else ''} the tolerance "
                     f"{r.tolerance_v:g} V; first {ch} at t={t:.6g} s (sample {k}): |du| = {d:.3g} V")
    return "\n".join(lines) + "\n"

