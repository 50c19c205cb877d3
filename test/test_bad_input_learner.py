"""Bad input to the learner node, case by case: refused, counted, logged, the model unchanged.

One learner per module (joint-state poses) and one with ``pose_source: pose``,
in-process; their callbacks are called directly. Frames come from the
synthetic rig (exact projections) with the WAM's forward kinematics. Each
case asserts that the specific counter of the diagnostics grows, that one log
line was written for the burst, that every state array of the learner is
unchanged (tiles, estimators, bootstrap samples, queue) and that a good frame
afterwards is still learned from. Time jumps (stamps or ``/clock`` going
back) clear the pose buffer, the waiting frame and the queue, keep every
tile, and learning goes on.
"""

from builtin_interfaces.msg import Time
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from test_bad_input_tracker import assert_refuses_to_start
import test_learner_node
from test_model_files import assert_same_model, model_state

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import (joint_state_from_positions, pose_stamped_from_transform,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.interfaces import features_message
from visuomotor_ros.nodes.learner import LearnerNode

# The tiles' learner (mode extended): these tests follow tiles and their samples.
SMALL = dict(mode='extended', tilings=4, capacity=512, budget=1000, queue_length=16,
             diagnostics_period=0.1)
SECOND = 1_000_000_000


class Harness(test_learner_node.Harness):
    """A learner node fed by hand with synthetic frames; ``now`` is its log's steady clock."""

    def __init__(self, **overrides):
        super().__init__(**dict(SMALL, **overrides))
        self.now = 0.0
        self.node.log.clock = lambda: self.now
        self.clock_pub = self.driver.create_publisher(Clock, '/clock', 10)
        rng = np.random.default_rng(8)
        self.rng, self.rig, self.home = rng, synthetic.SyntheticRig(), np.array(WAM_READY)
        self.targets = synthetic.scene_targets(rng, forward_kinematics(self.home), self.rig, n=4)
        self.k, self.stamp = 0, 10 * SECOND

    def values(self):
        return {kv.key: kv.value for kv in self.node.diagnostics().values}

    def frame(self):
        """Return the next (stamp ns, joints, features) of a motion around the ready pose."""
        self.k += 1
        self.stamp += 50_000_000
        q = self.home + (0.0 if self.k % 2 else self.rng.uniform(-0.1, 0.1, 7))
        return self.stamp, q, self.rig.observe(forward_kinematics(q), self.targets)

    def feed_pose(self, stamp, q):
        if self.node.params.pose_source == 'joint_states':
            self.node.poses._on_joints(joint_state_from_positions(
                WAM_DH.names, q, stamp=stamp_from_nanoseconds(stamp)))
        else:
            self.node.poses._on_pose(pose_stamped_from_transform(
                forward_kinematics(q), stamp_from_nanoseconds(stamp), 'base_link'))

    def good_frame(self):
        """Feed a good frame (pose, then features); assert it was learned from."""
        stamp, q, features = self.frame()
        self.node.learning.wait()
        frames = self.node.counts['frames']
        self.feed_pose(stamp, q)
        self.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
        self.node.learning.wait()  # learned on the learning thread
        assert self.node.counts['frames'] == frames + 1, 'a good frame is learned from'
        return stamp


def learned(learner):
    """Return the samples learned from so far (rank-1 updates and bootstrap samples)."""
    return learner.stats.rank1_updates + learner.stats.bootstrap_samples


def trained(h, frames=24):
    for _ in range(frames):
        h.good_frame()
    assert h.node.learner.tile_counts()[0] > 0
    return h


@pytest.fixture(scope='module')
def learner():
    h = trained(Harness())
    yield h
    h.close()


@pytest.fixture(scope='module')
def pose_learner():
    h = trained(Harness(pose_source='pose'), frames=6)
    yield h
    h.close()


def refused(h, key, feed, words, times=3, total=None, kind=None):
    """Feed ``times`` bad inputs: counters +times, one log line, the model unchanged.

    ``key`` is the diagnostics' counter (and ``total`` a sum including it),
    ``kind`` the log's (default ``key``). Afterwards a good frame is learned from.
    """
    h.now += 10.0
    kind = kind or key
    before, state = h.values(), model_state(h.node.learner)
    logged = h.node.log.logged.get(kind, 0)
    for _ in range(times):
        feed()
    after = h.values()
    assert int(after[key]) == int(before[key]) + times, key
    if total is not None:
        assert int(after[total]) == int(before[total]) + times, total
    assert h.node.log.logged.get(kind, 0) == logged + 1, 'a burst of refusals is one log line'
    for word in words:
        assert word in h.node.log.lines[kind], h.node.log.lines[kind]
    assert_same_model(state, h.node.learner)
    assert after['frames_learned'] == before['frames_learned']
    h.good_frame()


def features_with(h, change):
    """Return a features message of the next frame (its pose fed first) with ``change`` applied."""
    stamp, q, features = h.frame()
    h.feed_pose(stamp, q)
    message = features_message(features, stamp_from_nanoseconds(stamp))
    change(message)
    return message


def values_set(row, column, value):
    """Return a change putting ``value`` at ``row``, float column ``column`` (lx=0..ry=3)."""
    def change(message):
        data = bytearray(message.data)
        offset = row * message.point_step + 4 + 8 * column
        data[offset:offset + 8] = np.float64(value).tobytes()
        message.data = bytes(data)
    return change


def duplicate_first(message):
    data = bytearray(message.data)
    data[message.point_step:message.point_step + 4] = data[:4]
    message.data = bytes(data)


def drop_field(message):
    message.fields = message.fields[:-1]


def wrong_type(message):
    message.fields[1].datatype = 7  # FLOAT32


def short_data(message):
    message.data = bytes(message.data)[:-3]


def tall(message):
    message.height = 2


def empty(message):
    message.data, message.width, message.row_step = b'', 0, 0


@pytest.mark.parametrize('key, change, words', [
    ('features_non_finite', values_set(0, 1, np.nan), ('NaN or Inf',)),
    ('features_non_finite', values_set(2, 3, -np.inf), ('NaN or Inf',)),
    ('features_outside_image', values_set(1, 0, 640.0), ('outside the 640x480',)),
    ('features_outside_image', values_set(3, 1, -3.0), ('outside',)),
    ('features_duplicate_ids', duplicate_first, ('duplicate',)),
    ('features_empty', empty, ('no targets',)),
    ('features_layout', drop_field, ('lacks fields: ry',)),
    ('features_layout', wrong_type, ('wrong type',)),
    ('features_layout', short_data, ('bytes',)),
    ('features_layout', tall, ('height 1',)),
])
def test_bad_features_are_refused(learner, key, change, words):
    refused(learner, key, lambda: learner.node._on_features(features_with(learner, change)),
            words, total='features_rejected')


def test_too_many_targets_are_refused(learner):
    def feed():
        stamp, q, _ = learner.frame()
        learner.feed_pose(stamp, q)
        many = {i: (10.0 + i, 20.0, 5.0 + i, 20.0) for i in range(65)}
        learner.node._on_features(features_message(many, stamp_from_nanoseconds(stamp)))
    refused(learner, 'features_too_many', feed, ('65 targets',), total='features_rejected')


def joints_message(stamp, names=WAM_DH.names, positions=WAM_READY):
    return joint_state_from_positions(names, np.zeros(len(names)), stamp=stamp) if \
        positions is None else _joint_state(names, positions, stamp)


def _joint_state(names, positions, stamp):
    message = joint_state_from_positions(names, np.zeros(len(names)), stamp=stamp)
    message.position = [float(v) for v in positions]
    return message


@pytest.mark.parametrize('key, names, positions, words', [
    ('poses_joint_count', WAM_DH.names, list(WAM_READY)[:6], ('7 names but 6 positions',)),
    ('poses_joint_names', WAM_DH.names[:6], list(WAM_READY)[:6], ('lacks joints wam_joint_7',)),
    ('poses_joint_names', ('a',) + WAM_DH.names[1:], list(WAM_READY), ('lacks',)),
    ('poses_joint_names', WAM_DH.names[:6] + WAM_DH.names[:1], list(WAM_READY),
     ('twice',)),
    ('poses_non_finite', WAM_DH.names, [np.nan] + list(WAM_READY)[1:], ('NaN or Inf',)),
    ('poses_non_finite', WAM_DH.names, list(WAM_READY)[:6] + [np.inf], ('NaN or Inf',)),
    ('poses_joint_limits', WAM_DH.names, [2.8] + list(WAM_READY)[1:],
     ('wam_joint_1 outside the limits',)),
    ('poses_joint_limits', WAM_DH.names, list(WAM_READY)[:3] + [-1.2] + list(WAM_READY)[4:],
     ('wam_joint_4',)),
])
def test_bad_joint_states_are_refused(learner, key, names, positions, words):
    def feed():
        learner.stamp += 1_000_000
        learner.node.poses._on_joints(_joint_state(names, positions,
                                                   stamp_from_nanoseconds(learner.stamp)))
    length = len(learner.node.poses.poses)
    refused(learner, key, feed, words, total='poses_rejected')
    assert len(learner.node.poses.poses) <= length + 1, 'no refused pose was stored'


@pytest.mark.parametrize('key, change, words', [
    ('poses_non_finite', dict(x=np.nan), ('NaN or Inf',)),
    ('poses_non_finite', dict(qw=np.inf), ('NaN or Inf',)),
    ('poses_quaternion', dict(qx=0.0, qy=0.0, qz=0.0, qw=0.0), ('quaternion is zero',)),
    ('poses_quaternion', dict(qw=3.0), ('not unit',)),
    ('poses_frame_id', dict(frame='camera'), ("frame 'camera', expected 'base_link'",)),
])
def test_bad_hand_poses_are_refused(pose_learner, key, change, words):
    h = pose_learner

    def feed():
        h.stamp += 1_000_000
        message = pose_stamped_from_transform(forward_kinematics(WAM_READY),
                                              stamp_from_nanoseconds(h.stamp),
                                              change.get('frame', 'base_link'))
        for name, value in change.items():
            if name in ('x', 'y', 'z'):
                setattr(message.pose.position, name, value)
            elif name != 'frame':
                setattr(message.pose.orientation, name[1], value)
        h.node.poses._on_pose(message)
    refused(h, key, feed, words, total='poses_rejected')


def test_stale_features_beyond_the_pairing_tolerance_are_dropped(learner):
    def feed():  # poses at and after the stamp exist, none within the tolerance
        stamp, q, features = learner.frame()
        learner.feed_pose(stamp - 20_000_000, q)
        learner.feed_pose(stamp + 20_000_000, q)
        learner.stamp += 20_000_000
        learner.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
    refused(learner, 'features_unpaired', feed, ('no hand pose within 0.005 s',),
            kind='features_unpaired')


def test_out_of_order_features_are_refused(learner):
    last = learner.good_frame()

    def feed():
        stamp, q, features = learner.frame()
        learner.node._on_features(features_message(features,
                                                   stamp_from_nanoseconds(last - 25_000_000)))
    refused(learner, 'features_out_of_order', feed, ('not newer than the last frame',),
            total='features_rejected')


def test_features_waiting_for_their_pose_are_bounded(learner):
    before = learner.values()
    limit = learner.node.params.waiting_frames
    assert limit == 3
    frames = []
    for n in range(5):  # five frames whose poses have not come yet: the newest three wait
        frames.append(learner.frame())
        stamp, q, features = frames[-1]
        learner.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
        assert learner.values()['pending_features'] == str(min(n + 1, limit))
    after = learner.values()
    assert int(after['frames_dropped']) == int(before['frames_dropped']) + 5 - limit
    # Said at info (load shed, not bad input), the oldest first, with the total.
    line = learner.node.log.lines['frames_dropped']
    assert line.startswith('features at %d ns dropped: more than waiting_frames (3)'
                           % frames[0][0]), line
    assert '(%d dropped in all)' % (int(after['frames_dropped']) - 1) in line, line
    for stamp, q, _ in frames[-2:]:  # their poses come late, in order: each is learned from
        learner.feed_pose(stamp, q)
    # The newest waits for the learning of the one before; the executor takes it up then.
    assert learner.spin(lambda: not learner.node.waiting and not learner.node.learning.busy)
    assert learner.values()['pending_features'] == '0'
    # The third newest got no pose within the pairing tolerance: dropped as unpaired.
    assert int(learner.values()['frames_learned']) == int(after['frames_learned']) + 2
    assert int(learner.values()['features_unpaired']) == int(after['features_unpaired']) + 1


def test_the_pose_buffer_is_bounded(learner):
    cap = learner.node.params.pose_buffer
    before = learner.values()
    for _ in range(cap + 30):
        learner.stamp += 1_000_000
        learner.feed_pose(learner.stamp, WAM_READY)
    values = learner.values()
    assert values['pose_buffer_length'] == values['pose_buffer_capacity'] == str(cap)
    assert int(values['poses_evicted']) >= int(before['poses_evicted']) + 30
    learner.good_frame()


def test_stamps_jumping_back_clear_buffers_and_queue_and_keep_the_model(learner):
    learner.good_frame()
    stamp, q, features = learner.frame()
    learner.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
    before = learner.values()
    assert before['pending_features'] == '1' and int(before['queue_length']) > 0
    state = model_state(learner.node.learner)
    learner.stamp = 1 * SECOND  # the simulation restarted
    stamp, q, features = learner.frame()
    learner.feed_pose(stamp, q)  # the first stamp after the restart notices the jump
    after = learner.values()
    assert int(after['time_jumps']) == int(before['time_jumps']) + 1
    assert after['pending_features'] == '0' and after['queue_length'] == '0'
    assert after['pose_buffer_length'] == '1'
    state['queue'] = np.zeros(0)
    assert_same_model(state, learner.node.learner)
    assert 'time jumped back (stamps)' in learner.node.log.lines['time_jumps']
    learner.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
    learner.node.learning.wait()
    work = learned(learner.node.learner)
    for _ in range(6):
        learner.good_frame()
    assert learned(learner.node.learner) > work, 'learning goes on'
    assert int(learner.values()['queue_length']) > 0


def test_features_lagging_seconds_behind_the_poses_are_no_time_jump(learner):
    learner.good_frame()
    before = learner.values()
    stamp, q, features = learner.frame()
    learner.feed_pose(stamp, q)
    for k in range(1, 61):  # the tracker lags: poses already 3 s ahead of these features
        learner.feed_pose(stamp + k * 50_000_000, q)
    learner.node._on_features(features_message(features, stamp_from_nanoseconds(stamp)))
    after = learner.values()
    assert after['time_jumps'] == before['time_jumps']
    assert int(after['frames_learned']) == int(before['frames_learned']) + 1
    learner.stamp += 61 * 50_000_000


@pytest.mark.parametrize('name, value, words', [
    ('checkpoint_period', -1.0, ('checkpoint_period',)),
    ('checkpoint_period', 'often', ('type',)),
    ('tilings', 16, ('read-only',)),
    ('pair_tolerance', 0.5, ('read-only',)),
])
def test_bad_parameter_changes_are_refused_and_counted(learner, name, value, words):
    learner.now += 10.0
    before, state = learner.values(), model_state(learner.node.learner)
    result = learner.node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    after = learner.values()
    assert int(after['parameters_refused']) == int(before['parameters_refused']) + 1
    for word in words:
        assert word in learner.node.log.lines['parameters_refused']
    assert getattr(learner.node.params, name) != value
    assert_same_model(state, learner.node.learner)
    learner.good_frame()


@pytest.mark.parametrize('name, value', [('tilings', 0), ('tilings', 'eight'),
                                         ('mode', 'magic'), ('forgetting', 1.5),
                                         ('tile_widths', [1.0, -2.0, 3.0, 4.0]),
                                         ('dh_a', [float('nan')] * 7), ('joint_names', ['a']),
                                         ('joint_limit_margin', -0.1)])
def test_bad_parameters_at_start_are_refused(name, value):
    assert_refuses_to_start(LearnerNode, name, value)


def test_clock_jumping_back_clears_buffers_and_refuses_messages_from_before():
    h = Harness(use_sim_time=True)
    try:
        def clock(seconds):
            h.clock_pub.publish(Clock(clock=Time(sec=seconds)))
            assert h.spin(lambda: h.node.get_clock().now().nanoseconds == seconds * SECOND)
        assert h.spin(lambda: h.driver.count_subscribers('/clock') > 0)
        clock(100)
        h.stamp = 99 * SECOND
        trained(h, frames=12)
        state = model_state(h.node.learner)
        clock(1)  # the bridge restarted
        values = h.values()
        assert values['time_jumps'] == '1' and values['queue_length'] == '0'
        assert values['pose_buffer_length'] == '0' and values['pending_features'] == '0'
        assert 'time jumped back (clock)' in h.node.log.lines['time_jumps']
        state['queue'] = np.zeros(0)
        assert_same_model(state, h.node.learner)
        h.stamp = 1 * SECOND
        # Messages sent before the restart and arriving after it are ahead of the clock.
        refused(h, 'poses_future_stamp', lambda: h.feed_pose(99 * SECOND, WAM_READY),
                ('ahead of the clock',), times=1, total='poses_rejected')
        refused(h, 'features_future_stamp', lambda: h.node._on_features(
            features_message({0: (1.0, 2.0, 3.0, 4.0)}, stamp_from_nanoseconds(99 * SECOND))),
            ('ahead of the clock',), times=1, total='features_rejected')
        work = learned(h.node.learner)
        trained(h, frames=6)
        assert learned(h.node.learner) > work, 'learning goes on'
        assert h.values()['time_jumps'] == '1'
    finally:
        h.close()


def test_diagnostics_hold_every_counter_and_buffer_size(learner):
    keys = set(learner.values())
    for key in ('pending_features', 'pose_buffer_length', 'pose_buffer_capacity',
                'poses_evicted', 'queue_length', 'queue_capacity', 'frames_dropped',
                'features_rejected', 'poses_rejected', 'features_unpaired', 'time_jumps',
                'parameters_refused', 'checkpoints_saved', 'checkpoints_failed',
                'checkpoints_refused', 'features_layout', 'features_non_finite',
                'features_outside_image', 'features_duplicate_ids', 'features_empty',
                'features_out_of_order', 'features_future_stamp', 'poses_joint_count',
                'poses_joint_names', 'poses_joint_limits', 'poses_non_finite',
                'poses_quaternion', 'poses_frame_id', 'poses_future_stamp'):
        assert key in keys, key
