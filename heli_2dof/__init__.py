"""heli_2dof: adaptive neural fault-tolerant control of a 2-DOF helicopter on ROS 2."""

__version__ = "0.1.0"

#: How this package names itself as the recorder of a bag (the MCAP header's library field).
RECORDER = f"heli_2dof {__version__}"
