"""``rig_driver``: the helicopter on a data-acquisition card, in plant_sim's place (docs/rig.md).

The loop, its topics, pacing, arming handshake, statuses and real-time settings are
:class:`heli_2dof.ros.nodes.plant_sim.PlantSim`'s; the driver replaces the model by the card
(:mod:`heli_rig`): each published sample is measured from the encoder counts (counts 0 = the
rest pose ``initial_state``, rates by the plant model's filtered derivative), and each step
writes the command to the analog outputs through :class:`heli_rig.safety.Guard`.

Safety (docs/rig.md, "Safety"):

* **disarmed at start**: 0 V until the command stream is live (a command for the published
  sample has arrived) and ``~/arm`` is called; lockstep holds sample 0, real time keeps
  pinging it (the run's clock does not start before the arm);
* **e-stop**: ``~/estop`` (std_srvs/Trigger) or any message on ``heli/estop``
  (std_msgs/Empty): 0 V written at once, disarmed; only a new ``~/arm`` re-arms;
* **the card's watchdog** (``watchdog_period_s``), started with the run, is reloaded by a
  timer of this process and at every write: a dead or stopped driver leaves the outputs at 0 V;
* **soft stops** and the amplifier limits on every command; **protective limits** on the
  measured angles and rates write 0 V and end the run (``state_bounds``, the message names
  the limit);
* **every exit path** writes 0 V and closes the card: the end of the run, a command timeout
  (always 0 V on the rig, never the held command), more than one publisher on the command
  topic, a stall of the loop, SIGINT/SIGTERM/SIGHUP and an exception (:meth:`close`).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from std_msgs.msg import Empty
from std_srvs.srv import Trigger

from heli_2dof.contract import topics as tp
from heli_2dof.ros.nodes.qos import QOS_LOOP
from heli_2dof.ros.nodes.spin import node_main
from heli_2dof.ros.nodes.parameters import plain
from heli_2dof.ros.nodes.plant_sim import PlantSim
from heli_2dof.contract.params import schema
from heli_rig.backend import load_quanser_hil
from heli_rig.config import RIG_PARAMS, build_rig
from heli_sim.plant import PLANT_KEYS

NODE_NAME = "rig_driver"
ESTOP_TOPIC = "heli/estop"


class RigDriver(PlantSim):
    """The driver.  ``rig`` (:class:`heli_rig.config.Rig`), ``written`` (the volts written
    last) and the counters ``estops``, ``foreign_commands``, ``watchdog_expired`` for tests."""

    node_name, node_schema = NODE_NAME, schema(NODE_NAME)

    def __init__(self, **kwargs):
        self.rig = None
        self._ending = False
        super().__init__(**kwargs)
        values = {p.name: plain(self.get_parameter(p.name).value) for p in RIG_PARAMS}
        section = {k: plain(self.get_parameter(k).value) for k in PLANT_KEYS if self.has_parameter(k)}
        self.rig = build_rig(values, self.plant, section, self.h, NODE_NAME)
        self.watchdog_period_s = values["watchdog_period_s"]
        # Real time: the arm waits in the ping handshake (sample 0 again each period), also with
        # arm_samples 0 (then the loop engages at the first answer after the arm).
        self.engage_after = self.arm_samples
        if self.mode == "realtime":
            self.arm_samples = self.arming.samples = max(1, self.arm_samples)
        self.written = np.zeros(2)
        self.estops = 0
        self.foreign_commands = 0
        self.watchdog_expired = 0
        self.card_errors = 0
        self._ending = False
        self.engaged = False  # the run's clock has started (armed once)
        self._pending: np.ndarray | None = None  # lockstep: the command for sample 0 while disarmed
        self._live_wall: float | None = None  # wall time of the newest command for the published sample
        # the encoders' compiled kernels ready before the run (as plant_sim's advance)
        dataclasses.replace(self.rig.encoders).measure(np.zeros(2))
        try:
            self.rig.backend.open()
        except Exception:
            self._close_card()
            raise
        self.create_service(Trigger, "~/arm", self._on_arm)
        self.create_service(Trigger, "~/estop", self._on_estop_service)
        self.create_subscription(Empty, tp.relative(ESTOP_TOPIC), lambda _msg: self.estop("heli/estop"), QOS_LOOP)
        self._keepalive = self._wall_timer(self.watchdog_period_s / 4.0, self._reload)
        self.get_logger().info(f"{values['backend']} card open; watchdog {self.watchdog_period_s:g} s; disarmed "
                               "(0 V) until ~/arm")

    def declare_schema(self, section, params, **kwargs):
        values = super().declare_schema(section, params, **kwargs)
        if values.get("backend") == "quanser_hil":  # refused before the node says anything else
            load_quanser_hil(f"{NODE_NAME}.backend")
        return values

    # -- the card ---------------------------------------------------------------------------
    def measure_counts(self) -> np.ndarray:
        try:
            return self.rig.encoders.measure(self.rig.backend.read_counts())
        except Exception as exc:  # noqa: BLE001 - the card failed: 0 V, closed, the run ends
            self._card_failed("read_encoder", exc)
            return self.x

    def _card_failed(self, call: str, exc: Exception) -> None:
        self.card_errors += 1
        text = f"the card failed in {call}: {exc}; 0 V written and the card closed"
        try:
            self._close_card()
        except Exception:  # noqa: BLE001 - closed as far as the card allows
            pass
        if not self.finished:
            self._finish("card_error", text)

    def _write(self, volts: np.ndarray) -> None:
        if self.rig is None or not self.rig.backend.is_open:
            return
        try:
            if not self.rig.backend.reload_watchdog():
                self._expired()
                return
            self.rig.backend.write_volts(volts)
        except Exception as exc:  # noqa: BLE001
            if self._watchdog_expired():  # stopped between the reload and the write: a stall
                self._expired()
            else:
                self._card_failed("write_analog", exc)
            return
        self.written = np.asarray(volts, dtype=float).copy()

    def _watchdog_expired(self) -> bool:
        try:
            return self.rig.backend.watchdog_expired()
        except Exception:  # noqa: BLE001 - a card that cannot say is a failed card
            return False

    def _expired(self) -> None:
        """The watchdog found expired: this process lost its clock for longer than the
        watchdog's period; the outputs are at 0 V and the run ends stalled."""
        self.watchdog_expired += 1
        if not self.finished and not self._ending:
            self._finish("stalled", f"the card's watchdog ({self.watchdog_period_s:g} s) expired at "
                                    f"t={self.k * self.h:.3f} s: the outputs are at 0 V")

    def zero(self) -> None:
        """0 V on the outputs now."""
        self._write(np.zeros(2))

    def _reload(self) -> None:
        if self.rig is None or not self.rig.backend.is_open:
            return
        try:
            if not self.rig.backend.reload_watchdog():
                self._expired()
        except Exception as exc:  # noqa: BLE001
            self._card_failed("watchdog_reload", exc)

    def measure(self) -> np.ndarray:
        """Sample k from the encoders; past a protective limit: 0 V and the run ends."""
        y = self.x = self.measure_counts()
        reason = self.rig.guard.check(y)
        if reason and not self.finished:
            self.zero()
            self._finish("state_bounds", f"protective limit at t={self.k * self.h:.4f} s: {reason}")
        return y

    def advance(self, u_f: np.ndarray, t: float) -> np.ndarray:
        """Write the command of sample k (through the guard); the card moves until the next read."""
        if self._cmd_sub.get_publisher_count() > 1:  # a publisher besides the graph's own
            self.foreign_commands += 1
            self.guard.reject(self.input_topic, f"{self._cmd_sub.get_publisher_count()} publishers on the command "
                                                "topic: 0 V while more than one is matched")
            u_f = np.zeros(2)
        self._write(self.rig.guard.volts(u_f, self.x))
        return self.x

    # -- arming and the e-stop -----------------------------------------------------------------
    def start(self) -> bool:
        """Start the run: the card's watchdog runs from here on (reloaded by this process)."""
        if not self.started and self.rig.backend.is_open:
            try:
                self.rig.backend.arm_watchdog(self.watchdog_period_s)
            except Exception as exc:  # noqa: BLE001
                self._card_failed("watchdog_start", exc)
        return super().start()

    def _step(self, u_f: np.ndarray) -> None:
        if not self.engaged:  # lockstep, disarmed: hold sample 0 at 0 V
            if not self.rig.guard.armed:
                self._pending, self._live_wall = np.asarray(u_f, dtype=float), time.monotonic()
                self.zero()
                return
            self.engaged = True
        super()._step(u_f)

    def _check_timeout(self) -> None:
        if self.engaged:
            super()._check_timeout()

    def _timeout_command(self) -> np.ndarray:
        super()._timeout_command()
        return np.zeros(2)  # the rig never holds a command the controller no longer gives

    def _on_command(self, data: bytes) -> None:
        """plant_sim's; a command it took (neither refused nor stale) keeps the stream live."""
        refused, stale = sum(self.guard.rejected.values()), self.counts.stale_commands
        super()._on_command(data)
        if sum(self.guard.rejected.values()) == refused and self.counts.stale_commands == stale:
            self._live_wall = time.monotonic()

    def _on_arm_tick(self) -> None:
        if self.finished:
            return
        if self.rig.guard.armed:
            if self.engage_after == 0 and self._newest is not None:
                self.arming.armed_after_s = time.monotonic() - self.arming.start_wall
                self._engage()
            else:
                super()._on_arm_tick()
            return
        # Disarmed: keep pinging sample 0 at 0 V; arming's timeout counts from the arm request.
        self.zero()
        self.arming.hold(time.monotonic())
        self._republish()

    def _engage(self) -> None:
        self.engaged = True
        super()._engage()

    def arm(self) -> str:
        """Arm on request: '' if armed, else why not."""
        if self.finished:
            return f"not armed: the run has ended ({self.status})"
        if not self.started:
            return "not armed: the run has not started (~/start)"
        live = self._live_wall is not None and time.monotonic() - self._live_wall <= self.command_timeout_s
        if not live:
            return (f"not armed: the command stream on {self.input_topic} is not live (no command for the published "
                    f"sample within command_timeout_s = {self.command_timeout_s:g} s)")
        why = self.rig.guard.arm()
        if why:
            return why
        self.get_logger().warning("armed: commands reach the amplifiers")
        if self.mode == "lockstep" and not self.engaged and self._pending is not None:
            self._step(self._pending)
        return ""

    def _on_arm(self, _request, response):
        why = self.arm()
        response.success, response.message = not why, why or f"armed at t={self.k * self.h:.3f} s"
        return response

    def estop(self, by: str) -> None:
        """0 V now, disarmed; a new arm request re-arms."""
        self.rig.guard.estop()
        self.zero()
        self.estops += 1
        self.get_logger().error(f"e-stop ({by}) at t={self.k * self.h:.3f} s: 0 V, disarmed until ~/arm")

    def _on_estop_service(self, _request, response):
        self.estop("~/estop")
        response.success, response.message = True, f"0 V, disarmed at t={self.k * self.h:.3f} s"
        return response

    # -- the end ------------------------------------------------------------------------------
    def _finish(self, status: str, message: str) -> None:
        if self.finished or self._ending:
            return
        self._ending = True
        if self.rig is not None:
            self.rig.guard.estop()
        self.zero()
        super()._finish(status, message)

    def counters(self) -> dict[str, str]:
        values = super().counters()
        g = self.rig.guard if self.rig is not None else None
        values.update({
            "armed": str(bool(g and g.armed)).lower(),
            "estops": str(self.estops),
            "tripped": (g.tripped if g else "") or "no",
            "soft_limited": str(g.soft_limited if g else 0),
            "foreign_commands": str(self.foreign_commands),
            "watchdog_expired": str(self.watchdog_expired),
            "written_pitch_v": repr(float(self.written[0])),
            "written_yaw_v": repr(float(self.written[1])),
        })
        return values

    def _close_card(self) -> None:
        if self.rig is not None:
            self.rig.guard.estop()
            self.rig.backend.close()  # 0 V, watchdog stopped, closed

    def close(self) -> None:
        """0 V and the card closed, whatever else fails."""
        try:
            super().close()
        finally:
            self._close_card()

    def destroy_node(self):
        self._close_card()
        return super().destroy_node()


def main() -> None:
    node_main(RigDriver)


if __name__ == "__main__":
    main()
