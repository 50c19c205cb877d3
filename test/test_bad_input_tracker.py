"""Bad input to the tracker node, case by case: refused, counted, logged, and the node goes on.

One tracker per module, in-process; its image callback is called directly
with messages of synthetic stereo images (coloured discs on grey). Each case
asserts that the specific counter of the node's diagnostics grows by one,
that the refusal was logged (rate-limited: one line for a burst), and that a
good pair afterwards is still tracked and published. Time jumps are tested
with stamps going back and with ``/clock`` going back (``use_sim_time``).
"""

import colorsys

from builtin_interfaces.msg import Time
from conftest import refusal_at_start
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
import test_tracker_node

from visuomotor_ros.conversions import image_from_array, stamp_from_nanoseconds
from visuomotor_ros.interfaces import features_from_message, features_message
from visuomotor_ros.nodes.tracker import TrackerNode
from visuomotor_ros.tracking import SCENE_HUES

WIDTH, HEIGHT = 160, 120
#: Disc centres (x, y) of the six targets in the left image; the right is shifted by 12 px.
CENTRES = np.array([[30.0, 30.0], [80.0, 30.0], [130.0, 30.0], [30.0, 85.0], [80.0, 85.0],
                    [130.0, 85.0]])
SECOND = 1_000_000_000


def disc_image(centres, width=WIDTH, height=HEIGHT, radius=7.0):
    """Return an RGB image (uint8) of saturated discs of the scene's hues on grey."""
    image = np.full((height, width, 3), 90, dtype=np.uint8)
    y, x = np.mgrid[0:height, 0:width]
    for (cx, cy), hue in zip(centres, SCENE_HUES):
        colour = np.array(colorsys.hsv_to_rgb(hue / 360.0, 1.0, 1.0)) * 255.0
        image[(x - cx) ** 2 + (y - cy) ** 2 <= radius ** 2] = colour.astype(np.uint8)
    return image


LEFT = disc_image(CENTRES)
RIGHT = disc_image(CENTRES - [12.0, 0.0])


def pair(stamp, left=LEFT, right=RIGHT, encoding='rgb8'):
    """Return the left and right Image messages at ``stamp`` (ns)."""
    t = stamp_from_nanoseconds(stamp)
    return (image_from_array(left, encoding, t, 'left_optical'),
            image_from_array(right, encoding, t, 'right_optical'))


class Harness(test_tracker_node.Harness):
    """The node test's tracker harness, with the node's diagnostics and a /clock publisher."""

    def __init__(self, **overrides):
        super().__init__(**dict(dict(diagnostics_period=0.1), **overrides))
        # The log's steady clock, set by the tests: a burst at one instant is one line.
        self.now = 0.0
        self.node.log.clock = lambda: self.now
        self.diagnostics = []
        self.listener.create_subscription(DiagnosticArray, '/diagnostics',
                                          self.diagnostics.append, 10)
        self.clock_pub = self.listener.create_publisher(Clock, '/clock', 10)
        self.stamp = 10 * SECOND

    def spin(self, predicate, timeout=10.0):
        return self.spin_until(predicate, timeout)

    def values(self):
        return {kv.key: kv.value for kv in self.node.diagnostics().values}

    def next_stamp(self):
        self.stamp += 50_000_000
        return self.stamp

    def good_pair(self):
        """Feed a good pair; assert it is tracked and published with all six targets."""
        stamp = self.next_stamp()
        pairs = self.node.pairs
        left, right = pair(stamp)
        self.node._on_image('left', left)
        self.node._on_image('right', right)
        assert self.node.pairs == pairs + 1
        assert self.spin(lambda: stamp in self.features)
        features = features_from_message(self.features[stamp], WIDTH, HEIGHT)
        assert sorted(features) == list(range(6))
        np.testing.assert_allclose(np.array([features[i][:2] for i in range(6)]), CENTRES,
                                   atol=0.05)


@pytest.fixture(scope='module')
def tracker():
    h = Harness()
    yield h
    h.close()


def refused(h, key, feed, words, times=3):
    """Feed ``times`` bad inputs: counter ``key`` +times, one log line, the node goes on."""
    h.now += 10.0
    before = h.values()
    logged = h.node.log.logged.get(key, 0)
    for _ in range(times):
        feed()
    after = h.values()
    assert int(after[key]) == int(before[key]) + times, key
    assert h.node.log.logged.get(key, 0) == logged + 1, 'a burst of refusals is one log line'
    for word in words:
        assert word in h.node.log.lines[key], h.node.log.lines[key]
    h.good_pair()
    return after


def broken(stamp, **changes):
    """Return a left image at ``stamp`` with message fields changed."""
    message = pair(stamp)[0]
    for name, value in changes.items():
        setattr(message, name, value)
    return message


