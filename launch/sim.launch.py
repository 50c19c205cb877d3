"""The simulated graph: bridge (pybullet WAM), tracker, learner and servo on simulated time.

Usage: ``ros2 launch visuomotor_ros sim.launch.py [params_file:=...] [use_sim_time:=true]
[visualizer:=false]``. The visualizer (``visuomotor/overlay``, ``visuomotor/markers``, with the
simulation's ground truth) costs nothing while nobody watches; ``visualizer:=false`` leaves it out.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory('visuomotor_ros'), 'config',
                                  'visuomotor.yaml')
    params_file = LaunchConfiguration('params_file')
    use_sim_time = LaunchConfiguration('use_sim_time')
    nodes = [
        Node(package='visuomotor_ros', executable=name, name=name, output='screen',
             parameters=[params_file, {'use_sim_time': use_sim_time}])
        for name in ('bridge', 'tracker', 'learner', 'servo')
    ]
    visualizer = Node(package='visuomotor_ros', executable='visualizer', name='visualizer',
                      output='screen', condition=IfCondition(LaunchConfiguration('visualizer')),
                      parameters=[params_file, {'use_sim_time': use_sim_time,
                                                'ground_truth': True}])
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter file of all nodes'),
        DeclareLaunchArgument('use_sim_time', default_value='true',
                              description='run on the bridge clock (/clock)'),
        DeclareLaunchArgument('visualizer', default_value='true',
                              description='start the visualizer (overlay and markers)'),
    ] + nodes + [visualizer])
