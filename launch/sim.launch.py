"""The simulated graph: bridge (pybullet WAM), tracker, learner and servo on simulated time.

Usage: ``ros2 launch visuomotor_ros sim.launch.py [params_file:=...] [use_sim_time:=true]``.

The arguments and nodes are ``visuomotor_ros.launch_params.LAUNCH_FILES['sim.launch.py']``;
every argument reaches its nodes: its value goes in a second parameter file,
after ``params_file``, under each section of it that matches the node (see
``visuomotor_ros.launch_params``).
"""

from visuomotor_ros.launch_params import launch_description


def generate_launch_description():
    return launch_description('sim.launch.py')
