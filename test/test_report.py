"""Tests of the comparison report, ``heli analyze BAG... --report DIR`` (heli_2dof/analysis/report.py).

The bags are real closed-loop runs (heli_2dof.sim.runs.simulate_to_bag, sampled at 1 kHz, 1.5 s,
the paper's fault moved to t = 1.2 s so that both metric windows have samples): the proposed
adaptive controller (lambda = 0.1, which is stable at 1 kHz), the LQR baseline with
omega = +I, and the LQR with omega = -I, which leaves the state bounds at t ~ 0.57 s.  That
last bag's name holds HTML, Markdown and mathtext specials.  Every expected number comes
from heli_2dof.analysis.metrics.metrics of the same bags.
"""

from __future__ import annotations

import base64
import contextlib
import html
import io
import re
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis.metrics import load_run, metrics, status_text
from heli_2dof.cli.main import main
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.analysis.plots import envelope
from heli_2dof.analysis.report import md_escape, write_report
from heli_2dof.sim.runs import simulate_to_bag

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NASTY = 'lqr -I <i>&"$x$"'  # the unstable run's bag name: HTML, Markdown and mathtext specials
ALL_FIGURES = {"figures/errors.png", "figures/voltages.png", "figures/adaptive.png"}


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    out = tmp_path_factory.mktemp("report_bags")
    cfg = apply_overrides(load_config(PAPER), ["fault_injector.faults.paper_bias.start_s=1.2",
                                               "adaptive_controller.lambda=0.1"])
    paths = {}
    for key, name, controller, omega in (("adaptive", "adaptive_+I", "adaptive", "[1.0,1.0]"),
                                         ("lqr", "lqr_+I", "lqr", "[1.0,1.0]"),
                                         ("unstable", NASTY, "lqr", "[-1.0,-1.0]")):
        paths[key] = out / name
        with contextlib.redirect_stderr(io.StringIO()):  # progress lines
            simulate_to_bag(apply_overrides(cfg, [f"plant_sim.omega={omega}"]), controller, mode="sampled",
                            rate_hz=1000.0, duration_s=1.5, bag=paths[key])
    return paths


