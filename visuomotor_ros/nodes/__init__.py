"""Thin rclpy nodes: each wraps a core or simulation object (see the README for topics)."""
