"""The plant node's run logic apart from ROS (heli_2dof.ros.nodes.plant_run): arming, pacers, counters."""

from __future__ import annotations

from heli_2dof.ros.nodes.plant_run import CATCH_UP_MAX, Arming, LockstepPacer, PlantCounters, RealtimePacer


def test_arming_engages_after_the_consecutive_answers_and_restarts_the_count_on_a_miss():
    a = Arming(samples=3, timeout_s=10.0, period_s=0.001)
    a.begin(0.0)
    steps = []
    for i, latency in enumerate([0.0005, 0.0005, 0.002, 0.0005, 0.0005, 0.0005]):
        a.answer(a.ping_wall + latency)
        steps.append(a.tick(0.001 * (i + 1)))
    # the third answer is late: the count starts again; three in time then engage
    assert steps == ["ping", "ping", "ping", "ping", "ping", "engage"]
    assert a.ok == 3 and a.pings == 6 and a.armed_after_s == 0.006
    assert a.values() == {"arm_samples": "3", "arm_pings": "6", "arm_s": "0.006"}
    assert a.latency_max == 0.002


def test_arming_times_out_and_says_what_it_saw():
    a = Arming(samples=2, timeout_s=0.5, period_s=0.001)
    a.begin(0.0)
    assert a.tick(0.4) == "ping"
    assert a.tick(0.6) == "timed_out"
    text = a.timeout_message("/heli/voltage_applied")
    assert "after 0.5 s" in text and "2 pings" in text and "/heli/voltage_applied" in text


def test_the_realtime_pacer_catches_up_to_its_limit_and_counts_the_rest():
    c = PlantCounters()
    p = RealtimePacer(period_s=0.01, stall_limit_s=1.0, counters=c)
    p.start(0.0)
    late = p.late(0.01)  # on time
    assert late == 0.0 and p.behind(late) == 0 and p.catch_up(0) == 0
    late = p.late(0.02 + (CATCH_UP_MAX + 3) * 0.01 + 0.004)
    assert not p.stalled(late)
    behind = p.behind(late)
    assert behind == CATCH_UP_MAX + 3
    assert p.catch_up(behind) == CATCH_UP_MAX
    assert (c.late_periods, c.skipped_periods, c.stalls, c.tick_late.n) == (CATCH_UP_MAX, 3, 0, 2)
    assert p.stalled(1.5) and c.stalls == 1


def test_the_lockstep_pacer_holds_for_the_recorder_and_resends_an_unanswered_sample():
    c = PlantCounters()
    p = LockstepPacer(window=60, resend_s=1.0, counters=c)
    assert not p.hold(59) and not p.holding  # nothing recorded yet (-1): sample 59 is 60 ahead
    assert p.hold(61) and p.holding and c.recorder_waits == 1
    assert not p.recorded(0, 61)  # 61 - 0 > 60: still held
    assert p.recorded(1, 61) and not p.holding
    assert p.due(0.5, 0.0, 2.0) == "wait"
    assert p.due(1.0, 0.0, 2.0) == "resend" and c.resends == 1
    assert p.due(1.5, 0.0, 2.0) == "wait"  # one resend per resend_s
    assert p.due(2.0, 0.0, 2.0) == "timeout"
    assert not LockstepPacer(window=0, resend_s=1.0, counters=c).hold(10**6)  # no window: never held
