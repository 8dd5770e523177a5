"""The rig driver over real DDS on an emulated card that this test holds (docs/rig.md, "Safety").

The card (:class:`heli_rig.emulator.Card`, config/quanser.yaml's model) is served from the
test process (:class:`heli_rig.emulator.CardServer`); the driver process talks to it through
the HIL calls, so that it survives the driver's SIGKILL and its watchdog acts as a card's.
Each test reads what the card received, in order, with the sample (reads so far) of each
write: no assertion depends on how fast the machine is; the waits are safety nets.
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Empty
from std_srvs.srv import Trigger

from heli_2dof.contract import topics as tp
from heli_2dof.ros.launcher import node_params
from heli_2dof.ros.nodes.qos import QOS_LOOP
from heli_2dof.sim.config import load_config
from heli_rig.emulator import Card, CardServer
from heli_sim.plant import PLANT_KEYS, plant_from_config
from test.graphs import Nodes, Probe
from test.helpers import poll
from test.helpers import ROOT

QUANSER = ROOT / "config" / "quanser.yaml"

pytestmark = [pytest.mark.slow, pytest.mark.graph]

RATE_HZ = 250.0
H = 1.0 / RATE_HZ
UP_TIMEOUT_S = 60.0
COMMAND_TIMEOUT_S = 0.2
#: The card's watchdog period: long beside the driver's reload period (a quarter of it), so
#: that a loaded machine delaying the driver's timer does not expire it in a healthy run.
WATCHDOG_S = 2.0


class Rig:
    """The card the test holds, the driver's graph and the probe."""

    def __init__(self, nodes_: Nodes, probe_: Probe, tmp: Path, controller: str = "lqr_i", **plant):
        cfg = load_config(QUANSER)
        self.socket_dir = tempfile.mkdtemp(prefix="rig", dir="/tmp")  # a Unix socket path is short
        params = node_params(cfg, controller, mode="realtime", rate_hz=RATE_HZ, duration_s=600.0, bag=tmp / "bag",
                             overwrite=False, rig=True)
        sec = params["plant_sim"]["ros__parameters"]
        sec.update(dict(autostart=True, wait_for_subscribers=1, emulator_socket=f"{self.socket_dir}/card",
                        command_timeout_s=COMMAND_TIMEOUT_S, watchdog_period_s=WATCHDOG_S, arm_samples=1,
                        stall_limit_s=5.0), **plant)
        self.card = Card(plant_from_config({k: v for k, v in sec.items() if k in PLANT_KEYS}))
        self.server = CardServer(self.card, f"{self.socket_dir}/card")
        self.nodes, self.probe = nodes_, probe_
        pfile = nodes_.params_file(params)
        self.driver = nodes_.start("rig_driver", pfile)
        self.others = {n: nodes_.start(n, pfile) for n in ("reference", "fault_injector", "lqr_controller"
                                                            if controller.startswith("lqr") else "adaptive_controller")}

    def close(self) -> None:
        self.server.close()
        self.card.shutdown()

    def call(self, service: str, timeout: float = 30.0) -> Trigger.Response:
        client = self.probe.node.create_client(Trigger, service)
        try:
            assert client.wait_for_service(timeout_sec=timeout), f"{service} not available\n{self.nodes.logs()}"
            fut = client.call_async(Trigger.Request())
            poll(fut.done, timeout, f"an answer of {service}")
            return fut.result()
        finally:
            self.probe.node.destroy_client(client)

    def arm(self) -> None:
        """Arm once the stream is live (the driver refuses before), then wait for volts."""
        def armed():
            r = self.call("/plant_sim/arm")
            return r.success or (time.sleep(0.2) and False)
        poll(armed, UP_TIMEOUT_S, lambda: f"an arm\n{self.nodes.logs()}", alive=self.nodes.check_alive)
        self.wait_writes(lambda ev: ev.kind == "write" and ev.volts != (0.0, 0.0), "a non-zero write")

    def wait_writes(self, pred, what: str, timeout: float = UP_TIMEOUT_S, since: int = 0, alive: bool = True):
        """The first event since index ``since`` that ``pred`` accepts (``alive``: every
        process of the graph must live meanwhile)."""
        def found():
            return next((e for e in self.card.writes(since) if pred(e)), None)
        return poll(found, timeout, lambda: f"{what}; last events {self.card.writes()[-5:]}\n{self.nodes.logs()}",
                    alive=self.nodes.check_alive if alive else None)

    def samples_pass(self, n: int, *dead) -> None:
        """Wait until the card has been read ``n`` more times (processes ``dead`` may be gone)."""
        r0 = self.card.reads
        poll(lambda: self.card.reads >= r0 + n, UP_TIMEOUT_S, f"{n} more samples",
             alive=lambda: self.nodes.check_alive(*dead))


@pytest.fixture
def rig(nodes: Nodes, probe: Probe, tmp_path: Path):  # noqa: F811
    made: list[Rig] = []

    def make(**kw) -> Rig:
        r = Rig(nodes, probe, tmp_path, **kw)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            nodes.graph.stop()
            r.close()


