"""Bag replay: the schedule (heli_2dof.ros.playback) and the ``replay`` node over real DDS.

* Schedule unit tests: rate, start offset, topic selection, loop, ``/clock`` ticks, remap
  parsing, QoS, bad input.
* A run recorded by ``heli sim --mode sampled`` is replayed by the ``replay`` executable
  into a fresh ``recorder`` process (loopback DDS, the worker's private ROS_DOMAIN_ID from
  conftest.py, topics remapped to a name no other test uses): the new bag holds the same
  messages per topic, byte for byte, at the same log times.
* ``heli replay --clock`` publishes rosgraph_msgs/Clock carrying the bag's log times.
* :func:`heli_2dof.ros.playback.plan` checks the options of both the node and ``heli replay``,
  naming each option as its user gave it.
* Bad parameters exit 2 with one line; SIGINT ends a looped replay cleanly; a stopped replay
  says once where it stopped, relative to the bag's start, and ``--start-offset`` with that
  value resumes it; a damaged chunk under ``heli replay`` is one ``heli replay: error:`` line.

Every process is ended by PID in a fixture's teardown.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import pytest
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from heli_2dof.ros import playback as pb
from heli_2dof.contract import topics as tp
from heli_2dof.sim.config import load_config
from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.ros.nodes.qos import QOS_RECORD
from heli_bag import QOS_SENSOR, QOS_TRANSIENT_LOCAL, BagReader, qos_profile
from heli_bag.qos import parse_qos_profiles
from test.helpers import PAPER, ROOT
from test.graphs import Probe
from test.helpers import poll, ros_env

pytestmark = pytest.mark.graph  # starts node processes that talk over DDS: `make test-graph`

MS = 1_000_000
RATE_HZ = 200.0
DURATION_S = 0.5


# ============================================================================ schedule
def _msgs(*items: tuple[str, int]) -> list[tuple[str, int, bytes]]:
    return [(topic, t, f"{topic}@{t}".encode()) for topic, t in items]


BAG = _msgs(("/a", 0), ("/b", 0), ("/a", 10 * MS), ("/b", 15 * MS), ("/a", 20 * MS))


def _run(msgs, timeline, **kw) -> list[pb.Event]:
    return list(pb.schedule(lambda: iter(msgs), timeline, **kw))


def test_schedule_keeps_log_order_and_scales_by_rate() -> None:
    tl = pb.Timeline.for_bag(0, 20 * MS)
    ev = _run(BAG, tl)
    assert [(e.topic, e.log_ns, e.data) for e in ev] == list(BAG)
    assert [e.wall_ns for e in ev] == [0, 0, 10 * MS, 15 * MS, 20 * MS]
    fast = _run(BAG, pb.Timeline.for_bag(0, 20 * MS, rate=4.0))
    assert [e.wall_ns for e in fast] == [0, 0, 2_500_000, 3_750_000, 5 * MS]
    slow = _run(BAG, pb.Timeline.for_bag(0, 20 * MS, rate=0.5))
    assert [e.wall_ns for e in slow] == [0, 0, 20 * MS, 30 * MS, 40 * MS]
    assert not any(e.is_clock for e in ev)


def test_start_offset_skips_earlier_messages_and_starts_the_clock_there() -> None:
    tl = pb.Timeline.for_bag(1_000 * MS, 1_020 * MS, start_offset_s=0.012)
    assert tl.begin_ns == 1_012 * MS and tl.span_ns == 8 * MS
    shifted = [(t, n + 1_000 * MS, d) for t, n, d in BAG]
    ev = _run(shifted, tl)
    assert [(e.topic, e.log_ns - 1_000 * MS) for e in ev] == [("/b", 15 * MS), ("/a", 20 * MS)]
    assert [e.wall_ns for e in ev] == [3 * MS, 8 * MS]
    # the offset may be the whole duration (the last message), not more
    assert pb.Timeline.for_bag(0, 20 * MS, start_offset_s=0.02).begin_ns == 20 * MS
    with pytest.raises(ConfigError, match=r"start_offset_s: 0.021 s is past the end of the bag; expected a value "
                                          r"in \[0, 0.02\]"):
        pb.Timeline.for_bag(0, 20 * MS, start_offset_s=0.021)


def test_loop_shifts_each_pass_by_one_pass() -> None:
    tl = pb.Timeline.for_bag(0, 20 * MS, rate=2.0)
    assert tl.pass_ns == 10 * MS
    ev = _run(BAG, tl, loop=True, max_passes=3)
    assert len(ev) == 3 * len(BAG)
    assert [e.iteration for e in ev] == [0] * 5 + [1] * 5 + [2] * 5
    assert [e.wall_ns for e in ev[5:10]] == [10 * MS + e.wall_ns for e in ev[:5]]
    assert [e.log_ns for e in ev[10:]] == [n for _, n, _ in BAG]  # bag time jumps back
    # without loop one pass; a looped bag whose messages share one log time still advances
    assert len(_run(BAG, tl, max_passes=3)) == 5
    same = pb.Timeline.for_bag(5, 5)
    walls = [e.wall_ns for e in _run(_msgs(("/a", 5)), same, loop=True, max_passes=3)]
    assert walls == [0, pb.MIN_LOOP_PERIOD_NS, 2 * pb.MIN_LOOP_PERIOD_NS]
    # a pass with nothing to publish ends a loop instead of spinning
    assert _run([], tl, loop=True) == []


def test_loop_is_endless_without_max_passes() -> None:
    events = pb.schedule(lambda: iter(BAG), pb.Timeline.for_bag(0, 20 * MS), loop=True)
    first = [next(events) for _ in range(23)]
    assert first[-1].iteration == 4 and first[-1].log_ns == 10 * MS


def test_clock_ticks_at_each_log_time_before_its_messages() -> None:
    ev = _run(BAG, pb.Timeline.for_bag(0, 20 * MS), clock=True)
    assert [("clock" if e.is_clock else e.topic, e.log_ns) for e in ev] == [
        ("clock", 0), ("/a", 0), ("/b", 0), ("clock", 10 * MS), ("/a", 10 * MS), ("clock", 15 * MS),
        ("/b", 15 * MS), ("clock", 20 * MS), ("/a", 20 * MS)]
    assert all(e.wall_ns == e.log_ns for e in ev)


def test_clock_rate_ticks_in_wall_time_from_the_offset_to_the_end() -> None:
    # 200 Hz of wall time at rate 2: a tick every 10 ms of bag time, from 3 ms to the end (20 ms)
    ev = _run(BAG, pb.Timeline.for_bag(0, 20 * MS, rate=2.0, start_offset_s=0.003), clock=True, clock_rate_hz=200.0)
    ticks = [e for e in ev if e.is_clock]
    assert [e.log_ns for e in ticks] == [3 * MS, 13 * MS]
    assert [e.wall_ns for e in ticks] == [0, 5 * MS]
    order = [("clock" if e.is_clock else e.topic, e.log_ns) for e in ev]
    assert order == [("clock", 3 * MS), ("/a", 10 * MS), ("clock", 13 * MS), ("/b", 15 * MS), ("/a", 20 * MS)]
    # ticks past the last message still come (the bag ends at 40 ms here)
    late = _run(BAG, pb.Timeline.for_bag(0, 40 * MS), clock=True, clock_rate_hz=50.0)
    assert [e.log_ns for e in late if e.is_clock] == [0, 20 * MS, 40 * MS]
    assert late[-1].is_clock and late[-1].wall_ns == 40 * MS


@pytest.mark.parametrize(("kw", "match"), [
    (dict(rate=0.0), r"rate: expected a positive number \(> 0\), got 0.0"),
    (dict(rate=-2.0), "rate: expected a positive number"),
    (dict(rate=float("nan")), "rate: expected a finite number"),
    (dict(rate=float("inf")), "rate: expected a finite number"),
    (dict(rate="fast"), "rate: expected a number"),
    (dict(start_offset_s=-0.1), r"start_offset_s: expected a non-negative number \(>= 0\)"),
    (dict(start_offset_s=float("nan")), "start_offset_s: expected a finite number"),
])
def test_timeline_rejects_bad_rate_and_offset(kw, match) -> None:
    with pytest.raises(ConfigError, match=match):
        pb.Timeline.for_bag(0, 20 * MS, **kw)


def test_bad_clock_rate_is_an_error() -> None:
    with pytest.raises(ConfigError, match="clock_rate_hz: expected a non-negative number"):
        _run(BAG, pb.Timeline.for_bag(0, 20 * MS), clock=True, clock_rate_hz=-1.0)


def test_select_topics() -> None:
    available = ["/clock", "/heli/joint_states", "/heli/reference"]
    assert pb.select_topics(available, None) == available
    assert pb.select_topics(available, []) == available
    assert pb.select_topics(available, ["/heli/reference", "/clock", "/heli/reference"]) == ["/heli/reference",
                                                                                             "/clock"]
    with pytest.raises(BagError, match=r"--topics: the bag has no topic '/heli/joint_state'; its topics are: "
                                       r"/clock, /heli/joint_states, /heli/reference"):
        pb.select_topics(available, ["/heli/joint_state"], "--topics")
    with pytest.raises(ConfigError, match="expected a list of topic names"):
        pb.select_topics(available, "/clock")


def test_parse_remap() -> None:
    assert pb.parse_remap("/heli/joint_states:=/replay/joint_states") == ("/heli/joint_states",
                                                                          "/replay/joint_states")
    assert pb.parse_remap(" /a := /b_2 ") == ("/a", "/b_2")
    for bad in ("/a", "/a:=", ":=/b", "/a:=b", "a:=/b", "/a:=/b:=/c", "/a:=/b/", "/a:=//b", "/a:=/2b",
                "/a:=/b c", "/a=/b"):
        with pytest.raises(ConfigError, match="--remap"):
            pb.parse_remap(bad)
    with pytest.raises(ConfigError, match=r"'b' is not an absolute topic name"):
        pb.parse_remap("/a:=b")


def test_parse_remaps_and_plan_outputs() -> None:
    available = ["/clock", "/a", "/b"]
    rules = pb.parse_remaps(["/a:=/x/a", "/clock:=/bag_clock"], available)
    assert rules == {"/a": "/x/a", "/clock": "/bag_clock"}
    with pytest.raises(BagError, match=r"the bag has no topic '/c'; its topics are: /clock, /a, /b"):
        pb.parse_remaps(["/c:=/d"], available)
    with pytest.raises(ConfigError, match="/a is already remapped to /x"):
        pb.parse_remaps(["/a:=/x", "/a:=/y"], available)

    resolve = lambda t: rules.get(t, t)  # noqa: E731
    assert pb.plan_outputs(available, resolve) == ({"/clock": "/bag_clock", "/a": "/x/a", "/b": "/b"}, [])
    # with clock on, the bag's own /clock is replaced by the generated one ...
    assert pb.plan_outputs(available, lambda t: t, clock=True) == ({"/a": "/a", "/b": "/b"}, ["/clock"])
    # ... unless it is remapped elsewhere; another topic onto /clock is an error
    assert pb.plan_outputs(available, resolve, clock=True)[1] == []
    with pytest.raises(ConfigError, match="/a would be replayed on /clock, which the replay publishes itself"):
        pb.plan_outputs(available, {"/a": "/clock"}.get, clock=True)
    with pytest.raises(ConfigError, match="--remap: /b and /a would both be replayed on /x"):
        pb.plan_outputs(["/a", "/b"], lambda t: "/x", key="--remap")
    # only /clock selected with clock on: nothing left, unless the clock ticks at its own rate
    with pytest.raises(ConfigError, match="nothing to replay"):
        pb.plan_outputs(["/clock"], lambda t: t, clock=True)
    assert pb.plan_outputs(["/clock"], lambda t: t, clock=True, clock_rate_hz=10.0) == ({}, ["/clock"])


SPAN = SimpleNamespace(topics={"/clock": "rosgraph_msgs/msg/Clock", "/a": "std_msgs/msg/String",
                                "/b": "std_msgs/msg/String"}, start_time_ns=5_000 * MS, end_time_ns=5_020 * MS)
CLI_NAMES = {"rate": "--rate", "start_offset_s": "--start-offset", "topics": "--topics", "clock": "--clock",
             "clock_rate_hz": "--clock-rate", "remap": "--remap"}


def test_plan_checks_every_option_once_for_node_and_cli() -> None:
    plan = pb.plan(SPAN, pb.Options(rate=2.0, start_offset_s=0.005, topics=["/b", "/a"], clock=True,
                                    remap=["/a:=/x/a"], wait_for_subscribers_s=3))
    assert plan.selected == ("/b", "/a") and plan.outputs == {"/b": "/b", "/a": "/x/a"} and plan.dropped == ()
    assert plan.remaps == {"/a": "/x/a"} and plan.clock and not plan.loop and plan.wait_s == 3.0
    assert (plan.timeline.begin_ns, plan.timeline.end_ns, plan.rate) == (5_005 * MS, 5_020 * MS, 2.0)
    # a resolver (rcl's remapping, in the node) replaces the rules
    assert pb.plan(SPAN, pb.Options(), resolve=lambda t: "/r" + t).outputs == {t: "/r" + t for t in SPAN.topics}
    assert pb.plan(SPAN, pb.Options(clock=True)).dropped == ("/clock",)
    # one check, two ways of naming the option: the node's parameters, heli replay's flags
    cases = [
        (dict(rate=0), "rate: expected a positive number", "--rate: expected a positive number"),
        (dict(start_offset_s=0.03), "start_offset_s: 0.03 s is past the end", "--start-offset: 0.03 s is past"),
        (dict(topics=["/c"]), "topics: the bag has no topic '/c'", "--topics: the bag has no topic '/c'"),
        (dict(loop="yes"), "loop: expected true or false", "loop: expected true or false"),
        (dict(clock_rate_hz=5.0), "clock_rate_hz: only with clock", "--clock-rate: only with --clock"),
        (dict(clock_rate_hz=-1.0, clock=True), "clock_rate_hz: expected a non-negative", "--clock-rate: expected"),
        (dict(wait_for_subscribers_s=float("nan")), "wait_for_subscribers_s: expected a finite number",
         "wait_for_subscribers_s: expected a finite number"),
        (dict(remap=["/a:=/b"]), "remapping: /b and /a would both be replayed on /b",
         "--remap: /b and /a would both be replayed on /b"),
        (dict(topics=["/a"], remap=["/b:=/y"]), "remapping '/b:=/y': /b is not replayed; the selected topics "
         "(topics) are: /a", "--remap '/b:=/y': /b is not replayed; the selected topics (--topics) are: /a"),
    ]
    for kw, node_text, cli_text in cases:
        for names, text in (({}, node_text), (CLI_NAMES, cli_text)):
            with pytest.raises((ConfigError, BagError)) as err:
                pb.plan(SPAN, pb.Options(**kw, names=names))
            assert str(err.value).startswith(text), (kw, str(err.value))


def test_resume_offset_is_relative_to_the_bag_start_and_skips_nothing() -> None:
    plan = pb.plan(SPAN, pb.Options(start_offset_s=0.004))
    assert plan.resume_offset_s(5_012 * MS) == 0.012  # 12 ms into the bag, not 5.012 s
    assert plan.resume_offset_s(5_012 * MS + 999_999) == 0.012  # rounded down: nothing after it is lost
    assert pb.resume_offset_s(7 * MS, 3 * MS) == 0.0
    # the printed value is the offset that starts there
    assert pb.Timeline.for_bag(5_000 * MS, 5_020 * MS, start_offset_s=plan.resume_offset_s(5_012 * MS)).begin_ns \
        == 5_012 * MS
    assert pb.stopped_text(3.21, "--start-offset {}") == ("stopped at 3.210 s into the bag (use --start-offset 3.210 "
                                                          "to resume)")
    assert pb.stopped_text(0.0, "-p start_offset_s:={}").endswith("(use -p start_offset_s:=0.000 to resume)")


def test_clock_only_replay_ticks_and_loops() -> None:
    tl = pb.Timeline.for_bag(0, 20 * MS)
    ev = _run([], tl, clock=True, clock_rate_hz=100.0, loop=True, max_passes=2)
    assert [(e.log_ns, e.wall_ns) for e in ev] == [(0, 0), (10 * MS, 10 * MS), (20 * MS, 20 * MS),
                                                   (0, 20 * MS), (10 * MS, 30 * MS), (20 * MS, 40 * MS)]


def test_playback_qos_follows_the_recorded_offers() -> None:
    reliable, sensor, latched = (parse_qos_profiles(q) for q in (qos_profile(depth=100), QOS_SENSOR,
                                                                 QOS_TRANSIENT_LOCAL))
    assert pb.playback_qos(reliable) == {"history": "keep_last", "depth": 100, "reliability": "reliable",
                                         "durability": "volatile"}
    assert pb.playback_qos(sensor + reliable)["reliability"] == "best_effort"  # one best-effort publisher
    assert pb.playback_qos(sensor + reliable)["depth"] == 100
    assert pb.playback_qos(latched)["durability"] == "transient_local"
    assert pb.playback_qos(latched + reliable)["durability"] == "volatile"
    assert pb.playback_qos(parse_qos_profiles(qos_profile(history="keep_all", depth=0)))["history"] == "keep_all"
    assert pb.playback_qos([]) == pb.DEFAULT_QOS


def test_bag_qos_profiles_reads_list_and_string_forms(sim_bag: Path) -> None:
    with BagReader(sim_bag) as bag:
        info = bag.metadata["rosbag2_bagfile_information"]
    profiles = pb.bag_qos_profiles(info)
    assert set(profiles) == set(tp.TYPES)
    assert all(p[0]["reliability"] == "reliable" and p[0]["depth"] == 10 for p in profiles.values())
    old = {"topics_with_message_count": [{"topic_metadata": {"name": "/x", "offered_qos_profiles": QOS_SENSOR}}]}
    assert pb.bag_qos_profiles(old)["/x"][0]["reliability"] == "best_effort"
    bad = {"topics_with_message_count": [{"topic_metadata": {"name": "/x", "offered_qos_profiles": "[1, 2]"}}]}
    with pytest.raises(BagError, match="offered_qos_profiles"):
        pb.bag_qos_profiles(bad)


# ============================================================================ over DDS
@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory) -> Path:
    """A short `heli sim --mode sampled` run (in process, no DDS): every contract topic."""
    from heli_2dof.sim.runs import simulate_to_bag

    bag = tmp_path_factory.mktemp("replay") / "sim"
    simulate_to_bag(load_config(PAPER), "lqr", mode="sampled", rate_hz=RATE_HZ, duration_s=DURATION_S, bag=bag)
    return bag


def _exe(name: str) -> list[str]:
    exe = shutil.which(name, path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", f"heli_2dof.ros.nodes.{name}"]


def _text(log: Path) -> str:
    return log.read_text(errors="replace")


def _prefix() -> str:
    """A namespace no other test or graph on this domain publishes in."""
    return f"/test_replay_{os.getpid()}_{uuid.uuid4().hex[:8]}"


def _remaps(prefix: str, topics) -> list[str]:
    return [a for t in topics for a in ("-r", f"{t}:={prefix}{t}")]


def _own_status(data: bytes) -> bool:
    """A /diagnostics message of the recorder itself (its status), not a replayed one."""
    from diagnostic_msgs.msg import DiagnosticArray

    msg = deserialize_message(data, DiagnosticArray)
    return bool(msg.status) and all(st.name == "heli/recorder" for st in msg.status)


def test_replay_into_a_fresh_recorder_reproduces_the_bag(sim_bag: Path, procs, tmp_path: Path) -> None:
    prefix, out = _prefix(), tmp_path / "rerecorded"
    rec, rec_log = procs([*_exe("recorder"), "--ros-args", "-p", f"bag:={out}", *_remaps(prefix, tp.TYPES)],
                         "recorder")
    poll(lambda: "recording " in _text(rec_log), 30, lambda: f"the recorder to come up: {_text(rec_log)}",
         alive=lambda: rec.poll() is None or pytest.fail(f"recorder exited: {_text(rec_log)}"))
    t0 = time.monotonic()
    rep, rep_log = procs([*_exe("replay"), "--ros-args", "-p", f"bag:={sim_bag}", "-p", "rate:=2.0",
                          "-p", "wait_for_subscribers_s:=20.0", *_remaps(prefix, tp.TYPES)], "replay")
    assert rep.wait(timeout=60) == 0, _text(rep_log)
    elapsed = time.monotonic() - t0
    assert "end of the bag: " in _text(rep_log)
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=20) == 0, _text(rec_log)

    with BagReader(sim_bag) as a, BagReader(out) as b:
        assert b.topics == {prefix + t: ty for t, ty in a.topics.items()}
        original = {t: [(n, d) for _, n, d in a.raw_messages([t])] for t in a.topics}
        replayed = {t: [(n, d) for _, n, d in b.raw_messages([prefix + t])] for t in a.topics}
    ours = [m for m in replayed[tp.DIAGNOSTICS] if _own_status(m[1])]
    replayed[tp.DIAGNOSTICS] = [m for m in replayed[tp.DIAGNOSTICS] if not _own_status(m[1])]
    assert len(ours) >= 1  # the recorder's own final status is there, and nothing else of it
    for topic in a.topics:
        assert len(replayed[topic]) == len(original[topic]), topic
        assert replayed[topic] == original[topic], topic  # same log times, identical CDR bytes
    assert sum(len(v) for v in original.values()) > 500
    print(f"\nreplayed {sum(len(v) for v in original.values())} messages at rate 2 into a recorder; "
          f"replay process {elapsed:.2f} s wall")


def test_heli_replay_clock_publishes_bag_time(sim_bag: Path, procs) -> None:
    prefix = _prefix()
    js = prefix + tp.JOINT_STATES
    probe = Probe(f"test_replay_probe_{os.getpid()}")
    try:
        probe.watch(tp.CLOCK, Clock, QOS_RECORD)
        probe.watch(js, JointState, QOS_RECORD)
        offset_s = 0.2
        rep, log = procs([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(sim_bag), "--clock",
                          "--topics", tp.JOINT_STATES, "--start-offset", str(offset_s), "--rate", "4",
                          "--remap", f"{tp.JOINT_STATES}:={js}", "--wait-for-subscribers", "20"], "heli_replay")
        assert rep.wait(timeout=60) == 0, _text(log)
        with BagReader(sim_bag) as bag:
            times = [n for _, n, _ in bag.raw_messages([tp.JOINT_STATES]) if n >= round(offset_s * 1e9)]
        poll(lambda: len(probe.messages.get(js, [])) >= len(times), 10, "every joint state at the probe")
        poll(lambda: len(probe.messages.get(tp.CLOCK, [])) >= len(times), 10, "every /clock tick at the probe")
    finally:
        probe.close()
    clocks = [c.clock.sec * 1_000_000_000 + c.clock.nanosec for _, c in probe.messages[tp.CLOCK]]
    stamps = [s.header.stamp.sec * 1_000_000_000 + s.header.stamp.nanosec for _, s in probe.messages[js]]
    assert times and times[0] == 200_000_000  # 0.2 s is on the 200 Hz grid
    assert clocks == times  # one tick per log time, in order, nothing else on /clock
    assert stamps == times
    assert f"replayed {len(times)} messages on 1 topics" in _text(log)


def test_sigint_ends_a_looped_replay_cleanly(sim_bag: Path, procs) -> None:
    rep, log = procs([*_exe("replay"), "--ros-args", "-p", f"bag:={sim_bag}", "-p", "loop:=true",
                      "-p", "rate:=5.0", *_remaps(_prefix(), tp.TYPES)], "replay_loop")
    poll(lambda: "replaying " in _text(log), 30, lambda: f"the replay to start: {_text(log)}",
         alive=lambda: rep.poll() is None or pytest.fail(f"replay exited: {_text(log)}"))
    time.sleep(0.5)  # more than one pass at rate 5 (0.1 s each)
    assert rep.poll() is None, _text(log)  # still looping
    rep.send_signal(signal.SIGINT)
    assert rep.wait(timeout=20) == 0, _text(log)
    text = _text(log)
    assert "Traceback" not in text, text
    at, replayed = _stopped(text, "-p start_offset_s:={}")
    assert replayed > 606, text  # more than one pass of the 606-message bag
    assert 0.0 <= at <= DURATION_S  # relative to the bag's start (which is 0 here)


_STOPPED = re.compile(r"stopped at (\d+\.\d{3}) s into the bag \(use (.+?) to resume\)[:;] (\d+) messages replayed")


def _stopped(text: str, resume: str) -> tuple[float, int]:
    """(resume offset, messages replayed) of the one "stopped at" line in ``text``."""
    found = _STOPPED.findall(text)
    assert len(found) == 1, text  # said once
    at, hint, replayed = found[0]
    assert hint == resume.format(at), text
    return float(at), int(replayed)


@pytest.mark.slow
def test_bad_parameters_exit_2_with_one_line(sim_bag: Path, tmp_path: Path) -> None:
    base = [*_exe("replay"), "--ros-args"]
    cases = [
        ([], "replay.bag: expected the path of a bag"),
        (["-p", f"bag:={tmp_path / 'none'}"], "no such file or directory"),
        (["-p", f"bag:={sim_bag}", "-p", "rate:=0.0"], "replay.rate: expected a positive number (> 0), got 0.0"),
        (["-p", f"bag:={sim_bag}", "-p", "start_offset_s:=1.0"], "replay.start_offset_s: 1 s is past the end"),
        (["-p", f"bag:={sim_bag}", "-p", "topics:=[/nope]"], "replay.topics: the bag has no topic '/nope'"),
        (["-p", f"bag:={sim_bag}", "-p", "clock:=true", "-r", f"{tp.REFERENCE}:=/clock"], "would be replayed on /clock"),
        (["-p", f"bag:={sim_bag}", "-p", "bogus:=1"], "unknown parameter 'bogus'"),
        (["-p", f"bag:={sim_bag}", "-p", "clock_rate_hz:=5.0"], "replay.clock_rate_hz: only with replay.clock"),
    ]
    for args, text in cases:
        res = subprocess.run(base + args, env=ros_env(), capture_output=True, text=True, timeout=30)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and text in lines[0], (args, res.returncode, res.stderr)


@pytest.fixture(scope="module")
def damaged_bag(sim_bag: Path, tmp_path_factory) -> Path:
    """``sim_bag`` in many small chunks, one in the middle damaged."""
    from heli_bag import BagWriter
    from mcap.reader import make_reader

    bag = tmp_path_factory.mktemp("replay") / "damaged"
    with BagReader(sim_bag) as a, BagWriter(bag, chunk_size=4096) as b:  # many small chunks
        for topic, type_name in a.topics.items():
            b.add_topic(topic, type_name)
        for topic, t, data in a.raw_messages():
            b.write_serialized(topic, data, t)
    mcap = bag / "damaged_0.mcap"
    with open(mcap, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    mid = chunks[len(chunks) // 2]
    raw = bytearray(mcap.read_bytes())
    raw[mid.chunk_start_offset + mid.chunk_length // 2] ^= 0xFF
    mcap.write_bytes(bytes(raw))
    return bag


def test_a_damaged_chunk_stops_the_replay_with_exit_2(damaged_bag: Path) -> None:
    """A chunk found damaged while replaying: one error line, exit 2, no traceback."""
    res = subprocess.run([*_exe("replay"), "--ros-args", "-p", f"bag:={damaged_bag}", "-p", "rate:=50.0",
                          *_remaps(_prefix(), tp.TYPES)],
                         env=ros_env(), capture_output=True, text=True, timeout=60)
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert res.returncode == 2 and len(errors) == 1 and "corrupt data" in errors[0], res.stderr
    assert "Traceback" not in res.stderr
    _, replayed = _stopped(res.stderr, "-p start_offset_s:={}")
    assert 0 < replayed < 606  # it got part of the way


def test_heli_replay_reports_a_damaged_chunk_as_its_own_error(damaged_bag: Path) -> None:
    """In process the node's error is ``heli replay``'s: one ``heli replay: error:`` line, nothing else."""
    res = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(damaged_bag), "--rate", "50",
                          *[a for t in tp.TYPES for a in ("--remap", f"{t}:={_prefix()}{t}")]],
                         env=ros_env(), capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = [line for line in res.stderr.splitlines() if "[replay]: replaying " not in line]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("heli replay: error: bag file ") and "corrupt data" in lines[0], res.stderr
    m = re.search(r"the replay stopped at (\d+\.\d{3}) s into the bag, after (\d+) messages$", lines[0])
    assert m and 0 < int(m.group(2)) < 606 and 0 < float(m.group(1)) < DURATION_S, lines[0]


def _shifted(src: Path, dst: Path, shift_ns: int) -> Path:
    """A copy of ``src`` logged ``shift_ns`` later (a bag that does not start at time 0)."""
    from heli_bag import BagWriter

    with BagReader(src) as a, BagWriter(dst) as b:
        for topic, type_name in a.topics.items():
            b.add_topic(topic, type_name)
        for topic, t, data in a.raw_messages():
            b.write_serialized(topic, data, t + shift_ns)
    return dst


@pytest.mark.slow
def test_heli_replay_stopped_says_once_where_to_resume(sim_bag: Path, procs, tmp_path: Path) -> None:
    """SIGTERM: exit 130, one line with the offset from the bag's start; that offset resumes it."""
    bag = _shifted(sim_bag, tmp_path / "late", 1_000 * 1_000_000_000)  # starts at 1000 s of bag time
    remaps = [a for t in tp.TYPES for a in ("--remap", f"{t}:={_prefix()}{t}")]
    # 0.5 s of bag time at rate 0.1: 5 s; stopped once the progress line is out (after 2 s)
    rep, log = procs([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(bag), "--rate", "0.1", *remaps],
                     "heli_replay_stop")
    poll(lambda: "replay late: " in _text(log), 30, lambda: f"the progress line: {_text(log)}",
         alive=lambda: rep.poll() is None or pytest.fail(f"replay exited: {_text(log)}"))
    rep.send_signal(signal.SIGTERM)
    assert rep.wait(timeout=20) == 130, _text(log)
    text = _text(log)
    assert "Traceback" not in text and "[replay]: stopped" not in text, text  # the node says nothing of it
    at, replayed = _stopped(text, "--start-offset {}")
    assert [line for line in text.splitlines() if "stopped at" in line][0].startswith("heli replay: interrupted: ")
    assert "replay late: interrupted in " in text, text  # the progress line ends as the run did
    assert 0.1 < at < DURATION_S and 0 < replayed < 606, text  # ~0.2 s in, not 1000.2 s
    with BagReader(bag) as b:
        start = b.start_time_ns
        rest = sum(1 for _, n, _ in b.raw_messages() if n >= start + round(at * 1e9))
    # the printed offset resumes the replay where it stopped
    assert rest + replayed == 606  # all on the 5 ms grid: nothing twice, nothing lost
    res = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(bag), "--rate", "20",
                          "--start-offset", f"{at:.3f}", *remaps],
                         env=ros_env(), capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert f"replayed {rest} messages on " in res.stdout, res.stdout


