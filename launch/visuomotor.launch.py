"""The graph for a real robot: tracker, learner and servo (no bridge), topics remappable.

Usage::

    ros2 launch visuomotor_ros visuomotor.launch.py left_image:=/cam/left/image_raw \
        right_image:=/cam/right/image_raw joint_states:=/wam/joint_states \
        goal_pose:=/wam/cartesian_goal motion_status:=/wam/motion_status

The robot driver must execute ``goal_pose`` (PoseStamped of the hand in the
base frame) and report ``motion_status`` as the bridge does (see the README).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

#: Launch argument -> (default topic, the nodes' topic name it remaps).
TOPICS = {
    'left_image': ('stereo/left/image_raw', 'stereo/left/image_raw'),
    'right_image': ('stereo/right/image_raw', 'stereo/right/image_raw'),
    'joint_states': ('joint_states', 'joint_states'),
    'ee_pose': ('ee_pose', 'ee_pose'),
    'goal_pose': ('goal_pose', 'goal_pose'),
    'motion_status': ('motion_status', 'motion_status'),
}


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory('visuomotor_ros'), 'config',
                                  'visuomotor.yaml')
    params_file = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    remappings = [(topic, LaunchConfiguration(name)) for name, (_, topic) in TOPICS.items()]
    arguments = [
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter file of all nodes'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='true when the robot publishes /clock'),
        DeclareLaunchArgument('features_frame', default_value='',
                              description="frame id of the left images (the features' "
                              "frame) the servo accepts; '' accepts any"),
    ] + [DeclareLaunchArgument(name, default_value=default, description='topic of ' + name)
         for name, (default, _) in TOPICS.items()]
    own = {'servo': {'features_frame': LaunchConfiguration('features_frame')}}
    nodes = [
        Node(package='visuomotor_ros', executable=name, name=name, output='screen',
             parameters=[params_file, dict({'use_sim_time': use_sim_time}, **own.get(name, {}))],
             remappings=remappings)
        for name in ('tracker', 'learner', 'servo')
    ]
    return LaunchDescription(arguments + nodes)
