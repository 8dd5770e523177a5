"""The topic contract (docs/design.md section 5): names and message types, in one place.

The names below are the contract names: what a bag records and what the tools read
(``heli analyze``, ``heli replay``, rosbags).  On the wire every node uses them relative
(:func:`relative`: ``heli/joint_states``, ``clock``, ``diagnostics``), so a node's namespace
moves the whole graph: under ``/rig1`` the plant publishes ``/rig1/heli/joint_states`` and
``/rig1/clock``, and two graphs share a domain without a remapping.  In the root namespace the
names on the wire are the contract names.  The recorder writes each topic under its name
relative to its own namespace (:func:`contract_name`), so a namespaced run's bag has the same
topic names as a plain run's.
"""

JOINT_NAMES = ("pitch", "yaw")

JOINT_STATES = "/heli/joint_states"
REFERENCE = "/heli/reference"
VOLTAGE_CMD = "/heli/voltage_cmd"
VOLTAGE_APPLIED = "/heli/voltage_applied"
FAULT_STATE = "/heli/fault_state"
CONTROLLER_STATE = "/heli/controller_state"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"

#: Name of the run-status entry on ``/diagnostics``: how a run ended and what it was.
RUN_STATUS = "heli/run"
#: Name of the entry on ``/diagnostics`` that a node publishes when one of its parameters is
#: changed while it runs, or (frozen) a change is refused; its values are those of
#: :func:`describe_parameter_change`'s ``event`` (docs/nodes.md, "Runtime parameter changes").
PARAMETER_CHANGE = "heli/parameter_change"
#: Prefix of the per-fault entries on ``/heli/fault_state`` (``heli/faults/<name>``).
FAULT_STATUS_PREFIX = "heli/faults/"

TYPES = {
    JOINT_STATES: "sensor_msgs/msg/JointState",
    REFERENCE: "trajectory_msgs/msg/JointTrajectory",
    VOLTAGE_CMD: "sensor_msgs/msg/JointState",
    VOLTAGE_APPLIED: "sensor_msgs/msg/JointState",
    FAULT_STATE: "diagnostic_msgs/msg/DiagnosticArray",
    CONTROLLER_STATE: "sensor_msgs/msg/JointState",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    CLOCK: "rosgraph_msgs/msg/Clock",
}


def describe_parameter_change(event) -> str:
    """One line for a :data:`PARAMETER_CHANGE` status's values (``node``, ``parameter``,
    ``old``, ``new``, ``t_s``, ``accepted``): when, which node and parameter, old and new value."""
    t = event.get("t_s", "n/a")
    when = f"t={float(t):.3f} s" if t not in ("n/a", "") else "t=n/a"
    what = f"{event.get('node', '?')}.{event.get('parameter', '?')} {event.get('old', '?')} -> {event.get('new', '?')}"
    return f"{when}: {what}" + ("" if event.get("accepted", "true") == "true" else " (refused: parameters frozen)")
def relative(topic: str) -> str:
    """The name a node creates its endpoint with: the contract name without its leading ``/``,
    resolved in the node's namespace (``/heli/joint_states`` -> ``heli/joint_states``)."""
    return topic.lstrip("/")


def contract_name(resolved: str, namespace: str) -> str:
    """The contract name of a resolved topic name seen from ``namespace``: the namespace
    prefix removed (``/rig1/heli/joint_states`` in ``/rig1`` -> ``/heli/joint_states``); a
    name outside the namespace (a remapping to an absolute name) is kept as it is."""
    ns = namespace.rstrip("/")
    if ns and resolved.startswith(ns + "/"):
        return resolved[len(ns):]
    return resolved


def resolved(topic: str, namespace: str) -> str:
    """The fully qualified name of contract topic ``topic`` in ``namespace`` (no remapping):
    what the graph API reports (``/heli/joint_states`` in ``/rig1`` -> ``/rig1/heli/joint_states``)."""
    return namespace.rstrip("/") + "/" + relative(topic)


def normalize_namespace(text: str) -> str:
    """``rig1``, ``/rig1/`` -> ``/rig1``; ``''`` and ``/`` -> ``/``; ValueError for a name
    that ROS refuses (each token: letters, digits and ``_``, not starting with a digit)."""
    import re

    tokens = [t for t in text.strip().split("/") if t]
    for t in tokens:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", t):
            raise ValueError(f"namespace: expected tokens of letters, digits and _ (not starting with a digit) "
                             f"separated by /, got {text!r}")
    return "/" + "/".join(tokens)