def heli(*argv: str) -> tuple[int, str, str]:
    """Run ``heli`` in-process; returns (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def report(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "cmp"
    order = ("adaptive", "lqr", "unstable")
    rc, stdout, stderr = heli("analyze", *(str(bags[k]) for k in order), "--report", str(out))
    table = {k: metrics(load_run(bags[k])) for k in order}
    return {"rc": rc, "stdout": stdout, "stderr": stderr, "dir": out, "table": table,
            "md": (out / "report.md").read_text(encoding="utf-8"),
            "html": (out / "report.html").read_text(encoding="utf-8")}


def _md_figures(md: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", md)


def _html_images(page: str) -> list[bytes]:
    return [base64.b64decode(b, validate=True)
            for b in re.findall(r'<img src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]


def _md_rows(md: str) -> dict[tuple[str, str], list[str]]:
    """The metrics table of report.md: (run as written, axis) -> its cells."""
    section = md.split("## Metrics", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("| ")]
    header = [c.strip() for c in re.split(r"(?<!\\)\|", lines[0])[1:-1]]
    rows = {}
    for ln in lines[1:]:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]]
        rows[(cells[0], cells[1])] = dict(zip(header, cells))
    return rows


def _html_metric_rows(page: str) -> dict[tuple[str, str], list[str]]:
    """The metrics table of report.html: (run, axis) -> its cells (unescaped)."""
    section = page.split('id="metrics"', 1)[1].split("</table>", 1)[0]
    header = [html.unescape(h) for h in re.findall(r"<th>(.*?)</th>", section)]
    rows = {}
    for tr in re.findall(r"<tr>(.*?)</tr>", section.split("<tbody>", 1)[1]):
        cells = [html.unescape(c) for c in re.findall(r"<td[^>]*>(.*?)</td>", tr)]
        rows[(cells[0], cells[1])] = dict(zip(header, cells))
    return rows


def _g(x: float) -> str:
    return f"{x:.4g}"


# ----------------------------------------------------------------------------- the report
@pytest.mark.slow
def test_cli_writes_markdown_and_html(report):
    assert report["rc"] == 0, report["stderr"]
    d = report["dir"]
    assert f"report: {d / 'report.md'}, {d / 'report.html'}" in report["stdout"]
    assert (d / "report.md").is_file() and (d / "report.html").is_file()
    assert not list(d.glob(".*.tmp"))  # the temporary files are renamed away


def test_markdown_links_existing_pngs(report):
    figures = _md_figures(report["md"])
    assert set(figures) == ALL_FIGURES and len(figures) == 3  # one adaptive run: Fig. 4 panels present
    for rel in figures:
        data = (report["dir"] / rel).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 20_000


def test_html_is_self_contained(report):
    page = report["html"]
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    images = _html_images(page)
    assert page.count("<img ") == len(images) == len(_md_figures(report["md"]))
    # the embedded images are exactly the figures the Markdown links, in the same order
    assert images == [(report["dir"] / rel).read_bytes() for rel in _md_figures(report["md"])]
    assert all(img[:8] == PNG_MAGIC for img in images)
    for needle in ("http://", "https://", 'src="/', "href=", "<script", "<link", "url(", "@import", "file:"):
        assert needle not in page, needle
    assert "<style>" in page


def test_metrics_table_lists_every_run_with_its_numbers(report):
    md_rows, html_rows = _md_rows(report["md"]), _html_metric_rows(report["html"])
    assert len(md_rows) == len(html_rows) == 2 * 3
    in_order = [m["run"] for m in report["table"].values() for _ in range(2)]  # the order of the BAG arguments
    assert [run for run, _ in html_rows] == in_order
    assert [run for run, _ in md_rows] == [md_escape(r) for r in in_order]
    for m in report["table"].values():
        for axis, ch in (("pitch", "Vp"), ("yaw", "Vy")):
            md_row = md_rows[(md_escape(m["run"]).replace("|", "\\|"), axis)]
            html_row = html_rows[(m["run"], axis)]
            post = m["axes"][axis]["post"]
            expected = {"V rms [V]": _g(m["voltage_cmd"][ch]["rms_v"]),
                        "V peak [V]": _g(m["voltage_cmd"][ch]["peak_v"]),
                        "status": status_text(m)}
            if m["status"] == "completed":
                pre = m["axes"][axis]["pre"]
                assert pre["samples"] > 100 and post["samples"] > 100  # both windows are populated
                expected.update({"RMSE pre [deg]": _g(pre["rmse_deg"]), "RMSE post [deg]": _g(post["rmse_deg"]),
                                 "max post [deg]": _g(post["max_abs_deg"]), "IAE post [deg*s]": _g(post["iae_deg_s"])})
            for col, value in expected.items():
                assert md_row[col] == value, (m["run"], axis, col)
                assert html_row[col] == value, (m["run"], axis, col)
    adaptive = report["table"]["adaptive"]
    assert md_rows[("adaptive\\_+I", "pitch")]["theta_hat"] == _g(adaptive["theta_hat"])
    assert html_rows[("lqr_+I", "pitch")]["theta_hat"] == "-"  # LQR has no estimates


def test_unstable_run_status_appears(report):
    m = report["table"]["unstable"]
    assert m["status"] == "state_bounds" and 0.3 < m["stopped_at_s"] < 1.0
    status = status_text(m)
    assert status == f"UNSTABLE: state bounds at t={m['stopped_at_s']:.2f} s"
    assert status in report["md"] and status in report["html"]
    assert f'<td class="bad">{status}</td>' in report["html"]
    # the runs table also gives the plant's reason
    assert html.escape(m["message"]) in report["html"]
    assert report["table"]["lqr"]["status"] == "completed"


def test_text_from_bags_is_escaped(report):
    page, md = report["html"], report["md"]
    assert "<i>" not in page and "<i>" not in md  # the bag name never becomes markup
    assert html.escape(NASTY) in page
    assert 'lqr -I \\<i\\>\\&"\\$x\\$"' in md  # backslash escapes: renders as written
    assert report["dir"].joinpath("figures/errors.png").is_file()  # mathtext did not choke on "$x$"


@pytest.mark.slow
def test_adaptive_figure_only_with_an_adaptive_run(bags, report, tmp_path):
    # Re-use of a report directory: the stale adaptive.png of the earlier report goes away.
    out = tmp_path / "again"
    runs = [load_run(bags[k]) for k in ("adaptive", "lqr")]
    write_report(runs, [metrics(r) for r in runs], out)
    assert (out / "figures" / "adaptive.png").is_file()
    rc, _, err = heli("analyze", str(bags["lqr"]), str(bags["unstable"]), "--report", str(out))
    assert rc == 0, err
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert set(_md_figures(md)) == ALL_FIGURES - {"figures/adaptive.png"}
    assert len(_html_images(page)) == 2
    assert not (out / "figures" / "adaptive.png").exists()
    assert "No run has adaptive parameters" in md and "No run has adaptive parameters" in page
    assert "lqr\\_+I (lqr)" in md and "lqr_+I (lqr)" in page  # the skipped runs are named
    # with an adaptive run included, the LQR runs are listed as left out of that figure
    assert "Not in the adaptive-parameter figure" in report["md"]


def test_a_supervised_run_gets_its_timeline_in_heli_analyze_and_the_report(bags, tmp_path):
    """A run with the supervisor: its events (from the bag's controller state) are printed by
    heli analyze, are in --json and in both documents, and the supervisor figure is drawn; the
    report of runs without it has no such figure, and a stale one goes away."""
    from heli_2dof.analysis.metrics import supervisor_timeline
    from heli_controller import supervisor as S

    cfg = apply_overrides(load_config(ROOT / "config" / "realtime.yaml"), [
        "adaptive_controller.supervisor=true",
        "fault_injector.faults={f: {type: direction_reversal, actuators: [yaw], start_s: 1.0}}"])
    bag = tmp_path / "reversed_yaw"
    with contextlib.redirect_stderr(io.StringIO()):
        traj = simulate_to_bag(cfg, "adaptive", mode="sampled", rate_hz=1000.0, duration_s=1.5, bag=bag)[0]
    counts = traj.supervisor[:, [name for name, _ in S.RECORD].index("sup_reconfigurations")]
    k = int(np.flatnonzero(counts > 0)[0])  # the run's own first reconfiguration
    events = supervisor_timeline(load_run(bag))
    assert [(e["mode"], e["hypothesis"], e["actuator"], e["reconfigurations"]) for e in events] == [
        ("accommodated", "reversed", "yaw", 1)]
    assert events[0]["t_s"] == pytest.approx(traj.t[k], abs=1e-9)
    out = tmp_path / "rep"
    rc, stdout, err = heli("analyze", str(bag), str(bags["lqr"]), "--report", str(out))
    assert rc == 0, err
    line = f"t={traj.t[k]:.3f} s: accommodated (yaw actuator reversed); 1 reconfiguration(s)"
    assert f"supervisor ({bag}): {line}" in stdout
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert "## Supervisor events" in md and f"\\#1 reversed_yaw: {line}" in md
    assert f"<li>#1 reversed_yaw: {html.escape(line)}</li>" in page
    assert "figures/supervisor.png" in _md_figures(md) and len(_html_images(page)) == 4
    assert (out / "figures" / "supervisor.png").read_bytes().startswith(PNG_MAGIC)
    rc, stdout, _ = heli("analyze", str(bag), "--json")
    assert rc == 0 and '"supervisor"' in stdout and '"accommodated"' in stdout
    rc, _, err = heli("analyze", str(bags["lqr"]), "--report", str(out))
    assert rc == 0, err
    assert not (out / "figures" / "supervisor.png").exists()
    assert "Supervisor" not in (out / "report.md").read_text()


# ----------------------------------------------------------------------------- bad input
def test_report_dir_that_is_a_file_is_bad_input(bags, tmp_path):
    target = tmp_path / "taken"
    target.write_text("not a directory")
    rc, _, err = heli("analyze", str(bags["lqr"]), "--report", str(target))
    assert rc == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("heli analyze: error: --report ") and "is an existing file; expected a directory" in err
    assert target.read_text() == "not a directory"  # left alone


@pytest.mark.parametrize(("make", "sub", "needle"), [
    (lambda d: (d / "figures").write_text("x"), "", "figures' is a file; expected a directory for the figures"),
    (lambda d: (d / "report.md").mkdir(), "", "report.md' is a directory; expected a file"),
    (lambda d: (d / "file").write_text("x"), "file/sub", "cannot write "),  # a parent that is a file
])
def test_unusable_report_entries_are_bad_input(bags, tmp_path, make, sub, needle):
    make(tmp_path)
    target = tmp_path / sub if sub else tmp_path
    rc, _, err = heli("analyze", str(bags["lqr"]), "--report", str(target))
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"heli analyze: error: --report '{target}': ") and needle in err
    assert not (tmp_path / "report.html").exists()


# ----------------------------------------------------------------------------- helpers
def test_md_escape():
    assert md_escape("adaptive_omega_+I") == "adaptive_omega\\_+I"  # "_+" could close emphasis
    assert md_escape("a_b") == "a_b"  # intraword "_" is literal in CommonMark
    assert md_escape("<b>*x* [l](u) $m$ `c` a|b &amp; \\") == \
        "\\<b\\>\\*x\\* \\[l\\](u) \\$m\\$ \\`c\\` a|b \\&amp; \\\\"


def test_envelope_keeps_the_peak_of_each_bucket():
    t = np.arange(10.0)
    y = np.array([0.0, -3.0, 1.0, 2.0, np.nan, np.nan, 0.5, -0.25, 0.0, 4.0])
    te, ye = envelope(t, y, buckets=5)  # buckets of 2 samples
    assert te.tolist() == [1.0, 3.0, 6.0, 9.0]  # the all-NaN bucket is dropped
    assert ye.tolist() == [3.0, 2.0, 0.5, 4.0]
    te, ye = envelope(t, y, buckets=20)  # fewer samples than buckets: |y| itself, zeros dropped
    assert te.tolist() == [1.0, 2.0, 3.0, 6.0, 7.0, 9.0] and ye.tolist() == [3.0, 1.0, 2.0, 0.5, 0.25, 4.0]
