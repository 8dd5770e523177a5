"""The comparison report of several runs: ``heli analyze BAG... --report DIR``.

:func:`write_report` writes, into ``DIR``:

* ``report.md`` -- the runs (bag, controller, mode, sample rate, omega, fault, status), the
  metrics table of :func:`heli_2dof.analysis.metrics.format_table`, and the figures, which it links
  from ``figures/``;
* ``figures/errors.png``, ``figures/voltages.png``, when any run has adaptive estimates
  ``figures/adaptive.png``, and when any ran with the fault-tolerance supervisor
  ``figures/supervisor.png`` (its timeline, with its events listed in the report) -- the
  comparison figures of :mod:`heli_2dof.analysis.plots`;
* ``report.html`` -- the same report as one self-contained page: inline CSS, the tables as
  HTML tables and every figure embedded as a ``data:image/png;base64`` URI.  It links to
  nothing (no URL of any kind), so it opens offline and can be mailed as one file.

All text that comes from a bag (names, paths, controller, status message) is escaped: with
:func:`html.escape` in the page, with backslash escapes in the Markdown.  The report holds
no time stamp, so the same bags give the same report.  Both documents are written to a
temporary name and renamed, so an interrupted run never leaves half a report behind.

This module never imports rclpy (the bags are already loaded into
:class:`~heli_2dof.analysis.metrics.Run`) and imports matplotlib only through :mod:`heli_2dof.analysis.plots`.
"""

from __future__ import annotations

import base64
import html
import math
import os
import re
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from heli_2dof import __version__
from heli_2dof.analysis.metrics import (METRIC_COLUMNS, NUMERIC_COLUMNS, Run, event_text, format_table,
                                        has_supervisor, metric_rows, status_text, supervisor_timeline)
from heli_common.errors import HeliInputError
from heli_common.fileio import write_text_atomic
from heli_common.formats import markdown_table

REPORT_MD = "report.md"
REPORT_HTML = "report.html"
FIGURES_DIR = "figures"
#: Figure files of a report, by role; all under ``FIGURES_DIR``.
FIGURE_FILES = {"errors": "errors.png", "voltages": "voltages.png", "adaptive": "adaptive.png",
                "supervisor": "supervisor.png"}

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class ReportFigure:
    """One figure of the report: its file, a heading and a caption (plain text)."""

    key: str
    path: Path
    title: str
    caption: str


