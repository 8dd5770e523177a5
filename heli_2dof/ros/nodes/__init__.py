"""Thin rclpy nodes over the numerical core (DESIGN.md sections 4-6).  See docs/nodes.md."""
