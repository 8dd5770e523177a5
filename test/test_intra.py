"""Intra-process delivery between composed nodes (heli_2dof.ros.intra, docs/nodes.md
"Composition"): real rclpy nodes in one context, as heli_container builds them."""

from __future__ import annotations

import sys
import time

import pytest
import rclpy
from rclpy.context import Context
from rclpy.experimental import EventsExecutor
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState

from heli_2dof.contract import messages as m
from heli_2dof.contract import topics as tp
from heli_2dof.ros.intra import WATCH_PERIOD_S, IntraProcess, one_chain, routable
from heli_2dof.ros.nodes.qos import QOS_LOOP, QOS_OUT
from heli_2dof.ros.nodes.timers import wall_timer


@pytest.fixture
def ctx():
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def spin(ex, seconds: float, until=lambda: False) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end and not until():
        ex.spin_once(timeout_sec=0.02)


def cmd(ns: int, u: float) -> bytes:
    return bytes(m.RawSample.of(tp.VOLTAGE_CMD).fill(ns, (u, -u)))


def test_own_messages_are_delivered_once_in_process_and_still_written_to_dds(ctx) -> None:
    src = rclpy.create_node("intra_src", context=ctx)
    dst = rclpy.create_node("intra_dst", context=ctx)
    got: list[bytes] = []
    recorded: list[bytes] = []
    sub = routable(dst.create_subscription(JointState, tp.VOLTAGE_CMD, got.append, QOS_LOOP, raw=True))
    # Not marked routable (as the recorder's): it receives what DDS delivers.
    dst.create_subscription(JointState, tp.VOLTAGE_CMD, recorded.append, QOS_LOOP, raw=True)
    pub = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    ip = IntraProcess([src, dst])
    assert list(ip.routes) == [tp.VOLTAGE_CMD]
    ex = EventsExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(dst)
    spin(ex, 5.0, lambda: pub.get_subscription_count() >= 2)
    assert pub.get_subscription_count() == 2 and sub.get_publisher_count() == 1  # the DDS graph is unchanged
    sent = [cmd(k * 1_000_000, 0.5 * k) for k in range(5)]
    for data in sent:
        pub.publish(data)
    assert got == sent  # handed over within publish, before any spin
    spin(ex, 5.0, lambda: len(recorded) >= 5)
    spin(ex, 0.3)
    assert got == sent  # the parked subscription's DDS copies never reach the node
    assert [bytes(r[:len(s)]) for r, s in zip(recorded, sent)] == sent and len(recorded) == 5
    ip.close()
    assert sub in list(dst.subscriptions)  # handed back: destroy_node destroys it
    ex.shutdown()
    src.destroy_node()
    dst.destroy_node()


def test_an_after_chain_subscription_is_handed_each_message_with_the_dds_writes(ctx) -> None:
    """The recorder's way (``routable(sub, after_chain=True)``): every published message, in
    the order of publication, once the chain has run, never inside it; its DDS copies stay
    in the parked reader (``heli_parked``), which the recorder does not drain."""
    src = rclpy.create_node("intra_src", context=ctx)
    mid = rclpy.create_node("intra_mid", context=ctx)
    rec = rclpy.create_node("intra_rec", context=ctx)
    recorded: list[tuple[str, bytes]] = []
    seen_in_chain: list[int] = []
    pub_cmd = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    pub_applied = mid.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_OUT)

    def on_cmd(data: bytes) -> None:  # the fault injector's shape: answer within the chain
        seen_in_chain.append(len(recorded))
        pub_applied.publish(data)

    routable(mid.create_subscription(JointState, tp.VOLTAGE_CMD, on_cmd, QOS_LOOP, raw=True))
    subs = [routable(rec.create_subscription(JointState, topic, lambda d, t=topic: recorded.append((t, d)),
                                             QOS_LOOP, raw=True), after_chain=True)
            for topic in (tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED)]
    ip = IntraProcess([src, mid, rec])
    assert sorted(ip.routes) == sorted([tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED])
    assert all(s.heli_parked for s in subs)
    sent = [cmd(k * 1_000_000, 0.25 * k) for k in range(4)]
    for data in sent:
        pub_cmd.publish(data)
    assert seen_in_chain == [0, 2, 4, 6]  # each answer ran before its chain was recorded
    assert recorded == [(t, d) for d in sent for t in (tp.VOLTAGE_CMD, tp.VOLTAGE_APPLIED)]
    ip.close()
    assert not any(s.heli_parked for s in subs) and all(s in list(rec.subscriptions) for s in subs)
    for n in (src, mid, rec):
        n.destroy_node()