# ----------------------------------------------------------------------------- checks
def check_report_dir(out_dir: str | os.PathLike[str]) -> Path:
    """The report directory as a Path, or :class:`HeliInputError` if it cannot be one.

    The directory may exist (its report files are replaced) or not (it is created); it must
    not be an existing file, its ``figures`` entry must not be a file, and its ``report.md``
    and ``report.html`` entries must not be directories.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise HeliInputError(f"--report {str(out)!r}: is an existing file; expected a directory "
                             "(created if missing)")
    fig_dir = out / FIGURES_DIR
    if fig_dir.exists() and not fig_dir.is_dir():
        raise HeliInputError(f"--report {str(out)!r}: {str(fig_dir)!r} is a file; expected a directory "
                             "for the figures")
    for name in (REPORT_MD, REPORT_HTML):
        if (out / name).is_dir():
            raise HeliInputError(f"--report {str(out)!r}: {str(out / name)!r} is a directory; expected "
                                 "a file (or nothing) there")
    return out


# ----------------------------------------------------------------------------- content
def sample_rate_hz(run: Run) -> float | None:
    """The rate of the joint-state samples (1 / median stamp spacing), or None below 2 samples.

    That is the control rate of a sampled or node-graph run and the recording rate of a
    continuous-time one."""
    if run.stamp_ns.size < 2:
        return None
    step = float(np.median(np.diff(run.stamp_ns)))
    return 1e9 / step if step > 0 else None


def _fmt_s(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"


def run_rows(runs: Sequence[Run], table: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """The runs table of the report: (column names, one row of plain text per run)."""
    columns = ["#", "run", "controller", "mode", "sample rate [Hz]", "omega", "fault [s]",
               "duration [s]", "status", "bag"]
    rows = []
    for j, (run, m) in enumerate(zip(runs, table), start=1):
        rate = sample_rate_hz(run)
        window = run.fault_window_s
        fault = "-" if window is None else f"{', '.join(run.fault_names) or 'fault'} {window[0]:.2f}-{window[1]:.2f}"
        status = status_text(m)
        if m.get("status") not in (None, "completed") and m.get("message"):
            status += f" ({m['message']})"
        rows.append([str(j), str(m["run"]), run.controller or "-", run.mode or "-",
                     "-" if rate is None else f"{rate:.6g}", run.omega or "-", fault,
                     _fmt_s(run.duration_s), status, str(run.path)])
    return columns, rows


def _windows_note(table: Sequence[Mapping[str, Any]]) -> str:
    starts = sorted({float(m["windows"]["pre"][0]) for m in table})
    start = " / ".join(f"{s:g}" for s in starts)
    return (f"Errors e = y - yd in deg (eq. 10, Z1): RMSE, max |e| and IAE over pre = [{start} s, fault onset) "
            "and post = [fault onset, end] (without a fault, pre runs to the end and post is \"-\"). "
            "V rms / V peak: commanded voltage over the whole run. theta_hat, eta_hat, kappa: last values "
            "of the adaptive estimates (eqs. 19-21), \"-\" for controllers without them. A run that stopped "
            "early has no samples after its stop, so a window it never reached is \"-\".")


def render_figures(runs: Sequence[Run], fig_dir: Path) -> tuple[list[ReportFigure], list[Run]]:
    """Draw the comparison figures into ``fig_dir``.

    Returns the figures written and the runs left out of the adaptive-parameter figure
    (non-adaptive controllers, or no recorded estimates).  A stale ``adaptive.png`` from an
    earlier report of other runs is removed, so ``fig_dir`` matches the report.
    """
    from heli_2dof.analysis.plots import (has_adaptive_state, plot_adaptive_compare, plot_errors_compare,
                                          plot_supervisor_compare, plot_voltages_compare)

    fig_dir.mkdir(parents=True, exist_ok=True)
    figures = [
        ReportFigure("errors", plot_errors_compare(runs, fig_dir / FIGURE_FILES["errors"]),
                     "Tracking errors",
                     "Tracking error e = y - yd per axis, in deg, all runs overlaid. Top: linear; when some "
                     "runs stopped early the y-range is fitted to the others and the panel names what it "
                     "clips. Bottom: the peak |e| per time bucket on a log scale, so that errors of 0.001 deg "
                     "and of 10 deg read off the same panel. The fault window is shaded; an X marks the last "
                     "sample of a run that stopped early."),
        ReportFigure("voltages", plot_voltages_compare(runs, fig_dir / FIGURE_FILES["voltages"]),
                     "Input voltages",
                     "Commanded voltages Vp (pitch) and Vy (yaw), solid, and the voltages applied after the "
                     "faults u_f = u + f_u, dashed, where they were recorded and differ. Left: the start-up "
                     "at full range on symmetric-log axes (the Nussbaum search of eq. 17 can reach kV "
                     "while it finds the control direction). Right: the whole run, with the y-range fitted to the samples after "
                     "the start-up; the table gives the peaks."),
    ]
    skipped = [r for r in runs if not has_adaptive_state(r)]
    adaptive_path = fig_dir / FIGURE_FILES["adaptive"]
    adaptive = plot_adaptive_compare(runs, adaptive_path) if len(skipped) < len(runs) else None
    if adaptive is not None:
        figures.append(ReportFigure(
            "adaptive", adaptive, "Adaptive parameters",
            "Adaptive estimates of the adaptive runs (Fig. 4): theta_hat (eq. 19; ||W_hat||^2 for the "
            "conventional law), eta_hat per axis (eq. 20), the Nussbaum argument kappa (eq. 21) and the "
            "gain N(kappa) (eq. 17; kappa^2 cos(kappa) in the paper). With one Nussbaum gain per axis, "
            "pitch is solid and yaw dashed."))
    elif adaptive_path.is_file():
        adaptive_path.unlink()
    supervisor_path = fig_dir / FIGURE_FILES["supervisor"]
    supervised = plot_supervisor_compare(runs, supervisor_path)
    if supervised is not None:
        figures.append(ReportFigure(
            "supervisor", supervised, "Fault-tolerance supervisor",
            "The supervisor's timeline (docs/fault_tolerance.md), for the runs that ran with it: its mode "
            "(nominal, accommodated: a reversed actuator's command flipped, degraded: a lost actuator at 0 V and "
            "one axis held, safe_descent, at_rest) and its estimates of each actuator's effectiveness s_j, "
            "pitch solid and yaw dashed, on [-2, 2]. A dotted line marks each of its events, listed under \"Supervisor "
            "events\"."))
    elif supervisor_path.is_file():
        supervisor_path.unlink()
    return figures, skipped


def _skipped_note(skipped: Sequence[Run], any_adaptive: bool) -> str:
    if not skipped:
        return ""
    names = ", ".join(f"{r.name} ({r.controller or 'unknown controller'})" for r in skipped)
    if not any_adaptive:
        return f"No run has adaptive parameters, so there is no adaptive-parameter figure: {names}."
    return f"Not in the adaptive-parameter figure (no adaptive estimates): {names}."


# ----------------------------------------------------------------------------- Markdown
_MD_SPECIAL = re.compile(r"([\\`*\[\]<>&$~#!]|(?<![A-Za-z0-9])_|_(?![A-Za-z0-9]))")


def md_escape(text: str) -> str:
    """``text`` with the Markdown (and inline HTML) specials backslash-escaped, so that it
    renders as written.  ``|`` is left alone: table cells escape it themselves."""
    return _MD_SPECIAL.sub(r"\\\1", text)


def change_lines(runs: Sequence[Run]) -> list[str]:
    """``#i run: <change>`` for every runtime parameter change of the runs (empty: none)."""
    from heli_2dof.contract.topics import describe_parameter_change

    return [f"#{i} {run.name}: {describe_parameter_change(c)}" for i, run in enumerate(runs, 1)
            for c in run.parameter_changes]


