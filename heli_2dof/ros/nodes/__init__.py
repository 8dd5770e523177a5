"""Thin rclpy nodes over the numerical core (docs/design.md sections 4-6).  See docs/nodes.md."""
