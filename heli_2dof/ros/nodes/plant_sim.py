"""``plant_sim``: the simulated 2-DOF helicopter as a node (docs/nodes.md, docs/design.md sections 5-6).

Publishes the measured state on ``/heli/joint_states`` (and ``/clock``) and integrates eq. (4)
with the applied voltage it receives on ``/heli/voltage_applied`` (remappable, e.g. to
``/heli/voltage_cmd``).

* **lockstep** (default): sample k is published, then the plant waits for the applied command
  stamped t_k; its arrival advances the plant one control period (physics substeps) and sample
  k+1 is published from the subscription callback itself.  These are exactly the operations of
  :func:`heli_2dof.sim.loop.run_sampled`, in the same order (``measure`` once per published
  sample, ``advance(x, u_f, t_k, h, substeps)``, ``in_bounds``), so the states are
  bit-identical to ``heli sim --mode sampled``.  A command missing for ``command_timeout_s``
  of wall time makes the plant step with 0 V (or the held command) and count a timeout.
* **realtime**: a steady wall timer at ``control_rate_hz * real_time_factor`` advances the
  plant with the newest command held (zero-order hold); deadline misses and latency are
  counted.

The run has ``n = round(duration_s / h)`` samples (k = 0 .. n-1).  When the command for
sample n-1 has been applied, or when the state leaves its bounds, the plant publishes the
``heli/run`` status on ``/diagnostics``, stops stepping and idles until it is shut down.
"""

from __future__ import annotations

import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.ros.intra import one_chain, routable
from heli_2dof.contract.params import schema
from heli_2dof.contract.realtime import REALTIME_KEYS, settings_from
from heli_2dof.ros.rt import DEFERRED
from heli_2dof.ros.nodes.inputs import InputGuard, InputRejected, all_finite, voltage_wire
from heli_2dof.ros.nodes.parameters import SchemaNode, given_values, plain
from heli_2dof.ros.nodes.plant_run import Arming, LockstepPacer, PlantCounters, RealtimePacer
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT, QOS_PROGRESS, RECORDED_TOPIC
from heli_2dof.ros.nodes import spin
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.ros.nodes.status import serve_matched
from heli_2dof.ros.nodes.timers import wall_timer
from heli_sim.grid import SampleGrid
from heli_sim.params import get_param_set
from heli_sim.plant import PLANT_KEYS, plant_from_config

NODE_NAME = "plant_sim"
#: Publish times of the most recent samples, for latencies of late commands (real time).
PUBLISH_RING = 1024
AUTOSTART_POLL_S = 0.05
AUTOSTART_SETTLE_S = 0.2
#: Lockstep: publish the current sample again if it has not been answered after this long.
LOCKSTEP_RESEND_S = 1.0
DIAGNOSTICS_PERIOD_S = 1.0

SCHEMA = schema(NODE_NAME)
#: Parameters that may be changed while the node runs (validated by the schema on set).
RUNTIME_PARAMS = tuple(p.name for p in SCHEMA.node if p.tunable)
#: The node's own keys and duration_s: attributes of the node (the real-time settings are
#: the process's, :attr:`PlantSim.rt_settings`).
_NODE_PARAMS = tuple(p for p in (*SCHEMA.run, *SCHEMA.node) if p.name not in REALTIME_KEYS)