def supervisor_lines(runs: Sequence[Run]) -> list[str]:
    """``#i run: <event>`` for every supervisor event of the runs that ran with it, or ``#i
    run: no reconfiguration`` (empty: no run had the supervisor)."""
    out = []
    for i, run in enumerate(runs, 1):
        if has_supervisor(run):
            events = supervisor_timeline(run)
            out += [f"#{i} {run.name}: {event_text(e)}" for e in events] or [f"#{i} {run.name}: no reconfiguration"]
    return out


_SUPERVISOR_NOTE = ("These runs ran with the fault-tolerance supervisor: where it reconfigured, the commands sent "
                    "are not the adaptive law's alone.")

_CHANGES_NOTE = ("These runs' parameters were changed while they ran: their results are not those of their "
                 "configs. Each change is marked by a dotted line in the run's figures.")


def markdown_report(runs: Sequence[Run], table: Sequence[Mapping[str, Any]],
                    figures: Sequence[ReportFigure], skipped: Sequence[Run], base: Path) -> str:
    """The Markdown report; figure links are relative to ``base`` (the report's directory)."""
    columns, rows = run_rows(runs, table)
    # format_table escapes "|" in its cells; the other specials are escaped here.
    escaped = [{**m, "run": md_escape(str(m["run"])),
                "status": md_escape(str(m["status"])) if m.get("status") is not None else None} for m in table]
    parts = [
        f"# Comparison of {len(runs)} run{'s' if len(runs) != 1 else ''}\n",
        f"Written by `heli analyze --report` (heli_2dof {__version__}).\n",
        "## Runs\n",
        markdown_table(columns, rows, {"#", "sample rate [Hz]", "duration [s]"}, cell=md_escape),
        "## Metrics\n",
        format_table(escaped, markdown=True),
        _windows_note(table) + "\n",
    ]
    changes = change_lines(runs)
    if changes:
        parts += ["## Runtime parameter changes\n", _CHANGES_NOTE + "\n",
                  "\n".join(f"- {md_escape(c)}" for c in changes) + "\n"]
    events = supervisor_lines(runs)
    if events:
        parts += ["## Supervisor events\n", _SUPERVISOR_NOTE + "\n",
                  "\n".join(f"- {md_escape(e)}" for e in events) + "\n"]
    for fig in figures:
        rel = fig.path.relative_to(base).as_posix()
        parts += [f"## {fig.title}\n", f"![{fig.title}]({rel})\n", fig.caption + "\n"]
    note = _skipped_note(skipped, any(f.key == "adaptive" for f in figures))
    if note:
        if not any(f.key == "adaptive" for f in figures):
            parts.append("## Adaptive parameters\n")
        parts.append(md_escape(note) + "\n")
    return "\n".join(parts)