@pytest.mark.parametrize('key, changes, words', [
    ('images_encoding', dict(encoding='16UC1'), ('unsupported encoding',)),
    ('images_encoding', dict(encoding='mono8'), ('unsupported encoding', 'detect')),
    ('images_step', dict(step=100), ('step 100',)),
    ('images_data_size', dict(height=HEIGHT - 1), ('step * height',)),
    ('images_data_size', dict(data=bytes(WIDTH * HEIGHT * 3 - 7)), ('bytes',)),
    ('images_empty', dict(data=b'', width=0, height=0), ('empty',)),
    ('images_empty', dict(data=b''), ('empty',)),
])
def test_malformed_images_are_refused(tracker, key, changes, words):
    tracker.good_pair()
    after = refused(tracker, key, lambda: tracker.node._on_image(
        'left', broken(tracker.next_stamp(), **changes)), words)
    assert int(after['images_rejected']) >= 3
    assert after['pending_left'] == '0' and after['pending_right'] == '0'


def test_left_and_right_of_different_sizes_are_refused(tracker):
    def feed():
        left, right = pair(tracker.next_stamp(), right=RIGHT[:100, :150].copy())
        tracker.node._on_image('left', left)
        tracker.node._on_image('right', right)
    refused(tracker, 'images_size_mismatch', feed, ('left (160, 120), right (150, 100)',))


def test_mismatched_stamps_are_dropped_and_the_buffers_stay_bounded(tracker):
    def feed():  # a left image whose right partner has another stamp, then a good pair
        left, _ = pair(tracker.next_stamp())
        _, right = pair(tracker.next_stamp())
        tracker.node._on_image('left', left)
        tracker.node._on_image('right', right)
        good_left, good_right = pair(tracker.next_stamp())
        tracker.node._on_image('left', good_left)
        tracker.node._on_image('right', good_right)
    before = tracker.values()
    feed()
    after = tracker.values()
    assert int(after['images_unpaired']) == int(before['images_unpaired']) + 2
    assert int(after['frames_dropped']) == int(before['frames_dropped']) + 2
    assert 'no right image with the same stamp' in tracker.node.log.lines['images_unpaired']
    tracker.good_pair()
    # A burst of left images only: the buffer keeps pair_buffer of them, drops the rest.
    cap = tracker.node.params.pair_buffer
    for _ in range(cap + 5):
        tracker.node._on_image('left', pair(tracker.next_stamp())[0])
        assert len(tracker.node.buffers['left']) <= cap
    values = tracker.values()
    assert values['pending_left'] == str(cap)
    assert int(values['images_buffer_full']) == int(after['images_buffer_full']) + 5
    tracker.good_pair()  # pairs; the buffered left images older than it are dropped
    assert tracker.values()['pending_left'] == '0'


def test_out_of_order_images_are_refused(tracker):
    tracker.good_pair()
    last = tracker.stamp
    refused(tracker, 'images_out_of_order', lambda: tracker.node._on_image(
        'right', pair(last - 10_000_000)[1]), ('not newer than the last pair',))


def test_stamps_jumping_back_clear_the_buffers_and_tracking_goes_on(tracker):
    tracker.good_pair()
    tracker.node._on_image('left', pair(tracker.next_stamp())[0])
    assert tracker.values()['pending_left'] == '1'
    before = tracker.values()
    tracker.stamp = 2 * SECOND  # the simulation restarted: stamps from ~0 again
    tracker.good_pair()
    after = tracker.values()
    assert int(after['time_jumps']) == int(before['time_jumps']) + 1
    assert after['pending_left'] == '0' and after['images_out_of_order'] == \
        before['images_out_of_order']
    assert 'time jumped back (stamps)' in tracker.node.log.lines['time_jumps']


@pytest.mark.parametrize('name, value, words', [
    ('hue_tolerance', 120.0, ('hue_tolerance',)),
    ('hue_tolerance', 'wide', ('type',)),
    ('min_area', 50000, ('min_area',)),
    ('lost_threshold', 0.95, ('lost_threshold',)),
    ('pair_buffer', 3, ('read-only',)),
    ('min_saturation', -1.0, ('min_saturation',)),
])
def test_bad_parameter_changes_are_refused_and_counted(tracker, name, value, words):
    tracker.now += 10.0
    before = tracker.values()
    result = tracker.node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    after = tracker.values()
    assert int(after['parameters_refused']) == int(before['parameters_refused']) + 1
    for word in words:
        assert word in tracker.node.log.lines['parameters_refused']
    assert getattr(tracker.node.params, name) != value
    tracker.good_pair()


@pytest.mark.parametrize('name, value', [('pair_buffer', 0), ('pair_buffer', 'six'),
                                         ('method', 'kalman'), ('template_size', 20),
                                         ('target_hues', [float('nan')])])
def test_bad_parameters_at_start_are_refused(name, value):
    assert_refuses_to_start(TrackerNode, name, value)


