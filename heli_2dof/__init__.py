"""heli_2dof: adaptive neural fault-tolerant control of a 2-DOF helicopter on ROS 2."""

__version__ = "0.1.0"
