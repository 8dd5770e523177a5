"""PNG figures of recorded runs, laid out like the paper's section 4.

* :func:`plot_run` -- one run: ``<bag>_tracking.png`` with the five panels of Fig. 2 (LQR)
  or Fig. 3 (adaptive): (a) theta vs theta_d, (b) psi vs psi_d, (c) theta error,
  (d) psi error, (e) input voltages; adaptive runs also get ``<bag>_adaptive.png``, the
  two panels of Fig. 4: (a) theta_hat, (b) eta_hat (pitch, yaw).
* :func:`plot_overlay` -- several runs on shared axes: ``overlay_errors.png``,
  ``overlay_voltages.png`` and, when any run has adaptive estimates, ``overlay_adaptive.png``.

The fault onset is marked by a vertical line and the fault window shaded.  Figures use
the object-oriented matplotlib API with the Agg canvas (no pyplot, no global state), so
they work headless whatever MPLBACKEND says.  Long runs are min/max-decimated for drawing
only (the envelope, and so every peak, is kept); metrics always use all samples.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from heli_2dof.analysis import Run

DPI = 120
#: Above this many samples a series is min/max-decimated for drawing.
MAX_POINTS = 4000

_FAULT_COLOR = "tab:red"
_LABEL_DEG = "deg"


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Keep the min and the max of each of ~max_points/2 buckets, in time order.

    Returns (t, y) unchanged when there are at most ``max_points`` samples.  NaNs are kept
    out of the min/max unless a whole bucket is NaN.
    """
    n = t.size
    if n <= max_points:
        return t, y
    buckets = max(1, max_points // 2)
    size = int(np.ceil(n / buckets))
    pad = buckets * size - n
    yp = np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size)
    filled_lo = np.where(np.isnan(yp), np.inf, yp)
    filled_hi = np.where(np.isnan(yp), -np.inf, yp)
    i_lo = np.argmin(filled_lo, axis=1)
    i_hi = np.argmax(filled_hi, axis=1)
    base = np.arange(buckets) * size
    idx = np.sort(np.concatenate([base + i_lo, base + i_hi]))
    idx = np.unique(np.clip(idx, 0, n - 1))
    return t[idx], y[idx]


def _figure(rows: int, cols: int, height: float, width: float = 11.0) -> Figure:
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


def _line(ax, t: np.ndarray, y: np.ndarray, **kw) -> None:
    td, yd = decimate(t, y)
    ax.plot(td, yd, lw=1.0, **kw)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _title(run: Run) -> str:
    kind = {"adaptive": "proposed adaptive NN control (Fig. 3)",
            "conventional": "conventional RBF adaptive control (Fig. 3 layout)",
            "lqr": "LQR control (Fig. 2)", "lqr_i": "FF+LQR+I control (Fig. 2 layout)"}
    what = kind.get(run.controller or "", "adaptive control (Fig. 3 layout)" if run.is_adaptive
                    else "control (Fig. 2 layout)")
    extra = [f"{k}={v}" for k, v in (("mode", run.mode), ("omega", run.omega)) if v]
    if run.status and run.status != "completed":
        extra.append(f"status={run.status}")
    return f"{run.name}: {what}" + (f"  [{', '.join(extra)}]" if extra else "")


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

    fig = _figure(3, 2, 9.0)
    gs = fig.add_gridspec(3, 2)
    for i in range(2):
        ax = fig.add_subplot(gs[0, i])
        _line(ax, t, y_deg[:, i], color="tab:blue", label=f"${sym[i]}$")
        _line(ax, t, yd_deg[:, i], color="k", ls="--", label=f"${sym[i]}_d$")
        _mark_fault(ax, window, label=False)  # labelled once, in panel (e)
        ax.set(title=f"({'ab'[i]}) {name[i]} ${sym[i]}$ vs ${sym[i]}_d$", xlabel="t [s]",
               ylabel=f"${sym[i]}$ [{_LABEL_DEG}]")
        ax.legend(loc="best", fontsize="small", framealpha=0.8)
        ax = fig.add_subplot(gs[1, i])
        _line(ax, t, e_deg[:, i], color="tab:blue", label=f"$e_{sym[i]}$")
        ax.axhline(0.0, color="0.6", lw=0.5)
        _mark_fault(ax, window, label=False)
        ax.set(title=f"({'cd'[i]}) {name[i]} tracking error ${sym[i]} - {sym[i]}_d$",
               xlabel="t [s]", ylabel=f"$e_{sym[i]}$ [{_LABEL_DEG}]")
    ax = fig.add_subplot(gs[2, :])
    for i, (ch, color) in enumerate((("V_p", "tab:blue"), ("V_y", "tab:orange"))):
        _line(ax, t, run.u[:, i], color=color, label=f"${ch}$ command")
        if np.any(np.isfinite(run.u_f[:, i])) and not np.allclose(run.u_f[:, i], run.u[:, i], equal_nan=True):
            _line(ax, t, run.u_f[:, i], color=color, ls=":", label=f"${ch}$ applied (after faults)")
    _mark_fault(ax, window)
    ax.set(title="(e) input voltages", xlabel="t [s]", ylabel="voltage [V]")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle(_title(run))
    files = [_save(fig, out / f"{run.name}_tracking.png")]

    cs = run.controller_state
    if run.is_adaptive and any(k in cs for k in ("theta_hat", "eta_hat_pitch", "eta_hat_yaw")):
        fig = _figure(2, 1, 6.0, 9.0)
        ax_th, ax_eta = fig.subplots(2, 1, sharex=True)
        theta_label = r"$\|\hat W\|^2$" if run.controller == "conventional" else r"$\hat\vartheta$"
        if "theta_hat" in cs:
            _line(ax_th, t, cs["theta_hat"], color="tab:green", label=theta_label)
            ax_th.legend(loc="best", fontsize="small")
        _mark_fault(ax_th, window)
        ax_th.set(title=rf"(a) NN adaptive parameter {theta_label}", ylabel=f"{theta_label} [-]")
        for key, color, lab in (("eta_hat_pitch", "tab:blue", r"$\hat\eta_1$ (pitch)"),
                                ("eta_hat_yaw", "tab:orange", r"$\hat\eta_2$ (yaw)")):
            if key in cs:
                _line(ax_eta, t, cs[key], color=color, label=lab)
        _mark_fault(ax_eta, window, label=False)
        ax_eta.set(title=r"(b) fault-compensation estimate $\hat\eta$", xlabel="t [s]",
                   ylabel=r"$\hat\eta$ [rad/s$^2$]")
        ax_eta.legend(loc="best", fontsize="small")
        fig.suptitle(f"{run.name}: adaptive parameters (Fig. 4)")
        files.append(_save(fig, out / f"{run.name}_adaptive.png"))
    return files


