"""The rig's core without ROS: the emulated card (stepping on reads, quantised counts,
saturated outputs, the watchdog), the HIL backend on it, the encoders' zeroing and rates,
the guard (arming, e-stop, soft stops, protective limits), and backend quanser_hil without
Quanser's package."""

from __future__ import annotations

import time

import numpy as np
import pytest

from heli_2dof.sim.config import load_config
from heli_common.errors import ConfigError
from heli_rig.backend import BackendUnavailable, ChannelMap, HilBackend, load_quanser_hil
from heli_rig.config import RIG_PARAMS, build_rig
from heli_rig.emulator import Card, HILError, hil_class
from heli_sim.plant import PLANT_KEYS, plant_from_config
from test.helpers import ROOT

QUANSER = ROOT / "config" / "quanser.yaml"
RATE_HZ = 500.0


def quanser_section(**over) -> dict:
    sec = {k: v for k, v in load_config(QUANSER)["plant_sim"].items() if k in PLANT_KEYS}
    sec.update(control_rate_hz=RATE_HZ, **over)
    return sec


def rig_values(**over) -> dict:
    v = {p.name: p.parse(p.name, p.default) for p in RIG_PARAMS}
    v.update(over)
    return v


def make_rig(**over):
    sec = quanser_section()
    plant = plant_from_config(sec)
    return build_rig(rig_values(**over), plant, sec, 1.0 / RATE_HZ), plant


def test_the_card_steps_on_reads_and_matches_the_plant_model_within_one_count():
    rig, plant = make_rig()
    card = rig.card
    rig.backend.open()
    x = plant.x0.copy()
    y0 = rig.encoders.measure(rig.backend.read_counts())
    # zeroing: the rig at rest on its lower stop reads the configured rest angle
    assert y0[:2] == pytest.approx(plant.x0[:2], abs=0.0)
    u = np.array([12.0, 3.0])
    for _ in range(200):
        rig.backend.write_volts(u)
        x = plant.advance(x, u, 0.0, 1.0 / RATE_HZ, plant.substeps())
        y = rig.encoders.measure(rig.backend.read_counts())
    q = 2 * np.pi / np.array([4096.0, 8192.0])
    assert card.reads == 201
    assert np.all(np.abs(y[:2] - x[:2]) <= q / 2 + 1e-12)
    assert x[0] > plant.x0[0] + 0.05  # it moved: the check above is not at rest


def test_the_card_saturates_its_outputs_and_logs_every_write_with_its_sample():
    rig, _ = make_rig()
    rig.backend.open()
    rig.backend.read_counts()
    rig.backend.write_volts([100.0, -100.0])
    ev = rig.card.last()
    assert ev.kind == "write" and ev.volts == (24.0, -15.0) and ev.sample == 1


def test_the_watchdog_sets_the_expiration_state_and_refuses_writes_until_cleared():
    rig, _ = make_rig()
    rig.backend.open()
    rig.backend.write_volts([5.0, 5.0])
    rig.backend.arm_watchdog(0.5)
    for _ in range(5):  # reloaded: no expiry
        assert rig.backend.reload_watchdog()
        rig.backend.write_volts([5.0, 5.0])
    assert not any(e.kind == "expired" for e in rig.card.writes())
    assert not rig.backend.watchdog_expired()
    deadline = time.monotonic() + 10.0
    while not rig.card.watchdog_is_expired() and time.monotonic() < deadline:
        time.sleep(0.005)
    ev = [e for e in rig.card.writes() if e.kind == "expired"]
    assert len(ev) == 1 and ev[0].volts == (0.0, 0.0)
    assert not rig.backend.reload_watchdog() and rig.backend.watchdog_expired()
    with pytest.raises(HILError, match="watchdog has expired"):
        rig.backend.write_volts([5.0, 5.0])
    rig.card.watchdog_clear()
    rig.backend.write_volts([1.0, 1.0])
    assert rig.card.last().volts == (1.0, 1.0)


