"""Graph tests: the bridge runs as a real process (the console script ``ros2 run`` starts).

DDS stays on loopback in a test domain (conftest). Every run uses a start
configuration and goal stamps derived from the test's process id, so messages
from another run cannot pass. Waits have timeouts; nothing asserts wall-clock time.
"""

from dataclasses import fields, replace
import os
import subprocess
import time

from conftest import node_executable, running_node
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState

from visuomotor_ros.conversions import (array_from_image, distortion_from_camera_info,
                                        intrinsics_from_camera_info,
                                        nanoseconds_from_stamp, pose_stamped_from_transform,
                                        positions_from_joint_state, stamp_from_nanoseconds,
                                        transform_from_pose_stamped)
from visuomotor_ros.core.geometry import invert_transform, random_transform, rotation_angle
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.interfaces import format_stamp, status_message
from visuomotor_ros.launch_params import (launched_environment, node_environment,
                                          PROFILE_VARIABLES, transport_environment)
from visuomotor_ros.nodes.bridge import BridgeNode, BridgeParams, frames_due, world_from_params
from visuomotor_ros.nodes.common import descriptor, param_spec
from visuomotor_ros.paths import share_file
from visuomotor_ros.simulation import SIDES
from visuomotor_ros.tracking import ColourDetector

#: A per-run offset of J1 (rad): the run's unique payload, small enough to keep targets in view.
UNIQUE_J1 = 0.0002 * (1 + os.getpid() % 240)
START = (UNIQUE_J1,) + tuple(WAM_READY[1:])
GOAL_SECONDS = 1000 + 10 * (os.getpid() % 10000)
TIMEOUT = 60.0


def ros_arguments(params):
    """Return ``--ros-args -p name:=value`` for a dict of parameters."""
    args = ['--ros-args']
    for name, value in params.items():
        if isinstance(value, (tuple, list)):
            value = '[' + ','.join(repr(float(v)) for v in value) + ']'
        args += ['-p', '%s:=%s' % (name, value)]
    return args


def running_bridge(env, tmp_path, **params):
    """Start the bridge process; on exit, SIGINT it and check it exits cleanly."""
    return running_node('bridge', ros_arguments(params), env, tmp_path / 'bridge.log')