# ----------------------------------------------------------------------------- HTML
_CSS = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #222; margin: 0; }
main { max-width: 1500px; margin: 0 auto; padding: 1.5em 2em 3em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; margin-top: 1.8em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; }
p.meta, p.note, figcaption { color: #555; }
.scroll { overflow-x: auto; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.6em 0; }
th, td { border: 1px solid #d4d4d4; padding: 0.25em 0.55em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tbody tr:nth-child(even) { background: #fafafa; }
td.bad { color: #b00020; font-weight: 600; }
td.path { font-family: ui-monospace, monospace; font-size: 0.9em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #e4e4e4; }
"""


def _html_table(columns: Sequence[str], rows: Sequence[Sequence[str]], numeric: Collection[str],
                classes: Mapping[str, str] | None = None) -> str:
    """An HTML table of plain-text cells (escaped here); ``classes`` maps a column to a CSS class.
    A status cell that does not start with "completed" is flagged."""
    esc = html.escape
    classes = classes or {}
    head = "".join(f"<th>{esc(c)}</th>" for c in columns)
    body = []
    for r in rows:
        cells = []
        for c, v in zip(columns, r):
            cls = "num" if c in numeric else classes.get(c, "")
            if c == "status" and not v.startswith("completed"):
                cls = "bad"
            cells.append(f"<td class=\"{cls}\">{esc(v)}</td>" if cls else f"<td>{esc(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f"<div class=\"scroll\"><table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n"
            + "\n".join(body) + "\n</tbody></table></div>")


def png_data_uri(path: Path) -> str:
    """The PNG file at ``path`` as a ``data:image/png;base64,...`` URI."""
    data = path.read_bytes()
    if not data.startswith(_PNG_MAGIC):
        raise ValueError(f"{path}: not a PNG file")
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def html_report(runs: Sequence[Run], table: Sequence[Mapping[str, Any]],
                figures: Sequence[ReportFigure], skipped: Sequence[Run]) -> str:
    """The report as one self-contained HTML page (figures embedded, no external resource)."""
    esc = html.escape
    columns, rows = run_rows(runs, table)
    title = f"Comparison of {len(runs)} run{'s' if len(runs) != 1 else ''}"
    parts = [
        "<!DOCTYPE html>",
        "<html lang=\"en\">",
        "<head>",
        "<meta charset=\"utf-8\">",
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">",
        f"<title>{esc(title)}: {esc(', '.join(str(m['run']) for m in table))}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body><main>",
        f"<h1>{esc(title)}</h1>",
        f"<p class=\"meta\">Written by <code>heli analyze --report</code> (heli_2dof {esc(__version__)}). "
        "Self-contained: the figures are embedded in this page.</p>",
        "<h2 id=\"runs\">Runs</h2>",
        _html_table(columns, rows, {"#", "sample rate [Hz]", "duration [s]"}, {"bag": "path"}),
        "<h2 id=\"metrics\">Metrics</h2>",
        _html_table(METRIC_COLUMNS, metric_rows(table), NUMERIC_COLUMNS),
        f"<p class=\"note\">{esc(_windows_note(table))}</p>",
    ]
    changes = change_lines(runs)
    if changes:
        parts += ["<h2 id=\"changes\">Runtime parameter changes</h2>", f"<p class=\"note\">{esc(_CHANGES_NOTE)}</p>",
                  "<ul>", *(f"<li>{esc(c)}</li>" for c in changes), "</ul>"]
    events = supervisor_lines(runs)
    if events:
        parts += ["<h2 id=\"supervisor-events\">Supervisor events</h2>", f"<p class=\"note\">{esc(_SUPERVISOR_NOTE)}</p>",
                  "<ul>", *(f"<li>{esc(e)}</li>" for e in events), "</ul>"]
    for fig in figures:
        parts += [
            f"<h2 id=\"{esc(fig.key)}\">{esc(fig.title)}</h2>",
            "<figure>",
            f"<img src=\"{png_data_uri(fig.path)}\" alt=\"{esc(fig.title)}\">",
            f"<figcaption>{esc(fig.caption)}</figcaption>",
            "</figure>",
        ]
    note = _skipped_note(skipped, any(f.key == "adaptive" for f in figures))
    if note:
        if not any(f.key == "adaptive" for f in figures):
            parts.append("<h2 id=\"adaptive\">Adaptive parameters</h2>")
        parts.append(f"<p class=\"note\">{esc(note)}</p>")
    parts += ["</main></body>", "</html>", ""]
    return "\n".join(parts)


# ----------------------------------------------------------------------------- writing
def write_report(runs: Sequence[Run], table: Sequence[Mapping[str, Any]],
                 out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the comparison report of ``runs`` into ``out_dir`` (see the module docstring).

    ``table`` holds the :func:`heli_2dof.analysis.metrics.metrics` of each run, in the same order.
    Returns ``[report.md, report.html]``.  Raises :class:`HeliInputError` when ``out_dir``
    is an existing file or cannot be written.
    """
    if len(runs) != len(table):
        raise ValueError(f"write_report: {len(runs)} runs but {len(table)} metrics entries")
    if not runs:
        raise HeliInputError("--report: no runs to compare; give at least one BAG")
    out = check_report_dir(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        figures, skipped = render_figures(runs, out / FIGURES_DIR)
        md = write_text_atomic(out / REPORT_MD, markdown_report(runs, table, figures, skipped, out))
        page = write_text_atomic(out / REPORT_HTML, html_report(runs, table, figures, skipped))
    except OSError as exc:
        where = exc.filename if exc.filename else out
        raise HeliInputError(f"--report {str(out)!r}: cannot write {where}: {exc.strerror or exc}") from None
    return [md, page]
