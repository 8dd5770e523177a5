"""Tests of heli_faults: the paper's eq. (9) fault, every fault type, composition and config."""

from __future__ import annotations

import math

import numpy as np
import pytest

from heli_common.errors import ConfigError
from heli_faults import (
    FAULT_TYPES,
    BiasStep,
    DirectionReversal,
    Dropout,
    FaultSet,
    LossOfEffectiveness,
    SinusoidalBias,
    Stuck,
    faultset_from_config,
)

PAPER = {
    "faults": {
        "paper_bias": {
            "type": "sinusoidal_bias",
            "actuators": ["pitch", "yaw"],
            "start_s": 5.0,
            "amplitude_v": [5.0, -5.0],
            "frequency_rad_s": 1.0,
            "phase_rad": 0.0,
        }
    }
}


def one(fault_type: str, **params: object) -> FaultSet:
    return faultset_from_config({"faults": {"f": {"type": fault_type, **params}}})


def test_fault_types_listed() -> None:
    assert FAULT_TYPES == (
        "sinusoidal_bias",
        "loss_of_effectiveness",
        "stuck",
        "bias_step",
        "direction_reversal",
        "dropout",
    )


# --- the paper's fault, eq. (9) -------------------------------------------------------------


def test_paper_fault_values() -> None:
    fs = faultset_from_config(PAPER)
    u = np.array([1.5, -0.5])
    np.testing.assert_array_equal(fs.apply(4.99, u), u)  # f_u = 0 for t < 5
    np.testing.assert_allclose(fs.apply(5.0, u), u + [5 * math.cos(5.0), -5 * math.cos(5.0)],
                               rtol=1e-15)
    np.testing.assert_allclose(fs.apply(2 * math.pi, u), u + [5.0, -5.0], rtol=1e-15)
    np.testing.assert_allclose(fs.apply(3 * math.pi, u), u + [-5.0, 5.0], rtol=1e-15)
    assert fs.active(4.99) == [] and fs.active(5.0) == ["paper_bias"]
    assert fs.breakpoints() == [5.0]
    assert fs.names == ("paper_bias",)


def test_paper_defaults_are_the_papers_values() -> None:
    fs = faultset_from_config({"faults": {"b": {"type": "sinusoidal_bias", "start_s": 5.0}}})
    fs_explicit = faultset_from_config(PAPER)
    for t in [0.0, 4.999, 5.0, 7.3, 19.9]:
        np.testing.assert_array_equal(fs.apply(t, [0.0, 0.0]), fs_explicit.apply(t, [0.0, 0.0]))
    # Bias uses absolute time, not time since onset (as the paper's f_u).
    np.testing.assert_allclose(fs.apply(7.3, [0.0, 0.0]), [5 * math.cos(7.3), -5 * math.cos(7.3)])


def test_sinusoidal_bias_frequency_phase_and_mask() -> None:
    fs = one("sinusoidal_bias", actuators=["yaw"], amplitude_v=[2.0, 3.0], frequency_rad_s=2.0,
             phase_rad=0.5)
    t = 1.2
    np.testing.assert_allclose(fs.apply(t, [1.0, 1.0]), [1.0, 1.0 + 3.0 * math.cos(2.9)])


# --- each type --------------------------------------------------------------------------------


def test_loss_of_effectiveness() -> None:
    fs = one("loss_of_effectiveness", rho=[0.25, 0.6], start_s=1.0, end_s=2.0)
    u = np.array([4.0, -10.0])
    np.testing.assert_array_equal(fs.apply(0.999, u), u)
    np.testing.assert_allclose(fs.apply(1.0, u), [1.0, -6.0])
    np.testing.assert_allclose(fs.apply(1.999, u), [1.0, -6.0])
    np.testing.assert_array_equal(fs.apply(2.0, u), u)  # end_s is exclusive