def test_the_card_keeps_its_newest_output_changes_and_counts_them_all(monkeypatch):
    import heli_rig.emulator as emulator

    monkeypatch.setattr(emulator, "EVENTS_KEPT", 5)
    rig, _ = make_rig()
    rig.backend.open()  # opened, and 0 V written
    for v in range(1, 9):
        rig.backend.write_volts([float(v), 0.0])
    card = rig.card
    assert card.logged == 10 and len(card.events) == 5
    assert [e.volts[0] for e in card.writes()] == [4.0, 5.0, 6.0, 7.0, 8.0]
    assert [e.volts[0] for e in card.writes(since=8)] == [7.0, 8.0] and card.writes(since=10) == []
    assert [e.volts[0] for e in card.writes(since=2)] == [4.0, 5.0, 6.0, 7.0, 8.0]  # as far as kept
    card.shutdown()


def test_the_watchdog_thread_wakes_once_per_period_not_once_per_reload():
    """The driver's loop shares the card's process: reloads at every sample must not wake the
    watchdog's thread, which sleeps until the watchdog is due."""
    rig, _ = make_rig()
    rig.backend.open()
    period = 0.5  # long beside a loaded machine's stalls between two reloads
    rig.backend.arm_watchdog(period)
    woken = rig.card.watch_wakeups
    start = time.monotonic()
    reloads = 0
    while time.monotonic() - start < 3 * period:
        assert rig.backend.reload_watchdog()
        reloads += 1
        time.sleep(0.001)
    elapsed = time.monotonic() - start
    assert not rig.backend.watchdog_expired()
    # one wake-up per period at most (a late one only lowers the count), whatever the reloads
    assert rig.card.watch_wakeups - woken <= elapsed / period + 2 < reloads
    rig.card.shutdown()


def test_close_writes_0v_stops_the_watchdog_and_closes_the_card():
    rig, _ = make_rig()
    rig.backend.open()
    rig.backend.arm_watchdog(1.0)
    rig.backend.write_volts([5.0, -5.0])
    rig.backend.close()
    events = rig.card.writes()
    assert [e.kind for e in events[-2:]] == ["write", "closed"]
    assert events[-2].volts == (0.0, 0.0) and rig.card.closed == 1 and not rig.card.is_open
    assert rig.card.watchdog_period is None
    rig.backend.close()  # idempotent
    assert rig.card.closed == 1


def test_the_channel_map_and_encoder_sign_are_applied():
    sec = quanser_section()
    plant = plant_from_config(sec)
    card = Card(plant, sign=(-1.0, 1.0))
    backend = HilBackend(hil_class(card), channels=ChannelMap(encoder=(1, 0), analog=(1, 0)))
    backend.open()
    backend.read_counts()
    backend.write_volts([10.0, 2.0])  # pitch on output 1, yaw on output 0
    assert tuple(card.volts) == (2.0, 10.0)
    for _ in range(100):
        counts = backend.read_counts()
    # the card's channel 1 is the emulated rig's yaw: 10 V turn it; the driver reads the
    # swapped inputs (its pitch is the card's input 1)
    raw = np.round(card.sign * (card.x[:2] - card.rest) / card.q)
    assert counts[0] == raw[1] and counts[1] == raw[0]
    assert raw[1] != 0


def test_guard_disarmed_estop_and_nonfinite_give_0v():
    rig, plant = make_rig()
    g, y = rig.guard, np.zeros(4)
    assert g.volts(np.array([5.0, 5.0]), y).tolist() == [0.0, 0.0]  # disarmed at start
    assert g.arm() == ""
    assert g.volts(np.array([5.0, 5.0]), y).tolist() == [5.0, 5.0]
    assert g.volts(np.array([np.nan, 5.0]), y).tolist() == [0.0, 0.0]
    assert g.volts(np.array([1e12, -1e12]), y).tolist() == [24.0, -15.0]  # amplifier limits
    g.estop()
    assert g.volts(np.array([5.0, 5.0]), y).tolist() == [0.0, 0.0]
    assert g.volts(np.array([5.0, 5.0]), y).tolist() == [0.0, 0.0]  # stays until a new arm
    assert g.arm() == "" and g.volts(np.array([5.0, 5.0]), y).tolist() == [5.0, 5.0]


def test_guard_soft_stops_limit_only_the_command_into_the_stop():
    rig, _ = make_rig(soft_stop_deg=5.0)
    g = rig.guard
    g.arm()
    near_lo = np.array([np.deg2rad(-38.0), 0, 0, 0])  # 2 deg above the lower stop (-40)
    v = g.volts(np.array([-10.0, 1.0]), near_lo)
    assert v[0] == pytest.approx(-10.0 * 2.0 / 5.0) and v[1] == 1.0
    assert g.volts(np.array([10.0, 1.0]), near_lo)[0] == 10.0  # away from the stop: untouched
    at_hi = np.array([np.deg2rad(40.0), 0, 0, 0])
    assert g.volts(np.array([10.0, 0.0]), at_hi)[0] == 0.0
    mid = np.zeros(4)
    assert g.volts(np.array([-10.0, 0.0]), mid)[0] == -10.0