def test_a_publisher_outside_the_routes_is_heard_and_own_dds_copies_are_dropped(ctx) -> None:
    src = rclpy.create_node("intra_src", context=ctx)
    dst = rclpy.create_node("intra_dst", context=ctx)
    other = rclpy.create_node("intra_foreign", context=ctx)
    got: list[bytes] = []
    routable(dst.create_subscription(JointState, tp.VOLTAGE_CMD, got.append, QOS_LOOP, raw=True))
    # A reader outside the container (as the recorder's process): the own messages are written.
    other.create_subscription(JointState, tp.VOLTAGE_CMD, lambda _d: None, QOS_LOOP, raw=True)
    pub = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    ip = IntraProcess([src, dst])
    route = ip.routes[tp.VOLTAGE_CMD]
    ex = EventsExecutor(context=ctx)
    for n in (src, dst, other):
        ex.add_node(n)
    spin(ex, 5.0, lambda: pub.get_subscription_count() >= 2)
    spin(ex, 3 * WATCH_PERIOD_S)
    assert route.parked
    foreign_pub = other.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_LOOP)
    spin(ex, 10.0, lambda: not route.parked)
    assert not route.parked, "a foreign publisher must un-park the subscription"
    assert ip.topics() == {tp.VOLTAGE_CMD: "intra-process + DDS"}
    own = [cmd(k * 1_000_000, 1.0 + k) for k in range(3)]
    foreign = [cmd(k * 1_000_000 + 7, -3.0 - k) for k in range(3)]
    for a, b in zip(own, foreign):
        pub.publish(a)
        foreign_pub.publish(b)
    spin(ex, 5.0, lambda: len(got) >= 6)
    spin(ex, 0.3)
    got_b = [bytes(g[:len(own[0])]) for g in got]
    assert sorted(got_b) == sorted(own + foreign), "each message exactly once"
    assert got_b[:1] == own[:1]  # own messages in-process, at once
    assert ip.own_copies_dropped >= 3 and ip.dds_writes_skipped == 0  # the DDS copies of the own messages
    other.destroy_publisher(foreign_pub)
    spin(ex, 10.0, lambda: route.parked)
    assert route.parked, "parked again once the foreign publisher has gone"
    ip.close()
    ex.shutdown()
    for n in (src, dst, other):
        n.destroy_node()


def test_a_write_is_left_out_while_only_the_routed_subscriptions_would_read_it(ctx) -> None:
    """``--compose all``: every reader of a loop topic is a routed subscription of the
    container, handed each message already; the DDS write is left out until a reader from
    outside is matched (``ros2 topic echo``, another process), and then made again."""
    src = rclpy.create_node("intra_src", context=ctx)
    dst = rclpy.create_node("intra_dst", context=ctx)
    other = rclpy.create_node("intra_outside", context=ctx)
    got: list[bytes] = []
    routable(dst.create_subscription(JointState, tp.VOLTAGE_CMD, got.append, QOS_LOOP, raw=True))
    pub = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    ip = IntraProcess([src, dst])
    ex = EventsExecutor(context=ctx)
    for n in (src, dst, other):
        ex.add_node(n)
    spin(ex, 5.0, lambda: pub.get_subscription_count() >= 1)
    sent = [cmd(k * 1_000_000, 0.5 * k) for k in range(3)]
    for data in sent:
        pub.publish(data)
    assert got == sent and ip.dds_writes_skipped == 3
    heard: list[bytes] = []
    other.create_subscription(JointState, tp.VOLTAGE_CMD, heard.append, QOS_LOOP, raw=True)
    spin(ex, 5.0, lambda: pub.get_subscription_count() >= 2)
    for data in sent:
        pub.publish(data)
    spin(ex, 5.0, lambda: len(heard) >= 3)
    assert [bytes(h[:len(d)]) for h, d in zip(heard, sent)] == sent and ip.dds_writes_skipped == 3
    assert got == sent + sent
    ip.close()
    ex.shutdown()
    for n in (src, dst, other):
        n.destroy_node()


