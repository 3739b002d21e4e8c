"""Synthetic worlds, a lidar, robot paths and odometry with ground truth (numpy only)."""
