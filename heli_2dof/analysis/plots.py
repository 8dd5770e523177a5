"""PNG figures of recorded runs, laid out like the paper's section 4.

* :func:`plot_run` -- one run: ``<bag>_tracking.png`` with the five panels of Fig. 2 (LQR)
  or Fig. 3 (adaptive): (a) theta vs theta_d, (b) psi vs psi_d, (c) theta error,
  (d) psi error, (e) input voltages; adaptive runs also get ``<bag>_adaptive.png``, the
  two panels of Fig. 4: (a) theta_hat, (b) eta_hat (pitch, yaw).
* :func:`plot_overlay` -- several runs on shared axes: ``overlay_errors.png``,
  ``overlay_voltages.png`` and, when any run has adaptive estimates, ``overlay_adaptive.png``,
  drawn by the three comparison figures below (which ``heli analyze --report`` also uses):

  - :func:`plot_errors_compare` -- tracking error e = y - yd per axis in deg: linear panels,
    and below them the peak |e| on a log scale, since errors of one comparison span
    0.001 deg (adaptive, continuous time) to tens of degrees (LQR, omega = -I);
  - :func:`plot_voltages_compare` -- commanded voltage per axis (and the voltage applied
    after the faults, dashed, where it differs): the start-up at full range, then the whole
    run with the y-range fitted to t >= TRANSIENT_S;
  - :func:`plot_adaptive_compare` -- theta_hat, eta_hat (pitch, yaw), kappa and N(kappa)
    (Fig. 4 and eq. 17) of the runs that have them.

The fault onset is marked by a vertical line and the fault window shaded; each runtime
parameter change of a run (:attr:`Run.parameter_changes`) by a dotted line, labelled in
:func:`plot_run`'s voltage panel with the parameter and its new value.  A run that stopped
early (any status but ``completed``) is drawn up to its last sample, which carries an X, and
its legend entry says why and when it stopped.  Where a linear panel's y-range is fitted to
part of the data, the panel says so and names what it clips.  Each run keeps its colour in
every comparison figure.  Figures use the object-oriented matplotlib API with the Agg canvas
(no pyplot, no global state), so they work headless whatever MPLBACKEND says.  Long runs are
min/max-decimated for drawing only (the envelope, and so every peak, is kept); metrics always
use all samples.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from heli_2dof.analysis.metrics import (TRANSIENT_S, Run, has_supervisor, status_text, stop_time_s,
                                        supervisor_timeline)

DPI = 120
#: Above this many samples a series is min/max-decimated for drawing.
MAX_POINTS = 4000
#: Number of time buckets of the log-scale |e| envelope (20 ms each for a 20 s run).
ENVELOPE_BUCKETS = 1000
#: Names of the adaptive estimates on ``/heli/controller_state`` (Fig. 4).
ADAPTIVE_KEYS = ("theta_hat", "eta_hat_pitch", "eta_hat_yaw")

#: The start-up panels of the voltage figure are linear below these (symlog axes).  The
#: Nussbaum search of the adaptive law (eq. 17) reaches kV: within ~10 ms with the paper's
#: continuous-time gains (paper.yaml), over ~150 ms with the sampled-data design
#: (realtime.yaml); the 0-1 s start-up panel holds either.
_STARTUP_LINEAR_S = 0.01
_STARTUP_LINEAR_V = 10.0
_FAULT_COLOR = "tab:red"
_CHANGE_COLOR = "tab:purple"  # runtime parameter changes
_LABEL_DEG = "deg"
_STOP_MARKER = {"marker": "X", "ms": 8, "mec": "k", "mew": 0.6, "ls": "none", "zorder": 5}
_NOTE = {"fontsize": "x-small", "color": "0.3", "va": "bottom", "ha": "left",
         "bbox": {"fc": "white", "alpha": 0.8, "lw": 0, "pad": 1.5}}


def _bucketed(y: np.ndarray, buckets: int) -> tuple[np.ndarray, int]:
    """``y`` NaN-padded and reshaped to (buckets, size) rows of consecutive samples."""
    size = int(np.ceil(y.size / buckets))
    pad = buckets * size - y.size
    return np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size), size


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Keep the min and the max of each of ~max_points/2 buckets, in time order.

    Returns (t, y) unchanged when there are at most ``max_points`` samples.  NaNs are kept
    out of the min/max unless a whole bucket is NaN.
    """
    n = t.size
    if n <= max_points:
        return t, y
    buckets = max(1, max_points // 2)
    yp, size = _bucketed(y, buckets)
    i_lo = np.argmin(np.where(np.isnan(yp), np.inf, yp), axis=1)
    i_hi = np.argmax(np.where(np.isnan(yp), -np.inf, yp), axis=1)
    base = np.arange(buckets) * size
    idx = np.sort(np.concatenate([base + i_lo, base + i_hi]))
    idx = np.unique(np.clip(idx, 0, n - 1))
    return t[idx], y[idx]


def envelope(t: np.ndarray, y: np.ndarray, buckets: int = ENVELOPE_BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """The peak |y| of each of ``buckets`` time buckets, at the time it occurs.

    This is the magnitude a log-scale plot should show: drawing |y| itself on a log axis
    plunges at every zero crossing and fills the panel with spikes.  Returns |y| itself
    when there are at most ``buckets`` samples; all-NaN buckets and zeros (which a log axis
    cannot show) are dropped.
    """
    a = np.abs(y)
    if t.size > buckets:
        ap, size = _bucketed(a, buckets)
        filled = np.where(np.isnan(ap), -np.inf, ap)
        i_hi = np.argmax(filled, axis=1)
        idx = np.arange(buckets) * size + i_hi
        keep = np.isfinite(filled[np.arange(buckets), i_hi]) & (idx < t.size)
        t, a = t[idx[keep]], a[idx[keep]]
    keep = np.isfinite(a) & (a > 0)
    return t[keep], a[keep]


def new_figure(rows: int, cols: int, height: float, width: float = 11.0) -> Figure:
    """A figure of the project's style (size in inches, DPI, constrained layout) on an Agg canvas."""
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _mark_fault(ax, window: tuple[float, float] | None, label: bool = True) -> None:
    if window is None:
        return
    onset, end = window
    ax.axvspan(onset, end, color=_FAULT_COLOR, alpha=0.08, lw=0,
               label="fault window" if label else None)
    ax.axvline(onset, color=_FAULT_COLOR, ls="--", lw=1.0,
               label=f"fault onset t={onset:.2f} s" if label else None)


def _mark_changes(ax, run: Run, label: bool = True) -> None:
    """A dotted vertical line at each runtime parameter change of ``run`` (accepted ones),
    labelled with the node's parameter and its new value."""
    for j, c in enumerate(c for c in run.parameter_changes if c.get("accepted", "true") == "true"):
        try:
            t = float(c.get("t_run_s", "n/a"))
        except ValueError:
            continue
        ax.axvline(t, color=_CHANGE_COLOR, ls=":", lw=1.2,
                   label=_tex_safe(f"t={t:.2f} s: {c.get('node')}.{c.get('parameter')} = {c.get('new')}")
                   if label else None)


def _line(ax, t: np.ndarray, y: np.ndarray, **kw) -> None:
    td, yd = decimate(t, y)
    ax.plot(td, yd, lw=1.0, **kw)


def save_figure(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as a PNG at the project's DPI; returns ``path``."""
    fig.savefig(path, dpi=DPI)
    return path


def _tex_safe(text: str) -> str:
    """``text`` with its ``$`` escaped, so matplotlib's mathtext shows it as it is."""
    return text.replace("$", r"\$")


def _applied_differs(u: np.ndarray, u_f: np.ndarray) -> bool:
    """True when the applied voltage (after faults) was recorded and is not the command."""
    return bool(np.any(np.isfinite(u_f))) and not np.allclose(u_f, u, equal_nan=True)


def has_adaptive_state(run: Run) -> bool:
    """True for an adaptive run that recorded any of its estimates (:data:`ADAPTIVE_KEYS`)."""
    return run.is_adaptive and any(k in run.controller_state for k in ADAPTIVE_KEYS)


def _title(run: Run) -> str:
    kind = {"adaptive": "proposed adaptive NN control (Fig. 3)",
            "conventional": "conventional RBF adaptive control (Fig. 3 layout)",
            "lqr": "LQR control (Fig. 2)", "lqr_i": "FF+LQR+I control (Fig. 2 layout)"}
    what = kind.get(run.controller or "", "adaptive control (Fig. 3 layout)" if run.is_adaptive
                    else "control (Fig. 2 layout)")
    extra = [f"{k}={v}" for k, v in (("mode", run.mode), ("omega", run.omega)) if v]
    if run.status and run.status != "completed":
        extra.append(f"status={run.status}")
    return _tex_safe(f"{run.name}: {what}" + (f"  [{', '.join(extra)}]" if extra else ""))


def plot_run(run: Run, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the paper-style figures of one run into ``out_dir``; returns the files."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = run.t
    window = run.fault_window_s
    y_deg = np.rad2deg(run.y)
    yd_deg = np.rad2deg(run.yd)
    e_deg = np.rad2deg(run.error)
    sym = (r"\theta", r"\psi")
    name = ("pitch", "yaw")

    fig = new_figure(3, 2, 9.0)
    gs = fig.add_gridspec(3, 2)
    for i in range(2):
        ax = fig.add_subplot(gs[0, i])
        _line(ax, t, y_deg[:, i], color="tab:blue", label=f"${sym[i]}$")
        _line(ax, t, yd_deg[:, i], color="k", ls="--", label=f"${sym[i]}_d$")
        _mark_fault(ax, window, label=False)  # labelled once, in panel (e)
        _mark_changes(ax, run, label=False)
        ax.set(title=f"({'ab'[i]}) {name[i]} ${sym[i]}$ vs ${sym[i]}_d$", xlabel="t [s]",
               ylabel=f"${sym[i]}$ [{_LABEL_DEG}]")
        ax.legend(loc="best", fontsize="small", framealpha=0.8)
        ax = fig.add_subplot(gs[1, i])
        _line(ax, t, e_deg[:, i], color="tab:blue", label=f"$e_{sym[i]}$")
        ax.axhline(0.0, color="0.6", lw=0.5)
        _mark_fault(ax, window, label=False)
        _mark_changes(ax, run, label=False)
        ax.set(title=f"({'cd'[i]}) {name[i]} tracking error ${sym[i]} - {sym[i]}_d$",
               xlabel="t [s]", ylabel=f"$e_{sym[i]}$ [{_LABEL_DEG}]")
    ax = fig.add_subplot(gs[2, :])
    for i, (ch, color) in enumerate((("V_p", "tab:blue"), ("V_y", "tab:orange"))):
        _line(ax, t, run.u[:, i], color=color, label=f"${ch}$ command")
        if _applied_differs(run.u[:, i], run.u_f[:, i]):
            _line(ax, t, run.u_f[:, i], color=color, ls=":", label=f"${ch}$ applied (after faults)")
    _mark_fault(ax, window)
    _mark_changes(ax, run)
    ax.set(title="(e) input voltages", xlabel="t [s]", ylabel="voltage [V]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle(_title(run))
    files = [save_figure(fig, out / f"{run.name}_tracking.png")]

    cs = run.controller_state
    if has_adaptive_state(run):
        fig = new_figure(2, 1, 6.0, 9.0)
        ax_th, ax_eta = fig.subplots(2, 1, sharex=True)
        theta_label = r"$\|\hat W\|^2$" if run.controller == "conventional" else r"$\hat\vartheta$"
        if "theta_hat" in cs:
            _line(ax_th, t, cs["theta_hat"], color="tab:green", label=theta_label)
            ax_th.legend(loc="best", fontsize="small")
        _mark_fault(ax_th, window)
        _mark_changes(ax_th, run, label=False)
        ax_th.set(title=rf"(a) NN adaptive parameter {theta_label}", ylabel=f"{theta_label} [-]")
        for key, color, lab in (("eta_hat_pitch", "tab:blue", r"$\hat\eta_1$ (pitch)"),
                                ("eta_hat_yaw", "tab:orange", r"$\hat\eta_2$ (yaw)")):
            if key in cs:
                _line(ax_eta, t, cs[key], color=color, label=lab)
        _mark_fault(ax_eta, window, label=False)
        ax_eta.set(title=r"(b) fault-compensation estimate $\hat\eta$", xlabel="t [s]",
                   ylabel=r"$\hat\eta$ [rad/s$^2$]")
        ax_eta.legend(loc="best", fontsize="small")
        fig.suptitle(_tex_safe(f"{run.name}: adaptive parameters (Fig. 4)"))
        files.append(save_figure(fig, out / f"{run.name}_adaptive.png"))
    supervised = plot_supervisor_compare([run], out / f"{run.name}_supervisor.png")
    return files + ([supervised] if supervised is not None else [])


# ----------------------------------------------------------------------------- comparisons
def _labels(runs: Sequence[Run]) -> list[str]:
    """Run names for legends, qualified by the parent directory where names clash."""
    names = [r.name for r in runs]
    return [f"{r.path.resolve().parent.name}/{r.name}" if names.count(r.name) > 1 else r.name for r in runs]


def stopped_at_s(run: Run) -> float | None:
    """When a run that did not complete stopped (see :func:`heli_2dof.analysis.metrics.stop_time_s`),
    or None for a completed run or one without a recorded status."""
    return None if run.status in (None, "completed") else stop_time_s(run)


def _mark_faults(ax, runs: Sequence[Run], label: bool) -> None:
    """Shade each distinct fault onset once, up to the latest end among the runs sharing it."""
    windows: dict[float, float] = {}
    for r in runs:
        w = r.fault_window_s
        if w is not None:
            key = round(w[0], 6)
            windows[key] = max(windows.get(key, w[1]), w[1])
    for j, (onset, end) in enumerate(sorted(windows.items())):
        _mark_fault(ax, (onset, end), label=label and j == 0)


class _Series:
    """One run of a comparison figure: its colour, its legend label and how it is drawn."""

    def __init__(self, run: Run, label: str, color: str) -> None:
        self.run, self.color = run, color
        self.stopped = stopped_at_s(run)
        status = status_text({"status": run.status, "stopped_at_s": self.stopped})
        self.label = _tex_safe(label if self.stopped is None else f"{label} ({status})")

    def draw(self, ax, t: np.ndarray, y: np.ndarray, *, ls: str = "-", raw: bool = False,
             mark: bool = True) -> None:
        """Draw y(t) (decimated unless ``raw``); a stopped run gets an X on its last finite
        sample, unless ``mark`` is False (``t`` does not reach the run's end)."""
        td, yd = (t, y) if raw else decimate(t, y)
        ax.plot(td, yd, lw=1.0, ls=ls, color=self.color)
        if mark and self.stopped is not None:
            finite = np.flatnonzero(np.isfinite(yd))
            if finite.size:
                ax.plot(td[finite[-1]], yd[finite[-1]], color=self.color, **_STOP_MARKER)


def _series(runs: Sequence[Run]) -> list[_Series]:
    """One :class:`_Series` per run; colours follow the run's position, so that a run has the
    same colour in every comparison figure of the same list of runs."""
    return [_Series(r, lab, f"C{j % 10}") for j, (r, lab) in enumerate(zip(runs, _labels(runs)))]


def _fit_ylim(ax, fitted: Sequence[np.ndarray], everything: Sequence[np.ndarray], what: str, unit: str,
              margin: float = 0.08) -> bool:
    """Fit the y-range to the finite values of ``fitted``; if that clips any of
    ``everything``, say so in the panel (``what`` names the fitted data, ``unit`` their
    unit).  Returns whether the range was set (False: nothing to fit to, autoscale kept)."""
    vals = np.concatenate([v[np.isfinite(v)] for v in fitted]) if fitted else np.empty(0)
    if vals.size == 0:
        return False
    lo, hi = float(vals.min()), float(vals.max())
    pad = margin * (hi - lo) if hi > lo else max(abs(hi), 1e-9)
    lo, hi = lo - pad, hi + pad
    ax.set_ylim(lo, hi)
    outside = [float(np.nanmax(np.abs(v))) for v in everything
               if np.any(np.isfinite(v)) and (np.nanmin(v) < lo or np.nanmax(v) > hi)]
    if outside:
        ax.text(0.01, 0.02, f"y-range fitted to {what}; clipped: peaks up to {max(outside):.4g} {unit}",
                transform=ax.transAxes, **_NOTE)
    return True


def _legend_handles(series: Sequence[_Series], extra: Sequence[Line2D] = ()) -> list[Line2D]:
    """The legend of a comparison figure: runs, line styles, the fault window, the stop marker."""
    handles = [Line2D([], [], color=s.color, lw=1.5, label=s.label) for s in series]
    handles += list(extra)
    if any(s.run.fault_window_s is not None for s in series):
        handles += [Line2D([], [], color=_FAULT_COLOR, ls="--", lw=1.0, label="fault onset / window (shaded)")]
    if any(s.stopped is not None for s in series):
        handles += [Line2D([], [], color="0.5", label="run stopped (last sample)", **_STOP_MARKER)]
    return handles


def _figure_legend(fig: Figure, handles: Sequence[Line2D]) -> None:
    fig.legend(handles=handles, loc="outside lower center", ncols=min(3, len(handles)), fontsize="small")


def plot_errors_compare(runs: Sequence[Run], path: str | os.PathLike[str]) -> Path:
    """Tracking errors of several runs, one column per axis; writes and returns ``path``.

    Top row: e = y - yd in deg (paper eq. 10, Z1), linear.  When some runs stopped early,
    its y-range is fitted to the runs that did not (the diverging ones are then clipped,
    and the panel says so).  Bottom row: the peak |e| of each time bucket (:func:`envelope`)
    on a log scale, so that 0.001 deg and 10 deg can be read off the same panel.
    """
    series = _series(runs)
    fig = new_figure(2, 2, 8.0, 12.0)
    axes = fig.subplots(2, 2, sharex=True)
    running = [s for s in series if s.stopped is None]
    for i, (sym, axis) in enumerate(zip((r"\theta", r"\psi"), ("pitch", "yaw"))):
        ax_lin, ax_log = axes[0, i], axes[1, i]
        e_deg = [np.rad2deg(s.run.error[:, i]) for s in series]
        for s, e in zip(series, e_deg):
            s.draw(ax_lin, s.run.t, e)
            s.draw(ax_log, *envelope(s.run.t, e), raw=True)
        ax_lin.axhline(0.0, color="0.6", lw=0.5)
        if running and len(running) < len(series):
            _fit_ylim(ax_lin, [e for s, e in zip(series, e_deg) if s.stopped is None], e_deg,
                      "the runs that did not stop", _LABEL_DEG)
        ax_log.set_yscale("log")
        ax_log.grid(True, which="major", color="0.85", lw=0.5)
        for ax in (ax_lin, ax_log):
            _mark_faults(ax, runs, label=False)
        ax_lin.set(title=f"({'ab'[i]}) {axis} tracking error $e_{sym} = {sym} - {sym}_d$",
                   ylabel=f"$e_{sym}$ [{_LABEL_DEG}]")
        ax_log.set(title=f"({'cd'[i]}) {axis}: peak $|e_{sym}|$ per {_bucket_ms(runs)} (log scale)",
                   ylabel=f"$|e_{sym}|$ [{_LABEL_DEG}]", xlabel="t [s]")
    _figure_legend(fig, _legend_handles(series))
    fig.suptitle("Tracking errors")
    return save_figure(fig, Path(path))


def _bucket_ms(runs: Sequence[Run]) -> str:
    """The time span of one :func:`envelope` bucket, in words, for a panel title."""
    longest = max(runs, key=lambda r: r.n)
    if longest.n <= ENVELOPE_BUCKETS or longest.duration_s <= 0:
        return "sample"
    return f"{1e3 * longest.duration_s * np.ceil(longest.n / ENVELOPE_BUCKETS) / longest.n:.3g} ms"


def plot_voltages_compare(runs: Sequence[Run], path: str | os.PathLike[str],
                          transient_s: float = TRANSIENT_S) -> Path:
    """Commanded voltages of several runs, one row per channel; writes and returns ``path``.

    Left: the start-up, [0, transient_s], at full range (the Nussbaum search of the adaptive
    law shows there, eq. 17).  Right: the whole run, with the y-range fitted to
    t >= transient_s.  The voltage applied after the faults (u_f = u + f_u) is dashed where
    it was recorded and differs from the command.
    """
    series = _series(runs)
    fig = new_figure(2, 2, 7.5, 12.0)
    gs = fig.add_gridspec(2, 2, width_ratios=(1, 3))
    any_applied = False
    longest_s = max(r.duration_s for r in runs)
    start_end_s = min(transient_s, longest_s) if longest_s > 0 else transient_s
    for i, ch in enumerate(("V_p", "V_y")):
        ax_start = fig.add_subplot(gs[i, 0])
        ax_all = fig.add_subplot(gs[i, 1])
        late, everything = [], []
        for s in series:
            t, u, u_f = s.run.t, s.run.u[:, i], s.run.u_f[:, i]
            traces = [(u, "-")]
            if _applied_differs(u, u_f):
                traces.append((u_f, "--"))
                any_applied = True
            early = t <= transient_s
            for v, ls in traces:
                s.draw(ax_start, t[early], v[early], ls=ls, mark=bool(early.all()))
                s.draw(ax_all, t, v, ls=ls)
                late.append(v[t >= transient_s])
                everything.append(v)
        _fit_ylim(ax_all, late, everything, f"t >= {transient_s:g} s", "V")
        for ax in (ax_start, ax_all):
            _mark_faults(ax, runs, label=False)
            ax.axhline(0.0, color="0.6", lw=0.5)
        axis = ("pitch", "yaw")[i]
        ax_start.set_xscale("symlog", linthresh=_STARTUP_LINEAR_S, linscale=0.5)
        ax_start.set_yscale("symlog", linthresh=_STARTUP_LINEAR_V, linscale=0.5)
        ax_start.grid(True, which="major", color="0.85", lw=0.5)
        ax_start.set(title=f"({'ac'[i]}) ${ch}$ {axis}: start-up", ylabel="voltage [V]",
                     xlim=(0.0, start_end_s))
        ax_all.set(title=f"({'bd'[i]}) ${ch}$ {axis}: whole run")
        if i == 1:
            ax_start.set_xlabel(f"t [s] (linear below {1e3 * _STARTUP_LINEAR_S:g} ms)")
            ax_all.set_xlabel("t [s]")
    styles = [Line2D([], [], color="0.3", ls="-", label="commanded $u$")]
    if any_applied:
        styles.append(Line2D([], [], color="0.3", ls="--", label="applied after faults $u_f$"))
    _figure_legend(fig, _legend_handles(series, styles))
    fig.suptitle("Input voltages")
    return save_figure(fig, Path(path))


#: Panels of the adaptive-parameter figure: (recorded name, ylabel, title).  The Nussbaum
#: panels also draw the per-axis arguments ``<name>_pitch`` (solid) and ``<name>_yaw``
#: (dashed) of a controller with one Nussbaum gain per axis.
_ADAPTIVE_PANELS = (
    ("theta_hat", r"$\hat\vartheta$ [-]", r"NN adaptive parameter $\hat\vartheta$ (eq. 19)"),
    ("kappa", r"$\kappa$ [-]", r"Nussbaum argument $\kappa$ (eq. 21)"),
    ("eta_hat_pitch", r"$\hat\eta_1$ [rad/s$^2$]", r"fault estimate $\hat\eta_1$ pitch (eq. 20)"),
    ("n_kappa", r"$N(\kappa)$ [-]", r"Nussbaum gain $N(\kappa)$ (eq. 17)"),
    ("eta_hat_yaw", r"$\hat\eta_2$ [rad/s$^2$]", r"fault estimate $\hat\eta_2$ yaw (eq. 20)"),
)
_PER_AXIS = ("n_kappa", "kappa")


def plot_adaptive_compare(runs: Sequence[Run], path: str | os.PathLike[str]) -> Path | None:
    """Adaptive parameters of the runs that have them (:func:`has_adaptive_state`): theta_hat,
    kappa, eta_hat (pitch, yaw) and N(kappa).  Writes and returns ``path``, or returns None
    (and writes nothing) when no run has them.  For the conventional law the recorded
    ``theta_hat`` is ||W_hat||^2; per-axis Nussbaum arguments are drawn pitch solid, yaw
    dashed."""
    series = [s for s in _series(runs) if has_adaptive_state(s.run)]
    if not series:
        return None
    fig = new_figure(3, 2, 9.0, 12.0)
    axes = fig.subplots(3, 2, sharex=True).ravel()
    conventional = any(s.run.controller == "conventional" for s in series)
    per_axis = False
    for ax, (key, ylabel, title) in zip(axes, _ADAPTIVE_PANELS):
        for s in series:
            cs = s.run.controller_state
            if key in cs:
                s.draw(ax, s.run.t, cs[key])
            elif key in _PER_AXIS:
                for axis, ls in (("pitch", "-"), ("yaw", "--")):
                    if f"{key}_{axis}" in cs:
                        s.draw(ax, s.run.t, cs[f"{key}_{axis}"], ls=ls)
                        per_axis = True
        _mark_faults(ax, [s.run for s in series], label=False)
        if key == "theta_hat" and conventional:
            title += r"; conventional law: $\|\hat W\|^2$"
        ax.set(title=title, ylabel=ylabel)
    axes[3].set_xlabel("t [s]")
    axes[3].xaxis.set_tick_params(labelbottom=True)  # the panel below it holds the legend
    axes[4].set_xlabel("t [s]")
    axes[5].set_axis_off()
    styles = ([Line2D([], [], color="0.3", ls="-", label=r"per-axis $\kappa$, $N$: pitch"),
               Line2D([], [], color="0.3", ls="--", label=r"per-axis $\kappa$, $N$: yaw")] if per_axis else [])
    axes[5].legend(handles=_legend_handles(series, styles), loc="center", fontsize="small")
    fig.suptitle("Adaptive parameters (Fig. 4)")
    return save_figure(fig, Path(path))


#: The y-range of the effectiveness panel of :func:`plot_supervisor_compare`: the three
#: hypotheses (1, 0, -1) with a margin; the fits' transients beyond it are clipped.
S_RANGE = (-2.0, 2.0)


def plot_supervisor_compare(runs: Sequence[Run], path: str | os.PathLike[str]) -> Path | None:
    """The supervisor's timeline of the runs that recorded it (:func:`has_supervisor`): (a) its
    mode, (b) its estimates of each actuator's effectiveness s_j (1 healthy, 0 lost, -1
    reversed; pitch solid, yaw dashed; on :data:`S_RANGE`), with a dotted line at each event of
    :func:`supervisor_timeline`.  Writes and returns ``path``, or returns None (and writes
    nothing) when no run has the supervisor."""
    from heli_controller.supervisor import MODE_NAMES

    series = [s for s in _series(runs) if has_supervisor(s.run)]
    if not series:
        return None
    fig = new_figure(2, 1, 6.5, 11.0)
    ax_mode, ax_s = fig.subplots(2, 1, sharex=True)
    for s in series:
        cs = s.run.controller_state
        ax_mode.step(s.run.t, cs["sup_mode"], where="post", lw=1.2, color=s.color)
        for axis, ls in (("pitch", "-"), ("yaw", "--")):
            s.draw(ax_s, s.run.t, cs[f"sup_s_{axis}"], ls=ls)
        for event in supervisor_timeline(s.run):
            for ax in (ax_mode, ax_s):
                ax.axvline(event["t_s"], color=s.color, ls=":", lw=1.0)
    for ax in (ax_mode, ax_s):
        _mark_faults(ax, [s.run for s in series], label=False)
    ax_mode.set_yticks(range(len(MODE_NAMES)), MODE_NAMES)
    ax_mode.set_ylim(-0.5, len(MODE_NAMES) - 0.5)
    ax_mode.set(title="(a) supervisor mode (dotted: its events)")
    ax_s.axhline(0.0, color="0.6", lw=0.5)
    ax_s.set_ylim(*S_RANGE)
    ax_s.set(title=r"(b) effectiveness estimates $s_j$: 1 healthy, 0 lost, $-1$ reversed", xlabel="t [s]",
             ylabel=r"$s_j$ [-]")
    styles = [Line2D([], [], color="0.3", ls="-", label="pitch actuator"),
              Line2D([], [], color="0.3", ls="--", label="yaw actuator")]
    _figure_legend(fig, _legend_handles(series, styles))
    fig.suptitle("Fault-tolerance supervisor")
    return save_figure(fig, Path(path))


def plot_overlay(runs: Sequence[Run], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Overlay several runs (tracking errors, voltages, adaptive parameters) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_errors_compare(runs, out / "overlay_errors.png"),
             plot_voltages_compare(runs, out / "overlay_voltages.png")]
    adaptive = plot_adaptive_compare(runs, out / "overlay_adaptive.png")
    return files + ([adaptive] if adaptive is not None else [])
