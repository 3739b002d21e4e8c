"""The pure SLAM core: numpy and numba only, no rclpy, no message types."""
