"""The ROS 2 layer: the only part of slam_py that imports rclpy and message types."""
