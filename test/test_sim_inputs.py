"""`heli sim` and `heli run` refuse inputs that cannot make a run, each with one line and exit 2;
a run that stops before its first sample says so (exit 1); a Ctrl-C while the bag is being
written keeps what was written."""

from __future__ import annotations

import pytest

from heli_2dof.cli.main import main

from test.test_cli import PAPER


def sim(capsys, tmp_path, *args, mode="sampled"):
    """``heli sim`` in-process: (exit status, stderr lines)."""
    code = main(["sim", "--config", PAPER, "--mode", mode, "--bag", str(tmp_path / "bag"), *args])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize(("args", "mode", "needle"), [
    (["--duration", "1e-12"], "sampled",
     "--duration: expected a run of at least one control period (0.001 s at plant_sim.control_rate_hz 1000 Hz)"),
    (["--rate", "1e-9"], "sampled",
     "plant_sim.duration_s: expected a run of at least one control period (1e+09 s at --rate 1e-09 Hz), got 20 s"),
    (["--duration", "1e-12"], "continuous", "--duration: expected a run of at least one recording period"),
    (["--duration", "1", "--record-rate", "0.5"], "continuous",
     "--duration: expected a run of at least one recording period (2 s at --record-rate 0.5 Hz)"),
    (["--set", "plant_sim.initial_state=[1.0e+300,0.0,0.0,0.0]"], "sampled",
     "plant_sim.initial_state: expected a state inside the state bounds |theta|, |psi| <= [90, 360] deg"),
    (["--set", "plant_sim.initial_state=[0.0,0.0,0.0,40.0]"], "continuous",
     "(velocity_limit_deg_s), got [0, 0, 0, 40] rad, rad/s"),
])
def test_a_run_of_no_sample_is_refused_at_validation(capsys, tmp_path, args, mode, needle):
    code, err = sim(capsys, tmp_path, *args, mode=mode)
    assert code == 2, err
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "bag").exists()


@pytest.mark.parametrize("override", ["plant_sim.noise_std=[1.0e+300,0.0,0.0,0.0]",
                                      "adaptive_controller.lambda=1.0e-300"])
def test_a_run_non_finite_from_the_start_says_so(capsys, tmp_path, override):
    code, err = sim(capsys, tmp_path, "--duration", "1", "--set", override)
    assert code == 1, err
    assert len(err) == 1, err
    assert "non-finite command at t=0.0000 s; no samples" in err[0], err
    assert "bounds" not in err[0]
    from heli_bag.info import bag_info

    info = bag_info(tmp_path / "bag")  # complete and verified: the run's status only
    assert info["message_count"] == 1
