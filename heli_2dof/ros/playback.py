"""Bag replay, the part without ROS: which messages, in what order, at which wall time.

The ``replay`` node (:mod:`heli_2dof.ros.nodes.replay`) and ``heli replay BAG`` republish a bag's
topics with their recorded timing, as ``ros2 bag play`` does.  Everything they decide before
and while publishing is here, in plain Python, so that it is tested on its own:

* :func:`select_topics` -- which of the bag's topics are replayed (``--topics``);
* :func:`parse_remap` -- ``FROM:=TO`` remapping rules (``--remap``), absolute topic names;
* :func:`playback_qos` -- the QoS a replay publisher offers, from the offered profiles the
  bag recorded for the topic (``offered_qos_profiles``, see :mod:`heli_bag.qos`);
* :class:`Timeline` and :func:`schedule` -- the schedule: every message, in log-time order,
  with the wall-time offset at which it is published, and the ``/clock`` ticks;
* :func:`plan` -- all of the above checked against one bag, once, for both: every option of
  a replay (:class:`Options`) becomes a :class:`Plan` or a one-line error naming the option
  the way its user gave it (``replay.rate`` for the node, ``--rate`` for ``heli replay``).

Time.  ``begin_ns = bag start + start_offset`` is the first bag time replayed; messages
logged earlier are skipped.  A message logged at ``t`` is published ``(t - begin_ns) / rate``
after the replay started (integer nanoseconds).  With ``loop`` the bag is replayed again and
again; pass ``i`` is shifted by ``i`` times the length of one pass, ``(end_ns - begin_ns) /
rate`` (at least :data:`MIN_LOOP_PERIOD_NS`, so a bag whose messages share one log time does
not spin).  Bag time jumps back to ``begin_ns`` at each new pass, as with ``ros2 bag play
--loop``.

Clock.  With ``clock`` on, ``/clock`` carries the bag time: with ``clock_rate_hz = 0`` one
tick at each distinct log time, published just before the messages logged at that time (a
``use_sim_time`` node sees the time of a sample before the sample); with ``clock_rate_hz >
0`` ticks every ``1 / clock_rate_hz`` s of wall time (``rate / clock_rate_hz`` s of bag
time) from ``begin_ns`` to the end of the bag, as ``ros2 bag play --clock HZ`` does.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from heli_bag.errors import BagError
from heli_common.errors import ConfigError
from heli_2dof.contract.topics import CLOCK
from heli_common.validate import as_bool, as_float

__all__ = [
    "CLOCK",
    "MIN_LOOP_PERIOD_NS",
    "PARAMETER_NAMES",
    "BagSpan",
    "Event",
    "Options",
    "Plan",
    "Timeline",
    "bag_qos_profiles",
    "check_rate",
    "check_start_offset",
    "clock_period_text",
    "is_topic_name",
    "parse_remap",
    "parse_remaps",
    "plan",
    "plan_outputs",
    "playback_qos",
    "resume_offset_s",
    "schedule",
    "select_topics",
    "stopped_text",
]

#: Shortest wall time of one pass of a looped replay (1 ms).
MIN_LOOP_PERIOD_NS = 1_000_000
_NS = 1_000_000_000
#: An absolute ROS 2 topic name: ``/`` separated tokens of letters, digits and ``_``, no token
#: starting with a digit, no empty token, no trailing ``/``.
_TOPIC = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")
_REMAP_EXAMPLE = "e.g. /heli/joint_states:=/replay/joint_states"
#: What a publisher offers when the bag recorded no QoS for its topic (rclpy's default).
DEFAULT_QOS: dict[str, Any] = {"history": "keep_last", "depth": 10, "reliability": "reliable",
                               "durability": "volatile"}


# ----------------------------------------------------------------------------- options
def check_rate(value: Any, key: str = "rate") -> float:
    """The replay rate factor: a finite number > 0 (2.0 replays twice as fast)."""
    return as_float(key, value, positive=True)


def check_start_offset(value: Any, key: str = "start_offset_s") -> float:
    """The start offset in seconds of bag time: a finite number >= 0."""
    return as_float(key, value, nonnegative=True)


def is_topic_name(name: Any) -> bool:
    """True for an absolute, fully qualified topic name such as ``/heli/joint_states``."""
    return isinstance(name, str) and _TOPIC.fullmatch(name) is not None


def select_topics(available: Sequence[str], wanted: Sequence[str] | None, key: str = "topics") -> list[str]:
    """The topics to replay: ``wanted`` (duplicates dropped, in its order), or all of them.

    ``available`` are the bag's topics.  An empty or missing ``wanted`` selects every topic;
    a name the bag does not have is a :class:`BagError` naming the bag's topics.
    """
    if wanted is None or (not isinstance(wanted, str) and len(wanted) == 0):
        return list(available)
    if isinstance(wanted, str) or not all(isinstance(t, str) for t in wanted):
        raise ConfigError(f"{key}: expected a list of topic names, got {wanted!r}")
    unknown = [t for t in wanted if t not in available]
    if unknown:
        raise BagError(f"{key}: the bag has no topic {unknown[0]!r}; its topics are: "
                       f"{', '.join(available) or '(none)'}")
    return list(dict.fromkeys(wanted))


def parse_remap(text: str, key: str = "--remap") -> tuple[str, str]:
    """``FROM:=TO`` -> ``(FROM, TO)``; both must be absolute topic names."""
    if not isinstance(text, str) or text.count(":=") != 1:
        raise ConfigError(f"{key} {text!r}: expected FROM:=TO with absolute topic names, {_REMAP_EXAMPLE}")
    src, dst = (s.strip() for s in text.split(":="))
    for name in (src, dst):
        if not is_topic_name(name):
            raise ConfigError(f"{key} {text!r}: {name!r} is not an absolute topic name "
                              f"(/ separated letters, digits and _), {_REMAP_EXAMPLE}")
    return src, dst


def parse_remaps(texts: Iterable[str], available: Sequence[str] | None = None, key: str = "--remap") -> dict[str, str]:
    """Several ``FROM:=TO`` rules as ``{FROM: TO}``.

    A FROM given twice is an error; with ``available`` (the bag's topics) every FROM must be
    one of them.  Clashes of the resulting names are found by :func:`plan_outputs`.
    """
    rules: dict[str, str] = {}
    for text in texts:
        src, dst = parse_remap(text, key)
        if src in rules:
            raise ConfigError(f"{key} {text!r}: {src} is already remapped to {rules[src]}")
        if available is not None and src not in available:
            raise BagError(f"{key} {text!r}: the bag has no topic {src!r}; its topics are: "
                           f"{', '.join(available) or '(none)'}")
        rules[src] = dst
    return rules


def plan_outputs(selected: Sequence[str], resolve: Callable[[str], str], *, clock: bool = False,
                 clock_rate_hz: float = 0.0, key: str = "remapping") -> tuple[dict[str, str], list[str]]:
    """``({bag topic: name it is published on}, [bag topics not replayed])``.

    ``resolve`` maps a bag topic to the name it is published on (the remapping rules:
    ``rcl``'s ``-r`` in the node, :func:`parse_remaps` in ``heli replay``).  Two topics
    published on one name are an error.  With ``clock`` the replay generates ``/clock``
    itself: the bag's own ``/clock`` is then not replayed (unless remapped elsewhere), and
    another topic remapped onto ``/clock`` is an error.  So is a replay with nothing to
    publish: no topic left, and no clock ticks of their own (``clock_rate_hz`` 0 ticks only
    at the log times of replayed messages).
    """
    outputs: dict[str, str] = {}
    dropped: list[str] = []
    seen: dict[str, str] = {}
    for topic in selected:
        name = resolve(topic)
        if clock and name == CLOCK:
            if topic != CLOCK:
                raise ConfigError(f"{key}: {topic} would be replayed on {CLOCK}, which the replay publishes itself "
                                  "(clock is on)")
            dropped.append(topic)
            continue
        if name in seen:
            raise ConfigError(f"{key}: {topic} and {seen[name]} would both be replayed on {name}")
        seen[name] = topic
        outputs[topic] = name
    if not outputs and not (clock and clock_rate_hz > 0):
        raise ConfigError(f"nothing to replay: the only selected topic is {CLOCK}, which the replay publishes "
                          "itself with clock on; select other topics too, or give a clock rate")
    return outputs, dropped


# ----------------------------------------------------------------------------- QoS
def bag_qos_profiles(info: Mapping[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """``{topic: offered profiles}`` from a ``rosbag2_bagfile_information`` mapping.

    Metadata version 9 stores the profiles as a YAML sequence, versions <= 8 as a YAML
    string (:func:`heli_bag.qos.parse_qos_profiles` reads and checks that form).
    """
    from heli_bag.qos import parse_qos_profiles

    out: dict[str, list[dict[str, Any]]] = {}
    for entry in info.get("topics_with_message_count", []):
        meta = entry["topic_metadata"]
        offered = meta.get("offered_qos_profiles", "")
        if isinstance(offered, str):
            offered = parse_qos_profiles(offered)
        if not isinstance(offered, list) or not all(isinstance(p, dict) for p in offered):
            raise BagError(f"topic {meta['name']}: offered_qos_profiles is not a list of QoS mappings")
        out[meta["name"]] = offered
    return out


def playback_qos(profiles: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The QoS to replay a topic with, from the profiles its publishers offered when recorded.

    As ``ros2 bag play`` adapts them: reliable only when every recorded publisher was
    reliable, transient_local only when every one was; keep_all if any was, else keep_last
    with the largest depth (at least 1).  No profiles: :data:`DEFAULT_QOS`.
    """
    if not profiles:
        return dict(DEFAULT_QOS)
    reliable = all(p.get("reliability", "reliable") in ("reliable", "system_default") for p in profiles)
    latched = all(p.get("durability", "volatile") == "transient_local" for p in profiles)
    keep_all = any(p.get("history") == "keep_all" for p in profiles)
    depths = [p.get("depth", 0) for p in profiles]
    depth = max([d for d in depths if isinstance(d, int) and not isinstance(d, bool)] + [1])
    return {"history": "keep_all" if keep_all else "keep_last", "depth": depth,
            "reliability": "reliable" if reliable else "best_effort",
            "durability": "transient_local" if latched else "volatile"}


# ----------------------------------------------------------------------------- schedule
@dataclass(frozen=True)
class Timeline:
    """Bag time -> wall time of one replay (module docstring, "Time").

    ``begin_ns``: the first bag time replayed (bag start + start offset); ``end_ns``: the end
    of the bag; ``rate``: replay speed factor (2.0 = twice as fast).
    """

    begin_ns: int
    end_ns: int
    rate: float = 1.0

    @classmethod
    def for_bag(cls, start_ns: int, end_ns: int, *, rate: float = 1.0, start_offset_s: float = 0.0,
                rate_key: str = "rate", offset_key: str = "start_offset_s") -> Timeline:
        """The timeline of a bag spanning ``[start_ns, end_ns]``; validates rate and offset
        (errors name them ``rate_key`` and ``offset_key``)."""
        rate = check_rate(rate, rate_key)
        offset = check_start_offset(start_offset_s, offset_key)
        offset_ns = int(round(offset * _NS))
        span = end_ns - start_ns
        if offset_ns > span:
            raise ConfigError(f"{offset_key}: {offset:g} s is past the end of the bag; expected a value in "
                              f"[0, {span / _NS:g}] (the bag's duration in s)")
        return cls(start_ns + offset_ns, end_ns, rate)

    @property
    def span_ns(self) -> int:
        """Bag time covered by one pass."""
        return self.end_ns - self.begin_ns

    @property
    def pass_ns(self) -> int:
        """Wall time of one pass (and the shift between passes of a loop)."""
        return max(int(round(self.span_ns / self.rate)), MIN_LOOP_PERIOD_NS)

    def wall_ns(self, log_ns: int, iteration: int = 0) -> int:
        """Wall time, from the start of the replay, at which bag time ``log_ns`` is replayed."""
        return iteration * self.pass_ns + int(round((log_ns - self.begin_ns) / self.rate))

    def clock_ticks(self, clock_rate_hz: float) -> Iterator[int]:
        """Bag times of the ``/clock`` ticks at ``clock_rate_hz`` (wall), begin to end."""
        step = max(1, int(round(self.rate * _NS / clock_rate_hz)))
        t = self.begin_ns
        while t <= self.end_ns:
            yield t
            t += step


@dataclass(frozen=True)
class Event:
    """One thing to publish: a bag message (``topic`` and its CDR ``data``) or a clock tick.

    ``wall_ns`` is when, from the start of the replay; ``log_ns`` the bag time;
    ``topic is None`` marks a ``/clock`` tick carrying ``log_ns``.
    """

    wall_ns: int
    log_ns: int
    topic: str | None = None
    data: bytes = b""
    iteration: int = 0

    @property
    def is_clock(self) -> bool:
        return self.topic is None


Messages = Callable[[], Iterable[tuple[str, int, bytes]]]


def schedule(read: Messages, timeline: Timeline, *, loop: bool = False, clock: bool = False,
             clock_rate_hz: float = 0.0, max_passes: int | None = None) -> Iterator[Event]:
    """The replay, event by event, in publishing order (module docstring).

    ``read()`` returns the selected messages as ``(topic, log_time_ns, data)`` in log-time
    order (:meth:`heli_bag.BagReader.raw_messages`); it is called once per pass.  Messages
    before ``timeline.begin_ns`` are skipped.  ``loop`` repeats passes until ``max_passes``
    (None: forever); a pass with nothing to publish ends the replay.  ``clock`` adds
    ``/clock`` ticks (``clock_rate_hz`` 0: one per distinct log time).
    """
    rate_hz = as_float("clock_rate_hz", clock_rate_hz, nonnegative=True)
    if max_passes is not None and max_passes < 1:
        raise ConfigError(f"max_passes: expected an integer >= 1 or None, got {max_passes!r}")
    i = 0
    while True:
        ticks = iter(timeline.clock_ticks(rate_hz)) if clock and rate_hz > 0 else iter(())
        next_tick = next(ticks, None)
        last_log: int | None = None
        sent = 0  # events of this pass
        for topic, log_ns, data in read():
            if log_ns < timeline.begin_ns:
                continue
            while next_tick is not None and next_tick <= log_ns:
                sent += 1
                yield Event(timeline.wall_ns(next_tick, i), next_tick, None, b"", i)
                next_tick = next(ticks, None)
            if clock and rate_hz == 0 and log_ns != last_log:
                yield Event(timeline.wall_ns(log_ns, i), log_ns, None, b"", i)
            last_log = log_ns
            sent += 1
            yield Event(timeline.wall_ns(log_ns, i), log_ns, topic, data, i)
        while next_tick is not None:
            sent += 1
            yield Event(timeline.wall_ns(next_tick, i), next_tick, None, b"", i)
            next_tick = next(ticks, None)
        i += 1
        if not loop or sent == 0 or (max_passes is not None and i >= max_passes):
            return


def clock_period_text(clock_rate_hz: float) -> str:
    """How the clock ticks, for log lines."""
    return "at each log time" if clock_rate_hz == 0 else f"at {clock_rate_hz:g} Hz"


# ----------------------------------------------------------------------------- the plan
#: How :func:`plan`'s errors name each option by default: the ``replay`` node's parameter
#: names (``remap``: the remapping rules).  ``heli replay`` names them by its flags.
PARAMETER_NAMES: Mapping[str, str] = {
    "rate": "rate", "start_offset_s": "start_offset_s", "topics": "topics", "loop": "loop", "clock": "clock",
    "clock_rate_hz": "clock_rate_hz", "wait_for_subscribers_s": "wait_for_subscribers_s", "remap": "remapping"}


class BagSpan(Protocol):
    """What :func:`plan` reads of a bag; a :class:`heli_bag.BagReader` is one."""

    topics: Mapping[str, str]  # topic -> pkg/msg/Type
    start_time_ns: int
    end_time_ns: int


@dataclass(frozen=True)
class Options:
    """The options of one replay, as given; :func:`plan` checks them.

    The fields are the ``replay`` node's parameters, and ``remap``: ``FROM:=TO`` rules
    (``heli replay --remap``; the node gets its remapping from rcl instead).  ``names`` says
    how errors name each field (missing ones: :data:`PARAMETER_NAMES`).
    """

    rate: Any = 1.0
    start_offset_s: Any = 0.0
    topics: Any = None
    loop: Any = False
    clock: Any = False
    clock_rate_hz: Any = 0.0
    wait_for_subscribers_s: Any = 0.0
    remap: Sequence[str] = ()
    names: Mapping[str, str] = field(default_factory=dict)

    def name(self, key: str) -> str:
        """How errors name option ``key`` (a field name)."""
        return self.names.get(key, PARAMETER_NAMES[key])


@dataclass(frozen=True)
class Plan:
    """One checked replay of one bag (:func:`plan`).

    ``selected``: the topics asked for (``Options.topics``, or all); ``outputs``: {bag topic:
    name it is published on}, in replay order; ``dropped``: selected topics that are not
    replayed (the bag's ``/clock`` when the replay publishes its own); ``remaps``: the
    ``Options.remap`` rules as {FROM: TO}.
    """

    timeline: Timeline
    bag_start_ns: int
    start_offset_s: float
    selected: tuple[str, ...]
    outputs: dict[str, str]
    dropped: tuple[str, ...]
    remaps: dict[str, str]
    loop: bool
    clock: bool
    clock_rate_hz: float
    wait_s: float

    @property
    def rate(self) -> float:
        return self.timeline.rate

    def resume_offset_s(self, next_ns: int) -> float:
        """:func:`resume_offset_s` of this bag."""
        return resume_offset_s(self.bag_start_ns, next_ns)


def plan(bag: BagSpan, options: Options, resolve: Callable[[str], str] | None = None) -> Plan:
    """Check ``options`` against ``bag``: the replay to run, or one error naming the option.

    The ``replay`` node and ``heli replay`` (before any DDS) both call it.  Checks, in order:
    rate > 0 and start offset >= 0 (:func:`check_rate`, :func:`check_start_offset`), ``loop``
    and ``clock`` booleans, ``clock_rate_hz >= 0`` and > 0 only with ``clock``,
    ``wait_for_subscribers_s >= 0``; ``topics`` among the bag's (:func:`select_topics`);
    the ``remap`` rules (:func:`parse_remaps`), each FROM one of the selected topics; the
    published names (:func:`plan_outputs`, with ``resolve`` -- rcl's remapping in the node --
    or else the ``remap`` rules); the start offset within the bag (:meth:`Timeline.for_bag`).
    Raises :class:`ConfigError`, or :class:`BagError` for a topic the bag does not have.
    """
    n = options.name
    rate = check_rate(options.rate, n("rate"))
    offset = check_start_offset(options.start_offset_s, n("start_offset_s"))
    loop = as_bool(n("loop"), options.loop)
    clock = as_bool(n("clock"), options.clock)
    clock_rate_hz = as_float(n("clock_rate_hz"), options.clock_rate_hz, nonnegative=True)
    if clock_rate_hz > 0 and not clock:
        raise ConfigError(f"{n('clock_rate_hz')}: only with {n('clock')} (no /clock is published without it)")
    wait_s = as_float(n("wait_for_subscribers_s"), options.wait_for_subscribers_s, nonnegative=True)
    available = list(bag.topics)
    selected = select_topics(available, options.topics, n("topics"))
    rules = parse_remaps(options.remap, available, n("remap"))
    for src, dst in rules.items():
        if src not in selected:
            raise ConfigError(f"{n('remap')} '{src}:={dst}': {src} is not replayed; the selected topics "
                              f"({n('topics')}) are: {', '.join(selected)}")
    outputs, dropped = plan_outputs(selected, resolve if resolve is not None else (lambda t: rules.get(t, t)),
                                    clock=clock, clock_rate_hz=clock_rate_hz, key=n("remap"))
    timeline = Timeline.for_bag(bag.start_time_ns, bag.end_time_ns, rate=rate, start_offset_s=offset,
                                rate_key=n("rate"), offset_key=n("start_offset_s"))
    return Plan(timeline=timeline, bag_start_ns=bag.start_time_ns, start_offset_s=offset, selected=tuple(selected),
                outputs=outputs, dropped=tuple(dropped), remaps=rules, loop=loop, clock=clock,
                clock_rate_hz=clock_rate_hz, wait_s=wait_s)


def resume_offset_s(bag_start_ns: int, next_ns: int) -> float:
    """The start offset (s after the bag's start) that resumes a replay stopped before bag time
    ``next_ns`` (the first event it had not published).

    Rounded down to the millisecond, so that a replay started there skips nothing; what was
    logged in that millisecond before ``next_ns`` is replayed again.
    """
    return max(0, next_ns - bag_start_ns) // 1_000_000 / 1_000


def stopped_text(offset_s: float, resume_option: str) -> str:
    """``stopped at 3.210 s into the bag (use --start-offset 3.210 to resume)``.

    ``offset_s`` is a :func:`resume_offset_s`; ``resume_option`` formats it as its user
    gives it: ``"--start-offset {}"`` (``heli replay``), ``"-p start_offset_s:={}"`` (node).
    """
    at = f"{offset_s:.3f}"
    return f"stopped at {at} s into the bag (use {resume_option.format(at)} to resume)"
