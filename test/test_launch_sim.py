"""launch_testing: ``sim.launch.py`` brings the graph up, it learns, servos and shuts down cleanly.

Written as ROS users write launch tests (``launch_testing``, run by ``colcon
test`` on a ROS 2 Jazzy install through launch_testing's pytest plugin): the
launch file itself starts the four nodes (bridge, tracker, learner, servo);
the active tests check that images, features and the learner's parameters
flow and that the launch arguments reached the nodes, then explore, capture
the goal view (``/servo/capture_goal``), displace the arm, switch to
``mode:=servo`` and wait for ``converged``; the post-shutdown test checks that
every node exited with code 0.

Where ``launch_testing`` is not installed (as in the pip-only venv of
``make test``) the module is skipped with that reason. The same ground is
covered there by process-level tests: ``test_graph.py`` (the four console
scripts as processes: exploration, capture_goal, servoing back, exit codes
0), ``test_launch_params.py`` (what every launch argument gives each node,
with the real rcl/rclpy precedence), ``test_soak.py`` (exit codes after
SIGINT, no ERROR lines) and ``test_environment.py`` (the node processes keep
the discovery variables they were given).
"""

import os
import unittest

import pytest

launch_testing = pytest.importorskip(
    'launch_testing', reason='launch_testing is not installed (it comes with a ROS 2 Jazzy '
    'install; run colcon test there): test_graph.py and test_launch_params.py cover the '
    'same ground here')

from ament_index_python.packages import get_package_share_directory  # noqa: E402
import launch  # noqa: E402
from launch.actions import IncludeLaunchDescription  # noqa: E402
from launch.launch_description_sources import PythonLaunchDescriptionSource  # noqa: E402
import launch_testing.actions  # noqa: E402
import launch_testing.asserts  # noqa: E402
from rcl_interfaces.srv import GetParameters  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from visuomotor_ros.graph_demo import (displaced_pose, explore, Observer,  # noqa: E402
                                       servo_to_goal)

#: Simulated seconds of exploration before the servo test (as test_graph.py).
EXPLORE_SECONDS = 60.0
#: Wall-clock limit of every wait (a slow machine may need long; nothing asserts a duration).
TIMEOUT = 600.0
NODES = ('bridge', 'tracker', 'learner', 'servo')


@pytest.mark.launch_test
def generate_test_description():
    """Include the installed sim.launch.py with its defaults (use_sim_time:=true)."""
    path = os.path.join(get_package_share_directory('visuomotor_ros'), 'launch',
                        'sim.launch.py')
    sim = IncludeLaunchDescription(PythonLaunchDescriptionSource(path),
                                   launch_arguments={'use_sim_time': 'true'}.items())
    return launch.LaunchDescription([sim, launch_testing.actions.ReadyToTest()])


class TestSimGraph(unittest.TestCase):
    """The four nodes launched by sim.launch.py: data flows, the servo converges."""

    @classmethod
    def setUpClass(cls):
        cls.observer = Observer('launch_test_observer')
        cls.parameters = []
        cls.observer.node.create_subscription(PointCloud2, 'visuomotor/parameters',
                                              cls.parameters.append, 10)

    @classmethod
    def tearDownClass(cls):
        cls.observer.close()

    def test_1_images_features_and_parameters_flow(self):
        o = self.observer
        self.assertTrue(o.spin_until(lambda: {'left', 'right'} <= set(o.images)
                                     and o.features is not None and o.ee_pose is not None
                                     and o.learner and o.servo, TIMEOUT), 'no data')
        explore(o, 5.0, TIMEOUT)
        self.assertTrue(o.spin_until(lambda: self.parameters, TIMEOUT), 'no parameters')

    def test_2_launch_arguments_reached_the_nodes(self):
        o = self.observer
        for name in NODES:
            request = GetParameters.Request(names=['use_sim_time'])
            response = o.call(GetParameters, '/%s/get_parameters' % name, request)
            self.assertIsNotNone(response, name)
            self.assertTrue(response.values[0].bool_value, name)

    def test_3_after_exploring_the_servo_converges_to_the_captured_view(self):
        o = self.observer
        home = o.ee_pose[1]
        explore(o, EXPLORE_SECONDS, TIMEOUT)
        self.assertEqual(o.move_arm(home, TIMEOUT), 'reached')
        self.assertTrue(o.wait_sim(0.5, TIMEOUT))
        self.assertTrue(o.capture_goal().success)
        self.assertEqual(o.move_arm(displaced_pose(home, seed=3), TIMEOUT), 'reached')
        self.assertTrue(o.wait_sim(0.5, TIMEOUT))
        record = servo_to_goal(o, 10, TIMEOUT)
        self.assertTrue(record['converged'], record['final'])


@launch_testing.post_shutdown_test()
class TestShutdown(unittest.TestCase):
    """Every node exits 0 after the launch shuts down (SIGINT)."""

    def test_every_node_exits_0(self, proc_info):
        launch_testing.asserts.assertExitCodes(proc_info)
