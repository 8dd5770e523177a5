"""Reproduction of the paper's experiment (section 4) through `heli paper`.

One run of the real command produces the four bags (proposed and LQR, omega = +I and -I,
continuous time); the tests read them back through the analysis module.
"""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis.metrics import load_run, metrics
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.runs import simulate
from heli_bag import BagReader

#: Every test here simulates long runs or starts ROS 2 processes (`pytest -m "not slow"` leaves them out).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "paper", "--out", str(out)],
                       capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    runs = {p.name: load_run(p) for p in sorted((out / "bags").iterdir())}
    return {"out": out, "stdout": r.stdout, "runs": runs, "metrics": {k: metrics(v) for k, v in runs.items()}}


@pytest.mark.parametrize("run", ["adaptive_omega_+I", "adaptive_omega_-I"])
@pytest.mark.parametrize("window", ["pre", "post"])
@pytest.mark.parametrize("axis", ["pitch", "yaw"])
def test_proposed_tracks_within_0p02_deg(paper, run, window, axis):
    m = paper["metrics"][run]
    assert m["status"] == "completed"
    rmse = m["axes"][axis][window]["rmse_deg"]
    assert rmse <= 0.02, f"{run} {axis} {window}: RMSE {rmse:.4f} deg"


@pytest.mark.parametrize("run", ["adaptive_omega_+I", "adaptive_omega_-I"])
def test_theta_hat_rises_then_settles(paper, run):
    r = paper["runs"][run]
    th = r.controller_state["theta_hat"]
    final = th[-1]
    assert th[0] == 0.0 and final > 0.1
    assert th[r.t <= 1.0].max() >= 0.8 * final  # rises quickly ...
    late = th[r.t >= 10.0]
    assert np.ptp(late) <= 0.05 * final  # ... then settles


@pytest.mark.parametrize("omega", ["+I", "-I"])
def test_eta_hat_responds_after_fault(paper, omega):
    """eta_hat follows the fault-free run until the onset at 5 s and departs from it after."""
    r = paper["runs"][f"adaptive_omega_{omega}"]
    assert r.fault_onset_s == pytest.approx(5.0, abs=1e-3)
    sign = 1.0 if omega == "+I" else -1.0
    cfg = apply_overrides(load_config(ROOT / "config" / "paper.yaml"),
                          [f"plant_sim.omega=[{sign},{sign}]", "fault_injector.faults={}"])
    _, free = simulate(cfg, "adaptive", mode="continuous", duration_s=8.0)
    n = len(free.t)
    assert np.allclose(r.t[:n], free.t)
    eta = np.column_stack([r.controller_state["eta_hat_pitch"], r.controller_state["eta_hat_yaw"]])[:n]
    d = np.abs(eta - free.c[:, 1:3]).max(axis=1)
    before, after = d[free.t < 5.0].max(), d[free.t >= 7.0].max()
    assert before <= 1e-6, before
    assert after >= 1e-4 and after >= 100 * before, (before, after)


def test_lqr_error_is_10x_after_fault_for_omega_plus_I(paper):
    prop, lqr = paper["metrics"]["adaptive_omega_+I"], paper["metrics"]["lqr_omega_+I"]
    assert lqr["status"] == "completed"
    for axis in ("pitch", "yaw"):
        assert lqr["axes"][axis]["post"]["rmse_deg"] >= 10.0 * prop["axes"][axis]["post"]["rmse_deg"]


def test_lqr_goes_unstable_for_omega_minus_I_and_ends_cleanly(paper):
    m = paper["metrics"]["lqr_omega_-I"]
    assert m["status"] == "state_bounds"
    assert "UNSTABLE" in paper["stdout"]
    table = (paper["out"] / "results.md").read_text()
    assert "UNSTABLE" in table
    # No NaN or Inf anywhere in the bag.
    with BagReader(paper["out"] / "bags" / "lqr_omega_-I") as bag:
        for topic, _, msg in bag.messages():
            for field in ("position", "velocity", "effort"):
                values = list(getattr(msg, field, []) or [])
                assert all(math.isfinite(v) for v in values), (topic, field)
            for p in getattr(msg, "points", []):
                assert all(math.isfinite(v) for v in list(p.positions) + list(p.velocities) + list(p.accelerations))


def test_paper_writes_figures_and_table(paper):
    figs = sorted(p.name for p in (paper["out"] / "figures").glob("*.png"))
    assert "adaptive_omega_+I_tracking.png" in figs and "adaptive_omega_+I_adaptive.png" in figs
    assert "lqr_omega_+I_tracking.png" in figs and "overlay_errors.png" in figs
    assert all((paper["out"] / "figures" / f).stat().st_size > 10_000 for f in figs)
    assert "| adaptive_omega_+I" in (paper["out"] / "results.md").read_text()
