"""Tests of the tracker node: in-process (pairing, refusals, parameters) and as processes.

The graph test runs the real ``bridge`` and ``tracker`` console scripts (DDS on
loopback in the test's domain, see conftest) and checks the features against
the ground truth of the same seeded world built in-process.
"""

import subprocess
import time

from conftest import node_executable, running_node
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image, PointCloud2
from test_bridge import params_of, ros_arguments, running_bridge, START, TIMEOUT

from visuomotor_ros.conversions import (image_from_array, nanoseconds_from_stamp,
                                        stamp_from_nanoseconds)
from visuomotor_ros.interfaces import features_from_message, features_message
from visuomotor_ros.nodes.bridge import world_from_params
from visuomotor_ros.nodes.common import check_value, descriptor, RateLimitedLogger, refusal
from visuomotor_ros.nodes.tracker import TrackerNode, TrackerParams
from visuomotor_ros.simulation import SIDES, WamWorld

TOLERANCE = 0.5  # px


def truth_of(world):
    """Return the ground-truth projections (N, 4) of the targets' centres."""
    return np.hstack([world.target_pixels(side) for side in SIDES])


class Harness:
    """A tracker node and a listener in one context, driven by hand."""

    def __init__(self, **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        params = [Parameter(name, value=value) for name, value in overrides.items()]
        self.node = TrackerNode(context=self.context, parameter_overrides=params)
        self.listener = rclpy.create_node('listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.listener)
        self.features = {}
        self.listener.create_subscription(PointCloud2, 'features', self._keep,
                                          QoSProfile(depth=50))
        self.init_pub = self.listener.create_publisher(PointCloud2, 'features/init', 10)

    def _keep(self, message):
        self.features[nanoseconds_from_stamp(message.header.stamp)] = message

    def feed(self, side, message):
        self.node._on_image(side, message)

    def spin_until(self, predicate, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def close(self):
        self.executor.shutdown()
        self.listener.destroy_node()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture(scope='module')
def rendered():
    """Return the stereo images and ground truth of the default world."""
    with WamWorld() as world:
        left, right = world.render_stereo()
        yield left, right, truth_of(world)


def stereo(left, right, stamp, encoding='rgb8'):
    """Return the left and right Image messages of a pair at ``stamp`` (ns)."""
    t = stamp_from_nanoseconds(stamp)
    return (image_from_array(left, encoding, t, 'left_camera_optical'),
            image_from_array(right, encoding, t, 'right_camera_optical'))


def test_pairs_by_stamp_and_publishes_true_features(rendered):
    left, right, truth = rendered
    h = Harness()
    try:
        l1, r1 = stereo(left, right, 1_000)
        l2, r2 = stereo(left[..., ::-1].copy(), right[..., ::-1].copy(), 2_000, 'bgr8')
        h.feed('left', l1)
        h.feed('left', l2)
        h.feed('right', r2)  # pairs 2000; the left image of 1000 lost its chance
        h.feed('right', r1)  # arrives late: older than the last pair, refused
        assert h.spin_until(lambda: 2_000 in h.features)
        message = h.features[2_000]
        assert message.header.frame_id == 'left_camera_optical'
        features = features_from_message(message, 640, 480)
        assert sorted(features) == list(range(6))
        errors = np.array([features[i] - truth[i] for i in range(6)])
        print('in-process tracker vs ground truth: max %.3f px' % np.abs(errors).max())
        assert np.abs(errors).max() < TOLERANCE
        assert h.node.log.counts == {'images_unpaired': 1, 'images_out_of_order': 1}
        assert h.node.pairs == 1
    finally:
        h.close()


def test_bad_images_are_refused_counted_and_the_node_stays_up(rendered):
    left, right, truth = rendered
    h = Harness()
    try:
        bad = []
        message, _ = stereo(left, right, 10)
        message.encoding = '16UC1'
        bad.append(message)
        message, _ = stereo(left, right, 11)
        message.step = 100
        bad.append(message)
        message, _ = stereo(left, right, 12)
        message.data, message.width, message.height = b'', 0, 0
        bad.append(message)
        message, _ = stereo(left, right, 13)
        message.data = message.data[:-7]
        bad.append(message)
        for message in bad:
            h.feed('left', message)
        assert h.node.log.counts == {'images_encoding': 1, 'images_step': 1,
                                     'images_empty': 1, 'images_data_size': 1}
        # A pair of different sizes, then a mono image (detect needs colour).
        l1, r1 = stereo(left, right[:240, :320].copy(), 20)
        h.feed('left', l1)
        h.feed('right', r1)
        assert h.node.log.counts['images_size_mismatch'] == 1
        mono = image_from_array(left[..., 0].copy(), 'mono8', stamp_from_nanoseconds(21))
        h.feed('left', mono)
        assert h.node.log.counts['images_encoding'] == 2
        # Unpaired images beyond the buffer are dropped and counted.
        for k in range(h.node.params.pair_buffer + 2):
            h.feed('left', stereo(left, right, 100 + k)[0])
        assert h.node.log.counts['images_buffer_full'] == 2
        # Still up: the next good pair goes through.
        l2, r2 = stereo(left, right, 5_000)
        h.feed('right', r2)
        h.feed('left', l2)
        assert h.spin_until(lambda: 5_000 in h.features)
        assert list(h.features) == [5_000] and h.node.pairs == 1
    finally:
        h.close()


def test_ssd_initialised_from_the_init_topic_tracks_the_points(rendered):
    left, right, truth = rendered
    h = Harness(method='ssd')
    try:
        l1, r1 = stereo(left, right, 1_000)
        h.feed('left', l1)
        h.feed('right', r1)
        assert not h.features and h.node.pairs == 0  # nothing to track yet
        init = features_message({7: truth[0], 9: truth[3]}, stamp_from_nanoseconds(1_000))
        assert h.spin_until(lambda: h.listener.count_subscribers('features/init') > 0)
        h.init_pub.publish(init)
        assert h.spin_until(lambda: h.node._pending_init is not None)
        for stamp in (2_000, 3_000):
            for side, message in zip(SIDES, stereo(left, right, stamp)):
                h.feed(side, message)
        assert h.spin_until(lambda: 3_000 in h.features)
        features = features_from_message(h.features[3_000])
        assert sorted(features) == [7, 9]
        np.testing.assert_allclose(features[7], truth[0], atol=TOLERANCE)
        np.testing.assert_allclose(features[9], truth[3], atol=TOLERANCE)
    finally:
        h.close()


def test_parameters_are_validated_and_live_ones_applied():
    h = Harness(hue_tolerance=20.0)
    try:
        assert h.node.detector.settings.hue_tolerance == 20.0
        refused = h.node.set_parameters([Parameter('min_area', value=50000)])
        assert not refused[0].successful and 'min_area' in refused[0].reason
        refused = h.node.set_parameters([Parameter('hue_tolerance', value=120.0)])
        assert not refused[0].successful
        refused = h.node.set_parameters([Parameter('method', value='ssd')])
        assert not refused[0].successful and 'read-only' in refused[0].reason
        refused = h.node.set_parameters([Parameter('lost_threshold', value=0.95)])
        assert not refused[0].successful and 'lost_threshold' in refused[0].reason
        accepted = h.node.set_parameters([Parameter('min_saturation', value=60.0),
                                          Parameter('search_radius', value=40)])
        assert all(r.successful for r in accepted)
        assert h.node.detector.settings.min_saturation == 60.0
        assert h.node.ssd.left.settings.search_radius == 40
        assert h.node.params.search_radius == 40
    finally:
        h.close()


def test_every_parameter_has_a_descriptor_and_checks_its_values():
    from dataclasses import fields
    for item in fields(TrackerParams):
        d = descriptor(item)
        assert d.description and check_value(item, item.default) == ''
    by_name = {item.name: item for item in fields(TrackerParams)}
    assert 'one of' in check_value(by_name['method'], 'kalman')
    assert 'multiple of 4' in check_value(by_name['initial_points'], (1.0, 2.0))
    assert 'odd' in check_value(by_name['template_size'], 20)
    assert 'integer' in check_value(by_name['min_area'], 2.5)
    assert '[1.0, 90.0]' in check_value(by_name['hue_tolerance'], 91.0)
    assert refusal(TrackerParams(), [Parameter('use_sim_time', value=True)]) == ''


def test_rate_limited_logger_counts_every_event():
    class FakeNode:
        def get_logger(self):
            return self

        def warning(self, text):
            lines.append(text)
    lines = []
    log = RateLimitedLogger(FakeNode(), period=1.0)
    assert log.warn('bad', 'one', now=0.0)
    assert not log.warn('bad', 'two', now=0.5)
    assert log.warn('other', 'three', now=0.6)
    assert log.warn('bad', 'four', now=1.1)
    assert lines[-1] == 'four (1 similar suppressed; 3 bad in all)'
    assert log.counts == {'bad': 3, 'other': 1}


def test_refuses_to_start_with_a_bad_method(ros_env):
    result = subprocess.run([node_executable('tracker'), '--ros-args', '-p', 'method:=kalman'],
                            env=ros_env, capture_output=True, text=True, timeout=TIMEOUT)
    assert result.returncode == 2, result.stdout + result.stderr
    assert 'method must be one of' in result.stderr


# -- graph test: the bridge and two trackers as processes ------------------------------------

def running_tracker(env, tmp_path, name, args):
    """Start a tracker process; on exit, SIGINT it and check it exits with code 0."""
    return running_node('tracker', ['--ros-args', '-r', '__node:=%s' % name] + args, env,
                        tmp_path / ('%s.log' % name), name)


def test_graph_bridge_and_trackers_publish_true_features_at_image_stamps(ros_env, tmp_path):
    overrides = dict(camera_rate=20.0, real_time_factor=0.5, seed=5, start_configuration=START)
    world = world_from_params(params_of(**overrides))
    truth = truth_of(world)
    world.close()
    points = [float(v) for v in truth.ravel()]
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('tracker_test', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stores = {'features': {}, 'features_ssd': {}, 'image': set()}

    def keep(store):
        return lambda m: store.__setitem__(nanoseconds_from_stamp(m.header.stamp), m)
    node.create_subscription(PointCloud2, 'features', keep(stores['features']),
                             QoSProfile(depth=50))
    node.create_subscription(PointCloud2, 'features_ssd', keep(stores['features_ssd']),
                             QoSProfile(depth=50))
    node.create_subscription(Image, 'stereo/left/image_raw', lambda m: stores['image'].add(
        nanoseconds_from_stamp(m.header.stamp)), QoSProfile(depth=5))

    def spin_until(predicate):
        deadline = time.monotonic() + TIMEOUT
        while not predicate() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        return predicate()

    ssd_args = ros_arguments(dict(method='ssd', features_topic='features_ssd',
                                  initial_points=points))[1:]
    try:
        with running_tracker(ros_env, tmp_path, 'tracker', []), \
                running_tracker(ros_env, tmp_path, 'tracker_ssd', ssd_args), \
                running_bridge(ros_env, tmp_path, **overrides):
            def enough():
                return all(len(set(stores[k]) & stores['image']) >= 5
                           for k in ('features', 'features_ssd'))
            assert spin_until(enough), {k: len(v) for k, v in stores.items()}
            period = 50_000_000
            for key in ('features', 'features_ssd'):
                stamps = sorted(stores[key])
                assert all(s % period == 0 for s in stamps)  # the bridge's frame grid
                checked = sorted(set(stamps) & stores['image'])  # = image stamps seen
                errors = []
                for stamp in stamps:
                    features = features_from_message(stores[key][stamp], 640, 480)
                    assert sorted(features) == list(range(6))
                    errors += [features[i] - truth[i] for i in range(6)]
                errors = np.abs(np.array(errors))
                print('%s over %d frames (%d matched to image stamps): max %.3f px, '
                      'mean %.3f px' % (key, len(stamps), len(checked), errors.max(),
                                        errors.mean()))
                assert errors.max() < TOLERANCE
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
