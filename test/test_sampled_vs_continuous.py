"""The sampled-data loop at 10 kHz reproduces the continuous-time run (docs/design.md section 3)."""

import numpy as np
import pytest

from heli_2dof.sim.config import load_config
from heli_2dof.sim.runs import simulate
from test.helpers import PAPER

#: Every test here simulates long runs or starts ROS 2 processes (`pytest -m "not slow"` leaves them out).
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def pair():
    cfg = load_config(PAPER)
    _, cont = simulate(cfg, "adaptive", mode="continuous", record_rate_hz=1000.0)
    _, samp = simulate(cfg, "adaptive", mode="sampled", rate_hz=10000.0)
    return cont, samp


def test_sampled_10khz_matches_continuous(pair):
    cont, samp = pair
    assert cont.ok and samp.ok
    assert np.allclose(samp.t[::10], cont.t)
    diff_deg = np.rad2deg(np.abs(samp.x[::10, :2] - cont.x[:, :2]))
    after = cont.t >= 0.05
    # After the Nussbaum search transient of the first 50 ms: within 0.001 deg.
    assert diff_deg[after].max() <= 1e-3, diff_deg[after].max(axis=0)
    # During it |u| reaches ~1e4 V and the zero-order hold costs O(h): measured 0.0021 deg
    # on theta (0.0029 on psi) at 10 kHz, halving at 20 kHz.  Bound it so a regression fails.
    assert diff_deg[:, 0].max() <= 2.5e-3, diff_deg.max(axis=0)
    assert diff_deg[:, 1].max() <= 3.5e-3, diff_deg.max(axis=0)


def test_sampled_1khz_paper_gains_diverge_within_20ms():
    # docs/design.md section 3: the paper's gains sampled at 1 kHz with ZOH diverge for omega=+I.
    _, traj = simulate(load_config(PAPER), "adaptive", mode="sampled", rate_hz=1000.0, duration_s=1.0)
    assert traj.status == "state_bounds"
    assert traj.t[-1] < 0.02
    assert np.all(np.isfinite(traj.u)) and np.all(np.isfinite(traj.x))
