"""The controller nodes: ``adaptive_controller`` (the paper's law) and ``lqr_controller``.

One :class:`ControllerNode` serves both; they differ only in their parameters and in how the
core controller is built and retuned (:class:`ControllerKind`).

Per sample (stamp t_k, docs/nodes.md "Time and stepping"):

* the state ``y_k`` (``/heli/joint_states``) and the reference of the same stamp
  (``/heli/reference``) are paired, whichever arrives first;
* ``u_k, c_{k+1} = ctrl.step(t_k, y_k, ref_k, c_k, h)`` with ``t_k = stamp_ns * 1e-9`` and
  ``h = period_ns * 1e-9`` (``period_ns = round(1e9 / control_rate_hz)``), the operations of
  :func:`heli_2dof.sim.loop.run_sampled`, so lockstep runs are bit-identical to
  ``heli sim --mode sampled`` at the same rate;
* ``/heli/voltage_cmd`` gets ``u_k`` and ``/heli/controller_state`` gets
  the values of ``ctrl.diagnostics(t_k, y_k, ref_k, c_k)`` (``c`` before the update, as
  :mod:`heli_2dof.sim.record`), both stamped t_k.  Each state stamp is answered at most once.

Pairing.  A state whose reference has not arrived yet waits for it (lockstep: the reference
node answers the same ``/clock`` and may be later than the plant's state).  When a newer
state arrives while one is still waiting, the loop is running in real time and the reference
stream is behind: the waiting state is dropped (``superseded_states``) and, until a state
finds its own reference already there, each state is answered at once with the newest
reference (docs/nodes.md: "computes on each state with the newest reference").

Safety (docs/nodes.md "Safety").  0 V is commanded, and ``state_timeouts`` counted, when the
newest reference was received more than ``state_timeout_s`` ago (wall time) or its stamp is
more than ``state_timeout_s`` behind the state's; a 10 Hz wall timer also answers a state
that has waited that long for its reference.  When states stop arriving for
``state_timeout_s`` the same timer publishes 0 V once, stamped with the last state's stamp,
unless that state was already answered (``states_stopped``).  A non-finite ``u`` or ``c_{k+1}`` gives 0 V, keeps ``c`` and counts
``non_finite``; the first one is described in the status at once (``first_non_finite``: the
values that are NaN or infinite, and the inputs of the step), and ``heli run`` fails the run
on it.

Runtime tuning.  The adaptive gains ``k1, k2, lambda, sigma, gamma, gamma1, sigma1`` and the
LQR weights ``q, qi, r`` (and ``integrator_limit_v``) are the tunable parameters of the
sections' schemas (:mod:`heli_2dof.contract.params`); every other parameter is read-only.  A
change is checked by the schema first (:class:`~heli_2dof.ros.nodes.parameters.SchemaNode`: the
project's message, and nothing changes on a refusal), then by the controller
(``validate_gains``; for the LQR a redesign on a copy, which refuses weights without a
stabilising gain).  Accepted changes are applied with ``ctrl.set_gains`` at the start of the
next control step (``gain_updates``).  A refused change is counted
(``parameter_changes_refused``); log lines about changes are throttled (one per
``PARAM_LOG_THROTTLE_S``), so a storm of requests cannot flood the log.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.contract.params import schema
from heli_2dof.contract.realtime import settings_from
from heli_2dof.ros.rt import DEFERRED
from heli_common.errors import ConfigError
from heli_sim.grid import control_period_ns
from heli_2dof.ros.nodes.inputs import GuardedInputs, all_finite, reference_wire
from heli_2dof.ros.nodes.status import StampClock, StatusReporter, serve_matched
from heli_2dof.ros.nodes.inputs import state_wire
from heli_2dof.ros.nodes.timers import wall_timer
from heli_2dof.ros.nodes.inputs import InputRejected
from heli_2dof.ros.nodes.parameters import SchemaNode, plain
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.sim.scenario import build_controller
from heli_common.validate import short_repr
from heli_controller import adaptive, lqr
from heli_controller.base import BoundStep, Controller, RefSample, diagnostic_names, diagnostic_values, warm_up
from heli_controller.kernels import nominal_of
from heli_controller.supervisor import N_RECONF, RECORD as SUPERVISOR_RECORD, BoundSupervisor, status_values

#: Wall period of the timeout watchdog.
WATCHDOG_PERIOD_S = 0.1
#: How many recent references (by stamp) and answered state stamps are remembered.
HISTORY = 64
#: Shortest wall interval between two log lines about runtime parameter changes (each change
#: is still answered, and refusals counted in parameter_changes_refused).
PARAM_LOG_THROTTLE_S = 2.0

#: The sections' parameters (heli_2dof.contract.params): the core schema, param_set, the node's own.
ADAPTIVE_SECTION = "adaptive_controller"
LQR_SECTION = "lqr_controller"


# --------------------------------------------------------------------------------------
# adaptive_controller
# --------------------------------------------------------------------------------------
def _build_adaptive(section: str, values: dict[str, Any], period_s: float) -> Controller:
    law = values["law"]  # checked by the schema when declared
    return build_controller({ADAPTIVE_SECTION: dict(values)}, "adaptive" if law == "proposed" else "conventional",
                            period_s)


def _validate_adaptive(section: str, ctrl: Controller, changes: dict[str, Any]) -> None:
    adaptive.validate_gains(section, changes, ctrl.gains)  # a new AdaptiveGains; ctrl untouched


def _apply_adaptive(ctrl: Controller, changes: dict[str, Any]) -> None:
    ctrl.set_gains(**changes)


# --------------------------------------------------------------------------------------
# lqr_controller
# --------------------------------------------------------------------------------------
def _build_lqr(section: str, values: dict[str, Any], period_s: float) -> Controller:
    variant = values["variant"]  # checked by the schema when declared
    return build_controller({LQR_SECTION: dict(values)}, "lqr" if variant == "paper" else "lqr_i", period_s)


def _lqr_gains(ctrl: Controller, changes: dict[str, Any]) -> dict[str, Any]:
    """The set_gains arguments of ``changes`` (ROS names; checked by the schema on set)."""
    if isinstance(ctrl, lqr.QuanserLQRI):  # qi is its Q; q is accepted and unused
        mapping = {"qi": "q", "r": "r", "integrator_limit_v": "integrator_limit_v"}
    else:  # qi and integrator_limit_v are accepted and unused (as in lqr_from_config)
        mapping = {"q": "q", "r": "r"}
    return {mapping[k]: v for k, v in changes.items() if k in mapping}


def _validate_lqr(section: str, ctrl: Controller, changes: dict[str, Any]) -> None:
    gains = _lqr_gains(ctrl, changes)
    if gains:
        try:
            copy.deepcopy(ctrl).set_gains(**gains)  # redesign on a copy: raises if no stabilising gain
        except ConfigError as exc:
            raise ConfigError(f"{section}: {exc}") from None


def _apply_lqr(ctrl: Controller, changes: dict[str, Any]) -> None:
    gains = _lqr_gains(ctrl, changes)
    if gains:
        ctrl.set_gains(**gains)


# --------------------------------------------------------------------------------------
# the node
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerKind:
    """What distinguishes the two controller nodes."""

    node_name: str
    section: str
    build: Callable[[str, dict[str, Any], float], Controller]
    validate: Callable[[str, Controller, dict[str, Any]], None]  # raises ConfigError
    apply: Callable[[Controller, dict[str, Any]], None]


ADAPTIVE = ControllerKind("adaptive_controller", ADAPTIVE_SECTION, _build_adaptive, _validate_adaptive,
                          _apply_adaptive)
LQR = ControllerKind("lqr_controller", LQR_SECTION, _build_lqr, _validate_lqr, _apply_lqr)


#: Steps whose duration the status reports (median and max of the guarded step).
STEP_TIMES = 1000


class ControllerNode(SchemaNode):
    """State + reference -> ``ctrl.step`` -> command and controller state (module docstring)."""

    def __init__(self, kind: ControllerKind, **kwargs: Any) -> None:
        super().__init__(kind.node_name, **kwargs)
        self.kind = kind
        sec = kind.section
        self.schema = schema(sec)
        self.tunable = tuple(p.name for p in self.schema.flat() if p.tunable)
        values = self.declare_schema(sec, self.schema.flat())
        rate_hz = values["control_rate_hz"]
        self.state_timeout_s = values["state_timeout_s"]
        self.state_timeout_ns = int(round(self.state_timeout_s * 1e9))
        self.rt_settings = settings_from(sec, values)
        self.period_ns = control_period_ns(rate_hz)
        self.h = self.period_ns * 1e-9  # the period of run_sampled and of the discrete design
        node_only = self.schema.node_keys()
        core = {k: v for k, v in values.items() if k not in node_only}
        self.ctrl = kind.build(sec, core, self.h)
        self.c = self.ctrl.initial_state()
        warm_up(self.ctrl, self.h)  # compiled kernels ready before the first sample
        self._guarded_step = BoundStep(self.ctrl, self.h)
        # the fault-tolerance supervisor: the core's, called as heli sim's loop calls it
        sup_cfg = getattr(self.ctrl, "supervisor", None)
        self.supervisor = None if sup_cfg is None else BoundSupervisor(
            sup_cfg, nominal_of(self.ctrl.kernel_args().gains), self.h, self.ctrl.n_states)
        if self.supervisor is not None:
            self.supervisor.warm_up()
        self._step_ns: deque[int] = deque(maxlen=STEP_TIMES)

        self._pending: dict[str, Any] = {}
        self._refs: OrderedDict[int, RefSample] = OrderedDict()
        self._newest_ref: tuple[int, RefSample, float] | None = None  # (stamp, ref, wall time received)
        self._waiting: tuple[int, np.ndarray, float] | None = None  # (stamp, y, wall time received)
        self._answered: deque[int] = deque(maxlen=HISTORY)
        self._answered_set: set[int] = set()
        self._lagging = False
        self._last_state: tuple[int, float] | None = None  # (stamp, wall time received)
        self._stop_sent = False
        self._last_zero_ns: int | None = None
        self._first_non_finite: str | None = None  # what the first non-finite step gave, and from what
        self.counts = dict(steps=0, state_timeouts=0, non_finite=0, gain_updates=0, superseded_states=0,
                           duplicate_states=0, states_stopped=0, repeated_answers=0, parameter_changes_refused=0)
        # The command, built once as CDR bytes and refilled each sample (no per-sample
        # message objects, no conversion to C: heli_2dof.contract.messages.RawSample); _cmd_ns is
        # the stamp it answers.
        self._cmd_raw = m.RawSample.of(tp.VOLTAGE_CMD)
        self._cmd_ns: int | None = None
        self._diag_raw = None

        self.stamp_clock = StampClock(self)  # sim time from the states' stamps: no /clock reader
        self.inputs = GuardedInputs(self)
        self.cmd_pub = self.create_publisher(JointState, tp.relative(tp.VOLTAGE_CMD), QOS_OUT)
        self.state_pub = self.create_publisher(JointState, tp.relative(tp.CONTROLLER_STATE), QOS_OUT)
        serve_matched(self, self.cmd_pub, self.state_pub)
        self.inputs.subscribe(JointState, tp.relative(tp.JOINT_STATES), state_wire(), self._on_state, QOS_LOOP, check=self._on_grid)
        self.inputs.subscribe(JointTrajectory, tp.relative(tp.REFERENCE), reference_wire(), self._on_reference, QOS_LOOP,
                              check=self._on_grid)
        self.status = StatusReporter(self, self.inputs, self._counters, warn_keys=("state_timeouts", "non_finite"))
        self.watchdog = wall_timer(self, WATCHDOG_PERIOD_S, self._on_watchdog)
        self.add_on_set_parameters_callback(self._on_set_parameters)  # after declaring: not called for the file
        self.get_logger().info(
            f"{self.ctrl.name} controller at {rate_hz:g} Hz (period {self.period_ns} ns), "
            f"state timeout {self.state_timeout_s:g} s")

    # -- parameters ------------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: plain(p.value) for p in params if p.name in self.tunable}
        if not changes:
            return SetParametersResult(successful=True)
        merged = {**self._pending, **changes}
        try:
            self.kind.validate(self.kind.section, self.ctrl, merged)
        except ConfigError as exc:
            # Every refusal is counted and answered with its reason; the log is throttled, so
            # that a storm of requests cannot fill the disk with log lines.
            self.counts["parameter_changes_refused"] += 1
            self.get_logger().warning(
                f"refused parameter change: {exc} ({self.counts['parameter_changes_refused']} refused so far)",
                throttle_duration_sec=PARAM_LOG_THROTTLE_S)
            return SetParametersResult(successful=False, reason=str(exc))
        self._pending = merged
        self.get_logger().info(f"accepted {short_repr(changes)}; applied at the next control step",
                               throttle_duration_sec=PARAM_LOG_THROTTLE_S)
        return SetParametersResult(successful=True)

    def _apply_pending(self) -> None:
        pending, self._pending = self._pending, {}
        try:
            self.kind.apply(self.ctrl, pending)
        except ConfigError as exc:  # validated on set: only if the controller changed meanwhile
            self.get_logger().error(f"gain change {pending} not applied: {exc}")
            return
        finally:
            self._guarded_step.rebind()  # the kernel's arguments of the gains now in force
        self.counts["gain_updates"] += 1

    # -- inputs ----------------------------------------------------------------------------
    def _on_grid(self, value: tuple[int, Any]) -> tuple[int, Any]:
        """A state or reference stamped off the sample grid (sample k is k * period_ns) is no
        sample of the loop: rejected and counted (``rejected_<topic>``), so a flood of such
        messages never makes a control step."""
        if value[0] % self.period_ns:
            raise InputRejected(f"stamp {value[0]} ns is not on the sample grid (period {self.period_ns} ns)")
        return value

    def _on_state(self, value: tuple[int, np.ndarray]) -> None:
        ns, y = value
        self.stamp_clock.stamp(ns)
        now = time.monotonic()
        self._last_state, self._stop_sent = (ns, now), False
        if ns in self._answered_set:
            if ns == self._cmd_ns:
                # The newest answered stamp again (plant_sim's arming repeats sample 0; a
                # lockstep resend): the same command once more, no new control step, so the
                # adaptive states do not move.
                self.cmd_pub.publish(self._cmd_raw.data)
                self.counts["repeated_answers"] += 1
            else:
                self.counts["duplicate_states"] += 1
            return
        if self._waiting is not None and self._waiting[0] != ns:
            self.counts["superseded_states"] += 1  # real time, and its reference did not come in time
            self._lagging = True
        if ns in self._refs:
            self._lagging = False  # the reference stream is in step again
        self._waiting = (ns, y, now)
        self._try_answer()

    def _on_reference(self, value) -> None:
        ns, (yd, yd_dot, yd_ddot) = value
        ref = RefSample(yd, yd_dot, yd_ddot)
        self._refs[ns] = ref
        self._refs.move_to_end(ns)
        while len(self._refs) > HISTORY:
            self._refs.popitem(last=False)
        self._newest_ref = (ns, ref, time.monotonic())
        if self._waiting is not None and self._waiting[0] == ns:
            self._try_answer()

    def _try_answer(self) -> None:
        ns, y, _ = self._waiting
        ref = self._refs.get(ns)
        ref_ns = ns
        if ref is None:
            if not (self._lagging and self._newest_ref is not None):
                return  # wait for the reference of this sample; the watchdog bounds the wait
            ref_ns, ref, _ = self._newest_ref
        self._waiting = None
        newest_wall = self._newest_ref[2]
        if time.monotonic() - newest_wall > self.state_timeout_s or ns - ref_ns > self.state_timeout_ns:
            self._timeout(ns, f"reference stamped {ref_ns * 1e-9:.3f} s (received "
                              f"{time.monotonic() - newest_wall:.3f} s ago) for the state at {ns * 1e-9:.3f} s")
            return
        self._step(ns, y, ref)

    def _on_watchdog(self) -> None:
        now = time.monotonic()
        if self._waiting is not None:
            ns, _, received = self._waiting
            ref_age = None if self._newest_ref is None else now - self._newest_ref[2]
            if now - received > self.state_timeout_s or (ref_age is not None and ref_age > self.state_timeout_s):
                self._waiting = None
                self._timeout(ns, f"no reference for the state at {ns * 1e-9:.3f} s within "
                                  f"{self.state_timeout_s:g} s")
        if self._last_state is not None and not self._stop_sent and now - self._last_state[1] > self.state_timeout_s:
            self._stop_sent = True
            ns = self._last_state[0]
            # A stamp that was already answered is not answered twice (it would duplicate a
            # command in the bag); the plant's own command timeout then applies 0 V / hold.
            if self._last_zero_ns != ns and ns not in self._answered_set:
                self._publish_zero(ns)
            self.counts["states_stopped"] += 1
            self.get_logger().warning(f"no state for {self.state_timeout_s:g} s: commanding 0 V")

    # -- output ----------------------------------------------------------------------------
    def _mark_answered(self, ns: int) -> None:
        if len(self._answered) == self._answered.maxlen:
            self._answered_set.discard(self._answered[0])
        self._answered.append(ns)
        self._answered_set.add(ns)

    def _publish_command(self, ns: int, u0: float, u1: float) -> None:
        data = self._cmd_raw.fill(ns, (u0, u1))
        self._cmd_ns = ns
        self.cmd_pub.publish(data)

    def _publish_zero(self, ns: int) -> None:
        self._publish_command(ns, 0.0, 0.0)
        self._last_zero_ns = ns

    def _timeout(self, ns: int, why: str) -> None:
        self._mark_answered(ns)
        self.counts["state_timeouts"] += 1
        self._publish_zero(ns)
        self.get_logger().warning(f"state timeout: {why}; commanding 0 V", throttle_duration_sec=2.0)

    def _step(self, ns: int, y: np.ndarray, ref: RefSample) -> None:
        self._mark_answered(ns)
        if self._pending:
            self._apply_pending()
        t = ns * 1e-9
        t0 = time.perf_counter_ns()
        u, c_next, ok = self._guarded_step(t, y, ref, self.c)
        row = None
        if ok and self.supervisor is not None:  # the command to send, and the supervisor's columns
            u, row = self._supervise(t, y, ref, u, c_next)
            ok = all_finite(u)  # no NaN reaches a command, the supervisor's neither
        self._step_ns.append(time.perf_counter_ns() - t0)
        if not ok:
            self.counts["non_finite"] += 1
            self._publish_zero(ns)
            if self._first_non_finite is None:
                # The run's verdict: the status goes out now, naming the cause; heli run fails
                # the run on it (docs/nodes.md, "Safety").
                self._first_non_finite = self._non_finite_cause(t, y, ref)
                self.status.publish()
            self.get_logger().error(f"{self._first_non_finite}; commanding 0 V, keeping the controller state",
                                    throttle_duration_sec=2.0)
            return
        self._publish_command(ns, float(u[0]), float(u[1]))
        # The controller state is off the loop's critical path: in a container it is built
        # and published once the plant has its command (heli_2dof.ros.rt.Deferred).
        DEFERRED.defer(self._publish_controller_state, ns, t, y, ref, self.c, row)  # c before the update
        self.c = c_next.copy()  # the step's own buffer (BoundStep), copied once the command is out
        self.counts["steps"] += 1

    def _supervise(self, t: float, y: np.ndarray, ref: RefSample, u: np.ndarray, c_next: np.ndarray):
        """The supervisor's command for the controller's ``u`` (``c_next`` may be set back in
        place) and its recorded columns; a reconfiguration is logged."""
        sup = self.supervisor
        reconfigurations = sup.state[N_RECONF]
        u = sup(t, y, ref.yd, ref.yd_dot, ref.yd_ddot, u, c_next)
        row = sup.row.copy()
        if sup.state[N_RECONF] != reconfigurations:
            self.get_logger().warning(status_values(row)[1])
        return u, row

    def _non_finite_cause(self, t: float, y: np.ndarray, ref: RefSample) -> str:
        """What the step at ``t`` made non-finite, from the same step taken again unguarded
        (once, off the hot path): the command and the controller states that are NaN or
        infinite, and the finite inputs they came from."""
        with np.errstate(all="ignore"):
            u, c_next = self.ctrl.step(t, y, ref, self.c.copy(), self.h)
        names = [f"u_{axis}" for axis in ("pitch", "yaw")] + list(self.ctrl.state_names)
        values = list(np.asarray(u, dtype=float)) + list(np.asarray(c_next, dtype=float))
        bad = [f"{n}={float(v)!r}" for n, v in zip(names, values) if not np.isfinite(v)]
        return (f"{self.get_name()}: non-finite output at t={t:.6f} s ({', '.join(bad) or 'u or c'}) from finite "
                f"inputs (state {short_repr(np.asarray(y).tolist())}, controller state "
                f"{short_repr(np.asarray(self.c).tolist())})")

    def _publish_controller_state(self, ns: int, t: float, y: np.ndarray, ref: RefSample, c: np.ndarray,
                                  row: np.ndarray | None = None) -> None:
        # c before the update, as heli_2dof.sim.record; the values of ctrl.diagnostics, then the
        # supervisor's columns of the sample
        values = diagnostic_values(self.ctrl, y, ref, c)
        if row is not None:
            values = np.concatenate([values, row])
        if not all_finite(values):
            return
        if self._diag_raw is None:
            names = list(diagnostic_names(self.ctrl))
            if self.supervisor is not None:
                names += [name for name, _ in SUPERVISOR_RECORD]
            self._diag_raw = m.RawSample.of(tp.CONTROLLER_STATE, names)
        self.state_pub.publish(self._diag_raw.fill(ns, values.tolist()))

    def _counters(self) -> dict[str, object]:
        out = dict(self.counts, pending_gain_changes=len(self._pending))
        if self._first_non_finite is not None:
            out["first_non_finite"] = self._first_non_finite
        if self.supervisor is not None:  # its mode, hypothesis and detection time
            values, _ = status_values(self.supervisor.row)
            out.update(values)
        if self._step_ns:  # the controller step's own cost (BoundStep), last STEP_TIMES steps
            out["step_us_median"] = f"{statistics.median(self._step_ns) / 1e3:.2f}"
            out["step_us_max"] = f"{max(self._step_ns) / 1e3:.2f}"
        return out

    def close(self) -> None:
        self.status.close()


def adaptive_node() -> ControllerNode:
    return ControllerNode(ADAPTIVE)


def lqr_node() -> ControllerNode:
    return ControllerNode(LQR)


def adaptive_main() -> None:
    node_main(adaptive_node)


def lqr_main() -> None:
    node_main(lqr_node)