@pytest.mark.parametrize(("args", "needle"), [
    (["--rate", "-1"], "--rate: expected a positive number"),
    (["--start-offset", "5"], "--start-offset: 5 s is past the end of the bag"),
    (["--topics", "/nope"], "--topics: the bag has no topic '/nope'"),
    (["--remap", "/heli/joint_states"], "--remap '/heli/joint_states': expected FROM:=TO"),
    (["--remap", "/nope:=/x"], "the bag has no topic '/nope'"),
    (["--remap", f"{tp.JOINT_STATES}:={tp.REFERENCE}"], "would both be replayed on /heli/reference"),
    (["--clock-rate", "10"], "--clock-rate: only with --clock"),
    (["--topics", tp.REFERENCE, "--remap", f"{tp.JOINT_STATES}:=/x"],
     f"--remap '{tp.JOINT_STATES}:=/x': {tp.JOINT_STATES} is not replayed; the selected topics (--topics) are: "
     f"{tp.REFERENCE}"),
    (["--wait-for-subscribers", "-1"], "--wait-for-subscribers: expected a non-negative number"),
    (["--config", PAPER], "--config: only with --through"),
])
@pytest.mark.slow
def test_heli_replay_bad_input_exits_2_before_dds(sim_bag: Path, args, needle) -> None:
    res = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(sim_bag), *args], env=ros_env(),
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr
    assert "[replay]" not in res.stderr  # the node never started