def assert_refuses_to_start(node_class, name, value):
    """Assert ``node_class`` refuses parameter ``name`` = ``value`` in its constructor."""
    error = refusal_at_start(node_class, {name: value}, (ParameterException, ValueError))
    assert name in str(error) or 'type' in str(error)


def test_bad_init_features_are_refused_by_the_ssd_tracker():
    h = Harness(method='ssd')
    try:
        duplicate = features_message({0: (1.0, 2.0, 3.0, 4.0)})
        duplicate.data = bytes(duplicate.data) * 2
        duplicate.width = 2
        h.node._on_init(duplicate)
        nan = features_message({0: (np.nan, 2.0, 3.0, 4.0)})
        h.node._on_init(nan)
        assert h.node.log.counts == {'init_duplicate_ids': 1, 'init_non_finite': 1}
        assert h.values()['init_rejected'] == '2' and h.node._pending_init is None
        h.node._on_init(features_message({i: np.r_[c, c - [12.0, 0.0]]
                                          for i, c in enumerate(CENTRES)}))
        left, right = pair(h.next_stamp())
        h.node._on_image('left', left)
        h.node._on_image('right', right)
        assert h.spin(lambda: h.stamp in h.features)
        assert sorted(features_from_message(h.features[h.stamp])) == list(range(6))
    finally:
        h.close()


def test_clock_jumping_back_clears_the_buffers_and_old_images_are_refused():
    h = Harness(use_sim_time=True)
    try:
        def clock(seconds):
            h.clock_pub.publish(Clock(clock=Time(sec=seconds)))
            assert h.spin(lambda: h.node.get_clock().now().nanoseconds == seconds * SECOND)
        assert h.spin(lambda: h.listener.count_subscribers('/clock') > 0)
        clock(100)
        h.stamp = 100 * SECOND
        h.good_pair()
        h.node._on_image('left', pair(h.next_stamp())[0])
        assert h.values()['pending_left'] == '1'
        clock(1)  # the bridge restarted
        values = h.values()
        assert values['time_jumps'] == '1' and values['pending_left'] == '0'
        assert 'time jumped back (clock)' in h.node.log.lines['time_jumps']
        # An image sent before the restart, arriving after it: ahead of the clock.
        h.stamp = 1 * SECOND
        refused(h, 'images_future_stamp', lambda: h.node._on_image(
            'left', pair(100 * SECOND + 7)[0]), ('ahead of the clock',), times=1)
        assert h.values()['time_jumps'] == '1'
        h.good_pair()
        assert h.spin(lambda: any(s.name.endswith('stereo tracker') for a in h.diagnostics
                                  for s in a.status))
    finally:
        h.close()


class LostInfo:
    """What rclpy's message-lost event callback receives."""

    def __init__(self, total_count, total_count_change):
        self.total_count, self.total_count_change = total_count, total_count_change


def test_images_the_middleware_lost_are_counted_per_camera(tracker):
    before = dict(tracker.node.lost)
    tracker.node._on_lost('left', LostInfo(before['left'] + 2, 2))
    tracker.node._on_lost('right', LostInfo(before['right'] + 1, 1))
    assert tracker.values()['images_lost'] == str(sum(before.values()) + 3)
    assert tracker.node.log.counts['images_lost'] >= 2


def test_diagnostics_are_published_with_every_counter(tracker):
    assert tracker.spin(lambda: tracker.diagnostics)
    status = tracker.diagnostics[-1].status[0]
    keys = {kv.key for kv in status.values}
    for key in ('pairs_processed', 'pending_left', 'pending_right', 'pair_buffer',
                'frames_dropped', 'images_rejected', 'images_encoding', 'images_step',
                'images_data_size', 'images_empty', 'images_size_mismatch', 'images_unpaired',
                'images_buffer_full', 'images_out_of_order', 'images_future_stamp',
                'time_jumps', 'parameters_refused', 'init_rejected', 'images_lost'):
        assert key in keys, key


def test_an_unpaired_image_before_the_first_pair_is_logged_at_info_later_as_a_warning():
    # Start-up: one camera's subscription may match after the other's first images, so the
    # first frame's partner never comes (the soak's tracker saw it). Counted alike.
    h = Harness()
    lines = []

    class Recorder:
        def info(self, text):
            lines.append(('info', text))

        def warning(self, text):
            lines.append(('warn', text))

    try:
        h.node.log.logger = Recorder()
        for late in (False, True):  # first before any pair, then after one
            h.now += 10.0
            _, right = pair(h.next_stamp())
            h.node._on_image('right', right)   # its left image never comes
            h.good_pair()
            assert lines[-1][0] == ('warn' if late else 'info'), lines
            assert 'right image at' in lines[-1][1] and 'no left image' in lines[-1][1]
            assert ('before the first pair' in lines[-1][1]) == (not late)
        assert h.node.log.counts['images_unpaired'] == 2
    finally:
        h.close()
