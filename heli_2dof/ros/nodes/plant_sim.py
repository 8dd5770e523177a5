"""``plant_sim``: the simulated 2-DOF helicopter as a node (docs/nodes.md, DESIGN.md sections 5-6).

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
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from heli_2dof.ros import messages as m
from heli_2dof.ros import topics as tp
from heli_2dof.ros.rt import DEFERRED, REALTIME_SPECS, LatencyHistogram, settings_from
from heli_common.errors import ConfigError
from heli_2dof.sim.loop import _bounds_message, control_period_ns, sample_time
from heli_2dof.ros.nodes.common import (
    QOS_LOOP,
    QOS_OUT,
    QOS_STATUS,
    InputGuard,
    InputRejected,
    ParamSpec,
    all_finite,
    declare,
    node_main,
    plain,
    parse_voltage,
    wall_timer,
)
from heli_common.validate import as_bool, as_choice, as_float, as_int
from heli_sim.integrators import CONTINUOUS_METHODS, FIXED_STEP
from heli_sim.params import CENTRIPETAL_FORMS, PARAM_SETS, get_param_set
from heli_sim.plant import DEFAULT_PHYSICS_RATE_HZ, PLANT_KEYS, QUANSER_ENCODER_COUNTS, QUANSER_VOLTAGE_LIMIT_V, plant_from_config

NODE_NAME = "plant_sim"
MODES = ("lockstep", "realtime")
TIMEOUT_ACTIONS = ("zero", "hold")
#: Parameters that may be changed while the node runs (validated in the on-set callback).
RUNTIME_PARAMS = ("command_timeout_s", "command_timeout_action", "run_label")
#: Publish times of the most recent samples, for latencies of late commands (real time).
PUBLISH_RING = 1024
AUTOSTART_POLL_S = 0.05
AUTOSTART_SETTLE_S = 0.2
#: Lockstep: publish the current sample again if it has not been answered after this long.
LOCKSTEP_RESEND_S = 1.0
DIAGNOSTICS_PERIOD_S = 1.0



def _k(name: str) -> str:
    return f"{NODE_NAME}.{name}"


def plant_specs(centripetal_default: str = "printed") -> list[ParamSpec]:
    """The plant model parameters (:data:`heli_sim.plant.PLANT_KEYS`), defaults as in
    :func:`heli_sim.plant.plant_from_config`.  All structural: read-only."""
    sets = "|".join(PARAM_SETS)
    specs = [
        ParamSpec("param_set", "paper", f"plant parameter set (Table 2): {sets}", True, constraints=f"one of {sets}"),
        ParamSpec("centripetal", centripetal_default,
                  "pitch centripetal term: printed (M L, eq. 1 as printed) or quanser (M L^2); default: the param set's",
                  True, constraints=f"one of {'|'.join(CENTRIPETAL_FORMS)}"),
        ParamSpec("omega", [1.0, 1.0], "diag(omega): unknown control direction/gain of eq. (4) [pitch, yaw]", True,
                  constraints="2 nonzero finite numbers"),
        ParamSpec("delta_f", [0.0, 0.0], "model uncertainty dF = delta_f * F [pitch, yaw]", True,
                  constraints="2 numbers in [-0.99, 10.0]"),
        ParamSpec("delta_g", 0.0, "model uncertainty dG = delta_g * G", True, low=-0.99, high=10.0,
                  constraints="a number in [-0.99, 10.0]"),
        ParamSpec("integrator", "rk4", "fixed-step integrator of the physics substeps", True,
                  constraints=f"one of {'|'.join(FIXED_STEP)}"),
        ParamSpec("physics_rate_hz", DEFAULT_PHYSICS_RATE_HZ, "physics (integration substep) rate in Hz", True, low=0.0,
                  constraints="> 0"),
        ParamSpec("control_rate_hz", 1000.0, "control (sample) rate in Hz; period_ns = round(1e9 / rate)", True,
                  low=0.0, constraints="> 0"),
        ParamSpec("initial_state", [0.0, 0.0, 0.0, 0.0], "x(0) = [theta, psi, theta', psi'] in rad, rad/s", True,
                  constraints="4 finite numbers"),
        ParamSpec("saturation", False, "amplifier saturation of the applied voltage (voltage_limit_v)", True),
        ParamSpec("voltage_limit_v", [float(v) for v in QUANSER_VOLTAGE_LIMIT_V],
                  "amplifier limits [pitch, yaw] in V (used when saturation is true)", True,
                  constraints="2 positive finite numbers"),
        ParamSpec("quantization", False, "encoder quantisation of the measured angles (encoder_counts)", True),
        ParamSpec("encoder_counts", list(QUANSER_ENCODER_COUNTS),
                  "encoder counts per revolution [pitch, yaw] (used when quantization is true)", True,
                  constraints="2 positive finite numbers"),
        ParamSpec("noise_std", [0.0, 0.0, 0.0, 0.0], "measurement noise std [theta, psi, theta', psi'] (rad, rad/s)",
                  True, constraints="4 non-negative finite numbers"),
        ParamSpec("seed", 0, "seed of the measurement noise", True, constraints="an integer >= 0"),
        ParamSpec("position_limit_deg", [90.0, 360.0], "state bounds |theta|, |psi| in deg; the run stops outside",
                  True, constraints="2 positive finite numbers"),
        ParamSpec("velocity_limit_deg_s", [2000.0, 2000.0], "state bounds |theta'|, |psi'| in deg/s", True,
                  constraints="2 positive finite numbers"),
        ParamSpec("continuous_method", "RK45", "solve_ivp method of continuous runs (not used by the node)", True,
                  constraints=f"one of {'|'.join(CONTINUOUS_METHODS)}"),
        ParamSpec("rtol", 1e-8, "solve_ivp rtol of continuous runs (not used by the node)", True, low=0.0,
                  constraints="> 0"),
        ParamSpec("atol", 1e-10, "solve_ivp atol of continuous runs (not used by the node)", True, low=0.0,
                  constraints="> 0"),
    ]
    assert tuple(s.name for s in specs) == PLANT_KEYS
    return specs


def node_specs() -> list[ParamSpec]:
    """``duration_s`` and the node-only keys of ``NODE_KEYS['plant_sim']`` (use_sim_time is rclpy's)."""
    return [
        ParamSpec("duration_s", 20.0, "run length in s: n = round(duration_s / h) samples", True, low=0.0, high=1e5,
                  constraints="in (0, 1e5]"),
        ParamSpec("mode", "lockstep", "lockstep (deterministic, waits for each command) or realtime (wall-clock paced)",
                  True, constraints="one of lockstep|realtime"),
        ParamSpec("real_time_factor", 1.0, "realtime mode: pace at control_rate_hz * real_time_factor", True,
                  low=0.0, high=1000.0, constraints="in (0, 1000]"),
        ParamSpec("command_timeout_s", 0.5,
                  "wall time without a new applied command after which command_timeout_action applies", False,
                  low=0.0, high=3600.0, constraints="in (0, 3600]"),
        ParamSpec("command_timeout_action", "zero", "on a command timeout: zero (0 V) or hold (the last command)",
                  False, constraints="one of zero|hold"),
        ParamSpec("autostart", True, "start when wait_for_subscribers subscribers and an input publisher are seen",
                  True),
        ParamSpec("wait_for_subscribers", 1, "autostart: subscribers needed on the state topic", True,
                  constraints="an integer in [0, 1000]"),
        ParamSpec("publish_clock", True, "publish /clock (sim time t_k) with every sample", True),
        ParamSpec("run_label", "", "controller name reported in the heli/run status ('' = not reported)", False),
    ]


#: Arming of the real-time loop (docs/nodes.md, "Arming"): sample 0 is published again every
#: period, the plant at rest, until ``arm_samples`` consecutive commands for it have arrived
#: within one period each; only then does the plant step.
ARMING_SPECS = (
    ParamSpec("arm_samples", 50, "real time: consecutive periods in which the command for sample 0 must come back "
              "before the loop engages (the plant holds at rest meanwhile); 0 = engage at once", True,
              constraints="an integer in [0, 100000]"),
    ParamSpec("arm_timeout_s", 30.0, "real time: wall time allowed for arming; then the run ends (arming_timeout)",
              True, low=0.0, high=3600.0, constraints="in (0, 3600]"),
)
ARMING_DEFAULTS = {s.name: s.default for s in ARMING_SPECS}


def _arming_settings(values: dict[str, Any]) -> dict[str, Any]:
    checks = {
        "arm_samples": lambda v: as_int(_k("arm_samples"), v, low=0, high=100000),
        "arm_timeout_s": lambda v: as_float(_k("arm_timeout_s"), v, positive=True, high=3600.0),
    }
    return {name: checks[name](value) for name, value in values.items()}


def _as_str(key: str, value: Any) -> str:
    # heli_common.validate has no string helper; same message style as its helpers.
    if not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    return value


def _validate_runtime(name: str, value: Any) -> Any:
    if name == "command_timeout_s":
        return as_float(_k(name), value, positive=True, high=3600.0)
    if name == "command_timeout_action":
        return as_choice(_k(name), value, TIMEOUT_ACTIONS)
    if name == "run_label":
        return _as_str(_k(name), value)
    raise KeyError(name)


NODE_DEFAULTS = {s.name: s.default for s in node_specs()}


def _node_settings(values: dict[str, Any]) -> dict[str, Any]:
    """Validate the node-only keys present in ``values``; returns them cleaned."""
    checks = {
        "duration_s": lambda v: as_float(_k("duration_s"), v, positive=True, high=1e5),
        "mode": lambda v: as_choice(_k("mode"), v, MODES),
        "real_time_factor": lambda v: as_float(_k("real_time_factor"), v, positive=True, high=1000.0),
        "autostart": lambda v: as_bool(_k("autostart"), v),
        "wait_for_subscribers": lambda v: as_int(_k("wait_for_subscribers"), v, low=0, high=1000),
        "publish_clock": lambda v: as_bool(_k("publish_clock"), v),
    }
    out = {}
    for name, value in values.items():
        out[name] = _validate_runtime(name, value) if name in RUNTIME_PARAMS else checks[name](value)
    return out


class PlantSim(Node):
    """The plant node.  Counters are attributes (``steps``, ``command_timeouts``,
    ``deadline_misses``, ``stale_commands``, ``latencies_s``, ``guard.rejected``) for tests."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        overrides = {k: plain(p.value) for k, p in getattr(self, "_parameter_overrides", {}).items()}
        # Validate the given values with the core validators *before* declaring them, so a
        # bad value gives the same one-line message as `heli sim` (rclpy's range check in
        # declare_parameter would otherwise answer first, in its own words).
        plant_from_config({k: v for k, v in overrides.items() if k in PLANT_KEYS})
        _node_settings({k: v for k, v in overrides.items() if k in NODE_DEFAULTS})
        _arming_settings({k: v for k, v in overrides.items() if k in ARMING_DEFAULTS})
        # The default of `centripetal` is the form of the chosen parameter set, so that
        # passing the declared value to plant_from_config equals leaving it out.
        centripetal = get_param_set(overrides.get("param_set", "paper")).centripetal
        values = declare(self, plant_specs(centripetal) + node_specs() + list(ARMING_SPECS) + list(REALTIME_SPECS))
        self.rt_settings = settings_from(NODE_NAME, values)
        for name, value in _arming_settings({k: values[k] for k in ARMING_DEFAULTS}).items():
            setattr(self, name, value)
        self.plant = plant_from_config({k: values[k] for k in PLANT_KEYS})
        for name, value in _node_settings({k: values[k] for k in NODE_DEFAULTS}).items():
            setattr(self, name, value)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        DEFERRED.closer = True  # this process's deferred work runs when the loop has closed

        # Sampling exactly as run_sampled.
        self.period_ns = control_period_ns(self.plant.control_rate_hz)
        self.h = self.period_ns * 1e-9
        self.n = int(round(self.duration_s / self.h))
        self.substeps = max(1, int(round(self.plant.physics_rate_hz * self.h)))

        # State of the run.
        self.x = self.plant.x0.copy()
        self.k = 0  # index of the sample published last (the one awaiting its command)
        self.started = False
        self.finished = False
        # waiting | arming | running | completed | state_bounds | non_finite | arming_timeout | interrupted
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

        # Counters.
        self.guard = InputGuard(self)
        self.steps = 0
        self.command_timeouts = 0
        self.resends = 0
        self._sample_msgs = None
        self._resent_wall: float | None = None
        self.deadline_misses = 0
        self.stale_commands = 0
        self.non_finite = 0
        self.latencies = LatencyHistogram()  # O(1) per sample; percentiles in the 1 s status
        # Arming (real time): periods whose ping (sample 0 again) came back in time, in a row.
        self.arm_ok = 0
        self.arm_pings = 0
        self.arm_s: float | None = None
        self._arm_answered = False
        self._arm_pub_wall = 0.0
        self._arm_start = 0.0
        self._arm_latency_max = 0.0
        # The sample's messages, built once and refilled in place (hot path).
        self._clock_msg = m.clock(0)
        self._state_msg = m.joint_state(0, (0.0, 0.0), (0.0, 0.0))

        self._state_pub = self.create_publisher(JointState, tp.JOINT_STATES, QOS_OUT)
        self._clock_pub = self.create_publisher(ClockMsg, tp.CLOCK, QOS_OUT) if self.publish_clock else None
        self._diag_pub = self.create_publisher(DiagnosticArray, tp.DIAGNOSTICS, QOS_STATUS)
        self._cmd_sub = self.create_subscription(JointState, tp.VOLTAGE_APPLIED, self._on_command, QOS_LOOP)
        self.input_topic = self._cmd_sub.topic_name
        self.state_topic = self._state_pub.topic_name
        self._start_srv = self.create_service(Trigger, "~/start", self._on_start_service)

        self._diag_timer = self._wall_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self._step_timer = None  # realtime pacing
        self._timeout_timer = None  # lockstep command timeout
        self._poll_timer = None
        self._ready_since: float | None = None
        if self.autostart:
            self._poll_timer = self._wall_timer(AUTOSTART_POLL_S, self._poll_autostart)
        self.get_logger().info(
            f"{self.mode}: {self.n} samples at {self.plant.control_rate_hz:g} Hz ({self.substeps} substeps), "
            f"input {self.input_topic}, state {self.state_topic}; "
            + (f"autostart after {self.wait_for_subscribers} subscriber(s) and an input publisher"
               if self.autostart else "waiting for ~/start"))

    # -- helpers -------------------------------------------------------------------------
    def _wall_timer(self, period_s: float, callback):
        return wall_timer(self, period_s, callback)

    def _drop_timer(self, timer) -> None:
        if timer is not None:
            timer.cancel()
            self.destroy_timer(timer)

    def _on_set_parameters(self, params) -> SetParametersResult:
        new = {}
        for p in params:
            if p.name in RUNTIME_PARAMS:
                try:
                    new[p.name] = _validate_runtime(p.name, p.value)
                except ConfigError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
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
        if not self._publish_sample():
            return True
        if self.mode == "lockstep":
            self._timeout_timer = self._wall_timer(self._timeout_check_period(), self._check_timeout)
        elif self.arm_samples > 0:
            self.status = "arming"
            self._arm_start = self._arm_pub_wall = time.monotonic()
            self.arm_pings = 1
            self._step_timer = self._wall_timer(self.h / self.real_time_factor, self._on_arm_tick)
        else:
            self._step_timer = self._wall_timer(self.h / self.real_time_factor, self._on_tick)
        return True

    # -- arming (real time) ------------------------------------------------------------------
    def _on_arm_tick(self) -> None:
        """One period of arming: count the ping answered in time, engage, give up or ping again."""
        if self.finished:
            return
        now = time.monotonic()
        self.arm_ok = self.arm_ok + 1 if self._arm_answered else 0
        if self.arm_ok >= self.arm_samples:
            self._engage(now)
            return
        if now - self._arm_start > self.arm_timeout_s:
            self._finish("arming_timeout",
                         f"arming timed out after {self.arm_timeout_s:g} s: the command for sample 0 came back within "
                         f"one period ({self.h / self.real_time_factor * 1e3:g} ms) in at most {self.arm_ok} "
                         f"consecutive of the {self.arm_samples} periods needed ({self.arm_pings} pings; slowest "
                         f"answer {self._arm_latency_max * 1e3:.1f} ms); is {self.input_topic} connected and the "
                         "machine fast enough for this rate?")
            return
        # Ping again: the same messages (same stamp, same state; the plant stays at rest).
        self._arm_answered = False
        self._arm_pub_wall = now
        self.arm_pings += 1
        if self._clock_pub is not None:
            self._clock_pub.publish(self._sample_msgs[0])
        self._state_pub.publish(self._sample_msgs[1])

    def _engage(self, now: float) -> None:
        """Armed: sample 0's command is here; step now and pace by the step timer from here on."""
        self.arm_s = now - self._arm_start
        self._drop_timer(self._step_timer)
        self.status = "running"
        self._wall_start = self._arm_pub_wall  # sample 0 as published last
        self._ring_k[0], self._ring_t[0] = 0, self._arm_pub_wall
        self.get_logger().info(f"armed after {self.arm_s:.3f} s ({self.arm_pings} pings): the loop is engaged")
        self._step_timer = self._wall_timer(self.h / self.real_time_factor, self._on_tick)
        self._step(self._newest[1])

    # -- the loop --------------------------------------------------------------------------
    def _publish_sample(self) -> bool:
        """Publish /clock and the measured state of sample ``self.k``."""
        ns, _t = sample_time(self.k, self.period_ns)
        y = self.plant.measure(self.x)
        if not all_finite(y):  # cannot happen for an in-bounds state; guard anyway
            self.non_finite += 1
            self._finish("non_finite", f"plant measurement is non-finite at t={ns * 1e-9:.4f} s")
            return False
        clk, st = self._clock_msg, self._state_msg
        m.set_stamp(clk.clock, ns)
        m.set_stamp(st.header.stamp, ns)
        st.position[0], st.position[1] = float(y[0]), float(y[1])
        st.velocity[0], st.velocity[1] = float(y[2]), float(y[3])
        self._sample_msgs = (clk, st)
        self._resent_wall = None
        if self._clock_pub is not None:
            self._clock_pub.publish(self._sample_msgs[0])
        now = time.monotonic()
        self._state_pub.publish(self._sample_msgs[1])
        self._last_pub_ns, self._last_pub_wall = ns, now
        i = self.k % PUBLISH_RING
        self._ring_k[i], self._ring_t[i] = self.k, now
        self._got_k = False
        return True

    def _step(self, u_f: np.ndarray) -> None:
        """Advance from sample k to k+1 with ``u_f`` held, as run_sampled does; publish k+1."""
        _ns, t = sample_time(self.k, self.period_ns)
        self.x = self.plant.advance(self.x, u_f, t, self.h, self.substeps)
        self._held = u_f
        self.steps += 1
        if not self.plant.in_bounds(self.x):
            self._finish("state_bounds", _bounds_message(self.plant, t + self.h, self.x))
            return
        self.k += 1
        if self.k >= self.n:
            self._finish("completed", "")
            return
        self._publish_sample()

    def _timeout_command(self) -> np.ndarray:
        self.command_timeouts += 1
        self.get_logger().warning(
            f"no applied command on {self.input_topic} for {self.command_timeout_s:g} s: "
            f"stepping with {'0 V' if self.command_timeout_action == 'zero' else 'the held command'} "
            f"({self.command_timeouts} timeouts so far)", throttle_duration_sec=2.0)
        if self.command_timeout_action == "hold":
            return self._held.copy()
        return np.zeros(2)

    def _on_command(self, msg: JointState) -> None:
        try:
            ns, u = parse_voltage(msg)
        except InputRejected as exc:
            self.guard.reject(self.input_topic, str(exc))
            return
        rx = time.monotonic()
        if not self.started or self.finished:
            self.stale_commands += 1
            return
        if self.mode == "lockstep":
            if ns != self._last_pub_ns:
                self.stale_commands += 1
                return
            self.latencies.add(rx - self._last_pub_wall)
            self._step(u)  # publishes sample k+1 right here: no timer in the loop
            DEFERRED.run()
            return
        if self.status == "arming":
            if ns == self._last_pub_ns:  # the answer to the newest ping
                lat = rx - self._arm_pub_wall
                self._arm_latency_max = max(self._arm_latency_max, lat)
                if lat <= self.h / self.real_time_factor:
                    self._arm_answered = True
                self._newest = (ns, u, rx)
            else:
                self.stale_commands += 1
            return
        # realtime: keep the newest command (zero-order hold)
        if ns % self.period_ns or (self._newest is not None and ns <= self._newest[0]) or ns > self._last_pub_ns:
            self.stale_commands += 1
            return
        kc = ns // self.period_ns
        i = kc % PUBLISH_RING
        if self._ring_k[i] == kc:
            self.latencies.add(rx - self._ring_t[i])
        if ns == self._last_pub_ns:
            self._got_k = True
        self._newest = (ns, u, rx)
        DEFERRED.run()  # the loop has closed for this sample: the idle time begins

    def _check_timeout(self) -> None:
        """Lockstep: no command stamped t_k for command_timeout_s of wall time -> step anyway."""
        if self.finished or not self.started:
            return
        now = time.monotonic()
        if now - self._last_pub_wall >= self.command_timeout_s:
            self._step(self._timeout_command())
        elif now - (self._resent_wall or self._last_pub_wall) >= LOCKSTEP_RESEND_S:
            # A sample lost at start-up would stall lockstep: publish the same messages again
            # (the same stamp and values; nodes answer a stamp once, the recorder keeps one).
            self._resent_wall = now
            self.resends += 1
            if self._clock_pub is not None:
                self._clock_pub.publish(self._sample_msgs[0])
            self._state_pub.publish(self._sample_msgs[1])

    def _on_tick(self) -> None:
        """Real time: advance one period with the newest command held."""
        if self.finished:
            return
        if DEFERRED.queue:  # a sample whose command never came: do its deferred work now
            DEFERRED.run()
        now = time.monotonic()
        if not self._got_k:
            self.deadline_misses += 1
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
                f"run completed: {self.steps} steps in {self._wall_end - self._wall_start:.3f} s wall")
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
        values.update({
            "rejected_total": str(sum(self.guard.rejected.values())),
            "steps": str(self.steps),
            "command_timeouts": str(self.command_timeouts),
            "resends": str(self.resends),
            "deadline_misses": str(self.deadline_misses),
            "stale_commands": str(self.stale_commands),
            "non_finite": str(self.non_finite),
            "latency_median_ms": self.latencies.percentile_ms(50),
            "latency_p99_ms": self.latencies.percentile_ms(99),
            "latency_max_ms": self.latencies.max_ms(),
            "state": self.status,
            "arm_samples": str(self.arm_samples),
            "arm_pings": str(self.arm_pings),
            "arm_s": f"{self.arm_s:.3f}" if self.arm_s is not None else "n/a",
            "mode": self.mode,
            "samples": str(self.n),
            "wall_s": f"{wall:.3f}" if wall is not None else "n/a",
            "steps_per_wall_s": f"{self.steps / wall:.1f}" if wall else "n/a",
            # The voltage applied in the last step (0 V after a command timeout with action
            # zero) and, in real time, the wall age of the newest accepted command.
            "applied_pitch_v": repr(float(self._held[0])),
            "applied_yaw_v": repr(float(self._held[1])),
            "command_age_s": f"{time.monotonic() - self._newest[2]:.6f}" if self._newest is not None else "n/a",
        })
        return values

    def run_status(self):
        """The ``heli/run`` status (as :func:`heli_2dof.sim.record.run_status` builds it offline)."""
        unc = self.plant.uncertainty
        values = {"status": self.status}
        if self.run_label:
            values["controller"] = self.run_label
        values.update({
            "mode": self.mode,
            "rate_hz": f"{self.plant.control_rate_hz:g}",
            "omega": str(np.asarray(unc.omega).tolist()),
            "delta_f": str(np.asarray(unc.delta_f).tolist()),
            "delta_g": f"{float(unc.delta_g):g}",
            "param_set": self.plant.params.name,
            "steps": str(self.steps),
        })
        level = m.OK if self.status == "completed" else m.ERROR
        return m.diagnostic_status("heli/run", level, self.message or self.status, values)

    def _publish_diagnostics(self) -> None:
        c = self.counters()
        if self.status in ("state_bounds", "non_finite", "interrupted", "arming_timeout"):
            level, text = m.ERROR, self.status
        elif int(c["rejected_total"]) or self.command_timeouts or self.deadline_misses:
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
            self.message = f"interrupted at t={self.k * self.h:.3f} s"
            self._wall_end = time.monotonic()
            try:
                self._publish_diagnostics()
            except Exception:  # noqa: BLE001 - shutting down: nothing more to do
                pass


def main() -> None:
    node_main(PlantSim)


if __name__ == "__main__":
    main()