class Graph:
    """A test node recording everything the bridge publishes."""

    def __init__(self, topics=('left', 'right')):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('bridge_test', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.images = {side: {} for side in SIDES}
        self.infos = {side: {} for side in SIDES}
        self.joints, self.poses, self.clock, self.statuses = {}, {}, [], []
        reliable = QoSProfile(depth=20)
        for side in topics:
            self.node.create_subscription(Image, 'stereo/%s/image_raw' % side,
                                          self._keep(self.images[side], 60), reliable)
            self.node.create_subscription(CameraInfo, 'stereo/%s/camera_info' % side,
                                          self._keep(self.infos[side]), reliable)
        self.node.create_subscription(JointState, 'joint_states', self._keep(self.joints),
                                      reliable)
        self.node.create_subscription(PoseStamped, 'ee_pose', self._keep(self.poses), reliable)
        self.node.create_subscription(Clock, '/clock', lambda m: self.clock.append(
            nanoseconds_from_stamp(m.clock)), reliable)
        self.node.create_subscription(
            DiagnosticStatus, 'motion_status', self.statuses.append,
            QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.goal_pub = self.node.create_publisher(PoseStamped, 'goal_pose', 10)

    @staticmethod
    def _keep(store, limit=400):
        def callback(message):
            store[nanoseconds_from_stamp(message.header.stamp)] = message
            if len(store) > limit:
                del store[min(store)]
        return callback

    def spin_until(self, predicate, timeout=TIMEOUT):
        """Spin until ``predicate()`` holds; return whether it did."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def now(self):
        """Return the latest simulated time received on /clock (ns), 0 before any."""
        return max(self.clock, default=0)

    def wait_sim_time(self, seconds):
        """Spin until /clock advanced by ``seconds`` of simulated time."""
        target = self.now() + int(seconds * 1e9)
        assert self.spin_until(lambda: self.now() >= target), 'simulated time stalled'

    def stereo_stamps(self, after=-1):
        """Return sorted stamps after ``after`` with images, infos, joint states and ee_pose."""
        stamps = set(self.joints) & set(self.poses)
        for store in list(self.images.values()) + list(self.infos.values()):
            stamps &= set(store)
        return sorted(s for s in stamps if s > after)

    def status_of(self, goal_stamp, states):
        """Return the latest status for ``goal_stamp`` whose state is in ``states``, or None."""
        for status in reversed(self.statuses):
            values = {kv.key: kv.value for kv in status.values}
            if values.get('goal_stamp') == goal_stamp and status.message in states:
                return status, values
        return None

    def set_parameters(self, **params):
        """Set bridge parameters through its service; return the results."""
        client = self.node.create_client(SetParameters, '/bridge/set_parameters')
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        request = SetParameters.Request()
        for name, value in params.items():
            kind = Parameter.Type.DOUBLE_ARRAY if isinstance(value, list) else (
                Parameter.Type.DOUBLE)
            request.parameters.append(Parameter(name, kind, value).to_parameter_msg())
        future = client.call_async(request)
        assert self.spin_until(future.done)
        self.node.destroy_client(client)
        return future.result().results

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def graph():
    g = Graph()
    yield g
    g.close()


def params_of(**overrides):
    """Return the BridgeParams the bridge ends up with for these overrides."""
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return replace(BridgeParams(), **values)


def centroid_errors(image, world, q, side):
    """Return tracked centroids minus the ground truth through ``world``'s lens at ``q``."""
    E = invert_transform(forward_kinematics(q))
    truth = world.pixels_from_hand_points(side, world.target_positions() @ E[:3, :3].T
                                          + E[:3, 3])
    points = ColourDetector().points(image)
    assert sorted(points) == list(range(len(truth))), sorted(points)
    return np.array([points[i] for i in range(len(truth))]) - truth, truth


def test_streams_stereo_images_on_sim_time_with_true_centroids(ros_env, tmp_path, graph):
    # Paced at half real time: light enough that the test keeps up with every message.
    overrides = dict(camera_rate=20.0, real_time_factor=0.5, seed=3, start_configuration=START)
    period = 50_000_000
    with running_bridge(ros_env, tmp_path, **overrides):
        assert graph.spin_until(lambda: len(graph.stereo_stamps()) >= 12)
        stamps = graph.stereo_stamps()
        joint_stamps = sorted(graph.joints)
        # Simulated time advances by exactly one camera period per frame (a loaded
        # host may make the test lose a message, never the bridge skip a frame).
        assert all(s % period == 0 for s in stamps + joint_stamps + graph.clock)
        # Images (large, publisher depth 2) are what a starved test loses first: for
        # them only the grid and matching stamps are asserted.
        assert np.mean(np.diff(joint_stamps) == period) > 0.9
        assert np.mean(np.diff(sorted(set(graph.clock))) == period) > 0.9
        world = world_from_params(params_of(**overrides))
        checked = 0
        for stamp in stamps[-3:]:
            q = positions_from_joint_state(graph.joints[stamp], WAM_DH.names)
            np.testing.assert_allclose(q, START, atol=1e-12)  # this run's unique start
            np.testing.assert_allclose(
                transform_from_pose_stamped(graph.poses[stamp], 'base_link'),
                forward_kinematics(START), atol=1e-9)
            for side in SIDES:
                image, info = graph.images[side][stamp], graph.infos[side][stamp]
                assert image.encoding == 'rgb8' and (image.width, image.height) == (640, 480)
                assert image.header.frame_id == info.header.frame_id == (
                    '%s_camera_optical' % side)
                np.testing.assert_allclose(intrinsics_from_camera_info(info),
                                           world.intrinsics(side))
                errors, _ = centroid_errors(array_from_image(image), world, q, side)
                print('%s centroid errors (px): max %.3f' % (side, np.abs(errors).max()))
                assert np.abs(errors).max() < 0.5
                checked += 1
        assert checked == 6
        world.close()


MS = 1_000_000
PERIOD = 33 * MS


@pytest.mark.parametrize('next_call, schedule, limit, expected', [
    (PERIOD, None, 2, (1, (PERIOD, 1), 0)),                  # the first tick anchors
    (2 * PERIOD, (PERIOD, 1), 2, (1, (PERIOD, 2), 0)),       # on time (jitter below a period)
    (3 * PERIOD, (PERIOD, 1), 2, (2, (PERIOD, 3), 0)),       # one grid point skipped: 2 frames
    (4 * PERIOD, (PERIOD, 1), 2, (3, (PERIOD, 4), 0)),       # two skipped: the most caught up
    (5 * PERIOD, (PERIOD, 1), 2, (3, (PERIOD, 5), 1)),       # more: the most, one frame lost
    (9 * PERIOD, (PERIOD, 4), 2, (3, (PERIOD, 9), 2)),       # the grid stays after a loss
    (3 * PERIOD, (PERIOD, 1), 0, (1, (PERIOD, 3), 1)),       # never catching up: lost
    (3 * PERIOD + 3000, (PERIOD - 2000, 1), 2, (2, (PERIOD - 2000, 3), 0)),  # read a little off
])
def test_frames_due(next_call, schedule, limit, expected):
    assert frames_due(next_call, PERIOD, schedule, limit) == expected
    assert frames_due(next_call, 0, schedule, limit) == (1, (next_call, 1), 0), 'no pacing'


def rcl_ticks(delays, period):
    """Return (wall time, next call) of a steady rcl timer's calls delayed by ``delays`` (ns).

    rcl schedules the next call a period after the last scheduled one, skipping
    the periods a late call missed.
    """
    ticks, scheduled = [], period
    for delay in delays:
        now = scheduled + delay
        scheduled += period * (1 + max(0, (now - scheduled) // period))
        ticks.append((now, scheduled))
    return ticks


@pytest.mark.parametrize('limit, worst', [(0, 1.9), (1, 1.9), (2, 2.9), (2, 5.9)])
def test_late_ticks_within_the_catch_up_keep_simulated_time_on_the_wall_clock(limit, worst):
    rng = np.random.default_rng(5)
    # Most ticks a little late, one in ten by up to ``worst`` periods (a busy host).
    scale = np.where(rng.uniform(size=3000) < 0.1, worst, 0.6)
    delays = (rng.uniform(0.0, 1.0, 3000) * scale * PERIOD).astype(np.int64)
    published, lost, schedule, owed = 0, 0, None, []
    for now, next_call in rcl_ticks(delays, PERIOD):
        count, schedule, behind = frames_due(next_call, PERIOD, schedule, limit)
        assert 1 <= count <= 1 + limit
        published += count
        lost += behind
        owed.append((now - PERIOD) // PERIOD + 1 - published)  # due by now, not published
    late = np.mean(delays > PERIOD)
    beyond = np.mean(delays > (1 + limit) * PERIOD)
    print('limit %d, worst %.1f: %.1f %% of the ticks more than a period late, %.1f %% beyond '
          'the catch-up; frames owed at the end %d, at most %d, counted lost %d'
          % (limit, worst, 100 * late, 100 * beyond, owed[-1], max(owed), lost))
    assert late > 0.02
    assert owed[-1] == lost, 'every frame not published is counted as lost, no other'
    if worst < 1 + limit:
        assert max(owed) == 0, 'every frame owed was published at the late tick'
    else:
        assert beyond > 0.01 and 0 < lost <= sum(
            max(0, int(d // PERIOD) - limit) for d in delays), 'only frames beyond the catch-up'


def test_a_stalled_host_loses_frames_counts_them_and_says_so_in_one_line():
    # The real timer at 30 Hz; the executor is then held for `stall` s, as a busy host would.
    context = rclpy.Context()
    rclpy.init(context=context)
    node = BridgeNode(context=context, parameter_overrides=[
        Parameter('width', value=64), Parameter('height', value=48),
        Parameter('left_focal_length', value=50.0), Parameter('right_focal_length', value=50.0)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stall, period = 0.5, node.timer.timer_period_ns / 1e9

    def spin_for(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    try:
        spin_for(0.3)
        before, ticks = node.counters()['frames_behind'], node._ticks
        assert ticks >= 3 and not node.log.logged.get('late_ticks'), node.log.lines
        time.sleep(stall)
        spin_for(0.2)
        lost = node.counters()['frames_behind'] - before
        owed = int(stall / period) - node.params.max_catch_up_frames
        print('stalled %.1f s: %d frames lost (%d owed beyond the catch-up), line: %s'
              % (stall, lost, owed, node.log.lines.get('late_ticks')))
        assert owed - 2 <= lost <= owed + 1, 'the frames beyond the catch-up, within a period'
        assert node.log.logged['late_ticks'] == 1, 'one tick lost them: one line'
        line = node.log.lines['late_ticks']
        assert 'late: 3 frames published at once (max_catch_up_frames 2), %d lost' % lost in line
        assert line.endswith('now %d frames behind the wall clock'
                             % node.counters()['frames_behind'])
        assert node.world.time_ns == pytest.approx(node._ticks * period * 1e9, abs=1e3)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_transport_environment_names_the_profile_unless_the_deployment_did():
    names = {name: '/share/config/fastdds.xml' for name in PROFILE_VARIABLES}
    assert transport_environment({}, '/share/config/fastdds.xml') == names
    assert transport_environment({'FASTRTPS_DEFAULT_PROFILES_FILE': ''}, '/p.xml') == {
        name: '/p.xml' for name in PROFILE_VARIABLES}, 'an empty variable names no profile'
    for name in PROFILE_VARIABLES:
        assert transport_environment({name: '/own.xml'}, '/p.xml') == {}
    assert transport_environment({}, None) == {}
    share = os.path.dirname(os.path.dirname(share_file('config', 'fastdds.xml')))
    blas = {'OPENBLAS_NUM_THREADS': '1', 'OPENCV_FOR_THREADS_NUM': '1'}   # test_environment.py
    assert node_environment('bridge', {}, share) == dict(blas, **{
        name: os.path.join(share, 'config', 'fastdds.xml') for name in PROFILE_VARIABLES})
    assert node_environment('tracker', {}, share) == blas, 'only the bridge sends images'
    assert node_environment('bridge', {}, '/nowhere') == blas, 'no profile installed: none'


FASTDDS = 'rmw_fastrtps_cpp'


def shared_memory_segments(pid):
    """Return the sizes (bytes) of the Fast DDS shared-memory files process ``pid`` maps."""
    sizes = set()
    with open('/proc/%d/maps' % pid) as stream:
        for line in stream:
            path = line.split()[-1]
            if path.startswith('/dev/shm/fastrtps_') and os.path.exists(path):
                sizes.add(os.path.getsize(path))
    return sizes


@pytest.mark.skipif(os.environ.get('RMW_IMPLEMENTATION', FASTDDS) != FASTDDS,
                    reason='the profile is one of Fast DDS')
def test_the_bridge_process_sends_through_the_segment_of_its_profile(ros_env, tmp_path, graph):
    """A stereo frame (1.8 MB at 640x480) fits the bridge's segment, not Fast DDS's default."""
    env = launched_environment('bridge', {k: v for k, v in ros_env.items()
                                          if k not in PROFILE_VARIABLES})  # as launched
    text = open(share_file('config', 'fastdds.xml')).read()
    segment = int(text.split('<segment_size>')[1].split('<')[0])
    assert segment >= 4 * 2 * 640 * 480 * 3, 'several stereo frames in flight'
    with running_bridge(env, tmp_path, camera_rate=10.0, real_time_factor=0.5) as process:
        assert graph.spin_until(lambda: len(graph.stereo_stamps()) >= 2)
        sizes = shared_memory_segments(process.pid)
        print('shared-memory files the bridge maps (bytes): %s' % sorted(sizes))
        assert max(sizes) >= segment


def test_executes_goals_and_refuses_bad_ones(ros_env, tmp_path):
    graph = Graph(topics=())
    # Goal stamps are this run's (GOAL_SECONDS), not the bridge's clock: no age check here
    # (test_bad_input_servo_bridge checks it on a bridge in-process).
    overrides = dict(real_time_factor=0.0, width=160, height=120, left_focal_length=125.0,
                     right_focal_length=125.0, start_configuration=START, max_goal_age=0.0)
    try:
        with running_bridge(ros_env, tmp_path, **overrides):
            assert graph.spin_until(lambda: graph.joints and graph.poses
                                    and graph.goal_pub.get_subscription_count() > 0)
            start = forward_kinematics(START)
            counter = iter(range(100))

            def send(E=None, frame='base_link', edit=None):
                stamp = stamp_from_nanoseconds(
                    (GOAL_SECONDS + next(counter)) * 1_000_000_000 + 123)
                message = pose_stamped_from_transform(start if E is None else E, stamp, frame)
                if edit:
                    edit(message.pose)
                graph.goal_pub.publish(message)
                return '%d.%09d' % (stamp.sec, stamp.nanosec)

            def expect(goal_stamp, states):
                assert graph.spin_until(lambda: graph.status_of(goal_stamp, states)), (
                    [(s.message, [(v.key, v.value) for v in s.values])
                     for s in graph.statuses])
                return graph.status_of(goal_stamp, states)

            def latest_q():
                return positions_from_joint_state(graph.joints[max(graph.joints)],
                                                  WAM_DH.names)

            bad = {'NaN': lambda p: setattr(p.position, 'x', float('nan')),
                   'not unit': lambda p: setattr(p.orientation, 'w', 3.0)}
            for reason, edit in bad.items():
                status, values = expect(send(edit=edit), {'rejected'})
                assert reason in values['reason'] and status.level == DiagnosticStatus.ERROR
            _, values = expect(send(frame='world'), {'rejected'})
            assert "'world'" in values['reason']
            outside = start.copy()
            outside[0, 3] += 1.5
            _, values = expect(send(outside), {'rejected'})
            assert 'outside the workspace box' in values['reason']
            far = start.copy()
            far[:3, 3] = (0.95, 0.0, 0.95)  # in the workspace box, not in the arm's reach
            _, values = expect(send(far), {'unreachable'})
            assert 'out of reach' in values['reason']
            graph.wait_sim_time(0.5)
            np.testing.assert_array_equal(latest_q(), START)  # the arm held still

            goal = start @ random_transform(np.random.default_rng(8), 0.2, 0.05)
            moving_since = graph.now()
            goal_stamp = send(goal)
            _, values = expect(goal_stamp, {'reached'})
            assert float(values['duration']) > 0.0
            graph.wait_sim_time(0.1)
            reached = transform_from_pose_stamped(graph.poses[max(graph.poses)], 'base_link')
            position_error = np.linalg.norm(reached[:3, 3] - goal[:3, 3])
            angle_error = np.degrees(rotation_angle(reached[:3, :3].T @ goal[:3, :3]))
            print('goal error: %.2e m, %.2e deg' % (position_error, angle_error))
            assert position_error < 1e-3 and angle_error < 0.1
            np.testing.assert_allclose(forward_kinematics(latest_q()), reached, atol=1e-9)
            # The motion was continuous over simulated time: no jump between frames.
            # (Per simulated second: the test may miss a message, the bridge skips none.)
            stamps = np.array([s for s in sorted(graph.joints) if s >= moving_since])
            path = np.array([positions_from_joint_state(graph.joints[s], WAM_DH.names)
                             for s in stamps])
            assert len(path) > 5
            speeds = np.abs(np.diff(path, axis=0)) / (np.diff(stamps)[:, None] * 1e-9)
            assert speeds.max() <= 1.0 + 1e-6  # velocity_limit
    finally:
        graph.close()


def test_grasp_change_moves_targets_as_predicted(ros_env, tmp_path, graph):
    # Under lens distortion given on the command line (the graph's way to set one).
    overrides = dict(real_time_factor=0.0, start_configuration=START, noise_std=0.0,
                     left_distortion=(-0.25, 0.05, 0.001, 0.001, 0.0),
                     right_distortion=(-0.2, 0.04, 0.0, 0.001, 0.0))
    grasp = dict(grasp_pan=0.05, grasp_tilt=-0.04, grasp_offset=[0.01, 0.0, 0.005])
    with running_bridge(ros_env, tmp_path, **overrides):
        assert graph.spin_until(lambda: len(graph.stereo_stamps()) >= 1)
        before = graph.stereo_stamps()[-1]
        old_images = {side: array_from_image(graph.images[side][before]) for side in SIDES}
        refused = graph.set_parameters(grasp_pan=1.0)
        assert not refused[0].successful
        refused = graph.set_parameters(grasp_offset=[0.2, 0.0, 0.0])
        assert not refused[0].successful and '0.1 m' in refused[0].reason
        refused = graph.set_parameters(camera_rate=10.0)
        assert not refused[0].successful and 'read-only' in refused[0].reason
        results = graph.set_parameters(right_focal_length=540.0, **grasp)
        assert all(r.successful for r in results), [r.reason for r in results]
        # Messages in flight predate the change: the first frame with the new focal
        # length is the first with the new grasp (both applied in one callback).

        def changed_stamps():
            return [s for s in graph.stereo_stamps(before)
                    if graph.infos['right'][s].k[0] == 540.0]
        assert graph.spin_until(lambda: len(changed_stamps()) >= 1)
        stamp = changed_stamps()[0]
        world = world_from_params(params_of(right_focal_length=540.0, **overrides, **grasp))
        q = positions_from_joint_state(graph.joints[stamp], WAM_DH.names)
        np.testing.assert_allclose(q, START, atol=1e-12)
        assert intrinsics_from_camera_info(graph.infos['right'][stamp])[0, 0] == 540.0
        for side in SIDES:
            np.testing.assert_array_equal(distortion_from_camera_info(graph.infos[side][stamp]),
                                          overrides[side + '_distortion'])
        for side in SIDES:
            errors, truth = centroid_errors(array_from_image(graph.images[side][stamp]),
                                            world, q, side)
            old = np.array([centroid for _, centroid in sorted(
                ColourDetector().points(old_images[side]).items())])
            print('%s after the grasp change: moved %.1f px, error %.3f px'
                  % (side, np.linalg.norm(truth - old, axis=1).min(), np.abs(errors).max()))
            assert np.linalg.norm(truth - old, axis=1).min() > 5.0
            assert np.abs(errors).max() < 0.5
        world.close()


@pytest.mark.parametrize('params, message', [
    (dict(start_configuration=(3.0,) + tuple(WAM_READY[1:])), 'joint limits'),
    (dict(camera_rate=500.0), 'camera_rate'),
])
def test_refuses_to_start_with_bad_parameters(ros_env, tmp_path, params, message):
    result = subprocess.run([node_executable('bridge')] + ros_arguments(params), env=ros_env,
                            capture_output=True, text=True, timeout=TIMEOUT)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr


# -- in-process unit tests of the node's helpers -----------------------------------------------

def test_status_message_layout():
    status = status_message('unreachable', '12.000000034', 'out of reach', duration=0.5)
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == DiagnosticStatus.ERROR and status.message == 'unreachable'
    assert status.name == 'wam_sim/motion' and status.hardware_id == 'wam_sim'
    assert values == {'state': 'unreachable', 'goal_stamp': '12.000000034',
                      'reason': 'out of reach', 'position_error': 'nan',
                      'angle_error': 'nan', 'duration': '0.500000'}
    assert status_message('reached', '1.000000000', position_error=1e-9).level == (
        DiagnosticStatus.OK)
    assert format_stamp(stamp_from_nanoseconds(12_000_000_034)) == '12.000000034'


def test_every_parameter_has_a_descriptor_with_its_range():
    for item in fields(BridgeParams):
        d, spec = descriptor(item), param_spec(item)
        assert d.description and d.read_only == spec.read_only
        low = spec.low
        if isinstance(item.default, float) and low is not None:
            assert d.floating_point_range[0].from_value <= item.default <= (
                d.floating_point_range[0].to_value)
        elif isinstance(item.default, int) and low is not None:
            assert d.integer_range[0].from_value <= item.default <= d.integer_range[0].to_value
    world = world_from_params(BridgeParams())
    np.testing.assert_array_equal(world.joint_positions, WAM_READY)
    world.close()


def test_node_in_process_ticks_validates_goals_and_parameters():
    context = rclpy.Context()
    rclpy.init(context=context)
    overrides = [Parameter('width', value=64), Parameter('height', value=48),
                 Parameter('left_focal_length', value=50.0),
                 Parameter('right_focal_length', value=50.0)]
    node = BridgeNode(context=context, parameter_overrides=overrides)
    listener = rclpy.create_node('listener', context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        node.timer.cancel()  # ticks are driven by hand below
        statuses = []
        listener.create_subscription(
            DiagnosticStatus, 'motion_status', statuses.append,
            QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        executor.add_node(node)
        executor.add_node(listener)
        for _ in range(3):
            node._on_tick()
        assert node.world.time_ns == 3 * 33_333_333
        message = pose_stamped_from_transform(node.world.hand_pose(),
                                              stamp_from_nanoseconds(7), 'base_link')
        message.pose.orientation.w = float('nan')
        node._on_goal(message)
        deadline = time.monotonic() + TIMEOUT
        while not any(s.message == 'rejected' for s in statuses) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        rejected = [s for s in statuses if s.message == 'rejected'][0]
        assert {kv.key: kv.value for kv in rejected.values}['goal_stamp'] == '0.000000007'
        node._on_tick()
        np.testing.assert_array_equal(node.world.joint_positions, WAM_READY)
        # A goal replaced while the arm moves towards it is reported as preempted.
        for nanoseconds, dz in ((11, 0.05), (13, 0.03)):
            goal = node.world.hand_pose()
            goal[2, 3] += dz
            node._on_goal(pose_stamped_from_transform(goal, stamp_from_nanoseconds(nanoseconds),
                                                      'base_link'))
        deadline = time.monotonic() + TIMEOUT
        while not any(s.message == 'preempted' for s in statuses) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        preempted = [s for s in statuses if s.message == 'preempted'][0]
        values = {kv.key: kv.value for kv in preempted.values}
        assert values['goal_stamp'] == '0.000000011' and '0.000000013' in values['reason']
        node.world.stop()
        refused = node.set_parameters([Parameter('grasp_offset', value=[0.3, 0.0, 0.0]),
                                       Parameter('camera_rate', value=10.0),
                                       Parameter('noise_std', value=-1.0)])
        assert not any(r.successful for r in refused)
        accepted = node.set_parameters([Parameter('grasp_pan', value=0.05),
                                        Parameter('real_time_factor', value=2.0)])
        assert all(r.successful for r in accepted)
        assert node.world.grasp.pan == 0.05 and node.params.grasp_pan == 0.05
        assert node.timer.timer_period_ns == pytest.approx(1e9 / 60.0, abs=1)
    finally:
        executor.shutdown()
        listener.destroy_node()
        node.destroy_node()
        rclpy.shutdown(context=context)


class InProcessBridge:
    """A :class:`BridgeNode` driven by hand, and a listener keeping what it publishes."""

    def __init__(self, **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        parameters = [Parameter(name, value=list(value) if isinstance(value, tuple) else value)
                      for name, value in overrides.items()]
        self.node = BridgeNode(context=self.context, parameter_overrides=parameters)
        self.node.timer.cancel()  # ticks are driven by hand
        self.listener = rclpy.create_node('listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.listener)
        self.images = {side: {} for side in SIDES}
        self.infos = {side: {} for side in SIDES}
        for side in SIDES:
            self.listener.create_subscription(Image, 'stereo/%s/image_raw' % side,
                                              Graph._keep(self.images[side], 10), 10)
            self.listener.create_subscription(CameraInfo, 'stereo/%s/camera_info' % side,
                                              Graph._keep(self.infos[side], 10), 10)

    def tick(self):
        """Advance one frame; return its stamp (ns) once both images and infos arrived."""
        self.node._on_tick()
        stamp = self.node.world.time_ns
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline and not all(
                stamp in store for store in list(self.images.values()) + list(
                    self.infos.values())):
            self.executor.spin_once(timeout_sec=0.05)
        assert all(stamp in store for store in self.images.values()), 'no images'
        return stamp

    def set(self, **params):
        """Set parameters on the node (as the parameter service does); return the results."""
        kinds = {list: Parameter.Type.DOUBLE_ARRAY, float: Parameter.Type.DOUBLE}
        return self.node.set_parameters([Parameter(name, kinds[type(value)], value)
                                         for name, value in params.items()])

    def close(self):
        self.executor.shutdown()
        self.listener.destroy_node()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


MODEL_FAMILY = [-0.25, 0.05, 0.001, 0.001, 0.0]


def test_lens_parameters_change_live_and_bad_ones_are_refused_and_counted():
    bridge = InProcessBridge(width=160, height=120, left_focal_length=125.0,
                             right_focal_length=125.0)
    try:
        node = bridge.node
        stamp = bridge.tick()
        for side in SIDES:  # the defaults: pinhole cameras, D = 0
            assert list(bridge.infos[side][stamp].d) == [0.0] * 5
            assert bridge.infos[side][stamp].distortion_model == 'plumb_bob'
        bad = {'wrong length': [0.1, 0.0, 0.0, 0.0],
               'NaN': [float('nan'), 0.0, 0.0, 0.0, 0.0],
               'k too large': [2.0, 0.0, 0.0, 0.0, 0.0],
               'p too large': [0.0, 0.0, 0.5, 0.0, 0.0],
               'folding lens': [-0.6, 0.0, 0.0, 0.0, 0.0]}
        reasons = {}
        for label, value in bad.items():
            result = bridge.set(left_distortion=value)[0]
            assert not result.successful, label
            reasons[label] = result.reason
        print('refusals: %s' % reasons)
        assert 'shape' in reasons['wrong length'] and 'NaN' in reasons['NaN']
        assert 'k1 = 2 is beyond' in reasons['k too large']
        assert 'p1 = 0.5 is beyond' in reasons['p too large']
        assert 'not invertible' in reasons['folding lens']
        assert not bridge.set(warp_px=6.0)[0].successful  # rclpy's range
        # A focal length that is fine alone but not with the lens proposed with it.
        assert not node.set_parameters_atomically([
            Parameter('right_distortion', value=[-0.23, 0.0, 0.0, 0.0, 0.0]),
            Parameter('right_focal_length', value=100.0)]).successful
        assert node.counters()['parameters_refused'] == len(bad) + 2
        assert node.params.left_distortion == (0.0,) * 5 and not any(node.world.distortion('left'))

        assert all(r.successful for r in bridge.set(left_distortion=MODEL_FAMILY,
                                                    right_distortion=[0.1, 0.0, 0.0, 0.0, 0.02],
                                                    warp_px=1.0, right_focal_length=130.0))
        assert node.params.left_distortion == tuple(MODEL_FAMILY)
        np.testing.assert_array_equal(node.world.distortion('left'), MODEL_FAMILY)
        assert node.world.lens('right').warp_px == 1.0 and node.world.warp_px == 1.0
        stamp = bridge.tick()
        assert list(bridge.infos['left'][stamp].d) == MODEL_FAMILY
        assert list(bridge.infos['right'][stamp].d) == [0.1, 0.0, 0.0, 0.0, 0.02]
        assert bridge.infos['right'][stamp].k[0] == 130.0
        assert node.counters()['parameters_refused'] == len(bad) + 2
        # Back to the defaults: the pinhole images again.
        pinhole = world_from_params(BridgeParams(width=160, height=120, left_focal_length=125.0,
                                                 right_focal_length=125.0))
        assert all(r.successful for r in bridge.set(left_distortion=[0.0] * 5,
                                                    right_distortion=[0.0] * 5, warp_px=0.0,
                                                    right_focal_length=125.0))
        stamp = bridge.tick()
        for side in SIDES:
            np.testing.assert_array_equal(array_from_image(bridge.images[side][stamp]),
                                          pinhole.render(side))
        pinhole.close()
    finally:
        bridge.close()


def test_a_live_grasp_change_during_a_motion_moves_the_distorted_features_as_predicted():
    # The demo's change (3 deg pan, 3 deg tilt, 1 cm) while the arm moves, under distortion.
    lens = dict(left_distortion=tuple(MODEL_FAMILY), right_distortion=tuple(MODEL_FAMILY))
    bridge = InProcessBridge(**lens)
    detector = ColourDetector()
    try:
        node = bridge.node
        goal = node.world.hand_pose() @ random_transform(np.random.default_rng(9), 0.1, 0.03)
        node._on_goal(pose_stamped_from_transform(goal, stamp_from_nanoseconds(1), 'base_link'))
        assert node.world.moving
        stamp = bridge.tick()
        before = detector.track(*(array_from_image(bridge.images[side][stamp])
                                  for side in SIDES))
        grasp = dict(grasp_pan=float(np.radians(3.0)), grasp_tilt=float(np.radians(3.0)),
                     grasp_offset=[0.01, 0.0, 0.0])
        assert all(r.successful for r in bridge.set(**grasp))
        stamp = bridge.tick()
        assert node.world.moving  # the change came during the motion
        q = node.world.joint_positions
        after = detector.track(*(array_from_image(bridge.images[side][stamp]) for side in SIDES))
        truth_world = world_from_params(params_of(**lens, **grasp))
        P_S = truth_world.target_positions() @ invert_transform(forward_kinematics(q))[:3, :3].T
        P_S += invert_transform(forward_kinematics(q))[:3, 3]
        truth = np.hstack([truth_world.pixels_from_hand_points(side, P_S) for side in SIDES])
        truth_world.close()
        errors = np.array([after[i] - truth[i] for i in after])
        moved = np.array([np.abs(after[i] - before[i]).max() for i in after if i in before])
        print('live grasp change while moving: features moved %.1f-%.1f px, tracked vs true '
              'max %.3f px' % (moved.min(), moved.max(), np.abs(errors).max()))
        assert len(after) == 6 and moved.min() > 10.0
        assert np.abs(errors).max() < 0.4  # measured 0.2 px
        np.testing.assert_allclose(node.world.hand_from_rig(), truth_world.hand_from_rig())
    finally:
        bridge.close()


def test_lens_parameter_changes_are_applied_or_refused_and_counted_over_random_values():
    bridge = InProcessBridge(width=48, height=32, left_focal_length=40.0,
                             right_focal_length=40.0)
    rng = np.random.default_rng(31)
    node = bridge.node
    outcomes = {'applied': 0, 'refused': 0}
    try:
        for k in range(120):
            name = ('left_distortion', 'right_distortion', 'warp_px')[k % 3]
            kind = rng.integers(5)
            if name == 'warp_px':
                value = Parameter(name, value=float(rng.uniform(-1.0, 7.0)))
            elif kind == 0:  # a wrong length
                value = Parameter(name, value=list(rng.uniform(-0.1, 0.1, rng.choice(
                    [0, 1, 3, 4, 6, 8]))))
            elif kind == 1:  # NaN or Inf somewhere
                coefficients = list(rng.uniform(-0.1, 0.1, 5))
                coefficients[rng.integers(5)] = float(rng.choice([np.nan, np.inf, -np.inf]))
                value = Parameter(name, value=coefficients)
            elif kind == 2:  # integers: the wrong type
                value = Parameter(name, value=[int(v) for v in rng.integers(-1, 2, 5)])
            else:  # anything from harmless to folding or beyond the limits
                value = Parameter(name, value=list(rng.uniform(-1.0, 1.0, 5) * (
                    0.8, 0.5, 0.03, 0.03, 0.5) * rng.choice([0.3, 1.0, 2.5])))
            before, old = node.counters()['parameters_refused'], node.params
            result = node.set_parameters([value])[0]
            assert node.counters()['parameters_refused'] - before == (not result.successful)
            if result.successful:
                outcomes['applied'] += 1
                expected = tuple(value.value) if name != 'warp_px' else value.value
                assert getattr(node.params, name) == expected
                side = name.split('_')[0]
                if name == 'warp_px':
                    assert node.world.warp_px == value.value
                else:
                    np.testing.assert_array_equal(node.world.distortion(side), expected)
                    stamp = bridge.tick()
                    assert tuple(bridge.infos[side][stamp].d) == expected
            else:
                outcomes['refused'] += 1
                assert node.params == old and result.reason
            node._on_tick()  # the world still renders
    finally:
        bridge.close()
    print('random lens parameters: %s' % outcomes)
    assert outcomes['applied'] >= 20 and outcomes['refused'] >= 40