def test_bias_step() -> None:
    fs = one("bias_step", bias_v=[0.5, -2.0], start_s=3.0)
    np.testing.assert_array_equal(fs.apply(2.0, [1.0, 1.0]), [1.0, 1.0])
    np.testing.assert_allclose(fs.apply(3.0, [1.0, 1.0]), [1.5, -1.0])
    np.testing.assert_allclose(fs.apply(1e9, [1.0, 1.0]), [1.5, -1.0])  # never ends


def test_direction_reversal() -> None:
    fs = one("direction_reversal", start_s=2.0, actuators=["pitch"])
    np.testing.assert_array_equal(fs.apply(1.0, [3.0, 4.0]), [3.0, 4.0])
    np.testing.assert_array_equal(fs.apply(2.0, [3.0, 4.0]), [-3.0, 4.0])


def test_dropout() -> None:
    fs = one("dropout", start_s=1.0, end_s=1.5, actuators=["yaw"])
    np.testing.assert_array_equal(fs.apply(1.2, [3.0, 4.0]), [3.0, 0.0])
    np.testing.assert_array_equal(fs.apply(1.2, [3.0, np.inf]), [3.0, 0.0])  # exactly zero
    np.testing.assert_array_equal(fs.apply(1.5, [3.0, 4.0]), [3.0, 4.0])


def test_stuck_latches_input_at_onset_then_releases() -> None:
    fs = one("stuck", start_s=1.0, end_s=3.0, actuators=["pitch"])
    np.testing.assert_array_equal(fs.apply(0.5, [7.0, 1.0]), [7.0, 1.0])
    np.testing.assert_array_equal(fs.apply(1.0, [2.0, 1.0]), [2.0, 1.0])  # latches 2.0
    np.testing.assert_array_equal(fs.apply(1.5, [9.0, 8.0]), [2.0, 8.0])
    np.testing.assert_array_equal(fs.apply(2.999, [-9.0, -8.0]), [2.0, -8.0])
    np.testing.assert_array_equal(fs.apply(3.0, [-9.0, -8.0]), [-9.0, -8.0])  # released
    # The latch is kept until reset(), even if time goes back into the window ...
    np.testing.assert_array_equal(fs.apply(2.0, [5.0, 5.0]), [2.0, 5.0])
    # ... and reset() clears it: the next call inside the window latches afresh.
    fs.reset()
    np.testing.assert_array_equal(fs.apply(2.0, [5.0, 5.0]), [5.0, 5.0])
    np.testing.assert_array_equal(fs.apply(2.5, [6.0, 6.0]), [5.0, 6.0])


def test_stuck_latches_first_call_even_after_start() -> None:
    fs = one("stuck", start_s=1.0)
    fs.apply(0.9, [1.0, 1.0])
    np.testing.assert_array_equal(fs.apply(1.37, [3.0, -3.0]), [3.0, -3.0])
    np.testing.assert_array_equal(fs.apply(4.0, [0.0, 0.0]), [3.0, -3.0])


def test_stuck_forced_value() -> None:
    fs = one("stuck", start_s=1.0, value_v=[1.5, -2.5], actuators=["yaw"])
    np.testing.assert_array_equal(fs.apply(1.0, [9.0, 9.0]), [9.0, -2.5])
    np.testing.assert_array_equal(fs.apply(2.0, np.ones((3, 2))), [[1.0, -2.5]] * 3)


def test_stuck_latch_with_batched_u() -> None:
    fs = one("stuck", start_s=1.0)
    u0 = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(fs.apply(1.0, u0), u0)
    np.testing.assert_array_equal(fs.apply(2.0, np.zeros((3, 2))), u0)
    with pytest.raises(ValueError, match=r"latched a command of shape \(3, 2\).*shape \(4, 2\)"):
        fs.apply(2.0, np.zeros((4, 2)))
    fs.reset()
    np.testing.assert_array_equal(fs.apply(2.0, np.ones((4, 2))), np.ones((4, 2)))


# --- masks, shapes, composition ------------------------------------------------------------


