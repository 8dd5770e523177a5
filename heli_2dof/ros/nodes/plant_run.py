"""The parts of the plant node's run that are not ROS: its counters, its arming and its pacers.

:class:`heli_2dof.ros.nodes.plant_sim.PlantSim` owns one of each; they hold the numbers and
make the decisions, the node publishes and steps.  Times are wall seconds
(``time.monotonic``).
"""

from __future__ import annotations

from heli_2dof.ros.rt import LatencyHistogram

#: Real time: at most this many periods that the step timer skipped are stepped at once.
CATCH_UP_MAX = 5


class PlantCounters:
    """What a run counts: the values of the ``heli/plant_sim`` status (docs/nodes.md, "Diagnostics")."""

    def __init__(self) -> None:
        self.steps = 0
        self.command_timeouts = 0
        self.resends = 0
        self.deadline_misses = 0
        self.stale_commands = 0
        self.non_finite = 0
        self.commands_over_limit = 0
        self.over_limit_last = "n/a"  # the newest refused command, its stamp and the limit
        self.latencies = LatencyHistogram()  # O(1) per sample; percentiles in the 1 s status
        # Real time: how late each step ran after its due time on the timer's grid, the
        # periods the timer skipped (rcl moves a late timer on by whole periods) that were
        # stepped at once, and those beyond CATCH_UP_MAX, by which the plant fell behind.
        self.tick_late = LatencyHistogram()
        self.late_periods = 0
        self.skipped_periods = 0
        self.stalls = 0  # steps later than stall_limit_s (the first ends the run)
        self.recorder_waits = 0

    def values(self) -> dict[str, str]:
        """The counters as status values, in the order of the status."""
        return {
            "steps": str(self.steps),
            "command_timeouts": str(self.command_timeouts),
            "resends": str(self.resends),
            "deadline_misses": str(self.deadline_misses),
            "stale_commands": str(self.stale_commands),
            "non_finite": str(self.non_finite),
            "commands_over_limit": str(self.commands_over_limit),
            "over_limit_last": self.over_limit_last,
            "latency_median_ms": self.latencies.percentile_ms(50),
            "latency_p99_ms": self.latencies.percentile_ms(99),
            "latency_max_ms": self.latencies.max_ms(),
            "tick_late_median_ms": self.tick_late.percentile_ms(50),
            "tick_late_p99_ms": self.tick_late.percentile_ms(99),
            "tick_late_max_ms": self.tick_late.max_ms(),
            "late_periods": str(self.late_periods),
            "skipped_periods": str(self.skipped_periods),
            "stalls": str(self.stalls),
            "recorder_waits": str(self.recorder_waits),
        }


class Arming:
    """Arming of the real-time loop (docs/nodes.md, "Arming").

    Sample 0 is published again every period (a ping), the plant at rest, until ``samples``
    consecutive pings have been answered within one period (``period_s``) each; then the
    loop engages.  Beyond ``timeout_s`` of arming the run ends (``arming_timeout``)."""

    def __init__(self, samples: int, timeout_s: float, period_s: float) -> None:
        self.samples, self.timeout_s, self.period_s = samples, timeout_s, period_s
        self.ok = 0  # pings answered in time, in a row
        self.pings = 0
        self.armed_after_s: float | None = None
        self.answered = False
        self.ping_wall = 0.0  # when the newest ping was published
        self.start_wall = 0.0
        self.latency_max = 0.0

    def begin(self, now: float) -> None:
        """The first ping is published at ``now``."""
        self.start_wall = self.ping_wall = now
        self.pings = 1

    def answer(self, rx: float) -> None:
        """The command for the newest ping arrived at ``rx``."""
        lat = rx - self.ping_wall
        self.latency_max = max(self.latency_max, lat)
        if lat <= self.period_s:
            self.answered = True

    def tick(self, now: float) -> str:
        """One period: ``engage``, ``timed_out``, or ``ping`` (publish sample 0 again, now)."""
        self.ok = self.ok + 1 if self.answered else 0
        if self.ok >= self.samples:
            self.armed_after_s = now - self.start_wall
            return "engage"
        if now - self.start_wall > self.timeout_s:
            return "timed_out"
        self.answered = False
        self.ping_wall = now
        self.pings += 1
        return "ping"

    def hold(self, now: float) -> None:
        """A ping that does not count towards arming (a disarmed rig driver pings sample 0
        at 0 V): the run of answered pings and the arming timeout start again at ``now``."""
        self.start_wall = self.ping_wall = now
        self.ok, self.answered = 0, False
        self.pings += 1

    def timeout_message(self, input_topic: str) -> str:
        return (f"arming timed out after {self.timeout_s:g} s: the command for sample 0 came back within one "
                f"period ({self.period_s * 1e3:g} ms) in at most {self.ok} consecutive of the {self.samples} "
                f"periods needed ({self.pings} pings; slowest answer {self.latency_max * 1e3:.1f} ms); is "
                f"{input_topic} connected and the machine fast enough for this rate?")

    def values(self) -> dict[str, str]:
        return {"arm_samples": str(self.samples), "arm_pings": str(self.pings),
                "arm_s": f"{self.armed_after_s:.3f}" if self.armed_after_s is not None else "n/a"}