def test_a_chain_of_answers_does_not_recurse_and_leaves_the_executor_its_turns(ctx) -> None:
    """Lockstep's shape: each answer publishes the next message.  The trampoline runs the
    chain at a flat stack depth and hands back to the executor every SLICE_S (a timer fires
    meanwhile), and the chain completes."""
    a = rclpy.create_node("intra_a", context=ctx)
    b = rclpy.create_node("intra_b", context=ctx)
    n_rounds = 3000
    depths: list[int] = []
    rounds = [0]
    pub_cmd = a.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    pub_applied = b.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_OUT)
    applied = m.RawSample.of(tp.VOLTAGE_APPLIED)

    def on_cmd(data: bytes) -> None:  # b: answer each command
        depths.append(len(_stack()))
        pub_applied.publish(bytes(applied.fill(rounds[0], (0.0, 0.0))))

    def on_applied(data: bytes) -> None:  # a: the next command
        rounds[0] += 1
        if rounds[0] < n_rounds:
            pub_cmd.publish(cmd(rounds[0], 1.0))

    routable(b.create_subscription(JointState, tp.VOLTAGE_CMD, on_cmd, QOS_LOOP, raw=True))
    routable(a.create_subscription(JointState, tp.VOLTAGE_APPLIED, on_applied, QOS_LOOP, raw=True))
    ticks: list[int] = []
    wall_timer(a, 0.001, lambda: ticks.append(rounds[0]))
    ip = IntraProcess([a, b])
    ex = EventsExecutor(context=ctx)
    ex.add_node(a)
    ex.add_node(b)
    ex.create_task(lambda: pub_cmd.publish(cmd(0, 1.0)))
    spin(ex, 60.0, lambda: rounds[0] >= n_rounds)
    assert rounds[0] == n_rounds
    # no recursion: the depth is that of the trampoline's entry (a task, or its resume timer)
    assert max(depths) - min(depths) <= 4, (min(depths), max(depths))
    assert any(0 < r < n_rounds for r in ticks), "the executor ran a timer during the chain"
    ip.close()
    ex.shutdown()
    a.destroy_node()
    b.destroy_node()


def test_one_chain_delivers_a_nodes_publications_before_any_of_their_dds_writes(ctx) -> None:
    """The plant's sample: /clock, then the state.  Without one_chain the first
    publication's DDS write runs before the second is even made; in one_chain both are
    delivered first, in order, and the writes follow.  Outside a container it does nothing."""
    src = rclpy.create_node("intra_src", context=ctx)
    dst = rclpy.create_node("intra_dst", context=ctx)
    got: list[tuple[str, bytes, int]] = []
    ip = None

    def on(name: str):
        return lambda data: got.append((name, data, len(ip.outbox)))  # DDS writes still pending

    routable(dst.create_subscription(JointState, tp.VOLTAGE_CMD, on("cmd"), QOS_LOOP, raw=True))
    routable(dst.create_subscription(JointState, tp.VOLTAGE_APPLIED, on("applied"), QOS_LOOP, raw=True))
    pub_cmd = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    pub_applied = src.create_publisher(JointState, tp.VOLTAGE_APPLIED, QOS_OUT)
    x, y = cmd(1_000_000, 1.0), bytes(m.RawSample.of(tp.VOLTAGE_APPLIED).fill(1_000_000, (2.0, -2.0)))
    ip = IntraProcess([src, dst])
    pub_cmd.publish(x)
    pub_applied.publish(y)
    assert got == [("cmd", x, 1), ("applied", y, 1)]  # the first write ran before the second publish
    got.clear()
    with one_chain():
        pub_cmd.publish(x)
        pub_applied.publish(y)
        assert got == [] and len(ip.outbox) == 2  # queued until the chain's end
    assert got == [("cmd", x, 2), ("applied", y, 2)] and not ip.outbox  # delivered, then written
    ip.close()
    with one_chain():  # no container's routes any more: a no-op
        assert not ip.running
    src.destroy_node()
    dst.destroy_node()


