"""The graph for a real robot: tracker, learner and servo (no bridge), topics remappable.

Usage::

    ros2 launch visuomotor_ros visuomotor.launch.py left_image:=/cam/left/image_raw \
        right_image:=/cam/right/image_raw joint_states:=/wam/joint_states \
        goal_pose:=/wam/cartesian_goal motion_status:=/wam/motion_status \
        features_frame:=cam_left_optical

The robot driver must execute ``goal_pose`` (PoseStamped of the hand in the
base frame) and report ``motion_status`` as the bridge does (see the README).

The arguments and nodes are
``visuomotor_ros.launch_params.LAUNCH_FILES['visuomotor.launch.py']``; every
argument reaches its nodes: a parameter's value goes in a second parameter
file, after ``params_file``, under each section of it that matches the node
(see ``visuomotor_ros.launch_params``), a topic's as a remapping.
"""

from visuomotor_ros.launch_params import launch_description


def generate_launch_description():
    return launch_description('visuomotor.launch.py')
