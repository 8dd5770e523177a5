"""The batched sampled loop (heli_2dof.sim.batch).

* a batch of one reproduces heli_2dof.sim.loop.run_sampled bit for bit, and a batch of several
  scenarios equals each scenario run alone (also with encoder quantisation, seeded noise and
  saturation on): the recorded rows, statuses and stop times;
* the fault onset of a scenario is its first sample with a fault active, for every fault type;
* a row that diverges (state bounds, non-finite command) stops exactly where run_sampled
  stops, and the other rows are not affected;
* the streamed metrics equal heli_2dof.analysis.metrics.metrics of the run's bag;
* scenarios whose controllers (config sections) or plant models differ are refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from heli_2dof.analysis.metrics import AXES, load_run, metrics
from heli_2dof.sim.batch import run_batch
from heli_2dof.campaign.engine import CampaignSpec, draw_scenario, scenario_config
from heli_2dof.sim.config import apply_overrides, load_config
from heli_2dof.sim.loop import Scenario, run_sampled
from heli_2dof.sim.record import write_trajectory
from heli_2dof.sim.scenario import build_scenario
from heli_controller.base import Controller
from heli_faults import faultset_from_config
from heli_sim.dynamics import gravity_voltage
from heli_sim.params import PAPER as PAPER_PARAMS
from test.helpers import assert_same_trajectory

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"
REALTIME = ROOT / "config" / "realtime.yaml"
#: paper.yaml made stable at 1 kHz (the paper's lambda diverges there), one RK4 step per period.
PAPER_SAMPLED = ["adaptive_controller.lambda=0.1", "plant_sim.physics_rate_hz=2000.0"]


def base_configs():
    yield "paper", apply_overrides(load_config(PAPER), PAPER_SAMPLED)
    if REALTIME.is_file():  # config/realtime.yaml: the sampled-data design (other options of the controller)
        yield "realtime", load_config(REALTIME)


CONFIGS = dict(base_configs())


def campaign_scenarios(cfg, controller, n, seed=3, duration=2.0, **spec_kw):
    spec = CampaignSpec(n, seed, 1000.0, duration, onset_s=(0.4, min(1.2, duration / 2)), **spec_kw).validated()
    cfgs = [scenario_config(cfg, spec, draw_scenario(spec, i)) for i in range(n)]
    return spec, cfgs


@pytest.mark.slow
@pytest.mark.parametrize("config", list(CONFIGS))
@pytest.mark.parametrize("controller", ["adaptive", "lqr_i"])
def test_batch_of_one_is_run_sampled(config, controller):
    cfg = apply_overrides(CONFIGS[config], ["plant_sim.duration_s=2.0", "fault_injector.faults.paper_bias.start_s=0.5",
                                            "plant_sim.omega=[1.2,0.8]"])
    single = run_sampled(build_scenario(cfg, controller, mode="sampled"), 1000.0)
    res = run_batch([build_scenario(cfg, controller, mode="sampled")], 1000.0, record=True)
    assert single.ok and res.status_text(0) == "completed"
    assert_same_trajectory(single, res.trajectory(0))


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["adaptive", "lqr_i"])
def test_batch_of_several_equals_each_run_alone(controller):
    cfg = CONFIGS.get("realtime", CONFIGS["paper"])
    _, cfgs = campaign_scenarios(cfg, controller, 6)
    kinds = {next(iter(c["fault_injector"]["faults"])) for c in cfgs}
    assert len(kinds) >= 3  # the draws mix fault kinds (and references)
    res = run_batch([build_scenario(c, controller, mode="sampled") for c in cfgs], 1000.0, record=True)
    for i, c in enumerate(cfgs):
        assert_same_trajectory(run_sampled(build_scenario(c, controller, mode="sampled"), 1000.0), res.trajectory(i))


def test_batch_with_quantisation_noise_and_saturation_equals_each_run_alone():
    cfg = apply_overrides(CONFIGS["paper"], [
        "plant_sim.quantization=true", "plant_sim.noise_std=[1.0e-4,1.0e-4,1.0e-3,1.0e-3]",
        "plant_sim.saturation=true", "plant_sim.voltage_limit_v=[60.0,40.0]"])
    _, cfgs = campaign_scenarios(cfg, "lqr_i", 3, duration=1.0)
    assert len({c["plant_sim"]["seed"] for c in cfgs}) == 3  # one noise seed per scenario
    res = run_batch([build_scenario(c, "lqr_i", mode="sampled") for c in cfgs], 1000.0, record=True)
    for i, c in enumerate(cfgs):
        alone = run_sampled(build_scenario(c, "lqr_i", mode="sampled"), 1000.0)
        assert_same_trajectory(alone, res.trajectory(i))
        assert np.any(alone.y != alone.x)  # the noise was really on


# ----------------------------------------------------------------------------- faults
FAULT_SETS = [
    {},
    {"b": {"type": "sinusoidal_bias", "start_s": 0.3, "amplitude_v": [5.0, -5.0]}},
    {"b": {"type": "sinusoidal_bias", "actuators": ["yaw"], "start_s": 0.1, "end_s": 0.6,
           "amplitude_v": [2.0, 3.0], "frequency_rad_s": 7.0, "phase_rad": 0.4}},
    {"l": {"type": "loss_of_effectiveness", "start_s": 0.2, "rho": [0.3, 0.7]}},
    {"s": {"type": "stuck", "actuators": ["pitch"], "start_s": 0.25}},
    {"s": {"type": "stuck", "start_s": 0.25, "end_s": 0.5, "value_v": [1.5, -2.5]}},
    {"k": {"type": "bias_step", "actuators": ["yaw"], "start_s": 0.0, "bias_v": [9.0, -4.0]}},
    {"r": {"type": "direction_reversal", "actuators": ["yaw"], "start_s": 0.45}},
    {"d": {"type": "dropout", "actuators": ["pitch"], "start_s": 0.35, "end_s": 0.55}},
    # chains: order matters (stuck latches what the faults before it produced)
    {"a": {"type": "bias_step", "start_s": 0.1, "bias_v": [1.0, 2.0]},
     "b": {"type": "stuck", "actuators": ["yaw"], "start_s": 0.3, "end_s": 0.7, "order": 1},
     "c": {"type": "loss_of_effectiveness", "start_s": 0.5, "rho": [0.5, 0.25], "order": 2}},
    {"z": {"type": "direction_reversal", "start_s": 0.2},
     "y": {"type": "sinusoidal_bias", "start_s": 0.4, "order": -1}},
]


def test_the_fault_onset_is_the_first_sample_with_a_fault_active():
    sets = [faultset_from_config({"faults": f}) for f in FAULT_SETS]
    kinds = {ft.kind for fs in sets for ft in fs.faults}
    assert kinds == {"sinusoidal_bias", "loss_of_effectiveness", "stuck", "bias_step", "direction_reversal", "dropout"}
    t = np.arange(900) * 1e-3
    first = [next((k for k, tk in enumerate(t) if fs.active(tk)), t.size) for fs in sets]
    assert [fs.onset_index(t) for fs in sets] == first
    assert t.size in first  # a set whose faults all start after the run


# ----------------------------------------------------------------------------- divergence
def test_diverging_row_stops_like_run_sampled_and_others_are_unaffected():
    cfg = apply_overrides(CONFIGS["paper"], ["plant_sim.duration_s=1.5"])
    good = apply_overrides(cfg, ["fault_injector.faults.paper_bias.start_s=0.5"])
    bad = apply_overrides(cfg, ["fault_injector.faults={kick: {type: bias_step, start_s: 0.3, bias_v: [4000.0, 0.0]}}"])
    other = apply_overrides(good, ["plant_sim.omega=[0.8,1.3]", "reference.amplitude_deg=[5.0,8.0]"])
    cfgs = [good, bad, other]
    res = run_batch([build_scenario(c, "adaptive", mode="sampled") for c in cfgs], 1000.0, record=True)
    alone = [run_sampled(build_scenario(c, "adaptive", mode="sampled"), 1000.0) for c in cfgs]
    assert [a.status for a in alone] == ["completed", "state_bounds", "completed"]
    for i in range(3):
        assert_same_trajectory(alone[i], res.trajectory(i))
    assert 0.3 < res.stopped_at_s[1] < 0.6 and f"t={res.stopped_at_s[1]:.4f} s" in alone[1].message
    assert np.isnan(res.stopped_at_s[[0, 2]]).all()
    assert np.isfinite(res.rms_post_deg[[0, 2]]).all()


class _NaNAfter(Controller):
    """A test controller: gravity feedforward on pitch, but NaN once yd_dot on pitch falls
    below a threshold (so rows with other references fail at other times)."""

    name = "nan_after"
    state_names = ("s",)

    def rhs(self, t, x, ref, c):
        vp = gravity_voltage(x[..., 0], PAPER_PARAMS)
        u = np.stack([vp, np.zeros_like(vp)], axis=-1)
        return np.where(ref.yd_dot[..., :1] < 0.12, np.nan, u), np.ones_like(c)


def test_non_finite_command_stops_the_row_without_recording_it():
    cfg = apply_overrides(CONFIGS["paper"], ["plant_sim.duration_s=1.2"])
    scns = []
    for amp in (10.0, 8.0, 14.0):  # yd_dot = A cos t drops below the threshold at different times
        s = build_scenario(apply_overrides(cfg, [f"reference.amplitude_deg=[{amp},15.0]"]), "lqr", mode="sampled")
        scns.append(Scenario(s.plant, _NaNAfter(), s.reference, s.faults, s.duration_s))
    res = run_batch(scns, 1000.0, record=True)
    for i, s in enumerate(scns):
        alone = run_sampled(Scenario(s.plant, _NaNAfter(), s.reference, s.faults, s.duration_s), 1000.0)
        assert alone.status == "non_finite" and res.status_text(i) == "non_finite"
        assert_same_trajectory(alone, res.trajectory(i))
        assert f"t={res.stopped_at_s[i]:.4f} s" in alone.message
    assert res.status_text(1) == "non_finite" and res.samples[1] < res.samples[0] < res.samples[2]


# ----------------------------------------------------------------------------- metrics
@pytest.mark.slow
def test_streamed_metrics_equal_analysis_metrics_of_the_bag(tmp_path):
    cfg = apply_overrides(CONFIGS["paper"], [])
    spec, cfgs = campaign_scenarios(cfg, "adaptive", 4, seed=11, duration=2.5)
    cfgs.append(apply_overrides(cfgs[0], [  # and one that diverges
        "fault_injector.faults={kick: {type: bias_step, start_s: 1.6, bias_v: [4000.0, 0.0]}}"]))
    scns = [build_scenario(c, "adaptive", mode="sampled") for c in cfgs]
    res = run_batch(scns, 1000.0)
    assert res.status_text(4) == "state_bounds"
    for i, c in enumerate(cfgs):
        scn = build_scenario(c, "adaptive", mode="sampled")
        bag = tmp_path / f"run{i}"
        write_trajectory(run_sampled(scn, 1000.0), scn, bag)
        m = metrics(load_run(bag))
        assert m["status"] == res.status_text(i) and m["samples"] == res.samples[i]
        onset = np.nan if m["fault_onset_s"] is None else m["fault_onset_s"]  # None: no sample with a fault
        assert onset == pytest.approx(res.onset_s[i], abs=1e-12, nan_ok=True)
        for j, axis in enumerate(AXES):
            for w in ("pre", "post"):
                win = m["axes"][axis][w] or {"samples": 0, "rmse_deg": np.nan, "max_abs_deg": np.nan}  # None: no fault
                assert win["samples"] == getattr(res, f"samples_{w}")[i]
                for key, name in (("rmse_deg", "rms"), ("max_abs_deg", "max")):
                    want = getattr(res, f"{name}_{w}_deg")[i, j]
                    assert win[key] == pytest.approx(want, rel=1e-12, abs=1e-15, nan_ok=True), (i, axis, w, key)
            assert m["voltage_cmd"][("Vp", "Vy")[j]]["peak_v"] == pytest.approx(res.peak_u_v[i, j], rel=1e-12)


# ----------------------------------------------------------------------------- shared parts
@pytest.mark.parametrize(("controller", "override", "where"), [
    ("adaptive", "adaptive_controller.k1=[20.0,25.0]", "controller.gains.k1"),
    ("adaptive", "adaptive_controller.rbf_width=0.6", "controller.rbf."),
    ("adaptive", "adaptive_controller.kappa0=0.5", "controller._c0"),
    ("conventional", "adaptive_controller.printed_signs=true", "controller.printed_signs"),
    ("lqr_i", "lqr_controller.qi=[100.0,150.0,100.0,200.0,50.0,50.0]", "controller._gains"),
    ("lqr", "lqr_controller.param_set=quanser", "controller.params"),
])
def test_batch_refuses_scenarios_whose_controller_sections_differ(controller, override, where):
    cfg = apply_overrides(CONFIGS["paper"], ["plant_sim.duration_s=0.2"])
    other = apply_overrides(cfg, ["plant_sim.omega=[-1.0,0.9]", "reference.amplitude_deg=[5.0,8.0]"])
    same = [build_scenario(c, controller, mode="sampled") for c in (cfg, other, cfg)]  # built separately
    assert run_batch(same, 1000.0).n == 3  # equal sections: one batch
    differing = same[:2] + [build_scenario(apply_overrides(cfg, [override]), controller, mode="sampled")]
    with pytest.raises(ValueError, match=rf"scenario 2's {controller} controller differs from scenario 0's in "
                                         rf"{where.replace('.', '[.]')}.*\(adaptive_controller or lqr_controller\)"):
        run_batch(differing, 1000.0)


def test_batch_refuses_another_plant_model_controller_type_or_duration():
    cfg = apply_overrides(CONFIGS["paper"], ["plant_sim.duration_s=0.2"])
    a = build_scenario(cfg, "lqr_i", mode="sampled")
    with pytest.raises(ValueError, match="scenario 1 has another plant physics_rate_hz than scenario 0"):
        run_batch([a, build_scenario(apply_overrides(cfg, ["plant_sim.physics_rate_hz=4000.0"]), "lqr_i", mode="sampled")], 1000.0)
    with pytest.raises(ValueError, match=r"scenario 1 has another controller than scenario 0 \(lqr vs lqr_i\)"):
        run_batch([a, build_scenario(cfg, "lqr", mode="sampled")], 1000.0)
    with pytest.raises(ValueError, match="scenario 1 has another duration than scenario 0"):
        run_batch([a, build_scenario(cfg, "lqr_i", mode="sampled", duration_s=0.3)], 1000.0)
