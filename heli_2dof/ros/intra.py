"""Intra-process delivery between the nodes of one container (``heli_container``).

rclpy has no intra-process transport: a message from one composed node to another is
written to DDS, delivered into the reader's history, signalled to the executor and taken
again, all on the executor's thread, and the loop has five such hops per
sample (``/clock`` -> reference, reference and state -> controller, command -> fault
injector, applied voltage -> plant).  Like rclcpp's intra-process communication of composed
nodes, :class:`IntraProcess` hands a composed publisher's CDR bytes straight to the composed
subscribers of its topic.  Everything else stays as it was:

* every publication is still written to DDS, so the recorder, ``ros2 topic echo`` and any
  other process receive every message; the writes follow the chain of deliveries they
  belong to (:meth:`IntraProcess.run`), so a state's command does not wait for them.  A
  write is left out only while the sole readers matched on its topic are the container's
  routed subscriptions, which have been handed the message already (``--compose all``
  without a reader outside the container: the writes went to parked readers only and took
  a third of the container's thread);
* every subscription still exists in DDS (the graph, ``ros2 topic info`` and the matching
  counts of the start-up handshake are unchanged); it is only *parked*: the executor does
  not service it while the only publishers on its topic are the container's own;
* a publisher from outside the container on a routed topic (another process, a second
  writer by mistake, a test's flood) un-parks the subscription within ``WATCH_PERIOD_S``:
  its messages reach the node through the executor as before, guarded and counted, and the
  DDS copies of the container's own messages, which the node has already received, are
  recognised by their bytes and dropped.

Deliveries are queued and run in order by a trampoline: the outermost publication (from a
timer or service callback) runs the queue, and a publication made by a delivered callback
joins the queue instead of recursing.  So a callback never runs inside another node's
``publish``, and lockstep, where each answer publishes the next sample, does not grow the
stack.  The trampoline hands control back to the executor every ``SLICE_S`` of wall time
(timers, services, Ctrl-C) and resumes from a timer.

Only subscriptions that a node marks with :func:`routable` are routed: the loop's raw
inputs, and the recorder's loop topics.  The recorder's are marked ``after_chain``: it
receives a message where a reader in another process would, with the chain's DDS writes
(:meth:`IntraProcess._flush`), in the order of publication, and never inside the loop's
chain.  Composed with the loop (``heli run --compose all``), it so records every message
that is published, whatever the executor does with DDS deliveries: through DDS, a lockstep
chain at thousands of samples per second left the recorder's readers untaken for long
enough that their histories (1000 samples) overflowed.  The executor must run one callback
at a time (``events`` or ``single``, :func:`heli_2dof.ros.nodes.spin.make_executor`).
docs/nodes.md, "Composition and real-time settings", describes the behaviour for users.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from heli_2dof.ros.nodes.timers import wall_timer

if TYPE_CHECKING:
    from rclpy.node import Node

#: Wall time a trampoline runs before the executor gets its turn (lockstep: several samples).
SLICE_S = 0.002
#: How often the parked subscriptions are checked for publishers from outside the container.
WATCH_PERIOD_S = 0.2
#: How many of the container's own messages per topic are remembered, to recognise their
#: DDS copies while a subscription is un-parked (more than a reader's depth of 10).
RECENT = 64
#: A DDS payload may carry up to 3 bytes of alignment padding after the message.
_PAD = 3


class _OneChain:
    """``with one_chain():`` see :func:`one_chain`."""

    def __enter__(self) -> None:
        ip = _ACTIVE[0] if _ACTIVE else None
        if ip is None or ip.running:  # no routes, or inside a chain already: nothing to do
            self._ip = None
            return
        self._ip = ip
        ip.running = True

    def __exit__(self, *_exc) -> None:
        ip = self._ip
        if ip is not None:
            self._ip = None
            ip.running = False
            ip.run()


#: The intra-process delivery of this process's container, while it is active.
_ACTIVE: list[IntraProcess] = []
_ONE_CHAIN = _OneChain()


def one_chain() -> _OneChain:
    """A context in which a node's publications are delivered as one chain: the deliveries
    start when it ends, in order, and the DDS writes of all of them follow (instead of the
    writes of the first publication running before the second is made).  The plant publishes
    a sample's ``/clock`` and state in one.  Outside a container it does nothing.  Not
    reentrant across threads: the container's executor runs one callback at a time."""
    return _ONE_CHAIN