class RealtimePacer:
    """Real time: the grid of due times of the step timer (one every ``period_s``).

    The plant keeps to the wall clock: a tick more than one period late (rcl then skips the
    periods in between) is followed at once by the steps of those periods, at most
    ``CATCH_UP_MAX`` (``late_periods``); beyond that the plant falls behind
    (``skipped_periods``)."""

    def __init__(self, period_s: float, stall_limit_s: float, counters: PlantCounters) -> None:
        self.period_s, self.stall_limit_s, self.counters = period_s, stall_limit_s, counters
        self.due: float | None = None

    def start(self, now: float) -> None:
        self.due = now

    def late(self, now: float) -> float:
        """How late the tick at ``now`` runs after its due time (the grid moves on one period)."""
        self.due += self.period_s
        return now - self.due

    def stalled(self, late: float) -> bool:
        """True (and counted) for a tick later than ``stall_limit_s``: the run is not real time."""
        if late > self.stall_limit_s:
            self.counters.stalls += 1
            return True
        return False

    def behind(self, late: float) -> int:
        """The periods the timer skipped before this tick; the grid moves past them and the
        tick's lateness within its period is counted."""
        n = int(late // self.period_s) if late >= self.period_s else 0
        self.due += n * self.period_s
        self.counters.tick_late.add(late - n * self.period_s)
        return n

    def catch_up(self, behind: int) -> int:
        """How many of ``behind`` skipped periods to step at once (the rest are counted as skipped)."""
        n = min(behind, CATCH_UP_MAX)
        self.counters.late_periods += n
        self.counters.skipped_periods += behind - n
        return n


class LockstepPacer:
    """Lockstep: one sample in flight, stepped when its command arrives.

    A sample unanswered for ``resend_s`` is published again (one lost at start-up would stall
    the run); with a recorder ``window`` (``recorder_window`` > 0) sample k is published only
    while the recorder's progress is at most ``window`` samples behind."""

    def __init__(self, window: int, resend_s: float, counters: PlantCounters) -> None:
        self.window, self.resend_s, self.counters = window, resend_s, counters
        self.recorded_k = -1
        self.holding = False
        self.resent_wall: float | None = None

    def hold(self, k: int) -> bool:
        """True (and counted) if sample ``k`` must wait for the recorder."""
        if self.window and k - self.recorded_k > self.window:
            self.holding = True
            self.counters.recorder_waits += 1
            return True
        return False

    def recorded(self, k: int, current: int) -> bool:
        """The recorder holds sample ``k``; True if the held sample ``current`` may go now."""
        self.recorded_k = max(self.recorded_k, k)
        if self.holding and current - self.recorded_k <= self.window:
            self.holding = False
            return True
        return False

    def published(self) -> None:
        self.resent_wall = None

    def due(self, now: float, published_wall: float, timeout_s: float) -> str:
        """What the timeout check does at ``now`` for the sample published at ``published_wall``:
        ``timeout`` (step without a new command), ``resend`` or ``wait``."""
        if now - published_wall >= timeout_s:
            return "timeout"
        if now - (self.resent_wall or published_wall) >= self.resend_s:
            self.resent_wall = now
            self.counters.resends += 1
            return "resend"
        return "wait"