@pytest.mark.parametrize("y, word", [([0.0, np.deg2rad(341.0), 0, 0], "yaw"),
                                     ([np.deg2rad(-46.0), 0, 0, 0], "pitch"),
                                     ([0, 0, np.deg2rad(401.0), 0], "pitch rate"),
                                     ([0, 0, 0, np.nan], "yaw rate")])
def test_guard_trips_past_a_protective_limit_and_will_not_rearm(y, word):
    rig, _ = make_rig()
    g = rig.guard
    g.arm()
    assert g.check(np.zeros(4)) == ""
    reason = g.check(np.array(y))
    assert reason.startswith(word) and "protective limit" in reason
    assert g.volts(np.array([5.0, 5.0]), np.zeros(4)).tolist() == [0.0, 0.0]
    assert "tripped" in g.arm() and not g.armed


def test_quanser_hil_without_the_package_names_it():
    with pytest.raises(BackendUnavailable, match=r"rig_driver.backend: quanser_hil needs the Python package "
                                                 r"quanser\.hardware"):
        load_quanser_hil("rig_driver.backend")
    assert issubclass(BackendUnavailable, ConfigError)  # exit status 2 in the node


def test_the_quanser_hil_backend_is_the_code_that_drives_the_emulator():
    """Backend emulated is HilBackend itself on the emulator's HIL class: the calls a card gets."""
    rig, _ = make_rig()
    assert isinstance(rig.backend, HilBackend) and rig.backend.hil_class.card is rig.card


def test_build_rig_refuses_a_bad_sign_and_one_channel_twice():
    with pytest.raises(ConfigError, match=r"rig_driver.encoder_sign: expected \+1 or -1"):
        make_rig(encoder_sign=np.array([0.5, 1.0]))
    with pytest.raises(ConfigError, match=r"rig_driver.analog_channels: expected two different channels"):
        make_rig(analog_channels=[1, 1])


def test_a_watchdog_not_started_is_not_expired():
    """Before the run starts the watchdog does not run: a write then (an e-stop before the
    start) is a write, not an expiry that would end the run."""
    rig, _ = make_rig()
    rig.backend.open()
    assert rig.backend.reload_watchdog() and not rig.backend.watchdog_expired()
    rig.backend.write_volts([0.0, 0.0])
    assert rig.card.last().kind == "write"


def test_close_after_the_watchdog_expired_clears_it_writes_0v_and_closes():
    """An expired watchdog refuses writes: close clears it, writes 0 V and closes, without
    an error (the driver's exit status after a stall)."""
    rig, _ = make_rig()
    rig.backend.open()
    rig.backend.arm_watchdog(0.01)
    deadline = time.monotonic() + 10.0
    while not rig.card.watchdog_is_expired() and time.monotonic() < deadline:
        time.sleep(0.005)
    rig.backend.close()
    events = rig.card.writes()
    assert [e.kind for e in events[-3:]] == ["expired", "write", "closed"]
    assert events[-2].volts == (0.0, 0.0) and rig.card.closed == 1


@pytest.mark.parametrize("setting, words", [("rig_driver.soft_stop_deg=-1", "rig_driver.soft_stop_deg"),
                                            ("rig_driver.backnd=emulated", "rig_driver.backnd: unknown parameter")])
def test_heli_run_rig_refuses_a_bad_rig_driver_key_with_one_line_and_status_2(tmp_path, setting, words):
    import subprocess
    import sys
    from pathlib import Path

    heli = Path(sys.executable).parent / "heli"
    p = subprocess.run([str(heli), "run", "--rig", "--lockstep", "--set", setting, "--bag", str(tmp_path / "b")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], p.stderr
    assert not (tmp_path / "b").exists()


def test_heli_run_arm_without_rig_is_refused(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    heli = Path(sys.executable).parent / "heli"
    p = subprocess.run([str(heli), "run", "--arm", "--lockstep", "--bag", str(tmp_path / "b")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--arm: only with --rig" in p.stderr, p.stderr