def test_a_publication_without_composed_subscribers_made_in_a_chain_is_written_with_its_writes(ctx) -> None:
    """The controller state (no composed subscriber): written with the chain's DDS writes, in
    the order of publication, not inside the chain, where the write (the first one after an
    idle spell wakes the recorder's process) would delay the plant's next sample."""
    src = rclpy.create_node("intra_src", context=ctx)
    mid = rclpy.create_node("intra_mid", context=ctx)
    pub_cmd = src.create_publisher(JointState, tp.VOLTAGE_CMD, QOS_OUT)
    pub_state = mid.create_publisher(JointState, tp.CONTROLLER_STATE, QOS_OUT)
    writes: list[tuple[str, bytes]] = []
    for name, pub in (("cmd", pub_cmd), ("state", pub_state)):
        write = pub.publish
        pub.publish = lambda data, name=name, write=write: (writes.append((name, data)), write(data))
    written_in_chain: list[int] = []
    state = bytes(m.RawSample.of(tp.CONTROLLER_STATE, ("u_pitch",)).fill(1_000_000, (0.5,)))

    def on_cmd(data: bytes) -> None:
        pub_state.publish(state)
        written_in_chain.append(len(writes))

    routable(mid.create_subscription(JointState, tp.VOLTAGE_CMD, on_cmd, QOS_LOOP, raw=True))
    outside = rclpy.create_node("intra_outside", context=ctx)  # a reader the command is written for
    outside.create_subscription(JointState, tp.VOLTAGE_CMD, lambda _d: None, QOS_LOOP, raw=True)
    ip = IntraProcess([src, mid])
    assert list(ip.routes) == [tp.VOLTAGE_CMD]
    end = time.monotonic() + 60.0
    while pub_cmd.get_subscription_count() < 2 and time.monotonic() < end:
        time.sleep(0.01)
    x = cmd(1_000_000, 1.0)
    pub_cmd.publish(x)
    assert written_in_chain == [0]  # nothing was written inside the chain
    assert writes == [("cmd", x), ("state", state)] and not ip.outbox
    writes.clear()
    pub_state.publish(state)  # outside a chain (a timer's status): written at once
    assert writes == [("state", state)]
    ip.close()
    for n in (src, mid, outside):
        n.destroy_node()


def _stack() -> list:
    frames, f = [], sys._getframe()
    while f is not None:
        frames.append(f)
        f = f.f_back
    return frames


@pytest.mark.parametrize("value, enabled", [("", True), ("on", True), ("off", False), ("0", False)])
def test_the_intra_process_switch(monkeypatch, value: str, enabled: bool) -> None:
    from heli_2dof.ros.container import INTRA_PROCESS_ENV, intra_process_enabled

    monkeypatch.setenv(INTRA_PROCESS_ENV, value)
    assert intra_process_enabled() is enabled


def test_a_bad_intra_process_switch_is_bad_input(monkeypatch, capsys) -> None:
    from heli_2dof.ros import container

    monkeypatch.setenv(container.INTRA_PROCESS_ENV, "sometimes")
    assert container.main(["--nodes", "plant_sim"]) == 2
    err = capsys.readouterr().err
    assert "HELI_INTRA_PROCESS='sometimes'" in err and "on or off" in err


@pytest.mark.parametrize("names", ["adaptive_controller,lqr_controller", "plant_sim,rig_driver"])
def test_a_container_refuses_two_nodes_in_one_role(capsys, names: str) -> None:
    from heli_2dof.ros import container

    assert container.main(["--nodes", f"reference,{names}"]) == 2
    a, b = names.split(",")
    assert f"{a} and {b} both" in capsys.readouterr().err