def _nonzero(ev) -> bool:
    return ev.kind == "write" and ev.volts != (0.0, 0.0)


def test_disarmed_at_start_then_armed_then_estop_within_one_sample(rig, probe: Probe) -> None:  # noqa: F811
    r = rig()
    probe.watch(tp.VOLTAGE_APPLIED, JointState)
    # the controller's commands arrive (the stream is live), yet the card gets 0 V only
    poll(lambda: any(np.any(np.asarray(msg.effort) != 0.0) for _, msg in probe.messages[tp.VOLTAGE_APPLIED]),
         UP_TIMEOUT_S, lambda: f"a non-zero command\n{r.nodes.logs()}", alive=r.nodes.check_alive)
    time.sleep(0.5)
    writes = [e for e in r.card.writes() if e.kind == "write"]
    assert writes and all(e.volts == (0.0, 0.0) for e in writes), writes[-5:]
    assert r.card.reads <= 1  # sample 0 held: the run's clock waits for the arm
    r.arm()
    r.samples_pass(25)
    # e-stop (service): 0 V written at the sample the driver took the request in (it answers
    # with that sample's time), before the card is read again; and 0 V from then on
    n_events = r.card.logged
    answer = r.call("/plant_sim/estop")
    assert answer.success, answer.message
    k = round(float(answer.message.rsplit("t=", 1)[1].split()[0]) / H)
    stop = r.wait_writes(lambda e: e.kind == "write" and e.volts == (0.0, 0.0), "0 V after the e-stop",
                         since=n_events)
    assert stop.sample == k + 1, (stop, k)  # reads so far: samples 0..k
    r.samples_pass(50)
    after = [e for e in r.card.writes() if e.wall >= stop.wall]
    assert after and all(e.volts == (0.0, 0.0) for e in after)  # no re-arm without a request
    # a new request re-arms; then the e-stop topic stops it again
    r.arm()
    pub = probe.node.create_publisher(Empty, "/heli/estop", QOS_LOOP)
    poll(lambda: pub.get_subscription_count() >= 1, UP_TIMEOUT_S, "the driver on /heli/estop")
    n_events = r.card.logged
    pub.publish(Empty())
    stop = r.wait_writes(lambda e: e.kind == "write" and e.volts == (0.0, 0.0), "0 V after /heli/estop",
                         since=n_events)
    events = r.card.writes()
    driven = [e for e in events[: events.index(stop)] if _nonzero(e)][-1]
    assert stop.sample - driven.sample <= 1, (driven, stop)  # no sample driven between the two
    r.samples_pass(50)
    assert all(e.volts == (0.0, 0.0) for e in r.card.writes() if e.wall >= stop.wall)


def test_sigkill_of_the_driver_leaves_0v_within_the_watchdog_period(rig) -> None:
    r = rig()
    r.arm()
    r.samples_pass(25)
    os.kill(r.driver.proc.pid, signal.SIGKILL)
    r.driver.proc.wait(timeout=10)
    expired = r.wait_writes(lambda e: e.kind == "expired", "the watchdog's expiry", timeout=30.0, alive=False)
    events = r.card.writes()
    i = events.index(expired)
    before = [e for e in events[:i] if e.kind == "write"]
    assert before and before[-1].volts != (0.0, 0.0), events[-5:]  # the motors were driven when it died
    assert expired.volts == (0.0, 0.0) and events[i + 1:] == [], events[i - 2:]
    # the card's own check: it expired one watchdog period after the last reload (its poll
    # interval late at most, on an idle card thread), not later
    assert r.card.watchdog_period == WATCHDOG_S


def test_sigkill_of_the_controller_gives_0v_within_the_command_timeout(rig) -> None:
    r = rig()
    r.arm()
    r.samples_pass(25)
    ctrl = r.others["lqr_controller"]
    n = r.card.logged
    os.kill(ctrl.proc.pid, signal.SIGKILL)
    ctrl.proc.wait(timeout=10)
    zero = r.wait_writes(lambda e: e.kind == "write" and e.volts == (0.0, 0.0), "0 V after the kill", since=n,
                         alive=False)
    events = r.card.writes()
    last_driven = [e for e in events[: events.index(zero)] if _nonzero(e)][-1]
    # samples run on the wall clock (a late step is caught up, never run ahead), so the
    # timeout of wall time is at most this many samples
    assert zero.sample - last_driven.sample <= int(np.ceil(COMMAND_TIMEOUT_S / H)) + 1, (last_driven, zero)
    r.samples_pass(50, ctrl)
    assert all(e.volts == (0.0, 0.0) for e in r.card.writes() if e.wall >= zero.wall)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_write_0v_and_close_the_card(rig, sig) -> None:
    r = rig()
    r.arm()
    r.samples_pass(25)
    os.kill(r.driver.proc.pid, sig)
    assert r.driver.proc.wait(timeout=60) == 0
    events = r.card.writes()
    assert events[-1].kind == "closed" and r.card.closed == 1 and not r.card.is_open
    assert events[-2].kind == "write" and events[-2].volts == (0.0, 0.0)
    assert any(_nonzero(e) for e in events)


