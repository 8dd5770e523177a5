"""Which endpoints of a DDS domain are a heli_2dof graph's own (docs/security.md, "Trusted sources").

DDS without its security plugins authenticates nobody, and rclpy hands a subscriber no
publisher GID with a message, so a message cannot be traced to its sender.  What the graph
API does tell (``get_publishers_info_by_topic`` and friends) is which endpoints exist and
under which node name: the supervisor and the recorder compare that with the graph's own
topology here.  Functions take the endpoint info objects of rclpy
(``node_name``, ``node_namespace``), so this module itself needs no rclpy.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from heli_2dof.registry import CONTROLLER_NODES
from heli_2dof.contract import topics as tp

#: The node name of an endpoint whose participant has not announced its nodes yet (rmw's graph
#: learns endpoints first, node names a little later).
UNKNOWN_NAME = "_NODE_NAME_UNKNOWN_"
#: The node names of the project's nodes (either controller node, and the replay node, which
#: publishes a bag's loop topics in a graph's place, and the live view, which only reads the
#: graph's topics and publishes its status): what the recorder accepts on /diagnostics.
GRAPH_NODES = frozenset({"plant_sim", "reference", "fault_injector", "recorder", "replay", "live_view",
                         *CONTROLLER_NODES})


def graph_nodes(ctrl_node: str, live: bool = False) -> frozenset[str]:
    """The nodes of one graph: the plant, the reference, the fault injector, the recorder, the
    controller ``ctrl_node`` and, with ``live`` (heli run --live), the live view."""
    live_view = ("live_view",) if live else ()
    return frozenset({"plant_sim", "reference", "fault_injector", "recorder", ctrl_node, *live_view})


def single_writers(ctrl_node: str) -> dict[str, str]:
    """Every topic that one node of the graph publishes alone, and that node: the five loop
    topics, the fault state and the controller state.  (``/diagnostics`` has a writer in
    every node.)"""
    return {tp.CLOCK: "plant_sim", tp.JOINT_STATES: "plant_sim", tp.REFERENCE: "reference",
            tp.VOLTAGE_CMD: ctrl_node, tp.VOLTAGE_APPLIED: "fault_injector",
            tp.FAULT_STATE: "fault_injector", tp.CONTROLLER_STATE: ctrl_node}


def full_name(info) -> str:
    """``/namespace/name`` of an endpoint's node."""
    return f"{info.node_namespace.rstrip('/')}/{info.node_name}"


def own(info, names: Iterable[str], namespace: str = "/") -> bool:
    """True for an endpoint of a node called one of ``names`` in the graph's ``namespace``."""
    return info.node_name in names and info.node_namespace == namespace


def participant(info) -> bytes:
    """The GUID prefix of the DDS participant that holds an endpoint: the first 12 bytes of
    its GID (``endpoint_gid``), the same for every endpoint of one process's context."""
    return bytes(info.endpoint_gid[:12])


def participants(infos, names: Iterable[str], namespace: str = "/") -> set[bytes]:
    """The participants of the endpoints in ``infos`` that are of a node in ``names``."""
    names = frozenset(names)
    return {participant(i) for i in infos if own(i, names, namespace)}


def foreign(infos, names: Iterable[str], namespace: str = "/", known: Iterable[bytes] = ()) -> list[str]:
    """The full node names of the endpoints in ``infos`` that are not of a node in ``names``
    (in ``namespace``), in order, once each.  An endpoint whose node name the graph has not
    learnt (:data:`UNKNOWN_NAME`) is not foreign if its participant is one of ``known``, the
    participants already seen holding the graph's nodes: a participant that the domain lost
    for a while (a process stopped past its lease) is rediscovered endpoints first."""
    names, known = frozenset(names), frozenset(known)
    return list(dict.fromkeys(full_name(i) for i in infos if not own(i, names, namespace)
                              and not (known and i.node_name == UNKNOWN_NAME and participant(i) in known)))


def attribution(matched: int, infos, names: Iterable[str], namespace: str = "/",
                known: Iterable[bytes] = ()) -> bool | None:
    """Whether a reader with ``matched`` matched writers on a topic whose publishers are
    ``infos`` hears only nodes called ``names`` (in ``namespace``): True if it has no more
    matched writers than those nodes have endpoints there; False if the topic has a publisher
    of another node; None otherwise (the graph has not learnt every writer's node yet).  A
    message reaches a reader only from a writer it has matched, so a message taken while this
    is True is from one of ``names``.  An endpoint whose node name is not known yet counts as
    the graph's if its participant is one of ``known`` (:func:`foreign`)."""
    names, known = frozenset(names), frozenset(known)
    ours = sum(1 for i in infos if own(i, names, namespace)
               or (known and i.node_name == UNKNOWN_NAME and participant(i) in known))
    if matched <= ours:
        return True
    if any(not own(i, names, namespace) and i.node_name != UNKNOWN_NAME for i in infos):
        return False
    return None


def taken_names(names_and_namespaces, names: Iterable[str], namespace: str = "/") -> list[str]:
    """``'2 nodes named /recorder'`` for each graph node name held by more than one node of the
    domain (``Node.get_node_names_and_namespaces()``): a participant that takes a graph
    node's name could publish or serve as that node."""
    names = frozenset(names)
    count = Counter((n, ns) for n, ns in names_and_namespaces if n in names and ns == namespace)
    return [f"{k} nodes named {ns.rstrip('/')}/{n}" for (n, ns), k in sorted(count.items()) if k > 1]


def service_servers_topic(service: str) -> str:
    """The DDS topic of a service's replies (rmw_fastrtps): its writers are the servers."""
    return f"rr{service}Reply"