def _labels(runs: Sequence[Run]) -> list[str]:
    """Run names for legends, qualified by the parent directory where names clash."""
    names = [r.name for r in runs]
    return [f"{r.path.resolve().parent.name}/{r.name}" if names.count(r.name) > 1 else r.name for r in runs]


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


def plot_overlay(runs: Sequence[Run], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Overlay several runs (tracking errors, voltages, adaptive parameters) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = _labels(runs)
    files = []

    fig = _figure(2, 1, 7.0)
    axes = fig.subplots(2, 1, sharex=True)
    for i, (ax, sym, axis) in enumerate(zip(axes, (r"\theta", r"\psi"), ("pitch", "yaw"))):
        for r, lab in zip(runs, labels):
            _line(ax, r.t, np.rad2deg(r.error[:, i]), label=lab)
        ax.axhline(0.0, color="0.6", lw=0.5)
        _mark_faults(ax, runs, label=i == 0)
        ax.set(title=f"{axis} tracking error ${sym} - {sym}_d$", ylabel=f"$e_{sym}$ [{_LABEL_DEG}]")
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle("Tracking errors")
    files.append(_save(fig, out / "overlay_errors.png"))

    fig = _figure(2, 1, 7.0)
    axes = fig.subplots(2, 1, sharex=True)
    for i, (ax, ch) in enumerate(zip(axes, ("V_p (pitch)", "V_y (yaw)"))):
        for r, lab in zip(runs, labels):
            _line(ax, r.t, r.u[:, i], label=lab)
        _mark_faults(ax, runs, label=i == 0)
        ax.set(title=f"commanded voltage ${ch.split()[0]}$ {ch.split()[1]}", ylabel="voltage [V]")
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle("Input voltages")
    files.append(_save(fig, out / "overlay_voltages.png"))

    keys = (("theta_hat", r"$\hat\vartheta$ [-]"), ("eta_hat_pitch", r"$\hat\eta_1$ pitch [rad/s$^2$]"),
            ("eta_hat_yaw", r"$\hat\eta_2$ yaw [rad/s$^2$]"))
    adaptive = [(r, lab) for r, lab in zip(runs, labels) if any(k in r.controller_state for k, _ in keys)]
    if adaptive:
        fig = _figure(3, 1, 8.0)
        axes = fig.subplots(3, 1, sharex=True)
        for ax, (key, ylabel) in zip(axes, keys):
            for r, lab in adaptive:
                if key in r.controller_state:
                    _line(ax, r.t, r.controller_state[key], label=lab)
            _mark_faults(ax, [r for r, _ in adaptive], label=ax is axes[0])
            ax.set(ylabel=ylabel)
        axes[0].set_title("Adaptive parameters (Fig. 4)")
        axes[-1].set_xlabel("t [s]")
        axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
        files.append(_save(fig, out / "overlay_adaptive.png"))
    return files
