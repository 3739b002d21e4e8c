"""
Start localization_slam_toolbox_node as slam_toolbox's localization_launch.py does.

The arguments, the lifecycle node and its events are slam_toolbox's; they are built in
slam_py.ros.launch_description, shared by every launch file of this package.
"""

from slam_py.ros.launch_description import slam_toolbox_launch


def generate_launch_description():
    """Return the node, its arguments and its events (slam_toolbox_launch)."""
    return slam_toolbox_launch('localization_slam_toolbox_node',
                               'mapper_params_localization.yaml')