@pytest.mark.parametrize(
    ("fault_type", "extra"),
    [
        ("sinusoidal_bias", {}),
        ("loss_of_effectiveness", {"rho": [0.5, 0.5]}),
        ("stuck", {"value_v": [9.0, 9.0]}),
        ("bias_step", {"bias_v": [1.0, 1.0]}),
        ("direction_reversal", {}),
        ("dropout", {}),
    ],
)
@pytest.mark.parametrize("actuator", ["pitch", "yaw"])
def test_actuator_mask_leaves_other_actuator_alone(
    fault_type: str, extra: dict, actuator: str
) -> None:
    fs = one(fault_type, actuators=[actuator], start_s=0.0, **extra)
    u = np.array([3.0, -2.0])
    out = fs.apply(0.5, u)
    hit, other = (0, 1) if actuator == "pitch" else (1, 0)
    assert out[other] == u[other]
    assert out[hit] != u[hit]
    both = one(fault_type, start_s=0.0, **extra).apply(0.5, u)
    assert both[hit] == out[hit]
    assert both[other] != u[other]


def test_batched_shape_matches_rowwise() -> None:
    cfg = {
        "faults": {
            "bias": {"type": "sinusoidal_bias", "start_s": 0.0},
            "loe": {"type": "loss_of_effectiveness", "rho": [0.5, 0.8], "order": 1},
            "rev": {"type": "direction_reversal", "actuators": ["yaw"], "order": 2},
        }
    }
    fs = faultset_from_config(cfg)
    u = np.array([[1.0, 2.0], [-3.0, 0.5], [0.0, 0.0]])
    out = fs.apply(1.3, u)
    assert out.shape == (3, 2)
    for i in range(3):
        np.testing.assert_allclose(out[i], fs.apply(1.3, u[i]))
    assert fs.apply(1.3, np.zeros((4, 5, 2))).shape == (4, 5, 2)


def test_apply_never_modifies_u_and_returns_new_array() -> None:
    cfg = {
        "faults": {
            "a": {"type": "bias_step", "bias_v": [1.0, 1.0]},
            "b": {"type": "loss_of_effectiveness", "rho": [0.5, 0.5]},
            "c": {"type": "dropout", "actuators": ["yaw"]},
            "d": {"type": "stuck", "actuators": ["pitch"]},
            "e": {"type": "direction_reversal"},
        }
    }
    fs = faultset_from_config(cfg)
    u = np.array([[1.0, 2.0], [3.0, 4.0]])
    before = u.copy()
    out = fs.apply(1.0, u)
    np.testing.assert_array_equal(u, before)
    assert out is not u
    out2 = FaultSet().apply(1.0, u)  # no faults: still a copy
    assert out2 is not u and np.array_equal(out2, u)
    out2 += 1.0
    np.testing.assert_array_equal(u, before)
    # Integer input gives a float result.
    assert FaultSet().apply(0.0, [1, 2]).dtype == np.float64


def test_composition_order_by_order_then_name() -> None:
    # bias then LoE: (u + 1) * 0.5;  LoE then bias: u * 0.5 + 1.
    base = {
        "zz_bias": {"type": "bias_step", "bias_v": [1.0, 1.0]},
        "aa_loe": {"type": "loss_of_effectiveness", "rho": [0.5, 0.5]},
    }
    by_name = faultset_from_config({"faults": base})
    assert by_name.names == ("aa_loe", "zz_bias")
    np.testing.assert_allclose(by_name.apply(0.0, [4.0, 4.0]), [3.0, 3.0])
    reordered = {
        "zz_bias": {**base["zz_bias"], "order": -1},
        "aa_loe": base["aa_loe"],
    }
    by_order = faultset_from_config({"faults": reordered})
    assert by_order.names == ("zz_bias", "aa_loe")
    np.testing.assert_allclose(by_order.apply(0.0, [4.0, 4.0]), [2.5, 2.5])
    assert [f.name for f in by_order.faults] == list(by_order.names)