class PlantSim(SchemaNode):
    """The plant node.  What it counts is in ``counts`` (:class:`PlantCounters`), its arming
    in ``arming`` and its pacing in ``lockstep`` / ``realtime``; ``guard.rejected`` counts
    the refused commands."""

    #: The node's name and schema (the rig driver, a subclass, has its own).
    node_name, node_schema = NODE_NAME, SCHEMA

    def __init__(self, **kwargs):
        super().__init__(self.node_name, **kwargs)
        self._declare()
        DEFERRED.closer = True  # this process's deferred work runs when the loop has closed
        # Sampling exactly as run_sampled.
        self.grid = SampleGrid.for_run(self.plant.control_rate_hz, self.duration_s, self.plant.physics_rate_hz)
        self.period_ns, self.h, self.n, self.substeps = self.grid.period_ns, self.grid.h, self.grid.n, self.grid.substeps
        self._init_run()
        self._create_endpoints()
        self._diag_timer = self._wall_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self._step_timer = None  # realtime pacing
        self._timeout_timer = None  # lockstep command timeout
        self._poll_timer = None
        self._ready_since: float | None = None
        if self.autostart:
            self._poll_timer = self._wall_timer(AUTOSTART_POLL_S, self._poll_autostart)
        self.get_logger().info(
            f"{self.mode}: {self.n} samples at {self.plant.control_rate_hz:g} Hz ({self.substeps} substeps), "
            f"input {self._cmd_sub.topic_name}, state {self.state_topic}; "
            + (f"autostart after {self.wait_for_subscribers} subscriber(s) and an input publisher"
               if self.autostart else "waiting for ~/start"))

    def _declare(self) -> None:
        """Declare the parameters, build the plant and set the node's own keys as attributes."""
        overrides = given_values(self)
        # The whole model section first, as `heli sim` checks it (cross-key checks included).
        plant_from_config({k: v for k, v in overrides.items() if k in PLANT_KEYS})
        # The default of `centripetal` is the form of the chosen parameter set, so that
        # passing the declared value to plant_from_config equals leaving it out.
        centripetal = get_param_set(overrides.get("param_set", "paper")).centripetal
        values = self.declare_schema(self.node_name, self.node_schema.flat(), defaults={"centripetal": centripetal})
        self.rt_settings = settings_from(NODE_NAME, values)
        self.plant = plant_from_config({k: values[k] for k in PLANT_KEYS})
        self.plant.advance(self.plant.x0, np.zeros(2), 0.0, 1e-3, 1)  # compiled kernel ready before the run
        for p in _NODE_PARAMS:
            setattr(self, p.name, p.parse(f"{NODE_NAME}.{p.name}", values[p.name]))
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _init_run(self) -> None:
        """The state of the run, its counters, its arming and its pacers."""
        self.x = self.plant.x0.copy()
        self.k = 0  # index of the sample published last (the one awaiting its command)
        self.started = False
        self.finished = False
        # waiting | arming | running | completed | state_bounds | non_finite | arming_timeout | stalled
        # | interrupted
        self.status = "waiting"
        self.message = ""
        self._last_pub_ns: int | None = None
        self._last_pub_wall = 0.0
        self._ring_k = np.full(PUBLISH_RING, -1, dtype=np.int64)
        self._ring_t = np.zeros(PUBLISH_RING)
        self._got_k = False  # lockstep/realtime: command stamped t_k received
        self._held = np.zeros(2)  # last applied command (for `hold`)
        self._newest: tuple[int, np.ndarray, float] | None = None  # realtime: (stamp ns, u, wall rx)
        self._wall_start = self._wall_end = None
        self._sample_msgs = None
        self.guard = InputGuard(self)
        self.counts = PlantCounters()
        period_s = self.h / self.real_time_factor
        self.arming = Arming(self.arm_samples, self.arm_timeout_s, period_s)
        self.realtime = RealtimePacer(period_s, self.stall_limit_s, self.counts)
        # Lockstep paced by the recorder: sample k waits while the recorder holds less than k - window.
        self.lockstep = LockstepPacer(self.recorder_window if self.mode == "lockstep" else 0, LOCKSTEP_RESEND_S,
                                      self.counts)

    def _create_endpoints(self) -> None:
        """Publishers of /clock and the state (their messages as CDR bytes, refilled each
        sample: :class:`heli_2dof.contract.messages.RawSample`), the command subscription,
        ``~/start``, ``~/matched`` and the recorder's progress."""
        self._clock_raw = m.RawSample.of(tp.CLOCK)
        self._state_raw = m.RawSample.of(tp.JOINT_STATES)
        self._state_pub = self.create_publisher(JointState, tp.relative(tp.JOINT_STATES), QOS_OUT)
        self._clock_pub = self.create_publisher(ClockMsg, tp.relative(tp.CLOCK), QOS_OUT) if self.publish_clock else None
        serve_matched(self, self._clock_pub, self._state_pub)
        self._diag_pub = self.diagnostics_publisher()
        self._read_command = voltage_wire(tp.VOLTAGE_APPLIED)  # CDR bytes: a raw subscription
        self._cmd_sub = routable(self.create_subscription(JointState, tp.relative(tp.VOLTAGE_APPLIED), self._on_command, QOS_LOOP,
                                                          raw=True))
        self.input_topic = tp.contract_name(self._cmd_sub.topic_name, self.get_namespace())
        self.state_topic = self._state_pub.topic_name
        self._start_srv = self.create_service(Trigger, "~/start", self._on_start_service)
        self._recorded_sub = (self.create_subscription(ClockMsg, RECORDED_TOPIC, self._on_recorded, QOS_PROGRESS)
                              if self.lockstep.window else None)

    # -- helpers -------------------------------------------------------------------------
    def _wall_timer(self, period_s: float, callback):
        return wall_timer(self, period_s, callback)

    def _drop_timer(self, timer) -> None:
        if timer is not None:
            timer.cancel()
            self.destroy_timer(timer)

    def _on_set_parameters(self, params) -> SetParametersResult:
        # Values arrive checked by the schema (SchemaNode.set_parameters_atomically).
        new = {p.name: plain(p.value) for p in params if p.name in RUNTIME_PARAMS}
        for name, value in new.items():
            setattr(self, name, value)
        if "command_timeout_s" in new and self._timeout_timer is not None:
            self._drop_timer(self._timeout_timer)
            self._timeout_timer = self._wall_timer(self._timeout_check_period(), self._check_timeout)
        return SetParametersResult(successful=True)

    def _timeout_check_period(self) -> float:
        return min(0.05, max(0.002, self.command_timeout_s / 10.0))

    # -- start -----------------------------------------------------------------------------
    def _poll_autostart(self) -> None:
        if self.started:
            self._drop_timer(self._poll_timer)
            self._poll_timer = None
            return
        now = time.monotonic()
        if self._ready_since is None:
            if self.connected():
                self._ready_since = now  # give the matching of the endpoints a moment
        elif now - self._ready_since >= AUTOSTART_SETTLE_S:
            self.start()

    def connected(self) -> bool:
        """Matched (not merely discovered): subscribers of the state, a publisher of the input."""
        return (self._state_pub.get_subscription_count() >= self.wait_for_subscribers
                and self._cmd_sub.get_publisher_count() >= 1)

    def _on_start_service(self, request, response):
        if self.started:
            response.success = False
            response.message = f"already started ({self.status})"
        elif not self.connected():
            response.success = False
            response.message = (f"not connected yet: {self._state_pub.get_subscription_count()} of "
                                f"{self.wait_for_subscribers} state subscribers, "
                                f"{self._cmd_sub.get_publisher_count()} input publishers")
        else:
            self.start()
            response.success = True
            response.message = f"started: {self.mode}, {self.n} samples"
        return response

    def start(self) -> bool:
        """Start the run (once).  Returns False if it had already been started."""
        if self.started:
            return False
        self.started = True
        self.status = "running"
        self._drop_timer(self._poll_timer)
        self._poll_timer = None
        self._wall_start = time.monotonic()
        self.get_logger().info(f"run started: {self.mode}, {self.n} samples")
        if self.n <= 0:
            self._finish("completed", "")
            return True
        arming = self.mode != "lockstep" and self.arm_samples > 0
        if arming:  # before the first ping: its answer may come back within the publish
            self.status = "arming"
            self.arming.begin(time.monotonic())
        if not self._publish_sample() or self.finished:  # (composed lockstep may finish in there)
            return True
        if self.mode == "lockstep":
            self._timeout_timer = self._wall_timer(self._timeout_check_period(), self._check_timeout)
        elif arming:
            self._step_timer = self._wall_timer(self.h / self.real_time_factor, self._on_arm_tick)
        else:
            self._start_stepping()
        return True

    def _start_stepping(self) -> None:
        """The real-time step timer; its grid of due times starts now (``_on_tick``)."""
        self._step_timer = self._wall_timer(self.h / self.real_time_factor, self._on_tick)
        self.realtime.start(time.monotonic())

    # -- arming (real time) ------------------------------------------------------------------
    def _on_arm_tick(self) -> None:
        """One period of arming: engage, give up or ping again (:meth:`Arming.tick`)."""
        if self.finished:
            return
        now = time.monotonic()
        what = self.arming.tick(now)
        if what == "engage":
            self._engage()
        elif what == "timed_out":
            self._finish("arming_timeout", self.arming.timeout_message(self.input_topic))
        else:  # ping again: the same messages (same stamp, same state; the plant stays at rest)
            self._republish()

    def _republish(self) -> None:
        """Publish the current sample's messages again (same stamp, same values)."""
        if self._clock_pub is not None:
            self._clock_pub.publish(self._sample_msgs[0])
        self._state_pub.publish(self._sample_msgs[1])

    def _engage(self) -> None:
        """Armed: sample 0's command is here; step now and pace by the step timer from here on."""
        self._drop_timer(self._step_timer)
        self.status = "running"
        self._wall_start = self.arming.ping_wall  # sample 0 as published last
        self._ring_k[0], self._ring_t[0] = 0, self.arming.ping_wall
        self.get_logger().info(f"armed after {self.arming.armed_after_s:.3f} s ({self.arming.pings} pings): "
                               "the loop is engaged")
        self._start_stepping()
        self._step(self._newest[1])

    # -- the loop --------------------------------------------------------------------------
    def _publish_sample(self) -> bool:
        """Publish /clock and the measured state of sample ``self.k``."""
        ns, _t = self.grid.stamp(self.k)
        y = self.measure()
        if not all_finite(y):  # cannot happen for an in-bounds state; guard anyway
            self.counts.non_finite += 1
            self._finish("non_finite", f"plant measurement is non-finite at t={ns * 1e-9:.4f} s")
            return False
        self._sample_msgs = (self._clock_raw.fill(ns), self._state_raw.fill(ns, y.tolist()))
        self.lockstep.published()
        # The sample's bookkeeping comes first: in a container its command can come back
        # within the publish below (heli_2dof.ros.intra).
        now = time.monotonic()
        self._last_pub_ns, self._last_pub_wall = ns, now
        i = self.k % PUBLISH_RING
        self._ring_k[i], self._ring_t[i] = self.k, now
        self._got_k = False
        with one_chain():  # in a container: /clock's DDS writes do not delay the state
            if self._clock_pub is not None:
                self._clock_pub.publish(self._sample_msgs[0])
            self._state_pub.publish(self._sample_msgs[1])
        return True

    def measure(self) -> np.ndarray:
        """The measurement of sample ``self.k`` (once per published sample)."""
        return self.plant.measure(self.x)

    def advance(self, u_f: np.ndarray, t: float) -> np.ndarray:
        """The state one period after ``t`` with ``u_f`` held."""
        return self.plant.advance(self.x, u_f, t, self.h, self.substeps)

    def _step(self, u_f: np.ndarray) -> None:
        """Advance from sample k to k+1 with ``u_f`` held, as run_sampled does; publish k+1."""
        _ns, t = self.grid.stamp(self.k)
        self.x = self.advance(u_f, t)
        self._held = u_f
        self.counts.steps += 1
        if not self.plant.in_bounds(self.x):
            self._finish("state_bounds", self.plant.bounds_message(t + self.h, self.x))
            return
        self.k += 1
        if self.k >= self.n:
            self._finish("completed", "")
            return
        if self.lockstep.hold(self.k):
            return  # published by _on_recorded once the recorder has caught up
        self._publish_sample()

    def _on_recorded(self, msg) -> None:
        """The recorder's progress: publish the held sample once it is within the window."""
        k = (msg.clock.sec * 1_000_000_000 + msg.clock.nanosec) // self.period_ns
        if self.lockstep.recorded(k, self.k) and not self.finished:
            self._publish_sample()

    def _timeout_command(self) -> np.ndarray:
        self.counts.command_timeouts += 1
        self.get_logger().warning(
            f"no applied command on {self.input_topic} for {self.command_timeout_s:g} s: "
            f"stepping with {'0 V' if self.command_timeout_action == 'zero' else 'the held command'} "
            f"({self.counts.command_timeouts} timeouts so far)", throttle_duration_sec=2.0)
        if self.command_timeout_action == "hold":
            return self._held.copy()
        return np.zeros(2)

    def _on_command(self, data: bytes) -> None:
        try:
            ns, u = self._read_command(data)
        except InputRejected as exc:
            self.guard.reject(self.input_topic, str(exc))
            return
        if not self._within_limit(ns, u):
            return
        rx = time.monotonic()
        if not self.started or self.finished:
            self.counts.stale_commands += 1
        elif self.mode == "lockstep":
            self._lockstep_command(ns, u, rx)
        elif self.status == "arming":
            if ns == self._last_pub_ns:  # the answer to the newest ping
                self.arming.answer(rx)
                self._newest = (ns, u, rx)
            else:
                self.counts.stale_commands += 1
        else:
            self._realtime_command(ns, u, rx)

    def _within_limit(self, ns: int, u: np.ndarray) -> bool:
        """False (refused and counted) for a command beyond ``command_limit_v``: never applied."""
        lim = self.command_limit_v
        if abs(u[0]) <= lim and abs(u[1]) <= lim:
            return True
        c = self.counts
        c.commands_over_limit += 1
        c.over_limit_last = (f"[{u[0]:.6g}, {u[1]:.6g}] V for t={ns * 1e-9:.6f} s beyond command_limit_v = "
                             f"{self.command_limit_v:g} V")
        self.guard.reject(self.input_topic, f"command {c.over_limit_last}")
        if c.commands_over_limit == 1:
            self._publish_diagnostics()  # at once: heli run fails the run on it
        return False

    def _lockstep_command(self, ns: int, u: np.ndarray, rx: float) -> None:
        if ns != self._last_pub_ns:
            self.counts.stale_commands += 1
            return
        self.counts.latencies.add(rx - self._last_pub_wall)
        self._step(u)  # publishes sample k+1 right here: no timer in the loop
        DEFERRED.run()

    def _realtime_command(self, ns: int, u: np.ndarray, rx: float) -> None:
        """Keep the newest command (zero-order hold)."""
        if ns % self.period_ns or (self._newest is not None and ns <= self._newest[0]) or ns > self._last_pub_ns:
            self.counts.stale_commands += 1
            return
        kc = ns // self.period_ns
        i = kc % PUBLISH_RING
        if self._ring_k[i] == kc:
            self.counts.latencies.add(rx - self._ring_t[i])
        if ns == self._last_pub_ns:
            self._got_k = True
        self._newest = (ns, u, rx)
        DEFERRED.run()  # the loop has closed for this sample: the idle time begins

    def _check_timeout(self) -> None:
        """Lockstep: no command stamped t_k for command_timeout_s of wall time -> step anyway."""
        if self.finished or not self.started or self.lockstep.holding:
            return  # (holding: the sample is not published yet, no command is due)
        what = self.lockstep.due(time.monotonic(), self._last_pub_wall, self.command_timeout_s)
        if what == "timeout":
            self._step(self._timeout_command())
        elif what == "resend":
            # A sample lost at start-up would stall lockstep: publish the same messages again
            # (the same stamp and values; nodes answer a stamp once, the recorder keeps one).
            self._republish()

    def _on_tick(self) -> None:
        """Real time: advance one period with the newest command held, and catch up the
        periods the timer skipped (:class:`RealtimePacer`).  In a container the loop closes
        within each step (heli_2dof.ros.intra), so every caught-up sample still gets its own
        command."""
        if self.finished:
            return
        if DEFERRED.queue:  # a sample whose command never came: do its deferred work now
            DEFERRED.run()
        now = time.monotonic()
        pacer = self.realtime
        late = pacer.late(now)
        if pacer.stalled(late):  # stopped (SIGSTOP) or starved: the run is not real time
            self._finish("stalled", f"the plant's step ran {late:.3f} s late at t={self.k * self.h:.3f} s "
                                    f"(stall_limit_s = {self.stall_limit_s:g} s): the loop's process was stopped "
                                    f"or starved; {self.counts.skipped_periods} periods skipped before")
            return
        behind = pacer.behind(late)
        self._tick_step(now)
        for _ in range(pacer.catch_up(behind)):
            if self.finished:
                break
            self._tick_step(time.monotonic())

    def _tick_step(self, now: float) -> None:
        if not self._got_k:
            self.counts.deadline_misses += 1
        newest = self._newest
        last_rx = newest[2] if newest is not None else self._wall_start
        if now - last_rx > self.command_timeout_s:
            u = self._timeout_command()
        else:
            u = newest[1] if newest is not None else np.zeros(2)
        self._step(u)

    # -- end and diagnostics -----------------------------------------------------------------
    def _finish(self, status: str, message: str) -> None:
        if self.finished:
            return
        self.finished = True
        self.status, self.message = status, message
        self._wall_end = time.monotonic()
        self._drop_timer(self._step_timer)
        self._drop_timer(self._timeout_timer)
        self._step_timer = self._timeout_timer = None
        if status == "completed":
            self.get_logger().info(
                f"run completed: {self.counts.steps} steps in {self._wall_end - self._wall_start:.3f} s wall")
        else:
            self.get_logger().error(f"run ended ({status}): {message}")
        DEFERRED.run()
        self._publish_diagnostics()

    def counters(self) -> dict[str, str]:
        """The values of the ``heli/plant_sim`` status."""
        wall = None
        if self._wall_start is not None:
            wall = (self._wall_end if self._wall_end is not None else time.monotonic()) - self._wall_start
        values = {f"rejected_{self.input_topic.replace('/', '_')}": str(self.guard.rejected[self.input_topic])}
        values["rejected_total"] = str(sum(self.guard.rejected.values()))
        values.update(self.counts.values())
        values.update(self.parameter_limit.counters() if getattr(self, "parameter_limit", None) else {})
        values["state"] = self.status
        values.update(self.arming.values())
        values.update({
            "mode": self.mode,
            "samples": str(self.n),
            "wall_s": f"{wall:.3f}" if wall is not None else "n/a",
            "steps_per_wall_s": f"{self.counts.steps / wall:.1f}" if wall else "n/a",
            # The voltage applied in the last step (0 V after a command timeout with action
            # zero) and, in real time, the wall age of the newest accepted command.
            "applied_pitch_v": repr(float(self._held[0])),
            "applied_yaw_v": repr(float(self._held[1])),
            "command_age_s": f"{time.monotonic() - self._newest[2]:.6f}" if self._newest is not None else "n/a",
        })
        values.update(self.parameter_counters())
        return values

    def sim_time_s(self) -> float:
        """The time of the sample published last (the plant's clock is the wall's)."""
        return self.k * self.h

    def run_warnings(self) -> str:
        """What the run did beyond its soft bounds (``warn_*``), with the counts; '' if nothing."""
        over = []
        if self.mode == "realtime" and self.counts.skipped_periods > self.warn_skipped_periods:
            skipped = self.counts.skipped_periods
            over.append(f"skipped_periods {skipped} (> warn_skipped_periods {self.warn_skipped_periods}: the plant "
                        f"fell {skipped * self.h / self.real_time_factor:.3f} s behind the wall clock)")
        if self.counts.command_timeouts > self.warn_command_timeouts:
            over.append(f"command_timeouts {self.counts.command_timeouts} (> warn_command_timeouts "
                        f"{self.warn_command_timeouts}: steps taken without a new command)")
        return "; ".join(over)

    def run_status(self):
        """The ``heli/run`` status (:func:`heli_2dof.contract.messages.run_status`, as ``heli sim`` writes it)."""
        extra = {"steps": str(self.counts.steps), "command_timeouts": str(self.counts.command_timeouts)}
        if self.mode == "realtime":
            extra.update(skipped_periods=str(self.counts.skipped_periods), late_periods=str(self.counts.late_periods),
                         deadline_misses=str(self.counts.deadline_misses))
        return m.run_status(self.status, self.message, controller=self.run_label, mode=self.mode,
                            rate_hz=self.plant.control_rate_hz, plant=self.plant,
                            extra=extra | ({"run_id": self.run_id} if self.run_id else {}),
                            warnings=self.run_warnings() if self.status == "completed" else "")

    def _publish_diagnostics(self) -> None:
        c = self.counters()
        if self.status in ("state_bounds", "non_finite", "interrupted", "arming_timeout", "stalled", "card_error"):
            level, text = m.ERROR, self.status
        elif int(c["rejected_total"]) or self.counts.command_timeouts or self.counts.deadline_misses or \
                self.counts.skipped_periods:
            level, text = m.WARN, f"{self.status}: timeouts/deadline misses/rejected inputs"
        else:
            level, text = m.OK, self.status
        statuses = [m.diagnostic_status(f"heli/{NODE_NAME}", level, text, c)]
        if self.finished:
            statuses.append(self.run_status())  # repeated each second: the last one is authoritative
        ns = self._last_pub_ns if self._last_pub_ns is not None else 0
        self._diag_pub.publish(m.diagnostic_array(ns, statuses))

    def close(self) -> None:
        """Called by run_node before destroy_node: stop the timers; a run cut short by a
        signal is reported as ``interrupted`` (best effort: the context may be gone)."""
        for timer in (self._step_timer, self._timeout_timer, self._poll_timer, self._diag_timer):
            if timer is not None:
                timer.cancel()
        if self.started and not self.finished:
            self.finished = True
            self.status = "interrupted"
            by = f" by {spin.STOPPED_BY}" if spin.STOPPED_BY else ""
            self.message = f"interrupted{by} at t={self.k * self.h:.3f} s"
            self._wall_end = time.monotonic()
            try:
                self._publish_diagnostics()
            except Exception:  # noqa: BLE001 - shutting down: nothing more to do
                pass


def main() -> None:
    node_main(PlantSim)


if __name__ == "__main__":
    main()