def routable(sub, *, after_chain: bool = False):
    """Mark subscription ``sub`` (raw: its callback takes CDR bytes) as one that may be
    served intra-process in a container; returns it.  ``after_chain``: its callback runs with
    the DDS writes that follow a chain of deliveries (a reader that only records), not in
    the chain.  While its route is parked, ``sub.heli_parked`` is True: what DDS holds for
    it then are copies of what it has been handed."""
    sub.heli_intra_process = True
    sub.heli_after_chain = after_chain
    sub.heli_parked = False
    return sub


class _Route:
    """One topic: its composed publishers, the composed subscriptions it serves, and the
    container's most recent messages on it."""

    def __init__(self, topic: str):
        self.topic = topic
        self.publishers: list = []
        self.subs: list[tuple[Node, object, Callable[[bytes], None]]] = []
        self.callbacks: tuple[Callable[[bytes], None], ...] = ()  # delivered in the chain
        self.after_chain: tuple[Callable[[bytes], None], ...] = ()  # with the DDS writes
        self.recent: deque[bytes] = deque(maxlen=RECENT)
        self.parked = True

    def park(self, parked: bool, *, wake: bool = False) -> None:
        """Take the subscriptions from their nodes' executors (parked) or hand them back;
        ``wake``: make the executor re-read the nodes' entities."""
        self.parked = parked
        # rclpy has no public API to take a subscription from its node's executor: Node._subscriptions.
        for node, sub, _cb in self.subs:
            if parked:
                node._subscriptions.remove(sub)  # noqa: SLF001 - parked: the executor does not service it
            else:
                node._subscriptions.append(sub)  # noqa: SLF001
            sub.heli_parked = parked
            if wake:
                node._wake_executor()  # noqa: SLF001


