"""Recordings and files: text laser logs, bags, map and trajectory files (no rclpy)."""
