"""Tests of heli_reference: exact derivatives, the paper's sine, shapes and config errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from heli_common.errors import ConfigError
from heli_reference import REFERENCE_TYPES, reference_from_config, schroeder_phases

DEG = math.pi / 180.0

# One config per type, with blends short enough that the test times cross several of them.
CONFIGS = {
    "sine": {"type": "sine", "amplitude_deg": [10.0, -7.0], "frequency_rad_s": [1.0, 2.5],
             "phase_rad": [0.3, -1.0], "offset_deg": [2.0, -3.0]},
    "step": {"type": "step", "amplitude_deg": [10.0, -15.0], "offset_deg": [1.0, 2.0],
             "step_time_s": 1.0, "rise_time_s": 0.7},
    "square": {"type": "square", "amplitude_deg": [10.0, 15.0], "period_s": 3.0,
               "offset_deg": [0.5, -0.5], "rise_time_s": 0.4},
    "multisine": {"type": "multisine", "amplitude_deg": [3.0, 4.0],
                  "frequencies_rad_s": [0.5, 1.3, 2.9, 4.1], "offset_deg": [1.0, 0.0]},
    "chirp": {"type": "chirp", "amplitude_deg": [10.0, 15.0], "f0_hz": 0.1, "f1_hz": 0.8,
              "duration_s": 4.0, "offset_deg": [0.0, 1.0]},
}

# Where yd'' is not smooth: yd''' jumps at both ends of each quintic blend, and the
# chirp's yd'' itself jumps at t = 0 and t = duration_s.
H = 1e-5
KINKS = {
    "step": [1.0, 1.7],
    "square": [k * 1.5 + d for k in range(-1, 7) for d in (0.0, 0.4)],
    "chirp": [0.0, 4.0],
}
# Mid-blend times of the square wave (the step's are covered by the random times).
EXTRA_T = {"square": [0.2, 1.7, 3.2, 6.2]}


def sample_times(kind: str) -> np.ndarray:
    """Random times, plus times just either side of (not straddling) every kink."""
    rng = np.random.default_rng(1)
    near = [k + d for k in KINKS.get(kind, []) for d in (-2 * H, 2 * H)]
    return np.concatenate([rng.uniform(-1.0, 8.0, 200), near, EXTRA_T.get(kind, [])])


def test_reference_types_listed() -> None:
    assert REFERENCE_TYPES == ("sine", "step", "square", "multisine", "chirp")
    assert set(CONFIGS) == set(REFERENCE_TYPES)


@pytest.mark.parametrize("kind", REFERENCE_TYPES)
def test_derivatives_match_central_differences(kind: str) -> None:
    ref = reference_from_config(CONFIGS[kind])
    t = sample_times(kind)
    h = H
    y, yd, ydd = ref(t)
    yp, ydp, _ = ref(t + h)
    ym, ydm, _ = ref(t - h)
    fd1 = (yp - ym) / (2 * h)
    fd2 = (ydp - ydm) / (2 * h)
    np.testing.assert_allclose(yd, fd1, rtol=0, atol=1e-7)
    # A stencil straddling a kink of yd'' has an O(h) error; the sample times avoid that.
    kinks = np.array(KINKS.get(kind, [np.inf]))
    assert np.min(np.abs(t[:, None] - kinks[None, :])) > h
    np.testing.assert_allclose(ydd, fd2, rtol=0, atol=1e-6)
    # The test is not vacuous: every signal moves at the sample times.
    assert np.max(np.abs(yd)) > 0.05 and np.max(np.abs(ydd)) > 0.05


@pytest.mark.parametrize("kind", REFERENCE_TYPES)
def test_integrating_derivatives_recovers_signal(kind: str) -> None:
    """A global check: yd' integrates to yd, yd'' integrates to yd' (trapezoid, fine grid)."""
    ref = reference_from_config(CONFIGS[kind])
    # Restart at the chirp's yd'' jumps, where the trapezoid rule is only first order.
    cuts = [-0.5, 0.0, 4.0, 7.5] if kind == "chirp" else [-0.5, 7.5]
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        t = np.linspace(lo + 1e-12, hi - 1e-12, 80_001)
        y, yd, ydd = ref(t)
        dt = np.diff(t)[:, None]
        zero = np.zeros((1, 2))
        y_int = y[0] + np.concatenate([zero, np.cumsum(0.5 * (yd[1:] + yd[:-1]) * dt, 0)])
        yd_int = yd[0] + np.concatenate([zero, np.cumsum(0.5 * (ydd[1:] + ydd[:-1]) * dt, 0)])
        np.testing.assert_allclose(y_int, y, atol=1e-7)
        np.testing.assert_allclose(yd_int, yd, atol=1e-6)


@pytest.mark.parametrize("kind", ["step", "square"])
def test_blends_are_c2_continuous(kind: str) -> None:
    ref = reference_from_config(CONFIGS[kind])
    edges = [1.0, 1.7] if kind == "step" else [0.4, 1.5, 1.9, 3.0, 3.4]
    eps = 1e-9
    for e in edges:
        lo, hi = ref(e - eps), ref(e + eps)
        for a, b in zip(lo, hi):
            np.testing.assert_allclose(a, b, atol=1e-6)


def test_paper_sine_default() -> None:
    ref = reference_from_config({"type": "sine"})
    assert ref.kind == "sine"
    amp = np.array([10.0, 15.0]) * DEG
    for t in [0.0, 0.7, math.pi / 2, 3.0, 12.345]:
        y, yd, ydd = ref(t)
        np.testing.assert_allclose(y, amp * math.sin(t), atol=1e-15)
        np.testing.assert_allclose(yd, amp * math.cos(t), atol=1e-15)
        np.testing.assert_allclose(ydd, -amp * math.sin(t), atol=1e-15)
    y, yd, ydd = ref(math.pi / 2)
    np.testing.assert_allclose(y, [10 * math.pi / 180, 15 * math.pi / 180], rtol=1e-15)
    # An empty or missing config is the paper's sine too.
    for cfg in ({}, None):
        np.testing.assert_array_equal(reference_from_config(cfg)(1.1)[0], ref(1.1)[0])


def test_step_values() -> None:
    ref = reference_from_config({"type": "step", "amplitude_deg": [10.0, -20.0],
                                 "offset_deg": [1.0, 2.0], "step_time_s": 2.0,
                                 "rise_time_s": 1.0})
    y, yd, ydd = ref(np.array([0.0, 2.0, 2.5, 3.0, 10.0]))
    np.testing.assert_allclose(y[:, 0] / DEG, [1.0, 1.0, 6.0, 11.0, 11.0], atol=1e-12)
    np.testing.assert_allclose(y[:, 1] / DEG, [2.0, 2.0, -8.0, -18.0, -18.0], atol=1e-12)
    # Peak velocity of the minimum-jerk blend is 15/8 A / T at mid-rise; zero at both ends.
    np.testing.assert_allclose(yd[2] / DEG, [10 * 15 / 8, -20 * 15 / 8], rtol=1e-12)
    np.testing.assert_allclose(yd[[0, 1, 3, 4]], 0.0, atol=1e-15)
    np.testing.assert_allclose(ydd[[0, 1, 2, 3, 4]], 0.0, atol=1e-12)


def test_square_values() -> None:
    ref = reference_from_config({"type": "square", "amplitude_deg": [10.0, 15.0],
                                 "period_s": 4.0, "offset_deg": [1.0, 0.0],
                                 "rise_time_s": 0.5})
    t = np.array([0.0, 0.25, 0.5, 1.9, 2.0, 2.25, 2.5, 3.9, 4.0, 4.6, -1.0])
    y = ref(t)[0] / DEG
    np.testing.assert_allclose(y[:, 0], [-9, 1, 11, 11, 11, 1, -9, -9, -9, 11, -9], atol=1e-9)
    np.testing.assert_allclose(y[:, 1], [-15, 0, 15, 15, 15, 0, -15, -15, -15, 15, -15],
                               atol=1e-9)


def test_multisine_uses_schroeder_phases() -> None:
    w = [0.5, 1.3, 2.9]
    ref = reference_from_config({"type": "multisine", "amplitude_deg": [2.0, 3.0],
                                 "frequencies_rad_s": w})
    phi = schroeder_phases(3)
    np.testing.assert_allclose(phi, [0.0, -2 * math.pi / 3, -2 * math.pi])
    t = 1.7
    expect = sum(math.sin(wk * t + pk) for wk, pk in zip(w, phi))
    np.testing.assert_allclose(ref(t)[0], np.array([2.0, 3.0]) * DEG * expect, rtol=1e-13)


def test_chirp_frequency_sweep_and_continuation() -> None:
    ref = reference_from_config({"type": "chirp", "amplitude_deg": [10.0, 10.0],
                                 "f0_hz": 0.2, "f1_hz": 1.0, "duration_s": 5.0})
    # Hand-derived phase: f(t) = 0.2 + 0.16 t Hz on [0, 5], then 1 Hz.
    a = 10.0 * DEG
    for t in [0.0, 1.0, 2.5, 5.0, 7.0]:
        tc = min(max(t, 0.0), 5.0)
        phi = 2 * math.pi * (0.2 * tc + 0.5 * 0.16 * tc * tc + 1.0 * max(t - 5.0, 0.0))
        dphi = 2 * math.pi * (0.2 + 0.16 * tc)
        y, yd, _ = ref(t)
        np.testing.assert_allclose(y, a * math.sin(phi), atol=1e-14)
        np.testing.assert_allclose(yd, a * math.cos(phi) * dphi, atol=1e-13)
    # After the sweep the signal is a pure sine at f1: period 1 s.
    np.testing.assert_allclose(ref(6.3)[0], ref(7.3)[0], atol=1e-12)


@pytest.mark.parametrize("kind", REFERENCE_TYPES)
def test_vectorised_equals_scalar_and_shapes(kind: str) -> None:
    ref = reference_from_config(CONFIGS[kind])
    t = sample_times(kind)[:40]
    vec = ref(t)
    for out in vec:
        assert out.shape == (t.size, 2)
    for i, ti in enumerate(t):
        scalar = ref(float(ti))
        for a, b in zip(scalar, vec):
            assert a.shape == (2,)
            np.testing.assert_allclose(a, b[i], rtol=1e-14, atol=1e-15)
    grid = ref(t.reshape(4, 10))
    assert grid[0].shape == (4, 10, 2)
    np.testing.assert_allclose(grid[2].reshape(40, 2), vec[2], rtol=1e-14, atol=1e-15)


def test_outputs_are_fresh_arrays() -> None:
    ref = reference_from_config({"type": "step"})
    y, _, _ = ref(0.0)
    y += 1.0
    np.testing.assert_array_equal(ref(0.0)[0], [0.0, 0.0])


@pytest.mark.parametrize(
    ("cfg", "match"),
    [
        ({"type": "sin"}, r"reference\.type: expected one of sine, step, square, multisine, "
                          r"chirp, got 'sin'"),
        ({"type": "sine", "amplitud_deg": [1, 2]},
         r"reference\.amplitud_deg: unknown key 'amplitud_deg'; valid keys are: amplitude_deg, "
         r"frequency_rad_s, offset_deg, phase_rad, type"),
        ({"type": "step", "period_s": 3.0}, r"reference\.period_s: unknown key.*rise_time_s"),
        ({"frequency_rad_s": [1, -1]},
         r"reference\.frequency_rad_s: expected 2 positive finite numbers, got \[1, -1\]"),
        ({"frequency_rad_s": [1.0]}, r"reference\.frequency_rad_s: expected 2 positive"),
        ({"amplitude_deg": [1.0, float("nan")]}, r"reference\.amplitude_deg: .*non-finite"),
        ({"amplitude_deg": "10"}, r"reference\.amplitude_deg: expected 2 finite numbers"),
        ({"type": "step", "rise_time_s": 0.0}, r"reference\.rise_time_s: expected a positive"),
        ({"type": "step", "step_time_s": float("inf")}, r"reference\.step_time_s: .*finite"),
        ({"type": "square", "period_s": 2.0, "rise_time_s": 1.0},
         r"reference\.rise_time_s: expected a number < period_s / 2 = 1, got 1"),
        ({"type": "square", "period_s": -1.0}, r"reference\.period_s: expected a positive"),
        ({"type": "multisine", "frequencies_rad_s": []},
         r"reference\.frequencies_rad_s: expected a list of positive finite numbers"),
        ({"type": "multisine", "frequencies_rad_s": [1.0, 0.0]},
         r"reference\.frequencies_rad_s: expected a list of positive"),
        ({"type": "chirp", "duration_s": 0}, r"reference\.duration_s: expected a positive"),
        ({"type": "chirp", "f0_hz": -0.1}, r"reference\.f0_hz: expected a non-negative"),
        ({"type": "chirp", "f1_hz": True}, r"reference\.f1_hz: expected a number, got True"),
        ([1, 2], r"reference: expected a mapping"),
    ],
)
def test_config_errors(cfg: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        reference_from_config(cfg)  # type: ignore[arg-type]


def test_config_section_and_extra_keys() -> None:
    with pytest.raises(ConfigError, match=r"^ref_node\.frequency_rad_s: "):
        reference_from_config({"frequency_rad_s": [0, 1]}, section="ref_node")
    with pytest.raises(ConfigError, match=r"reference\.rate_hz: unknown key"):
        reference_from_config({"rate_hz": 100.0})
    ref = reference_from_config({"rate_hz": 100.0}, extra_keys=["rate_hz"])
    assert ref.kind == "sine"


def test_config_accepts_ints_and_tuples() -> None:
    ref = reference_from_config({"type": "sine", "amplitude_deg": (10, 15),
                                 "frequency_rad_s": [1, 1]})
    np.testing.assert_allclose(ref(1.0)[0], np.array([10.0, 15.0]) * DEG * math.sin(1.0))