class IntraProcess:
    """The intra-process routes of ``nodes`` (one container); see the module docstring."""

    def __init__(self, nodes: Sequence[Node]):
        self.routes: dict[str, _Route] = {}
        self.queue: deque[tuple[Callable[[bytes], None], bytes]] = deque()
        self.outbox: deque[tuple[Callable, object, bytes | None, tuple, tuple | None]] = deque()
        self.running = False
        self.own_copies_dropped = 0
        self.dds_writes_skipped = 0
        by_topic: dict[str, list] = {}
        local: dict[str, int] = {}  # every subscription of the composed nodes, per topic (routed or not)
        for node in nodes:
            for sub in node.subscriptions:
                local[sub.topic_name] = local.get(sub.topic_name, 0) + 1
            for pub in node.publishers:
                by_topic.setdefault(pub.topic_name, []).append(pub)
        for node in nodes:
            for sub in list(node.subscriptions):
                if not getattr(sub, "heli_intra_process", False) or sub.topic_name not in by_topic:
                    continue
                route = self.routes.get(sub.topic_name)
                if route is None:
                    route = self.routes[sub.topic_name] = _Route(sub.topic_name)
                    route.publishers = by_topic[sub.topic_name]
                callback = sub.callback
                route.subs.append((node, sub, callback))
                sub.callback = self._from_dds(route, callback)  # while un-parked: DDS copies dropped
        for route in self.routes.values():
            route.park(True)
            route.callbacks = tuple(cb for _n, s, cb in route.subs if not s.heli_after_chain)
            route.after_chain = tuple(cb for _n, s, cb in route.subs if s.heli_after_chain)
        # rclpy has no public hook for in-process delivery: the routed publishers' publish is replaced.
        for route in self.routes.values():
            # Its write may be left out while no more readers are matched than the routed ones
            # (only where every local subscription on the topic is routed).
            readers = len(route.subs) if local.get(route.topic, 0) == len(route.subs) else None
            for pub in route.publishers:
                check = None if readers is None else (pub, readers)
                pub.publish = self._publisher(route, pub.publish, check)
        routed = {id(pub) for route in self.routes.values() for pub in route.publishers}
        for node in nodes:
            for pub in node.publishers:
                if id(pub) not in routed:
                    pub.publish = self._deferrable(pub.publish)
        self._resume = None
        self._watch = None
        if self.routes:
            _ACTIVE.append(self)
            owner = nodes[0]
            self._resume = wall_timer(owner, 1e-6, self._resumed)
            self._resume.cancel()
            self._watch = wall_timer(owner, WATCH_PERIOD_S, self.watch)

    # -- delivery ------------------------------------------------------------------------
    def _publisher(self, route: _Route, publish: Callable, check: tuple | None) -> Callable:
        def publish_intra(msg) -> None:
            data = msg if isinstance(msg, bytes) else _serialize(msg)
            route.recent.append(data)
            self.outbox.append((publish, msg, data, route.after_chain, check))
            self.queue.extend((cb, data) for cb in route.callbacks)
            if not self.running:
                self.run()

        return publish_intra

    def _deferrable(self, publish: Callable) -> Callable:
        """A publisher without composed subscribers (the controller state, statuses): made
        inside a chain, its DDS write joins the chain's writes (:meth:`_flush`); outside one
        it is written at once."""

        def publish_after_chain(msg) -> None:
            if self.running:
                self.outbox.append((publish, msg, None, (), None))
            else:
                publish(msg)

        return publish_after_chain

    def run(self) -> None:
        """Deliver the queue in order, for at most ``SLICE_S`` (the rest after the executor's
        next turn), then write what was published meanwhile to DDS, in order."""
        self.running = True
        queue = self.queue
        end = time.monotonic() + SLICE_S
        try:
            while queue:
                callback, data = queue.popleft()
                callback(data)
                if queue and time.monotonic() > end:
                    self._resume.reset()
                    return
        finally:
            self.running = False
            self._flush()

    def _flush(self) -> None:
        """The DDS writes of the publications made in the chain (routed, and those without
        composed subscribers, :meth:`_deferrable`), once the loop's chain has run: the
        recorder and other processes receive every message, a few microseconds later, and
        the chain from a state to its applied command waits for none of the writes.  A write
        whose only matched readers are the routed subscriptions is left out (module docstring)."""
        outbox = self.outbox
        while outbox:
            publish, msg, data, after_chain, check = outbox.popleft()
            if check is None or check[0].get_subscription_count() > check[1]:  # 0.9 us against a write's 15
                publish(msg)
            else:  # only the routed subscriptions, which have it, would receive it
                self.dds_writes_skipped += 1
            for callback in after_chain:
                callback(data)

    def _resumed(self) -> None:
        self._resume.cancel()
        if self.queue and not self.running:
            self.run()

    # -- publishers from outside the container ------------------------------------------------
    def _from_dds(self, route: _Route, callback: Callable[[bytes], None]) -> Callable[[bytes], None]:
        def on_dds(data: bytes) -> None:
            for own in route.recent:
                if len(data) - len(own) <= _PAD and data[:len(own)] == own:
                    self.own_copies_dropped += 1
                    return  # the container's own message, already delivered intra-process
            callback(data)

        return on_dds

    def watch(self) -> None:
        """Un-park a route's subscriptions while a publisher outside the container is matched
        on its topic, park them again once it has gone."""
        for route in self.routes.values():
            own = len(route.publishers)
            foreign = any(sub.get_publisher_count() > own for _n, sub, _cb in route.subs)
            if foreign == route.parked:
                route.park(not foreign, wake=True)

    def close(self) -> None:
        """Hand the parked subscriptions back to their nodes (``destroy_node`` destroys them)
        and stop the timers; what is queued is dropped (the nodes have closed), what was
        published is still written to DDS."""
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        self.queue.clear()
        self._flush()
        for route in self.routes.values():
            if route.parked:
                route.park(False)
        for timer in (self._resume, self._watch):
            if timer is not None:
                timer.cancel()

    def topics(self) -> dict[str, str]:
        """``{topic: "intra-process" | "intra-process + DDS"}`` of the routed topics."""
        return {t: "intra-process" if r.parked else "intra-process + DDS" for t, r in sorted(self.routes.items())}


def _serialize(msg) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(msg)
