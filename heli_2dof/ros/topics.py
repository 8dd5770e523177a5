"""The topic contract (docs/design.md section 5): names and message types, in one place."""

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
