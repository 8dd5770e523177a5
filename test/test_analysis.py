"""Tests of the bag analysis (heli_2dof/analysis/metrics.py) and the figures (heli_2dof/analysis/plots.py).

Synthetic bags with known error signals are written with heli_bag.BagWriter and
heli_2dof.contract.messages, so every metric has a hand-derived value.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from heli_2dof.contract import messages as M
from heli_2dof.contract import topics as T
from heli_2dof.analysis.metrics import format_table, load_run, metrics, to_json
from heli_bag.errors import BagError
from heli_2dof.analysis.plots import decimate, plot_overlay, plot_run
from heli_bag import BagWriter

DT_NS = 2_000_000  # 2 ms control period
ONSET_S = 5.0
DEG = math.pi / 180.0

# Known signals (deg): pitch error 0.5 sin(2 pi t) before the onset, 2 sin(2 pi t) after;
# yaw error +1 (constant) before, 0.2 (t - 5) after.  Vp = 3 + 4 sin(2 pi t), Vy = -2.
A_PRE, A_POST, C_YAW, SLOPE_YAW = 0.5, 2.0, 1.0, 0.2


def _errors_deg(t: float) -> tuple[float, float]:
    if t < ONSET_S:
        return A_PRE * math.sin(2 * math.pi * t), C_YAW
    return A_POST * math.sin(2 * math.pi * t), SLOPE_YAW * (t - ONSET_S)


def _write_bag(path, *, duration_s=10.0, fault=True, status="completed", message="", controller="adaptive",
               adaptive=True, skip_topics=(), extra_diag_first=True, t0_ns=0):
    topics = [tp for tp in T.TYPES if tp not in skip_topics]
    w = BagWriter(path)
    try:
        for tp in topics:
            w.add_topic(tp, T.TYPES[tp])
        n = int(round(duration_s * 1e9 / DT_NS))

        def diag(ns, st):
            vals = {"status": st, "controller": controller, "mode": "sampled", "omega": "[1.0, -1.0]"}
            return M.diagnostic_array(ns, [M.diagnostic_status("heli/run", M.OK, message, vals)])

        if T.DIAGNOSTICS in topics and extra_diag_first:  # an earlier, superseded status
            w.write(T.DIAGNOSTICS, diag(t0_ns, "interrupted"), t0_ns)
        fault_was = None
        for k in range(n + 1):
            ns = t0_ns + k * DT_NS
            t = k * DT_NS * 1e-9
            yd = (10 * DEG * math.sin(t), 15 * DEG * math.sin(t))
            ep, ey = _errors_deg(t)
            y = (yd[0] + ep * DEG, yd[1] + ey * DEG)
            if T.CLOCK in topics:
                w.write(T.CLOCK, M.clock(ns), ns)
            if T.JOINT_STATES in topics:
                w.write(T.JOINT_STATES, M.joint_state(ns, y, (0.0, 0.0)), ns)
            if T.REFERENCE in topics:
                w.write(T.REFERENCE, M.reference(ns, yd, (0.0, 0.0), (0.0, 0.0)), ns)
            u = (3.0 + 4.0 * math.sin(2 * math.pi * t), -2.0)
            active = fault and t >= ONSET_S
            w.write(T.VOLTAGE_CMD, M.voltage(ns, u), ns)
            w.write(T.VOLTAGE_APPLIED, M.voltage(ns, (u[0] + 5.0 * active, u[1])), ns)
            if adaptive and k % 2 == 0:  # at half rate, to exercise nearest-stamp alignment
                w.write(T.CONTROLLER_STATE, M.named_values(ns, {
                    "theta_hat": 0.1 * t, "eta_hat_pitch": 0.5, "eta_hat_yaw": -0.5 * t, "kappa": 2.0,
                    "n_kappa": 0.0, "psi_sq": 1.0}), ns)
            elif not adaptive:
                w.write(T.CONTROLLER_STATE, M.named_values(ns, {"int_e_theta": t}), ns)
            if T.FAULT_STATE in topics and (k % 50 == 0 or active != fault_was):  # 10 Hz + transitions
                desc = [{"name": "bias", "type": "bias", "active": active, "actuators": ["pitch"]},
                        {"name": "other", "type": "loss", "active": False, "actuators": ["yaw"]}]
                w.write(T.FAULT_STATE, M.fault_state(ns, desc), ns)
                fault_was = active
        if T.DIAGNOSTICS in topics:
            w.write(T.DIAGNOSTICS, diag(t0_ns + n * DT_NS, status), t0_ns + n * DT_NS)
    finally:
        w.close()
    return path


@pytest.fixture(scope="module")
def fault_bag(tmp_path_factory):
    return _write_bag(tmp_path_factory.mktemp("bags") / "fault_run", t0_ns=3_000_000_000)


@pytest.fixture(scope="module")
def fault_run(fault_bag):
    return load_run(fault_bag)


@pytest.mark.slow
def test_load_run_aligns_on_joint_state_stamps(fault_run):
    run = fault_run
    assert run.name == "fault_run"
    assert run.n == 5001
    assert run.t[0] == 0.0 and run.t[-1] == pytest.approx(10.0)  # relative to the first sample
    assert run.yd[:, 0] == pytest.approx(10 * DEG * np.sin(run.t), abs=1e-12)
    # e = y - yd, with its sign: yaw error is +1 deg before the onset.
    assert np.rad2deg(run.error[run.t < ONSET_S, 1]) == pytest.approx(np.ones(2500))
    assert run.u[:, 1] == pytest.approx(-2.0)
    assert run.u_f[run.t >= ONSET_S, 0] - run.u[run.t >= ONSET_S, 0] == pytest.approx(5.0)
    # controller_state at half rate: odd samples take the nearest (earlier, on a tie) value.
    assert run.controller_state["theta_hat"][:4] == pytest.approx([0.0, 0.0, 0.0004, 0.0004])
    assert run.fault_onset_s == pytest.approx(ONSET_S)
    assert run.fault_end_s is None and run.fault_window_s == pytest.approx((5.0, 10.0))
    assert run.fault_names == ("bias",)
    # the last heli/run status wins over the earlier "interrupted" one
    assert (run.status, run.controller, run.mode, run.omega) == ("completed", "adaptive", "sampled", "[1.0, -1.0]")
    assert run.is_adaptive


def test_metrics_against_hand_computed_values(fault_run):
    m = metrics(fault_run)
    pitch, yaw = m["axes"]["pitch"], m["axes"]["yaw"]
    # windows: pre = [1, 5) -> 2000 samples of 2 ms, post = [5, 10] -> 2501 samples
    assert m["windows"] == {"pre": [1.0, 5.0], "post": [5.0, 10.0]}
    assert pitch["pre"]["samples"] == 2000 and pitch["post"]["samples"] == 2501
    # sine over whole periods: RMSE = A / sqrt(2), max = A (sampled at t = 1.25), IAE = A * 2/pi per period
    assert pitch["pre"]["rmse_deg"] == pytest.approx(A_PRE / math.sqrt(2), rel=1e-9)
    assert pitch["pre"]["max_abs_deg"] == pytest.approx(A_PRE, rel=1e-12)
    assert pitch["pre"]["iae_deg_s"] == pytest.approx(A_PRE * 4 * 2 / math.pi, rel=1e-4)
    assert pitch["post"]["rmse_deg"] == pytest.approx(A_POST / math.sqrt(2), rel=1e-3)
    assert pitch["post"]["max_abs_deg"] == pytest.approx(A_POST, rel=1e-12)
    assert pitch["post"]["iae_deg_s"] == pytest.approx(A_POST * 5 * 2 / math.pi, rel=1e-4)
    # constant +1 deg: IAE over the samples in [1, 5), i.e. from t = 1 to t = 4.998
    assert yaw["pre"]["rmse_deg"] == pytest.approx(C_YAW)
    assert yaw["pre"]["max_abs_deg"] == pytest.approx(C_YAW)
    assert yaw["pre"]["iae_deg_s"] == pytest.approx(C_YAW * 3.998, rel=1e-9)
    # ramp 0.2 (t - 5) on [5, 10]: RMSE = 0.2 * 5 / sqrt(3), max = 1, IAE = 0.2 * 25 / 2 (exact for trapezoids)
    assert yaw["post"]["rmse_deg"] == pytest.approx(SLOPE_YAW * 5 / math.sqrt(3), rel=1e-3)
    assert yaw["post"]["max_abs_deg"] == pytest.approx(1.0)
    assert yaw["post"]["iae_deg_s"] == pytest.approx(2.5, rel=1e-9)
    # Vp = 3 + 4 sin: RMS = sqrt(9 + 8), peak 7; Vy = -2: RMS 2, peak 2
    assert m["voltage_cmd"]["Vp"]["rms_v"] == pytest.approx(math.sqrt(17.0), rel=1e-3)
    assert m["voltage_cmd"]["Vp"]["peak_v"] == pytest.approx(7.0)
    assert m["voltage_cmd"]["Vy"] == pytest.approx({"rms_v": 2.0, "peak_v": 2.0})
    # final estimates (last controller_state sample at t = 10)
    assert m["theta_hat"] == pytest.approx(1.0)
    assert m["eta_hat"] == pytest.approx({"pitch": 0.5, "yaw": -5.0})
    assert m["kappa"] == pytest.approx(2.0)
    assert (m["status"], m["samples"], m["duration_s"]) == ("completed", 5001, pytest.approx(10.0))


def test_no_fault_uses_one_window_and_lqr_has_no_estimates(tmp_path):
    run = load_run(_write_bag(tmp_path / "lqr_run", duration_s=4.0, fault=False, controller="lqr", adaptive=False))
    assert run.fault_onset_s is None and run.fault_window_s is None and not run.is_adaptive
    m = metrics(run)
    assert m["windows"] == {"pre": [1.0, 4.0], "post": None}
    assert m["axes"]["pitch"]["post"] is None
    assert m["axes"]["pitch"]["pre"]["samples"] == 1501  # [1, 4] closed
    assert m["axes"]["pitch"]["pre"]["rmse_deg"] == pytest.approx(A_PRE / math.sqrt(2), rel=1e-3)
    assert m["theta_hat"] is None and m["kappa"] is None and m["eta_hat"] == {"pitch": None, "yaw": None}
    doc = json.loads(to_json([m]))
    assert doc[0]["axes"]["yaw"]["post"] is None and doc[0]["theta_hat"] is None


@pytest.mark.parametrize("missing", [T.REFERENCE, T.JOINT_STATES])
def test_missing_topic_is_a_bag_error(tmp_path, missing):
    path = _write_bag(tmp_path / "partial", duration_s=0.1, skip_topics=(missing,))
    with pytest.raises(BagError, match=rf"^bag .*partial: missing topic {missing} \(it has: "):
        load_run(path)


def test_not_a_bag_is_a_bag_error(tmp_path):
    with pytest.raises(BagError):
        load_run(tmp_path / "nope")


def test_json_turns_nan_into_null(fault_run):
    m = metrics(fault_run, transient_s=6.0)  # pre window [6, 5) is empty -> NaN
    assert math.isnan(m["axes"]["pitch"]["pre"]["rmse_deg"])
    text = to_json([m])
    assert "NaN" not in text
    doc = json.loads(text)
    assert doc[0]["axes"]["pitch"]["pre"] == {"rmse_deg": None, "max_abs_deg": None, "iae_deg_s": None, "samples": 0}
    assert doc[0]["axes"]["pitch"]["post"]["max_abs_deg"] == pytest.approx(A_POST)


def test_table_flags_state_bounds_as_unstable(tmp_path, fault_run):
    msg = "plant state left its bounds at t=2.3100 s: pitch=95.00 deg, yaw=3.00 deg"
    bad = load_run(_write_bag(tmp_path / "diverged", duration_s=2.3, fault=False, status="state_bounds", message=msg))
    assert bad.status == "state_bounds" and bad.message == msg
    ms = [metrics(fault_run), metrics(bad)]
    text = format_table(ms)
    lines = text.splitlines()
    assert len(lines) == 2 + 4  # header, rule, two rows per run
    assert lines[0].startswith("run") and "RMSE pre [deg]" in lines[0] and "status" in lines[0]
    diverged = [ln for ln in lines if ln.startswith("diverged")]
    assert len(diverged) == 2 and all("UNSTABLE: state bounds at t=2.31 s" in ln for ln in diverged)
    assert all("completed" in ln for ln in lines if ln.startswith("fault_run"))
    assert f"{A_PRE / math.sqrt(2):.4g}" in lines[2]  # pitch RMSE pre of fault_run
    md = format_table(ms, markdown=True).splitlines()
    assert md[0].startswith("| run | axis |") and set(md[1]) <= set("|-:")
    assert "UNSTABLE: state bounds at t=2.31 s" in md[-1] and md[-1].count("|") == md[0].count("|")


def test_plot_run_writes_paper_figures(tmp_path, fault_run):
    files = plot_run(fault_run, tmp_path / "plots")
    assert [f.name for f in files] == ["fault_run_tracking.png", "fault_run_adaptive.png"]
    for f in files:
        assert f.is_file() and f.stat().st_size > 10_000
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_plot_run_lqr_has_no_adaptive_figure(tmp_path):
    run = load_run(_write_bag(tmp_path / "lqr", duration_s=2.0, controller="lqr", adaptive=False))
    files = plot_run(run, tmp_path)
    assert [f.name for f in files] == ["lqr_tracking.png"]


@pytest.mark.slow
def test_plot_overlay(tmp_path, fault_run):
    lqr = load_run(_write_bag(tmp_path / "lqr", duration_s=6.0, controller="lqr", adaptive=False))
    files = plot_overlay([fault_run, lqr], tmp_path / "ov")
    assert [f.name for f in files] == ["overlay_errors.png", "overlay_voltages.png", "overlay_adaptive.png"]
    assert all(f.stat().st_size > 10_000 for f in files)
    assert [f.name for f in plot_overlay([lqr], tmp_path / "ov2")] == ["overlay_errors.png", "overlay_voltages.png"]


def test_decimate_keeps_the_envelope():
    t = np.linspace(0.0, 20.0, 20001)
    y = np.sin(t)
    y[12345] = 50.0  # a one-sample spike must survive
    td, yd = decimate(t, y, max_points=1000)
    assert td.size <= 1000 and np.all(np.diff(td) > 0)
    assert yd.max() == 50.0 and yd.min() == pytest.approx(-1.0, abs=1e-4)
    assert decimate(t[:10], y[:10])[0].size == 10


@pytest.mark.slow
def test_large_run_plots(tmp_path, fault_run):
    # How long this takes is measured in benchmarks/offline.py (section 3), not asserted here.
    n = 20_001
    idx = np.arange(n) % fault_run.n  # a 20k-sample run built from the loaded one
    big = type(fault_run)(**{**fault_run.__dict__, "name": "big", "t": np.linspace(0.0, 20.0, n),
                             "stamp_ns": np.arange(n, dtype=np.int64) * 1_000_000,
                             **{k: getattr(fault_run, k)[idx] for k in ("theta", "psi", "theta_dot", "psi_dot", "yd",
                                                                         "yd_dot", "u", "u_f")},
                             "controller_state": {k: v[idx] for k, v in fault_run.controller_state.items()}})
    # No wall-time budget here (it fails on a loaded machine); the speed is a benchmark's.
    files = plot_run(big, tmp_path) + plot_overlay([big, fault_run], tmp_path)
    assert len(files) == 5 and all(f.stat().st_size > 0 for f in files)


# --------------------------------------------------------------------------- many diagnostics
#: Extra /diagnostics messages of the bag the bounded-reading test analyses (benchmarks/bagread.py
#: measures 10^6).
MANY_DIAGNOSTICS = 200_000


@pytest.fixture(scope="module")
def many_diagnostics(tmp_path_factory):
    """benchmarks/bagread.py's bag (a 2 s sampled run at 1 kHz with MANY_DIAGNOSTICS tiny
    heli/plant_sim statuses interleaved on /diagnostics) and the same run without them."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "benchmarks" / "bagread.py"
    root = tmp_path_factory.mktemp("diag")
    bags = {}
    for name, n in (("plain", 0), ("many", MANY_DIAGNOSTICS)):
        res = subprocess.run([sys.executable, str(script), "--make", str(root / name), "--messages", str(n)],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        bags[name] = root / name
    return bags


def _analyze_peak_rss_kib(bag) -> tuple[int, str]:
    """``heli analyze BAG`` as the only child of a fresh Python: its exit status must be 0;
    returns its peak resident memory (ru_maxrss of RUSAGE_CHILDREN, KiB) and its stdout."""
    import os
    import subprocess
    import sys

    probe = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); "
             "sys.stderr.write(r.stdout + r.stderr)")
    res = subprocess.run([sys.executable, "-c", probe, sys.executable, "-m", "heli_2dof.cli.main", "analyze",
                          str(bag)], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    code, rss = map(int, res.stdout.split())
    assert code == 0, res.stderr[-2000:]
    return rss, res.stderr


@pytest.mark.slow
def test_analyze_holds_no_diagnostics_message(many_diagnostics):
    """analyze keeps of /diagnostics only the last heli/run status.  Its peak memory with
    200 000 extra messages is compared with the same run without them: holding them decoded
    took about 1.3 kB each (+250 MB), holding even their CDR bytes would take 22 MB (about
    110 bytes each); the bound, 16 MiB, is below both.  The metrics are the same."""
    plain, plain_out = _analyze_peak_rss_kib(many_diagnostics["plain"])
    many, many_out = _analyze_peak_rss_kib(many_diagnostics["many"])
    assert many - plain < 16 << 10, (many, plain)
    table = [line.split(None, 1)[1] for line in plain_out.splitlines() if line.startswith("plain ")]
    assert table and table == [line.split(None, 1)[1] for line in many_out.splitlines()
                               if line.startswith("many ")], (plain_out, many_out)
    assert "completed" in table[0]  # the run's final heli/run status was found among the others


def test_analyze_shows_its_progress(many_diagnostics, monkeypatch, capsys):
    """A progress line on stderr while analyze reads (heli_common.progress.Progress, the one of
    the long commands; its quiet time set to 0 so that the test does not depend on speed),
    then "done"; the result on stdout is the same as without it."""
    import functools

    from heli_2dof.cli.main import main
    from heli_common import progress

    assert main(["analyze", str(many_diagnostics["many"])]) == 0
    quiet_out, _ = capsys.readouterr()
    monkeypatch.setattr(progress, "Progress", functools.partial(progress.Progress, quiet_s=0.0))
    assert main(["analyze", str(many_diagnostics["many"])]) == 0
    out, err = capsys.readouterr()
    assert out == quiet_out
    lines = err.splitlines()
    assert len(lines) >= 2 and all(line.startswith("analyze many: ") for line in lines), err
    assert "% (t=" in lines[0] and "/2.0 s, " in lines[0], err
    assert lines[-1].startswith("analyze many: done in "), err