def test_stuck_latches_its_own_input_in_the_chain() -> None:
    fs = faultset_from_config({"faults": {
        "bias": {"type": "bias_step", "bias_v": [10.0, 0.0]},
        "stk": {"type": "stuck", "start_s": 1.0, "order": 1},
    }})
    np.testing.assert_array_equal(fs.apply(1.0, [1.0, 2.0]), [11.0, 2.0])
    np.testing.assert_array_equal(fs.apply(2.0, [0.0, 0.0]), [11.0, 2.0])


def test_latch_is_not_aliased_to_later_faults_or_the_output() -> None:
    fs = faultset_from_config({"faults": {
        "stk": {"type": "stuck", "start_s": 1.0},
        "bias": {"type": "bias_step", "bias_v": [10.0, 10.0], "order": 1},
    }})
    out = fs.apply(1.0, [1.0, 2.0])
    np.testing.assert_array_equal(out, [11.0, 12.0])
    out[:] = -100.0  # the caller reuses the returned array
    np.testing.assert_array_equal(fs.apply(2.0, [0.0, 0.0]), [11.0, 12.0])
    np.testing.assert_array_equal(fs.faults[0].latched, [1.0, 2.0])


def test_breakpoints_and_active() -> None:
    fs = faultset_from_config({"faults": {
        "a": {"type": "dropout", "start_s": 2.0, "end_s": 4.0},
        "b": {"type": "bias_step", "bias_v": [1.0, 1.0], "start_s": 4.0},
        "c": {"type": "direction_reversal", "start_s": 0.0, "end_s": float("inf")},
        "d": {"type": "stuck", "start_s": 1.0, "end_s": 2.0},
    }})
    assert fs.breakpoints() == [0.0, 1.0, 2.0, 4.0]
    assert fs.active(0.5) == ["c"]
    assert fs.active(1.0) == ["c", "d"]
    assert fs.active(2.0) == ["a", "c"]
    assert fs.active(4.0) == ["b", "c"]
    assert FaultSet().breakpoints() == [] and FaultSet().active(1.0) == []


def test_describe() -> None:
    fs = faultset_from_config({"faults": {
        **PAPER["faults"],
        "weak": {"type": "loss_of_effectiveness", "rho": [1.0, 0.5], "actuators": ["yaw"],
                 "order": 1},
        "stk": {"type": "stuck", "start_s": 10.0, "order": 2},
    }})
    u = np.array([1.0, 2.0])
    d = fs.describe(2 * math.pi, u)
    assert [e["name"] for e in d] == ["paper_bias", "weak", "stk"]
    bias, weak, stk = d
    assert bias == {
        "name": "paper_bias", "type": "sinusoidal_bias", "active": True,
        "actuators": ["pitch", "yaw"],
        "values": {"start_s": 5.0, "end_s": math.inf, "u_in_pitch_v": 1.0, "u_in_yaw_v": 2.0,
                   "u_out_pitch_v": 6.0, "u_out_yaw_v": -3.0, "f_pitch_v": 5.0,
                   "f_yaw_v": -5.0},
    }
    assert weak["active"] and weak["actuators"] == ["yaw"]
    assert weak["values"]["rho_yaw"] == 0.5 and weak["values"]["rho_pitch"] == 1.0
    assert weak["values"]["u_in_yaw_v"] == -3.0 and weak["values"]["u_out_yaw_v"] == -1.5
    assert not stk["active"] and math.isnan(stk["values"]["hold_pitch_v"])
    np.testing.assert_allclose(fs.apply(2 * math.pi, u), [6.0, -1.5])
    for e in d:
        assert all(isinstance(v, float) for v in e["values"].values())
    # describe() does not latch: the stuck fault still latches on the first apply().
    assert fs.describe(11.0, u)[2]["active"]
    first = fs.apply(11.0, [0.0, 0.0])  # latches the stuck fault's input (after bias and LoE)
    np.testing.assert_allclose(first, [5 * math.cos(11.0), -2.5 * math.cos(11.0)])
    np.testing.assert_allclose(fs.apply(12.0, [7.0, 8.0]), first)
    held = fs.describe(12.0, [3.0, 3.0])[2]["values"]
    assert (held["hold_pitch_v"], held["hold_yaw_v"]) == (first[0], first[1])
    assert (held["u_out_pitch_v"], held["u_out_yaw_v"]) == (first[0], first[1])
    with pytest.raises(ValueError, match=r"expected shape \(2,\)"):
        fs.describe(1.0, np.zeros((3, 2)))


