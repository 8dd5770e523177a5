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
