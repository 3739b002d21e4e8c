"""
The launch description behind launch/*_launch.py, as slam_toolbox's launch files build it.

Same arguments as slam_toolbox's: autostart (default true; ignored when
use_lifecycle_manager is true), use_lifecycle_manager (default false), use_sim_time (default
true) and slam_params_file (default: the launch file's parameter file in this package's
config/). The node is a LifecycleNode named slam_toolbox; with autostart, the launch
configures it when it starts and activates it when it reaches inactive. The node's own
autostart is turned off here, so these events drive it exactly as they drive slam_toolbox.
Imported by the launch files only: it needs the launch and launch_ros packages of a ROS 2
install.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, LogInfo, RegisterEventHandler
from launch.conditions import IfCondition
from launch.events import matches_action
from launch.substitutions import AndSubstitution, LaunchConfiguration, NotSubstitution
from launch_ros.actions import LifecycleNode
from launch_ros.event_handlers import OnStateTransition
from launch_ros.events.lifecycle import ChangeState
from lifecycle_msgs.msg import Transition


def slam_toolbox_launch(executable: str, params_file: str):
    """
    Return the launch description of one slam_py executable, as slam_toolbox's launch files.

    :param executable: the slam_py executable to start (an entry point of setup.py).
    :param params_file: the default slam_params_file, a file in this package's config/.
    """
    autostart = LaunchConfiguration('autostart')
    use_lifecycle_manager = LaunchConfiguration('use_lifecycle_manager')
    use_sim_time = LaunchConfiguration('use_sim_time')
    slam_params_file = LaunchConfiguration('slam_params_file')
    arguments = [
        DeclareLaunchArgument(
            'autostart', default_value='true',
            description='Configure and activate the node when it starts; '
                        'ignored when use_lifecycle_manager is true'),
        DeclareLaunchArgument(
            'use_lifecycle_manager', default_value='false',
            description="Leave the transitions to Nav2's lifecycle manager"),
        DeclareLaunchArgument(
            'use_sim_time', default_value='true', description='Use the /clock time'),
        DeclareLaunchArgument(
            'slam_params_file',
            default_value=os.path.join(get_package_share_directory('slam_py'), 'config',
                                       params_file),
            description='Parameter file of the slam_toolbox node'),
    ]
    node = LifecycleNode(
        package='slam_py',
        executable=executable,
        name='slam_toolbox',
        namespace='',
        output='screen',
        parameters=[slam_params_file, {'use_lifecycle_manager': use_lifecycle_manager,
                                       'use_sim_time': use_sim_time,
                                       'autostart': False}],
    )
    driven = IfCondition(AndSubstitution(autostart, NotSubstitution(use_lifecycle_manager)))
    configure = EmitEvent(
        event=ChangeState(lifecycle_node_matcher=matches_action(node),
                          transition_id=Transition.TRANSITION_CONFIGURE),
        condition=driven)
    activate = RegisterEventHandler(
        OnStateTransition(
            target_lifecycle_node=node, start_state='configuring', goal_state='inactive',
            entities=[
                LogInfo(msg='[LifecycleLaunch] the slam_toolbox node is activating'),
                EmitEvent(event=ChangeState(lifecycle_node_matcher=matches_action(node),
                                            transition_id=Transition.TRANSITION_ACTIVATE)),
            ]),
        condition=driven)
    return LaunchDescription([*arguments, node, configure, activate])
