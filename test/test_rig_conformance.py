"""Conformance: the same closed-loop run through plant_sim and through rig_driver on the
emulated card gives the same trajectory, within the encoders' quantisation (docs/rig.md).

Both runs are ``heli run`` with config/quanser.yaml at 500 Hz, for the adaptive controller and
FF+LQR+I, with the driver's soft stops off (``soft_stop_deg: 0``): they are the rig's own
protection and change the command near a stop, which plant_sim does not (their test is
test_rig_core.py's).  What then differs is only where the quantiser's grid sits: plant_sim
rounds an angle to a multiple of one count, the card counts from the rest pose (the rig's
zeroing).

* lockstep (the emulator steps on the driver's reads, the loop waits for each command),
  rest pose on the grid (pitch -455 counts): the two runs are identical, sample for sample,
  but for the last bit of an angle (the card's ``rest + counts * q`` against ``counts * q``);
* lockstep, config/quanser.yaml's rest pose (-40 deg, not a multiple of a count): each
  measured angle differs by less than one count, and the closed loop turns that into
  trajectories within ``LOCKSTEP_COUNTS`` counts at every sample;
* real time at 500 Hz: a sample's command may come one period late in either run (the zero-
  order hold of the newest command), so the runs are compared by their tracking: the RMS
  tracking errors agree within ``REALTIME_RMSE_DEG`` per axis.  That holds for runs that
  kept to real time: on a machine too loaded for 500 Hz (deadline misses beyond
  ``REALTIME_MISSES``, skipped periods) the test says so and skips.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis.metrics import load_run, metrics
from heli_2dof.ros.launcher import run_graph
from heli_2dof.sim.config import load_config
from test.helpers import ROOT

QUANSER = ROOT / "config" / "quanser.yaml"

pytestmark = [pytest.mark.slow, pytest.mark.graph]

RATE_HZ = 500.0
#: Real time: long enough for the RMS tracking errors to average over many periods' jitter.
DURATION_S = 4.0
#: Lockstep: the rise from the rest pose on the lower stop to the reference's first level and
#: a second of settling; the two runs' sample-for-sample agreement is checked over all of it.
LOCKSTEP_DURATION_S = 2.0
COUNTS = np.array([4096.0, 8192.0])
#: Lockstep: the angles of the two runs agree within this many encoder counts.
LOCKSTEP_COUNTS = 3.0
#: Real time: the RMS tracking errors [deg] of the two runs agree within this.
REALTIME_RMSE_DEG = 0.5
#: Real time: runs with more deadline misses than this share of their samples (or any skipped
#: period) did not run in real time; the comparison is then skipped, with the counts.
REALTIME_MISSES = 0.01


#: Pitch at rest on the count grid, just above the -40 deg stop.
ON_GRID_REST = -455 * 2 * np.pi / COUNTS[0]


def _run(tmp: Path, controller: str, mode: str, rig: bool, rest: float | None = None):
    bag = tmp / f"{controller}-{mode}-{'rig' if rig else 'sim'}-{rest}"
    cfg = load_config(QUANSER)
    cfg["rig_driver"]["soft_stop_deg"] = 0.0
    if rest is not None:
        cfg["plant_sim"]["initial_state"] = [rest, 0.0, 0.0, 0.0]
    if mode == "realtime":
        cfg["plant_sim"]["arm_samples"] = 0  # the handshake's timing is not what this compares
    duration = LOCKSTEP_DURATION_S if mode == "lockstep" else DURATION_S
    status, _, _ = run_graph(cfg, controller, mode=mode, rate_hz=RATE_HZ, duration_s=duration, bag=bag,
                             rig=rig, arm=rig)
    assert status["status"] == "completed", status
    run = load_run(bag)
    run.graph_status = status
    return run


@pytest.mark.parametrize("controller", ["adaptive", "lqr_i"])
def test_lockstep_rig_driver_is_plant_sim_with_the_rest_pose_on_the_count_grid(tmp_path, controller):
    sim = _run(tmp_path, controller, "lockstep", False, ON_GRID_REST)
    rig = _run(tmp_path, controller, "lockstep", True, ON_GRID_REST)
    assert len(sim.t) == len(rig.t) == round(LOCKSTEP_DURATION_S * RATE_HZ)
    # identical but for the last bit of an angle (rest + counts * q against counts * q)
    for name, atol in (("theta", 1e-9), ("psi", 1e-9), ("theta_dot", 1e-6), ("psi_dot", 1e-6)):
        np.testing.assert_allclose(getattr(rig, name), getattr(sim, name), rtol=0, atol=atol, err_msg=name)
    np.testing.assert_allclose(rig.u_f, sim.u_f, rtol=0, atol=1e-6)
    assert np.rad2deg(np.ptp(rig.psi)) > 5.0  # it tracked its reference: not two rigs at rest


@pytest.mark.parametrize("controller", ["adaptive", "lqr_i"])
def test_lockstep_rig_driver_matches_plant_sim_within_the_quantisation(tmp_path, controller):
    sim, rig = _run(tmp_path, controller, "lockstep", False), _run(tmp_path, controller, "lockstep", True)
    assert len(sim.t) == len(rig.t) == round(LOCKSTEP_DURATION_S * RATE_HZ)
    q = 2 * np.pi / COUNTS
    for i, name in enumerate(("theta", "psi")):
        d = np.abs(getattr(sim, name) - getattr(rig, name)) / q[i]
        assert d.max() <= LOCKSTEP_COUNTS, f"{name}: {d.max():.2f} counts apart at t={sim.t[int(np.argmax(d))]:.3f} s"
    moved = np.rad2deg(np.ptp(rig.psi))
    assert moved > 5.0  # the run tracked its reference: the agreement is not of two rigs at rest


@pytest.mark.parametrize("controller", ["adaptive", "lqr_i"])
def test_realtime_rig_driver_tracks_as_plant_sim_at_500hz(tmp_path, controller):
    sim, rig = _run(tmp_path, controller, "realtime", False), _run(tmp_path, controller, "realtime", True)
    n = round(DURATION_S * RATE_HZ)
    late = {name: (int(r.graph_status.get("deadline_misses", 0)), int(r.graph_status.get("skipped_periods", 0)))
            for name, r in (("plant_sim", sim), ("rig_driver", rig))}
    if any(miss > REALTIME_MISSES * n or skipped for miss, skipped in late.values()):
        pytest.skip(f"the machine did not keep {RATE_HZ:g} Hz (deadline misses, skipped periods: {late}): "
                    "the runs are not real-time runs to compare")
    ms, mr = metrics(sim), metrics(rig)
    for axis in ("pitch", "yaw"):
        a, b = ms["axes"][axis]["pre"]["rmse_deg"], mr["axes"][axis]["pre"]["rmse_deg"]
        assert abs(a - b) <= REALTIME_RMSE_DEG, f"{axis}: RMSE {a:.3f} deg (plant_sim) against {b:.3f} deg (rig)"