@pytest.mark.slow
def test_heli_replay_reports_node_start_errors_as_its_own(sim_bag: Path, tmp_path: Path) -> None:
    """Errors found when the node starts are ``heli replay: error:`` lines too, not the node's ``error:``."""
    env = {**ros_env(), "HELI_EXECUTOR": "bogus"}
    res = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "replay", str(sim_bag)], env=env,
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        "heli replay: error: HELI_EXECUTOR='bogus': expected one of single|multi|events"], res.stderr
    # the bag gone between the check and the node (the node's own BagError, raised by heli replay)
    gone = _shifted(sim_bag, tmp_path / "gone", 0)
    code = ("import shutil, sys; from heli_2dof.ros import playback as pb; from heli_2dof.cli.replay import _run_node; "
            "from heli_bag import BagReader\n"
            f"with BagReader({str(gone)!r}) as b: plan = pb.plan(b, pb.Options())\n"
            f"shutil.rmtree({str(gone)!r})\n"
            "try: _run_node(sys.argv[1], plan)\n"
            "except Exception as exc: print(type(exc).__name__, exc)")
    res = subprocess.run([sys.executable, "-c", code, str(gone)], env=ros_env(), capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert res.returncode == 0 and res.stdout.startswith("BagError ") and "no such file" in res.stdout, res
    assert "error:" not in res.stderr and "Traceback" not in res.stderr, res.stderr