def test_an_angle_past_the_protective_limit_writes_0v_and_ends_the_run(rig, probe: Probe) -> None:  # noqa: F811
    r = rig(protective_limit_deg=[45.0, 5.0])  # the square wave's yaw steps to 30 deg
    r.arm()
    st = poll(lambda: next((s for s in probe.history("heli/run") if s.values.get("status") == "state_bounds"), None),
              UP_TIMEOUT_S, lambda: f"the run ended by the limit\n{r.nodes.logs()}", alive=r.nodes.check_alive)
    assert "protective limit" in st.message or "protective limit" in st.values.get("message", ""), st
    last_write = [e for e in r.card.writes() if e.kind == "write"][-1]
    assert last_write.volts == (0.0, 0.0)
    yaw = np.rad2deg(r.card.x[1])
    assert abs(yaw) > 5.0 - 2.0  # it did get near the limit: the trip was the measurement's
    r.samples_pass(0)
    time.sleep(0.5)
    assert [e for e in r.card.writes() if e.kind == "write"][-1].volts == (0.0, 0.0)


def test_nan_huge_and_foreign_commands_are_refused_with_0v(rig, probe: Probe) -> None:  # noqa: F811
    r = rig()
    r.arm()
    r.samples_pass(25)
    pub = probe.node.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_LOOP)
    poll(lambda: pub.get_subscription_count() >= 1, UP_TIMEOUT_S, "the driver on the command topic")
    n = r.card.logged
    for effort in ([float("nan"), 1.0], [1e12, -1e12], [5.0, 5.0]):
        msg = JointState()
        msg.name = list(tp.JOINT_NAMES)
        msg.effort = effort
        pub.publish(msg)
    zero = r.wait_writes(lambda e: e.kind == "write" and e.volts == (0.0, 0.0), "0 V with a foreign publisher",
                         since=n)
    r.samples_pass(25)
    during = [e for e in r.card.writes() if e.wall >= zero.wall]
    assert all(e.volts == (0.0, 0.0) for e in during)
    probe.node.destroy_publisher(pub)
    back = r.wait_writes(_nonzero, "driven again once the foreign publisher left", since=r.card.logged)
    assert all(np.isfinite(e.volts).all() and abs(e.volts[0]) <= 24.0 and abs(e.volts[1]) <= 15.0
               for e in r.card.writes())
    assert back.sample > zero.sample
    def counted():  # the driver's 1 s status that counts the foreign publisher's commands
        st = probe.latest("heli/plant_sim")
        return st is not None and int(st.values.get("foreign_commands", "0")) > 0

    poll(counted, UP_TIMEOUT_S, lambda: f"a status counting foreign commands: {probe.latest('heli/plant_sim')}")


def test_a_failing_card_gets_0v_and_is_closed(rig, probe: Probe) -> None:  # noqa: F811
    r = rig()
    r.arm()
    r.samples_pass(25)
    r.card.failing.add("read_encoder")
    r.wait_writes(lambda e: e.kind == "closed", "the card closed")
    events = r.card.writes()
    assert events[-2].kind == "write" and events[-2].volts == (0.0, 0.0)
    st = poll(lambda: next((s for s in probe.history("heli/run") if s.values.get("status") == "card_error"), None),
              UP_TIMEOUT_S, "the run's card_error status")
    assert "read_encoder" in (st.message + st.values.get("message", ""))


def test_a_stopped_driver_is_a_lost_clock_0v_by_the_watchdog_then_the_run_ends(rig, probe: Probe) -> None:  # noqa: F811
    r = rig(stall_limit_s=0.5)
    r.arm()
    r.samples_pass(25)
    os.kill(r.driver.proc.pid, signal.SIGSTOP)
    try:
        r.wait_writes(lambda e: e.kind == "expired", "the watchdog's expiry", timeout=30.0, alive=False)
    finally:
        os.kill(r.driver.proc.pid, signal.SIGCONT)
    st = poll(lambda: next((s for s in probe.history("heli/run") if s.values.get("status") == "stalled"), None),
              UP_TIMEOUT_S, lambda: f"the run's stalled status\n{r.nodes.logs()}")
    assert st is not None
    expired = next(e for e in r.card.writes() if e.kind == "expired")
    assert all(e.volts == (0.0, 0.0) for e in r.card.writes() if e.wall >= expired.wall)


def test_backend_quanser_hil_without_the_package_exits_2_naming_it(nodes: Nodes) -> None:  # noqa: F811
    import subprocess

    from heli_2dof.ros.launcher import node_command

    p = subprocess.run(node_command("rig_driver") + ["--ros-args", "-p", "backend:=quanser_hil"], env=nodes.env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "quanser.hardware" in lines[0] and "backend" in lines[0], p.stderr
    assert "Traceback" not in p.stderr
