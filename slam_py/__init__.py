"""slam_py: 2D LiDAR SLAM in Python, a drop-in replacement for slam_toolbox."""

__version__ = '0.1.0'