def test_inactive_bias_describes_zero() -> None:
    d = faultset_from_config(PAPER).describe(1.0, [0.0, 0.0])[0]
    assert d["active"] is False and d["values"]["f_pitch_v"] == 0.0


def test_bad_u_shape() -> None:
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 2\)"):
        FaultSet().apply(0.0, np.zeros(3))
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 2\)"):
        FaultSet().apply(0.0, 1.0)


def test_direct_construction() -> None:
    fs = FaultSet([
        SinusoidalBias("paper", start_s=5.0),
        LossOfEffectiveness("l", rho=[0.5, 1.0], order=1),
        BiasStep("b", bias_v=[0.0, 1.0], order=2),
        DirectionReversal("r", actuators=["yaw"], order=3, start_s=100.0),
        Dropout("d", start_s=100.0),
        Stuck("s", start_s=100.0),
    ])
    assert len(fs) == 6
    np.testing.assert_allclose(fs.apply(2 * math.pi, [1.0, 1.0]), [3.0, -3.0])
    with pytest.raises(ConfigError, match="repeated: x"):
        FaultSet([Dropout("x"), Dropout("x", order=1)])


# --- config ------------------------------------------------------------------------------------


def test_empty_configs() -> None:
    for cfg in (None, {}, {"faults": {}}, {"faults": None}):
        fs = faultset_from_config(cfg)
        assert fs.faults == () and fs.names == ()
        np.testing.assert_array_equal(fs.apply(10.0, [1.0, 2.0]), [1.0, 2.0])


def test_flat_parameter_names() -> None:
    flat = {f"faults.paper_bias.{k}": v for k, v in PAPER["faults"]["paper_bias"].items()}
    fs = faultset_from_config(flat)
    np.testing.assert_allclose(fs.apply(2 * math.pi, [0.0, 0.0]), [5.0, -5.0])
    mixed = faultset_from_config({"faults": {"s": {"type": "stuck"}}, "faults.s.start_s": 3.0})
    assert mixed.faults[0].start_s == 3.0
    with pytest.raises(ConfigError, match=r"fault_injector\.faults\.s\.start_s: given twice"):
        faultset_from_config({"faults": {"s": {"type": "stuck", "start_s": 1.0}},
                              "faults.s.start_s": 3.0})


def test_extra_keys() -> None:
    with pytest.raises(ConfigError, match=r"fault_injector\.rate_hz: unknown key 'rate_hz'; "
                                          r"valid keys are: faults"):
        faultset_from_config({"rate_hz": 100.0})
    assert len(faultset_from_config({"rate_hz": 1.0, **PAPER}, extra_keys=["rate_hz"])) == 1


def bad(fault: dict) -> dict:
    return {"faults": {"paper_bias": fault}}


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        (bad({"type": "sinusoidal_bias", "amplitde_v": [5.0, -5.0]}),
         r"^fault_injector\.faults\.paper_bias\.amplitde_v: unknown key 'amplitde_v'; valid keys "
         r"are: actuators, amplitude_v, end_s, frequency_rad_s, order, phase_rad, start_s, type$"),
        (bad({"type": "dropout", "rho": [1.0, 1.0]}),
         r"paper_bias\.rho: unknown key 'rho'; valid keys are: actuators, end_s, order, "
         r"start_s, type$"),
        (bad({"start_s": 1.0}), r"paper_bias\.type: missing; expected one of sinusoidal_bias, "
                                r"loss_of_effectiveness, stuck, bias_step, direction_reversal"),
        (bad({"type": "bias"}), r"paper_bias\.type: expected one of sinusoidal_bias, .*got 'bias'"),
        (bad({"type": "dropout", "start_s": -1.0}),
         r"paper_bias\.start_s: expected a non-negative number"),
        (bad({"type": "dropout", "start_s": 5.0, "end_s": 5.0}),
         r"paper_bias\.end_s: expected a number > start_s = 5, got 5\.0"),
        (bad({"type": "dropout", "end_s": float("nan")}),
         r"paper_bias\.end_s: expected a finite number"),
        (bad({"type": "loss_of_effectiveness", "rho": [0.5, 1.5]}),
         r"paper_bias\.rho: expected 2 finite numbers in \[0\.0, 1\.0\], got \[0\.5, 1\.5\]"),
        (bad({"type": "loss_of_effectiveness", "rho": [-0.1, 0.5]}),
         r"paper_bias\.rho: expected 2 finite numbers in \[0\.0, 1\.0\]"),
        (bad({"type": "loss_of_effectiveness"}),
         r"paper_bias\.rho: missing; required for type loss_of_effectiveness"),
        (bad({"type": "bias_step"}), r"paper_bias\.bias_v: missing; required for type bias_step"),
        (bad({"type": "bias_step", "bias_v": [1.0]}), r"paper_bias\.bias_v: expected 2 finite"),
        (bad({"type": "sinusoidal_bias", "amplitude_v": [5.0, float("inf")]}),
         r"paper_bias\.amplitude_v: expected 2 finite numbers, got non-finite"),
        (bad({"type": "sinusoidal_bias", "frequency_rad_s": -1.0}),
         r"paper_bias\.frequency_rad_s: expected a non-negative number"),
        (bad({"type": "sinusoidal_bias", "phase_rad": "0"}),
         r"paper_bias\.phase_rad: expected a number, got '0'"),
        (bad({"type": "stuck", "value_v": [1.0, 2.0, 3.0]}), r"paper_bias\.value_v: expected 2"),
        (bad({"type": "dropout", "actuators": ["pitch", "roll"]}),
         r"paper_bias\.actuators\[1\]: expected one of pitch, yaw, got 'roll'"),
        (bad({"type": "dropout", "actuators": []}),
         r"paper_bias\.actuators: expected a non-empty list of pitch and/or yaw"),
        (bad({"type": "dropout", "actuators": ["yaw", "yaw"]}),
         r"paper_bias\.actuators: expected each of pitch, yaw at most once"),
        (bad({"type": "dropout", "order": 1.5}), r"paper_bias\.order: expected an integer"),
        (bad("dropout"), r"fault_injector\.faults\.paper_bias: expected a group of parameters"),
        ({"faults": [{"type": "dropout"}]}, r"fault_injector\.faults: expected a group of named"),
        ({"faults": {"2bad": {"type": "dropout"}}}, r"fault_injector\.faults\.2bad: expected a "
                                                    r"fault name"),
        ({"fault": {}}, r"fault_injector\.fault: unknown key 'fault'; valid keys are: faults"),
        ("faults", r"fault_injector: expected a mapping"),
    ],
)
def test_config_errors(cfg: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        faultset_from_config(cfg)  # type: ignore[arg-type]


def test_config_section_prefix() -> None:
    with pytest.raises(ConfigError, match=r"^fi\.faults\.x\.rho: "):
        faultset_from_config({"faults": {"x": {"type": "loss_of_effectiveness", "rho": 2}}},
                             section="fi")


def test_single_actuator_string_and_end_inf_accepted() -> None:
    fs = one("bias_step", bias_v=[1.0, 1.0], actuators="yaw", end_s=float("inf"))
    assert fs.faults[0].actuators == ("yaw",)
    assert fs.breakpoints() == [0.0]
