"""Hand poses paired by stamp, without rclpy: draining a subscription, the pairing decision.

An rclpy executor hands a node one message per subscription and wait, so a
node busy for longer than a frame falls behind on its pose topic while the
features keep coming (measured with the learner: the pose lag grew by about
one frame per 1.5 frames learned). :func:`take_pending` takes what the
subscription holds; :func:`next_paired` drains before a frame is left waiting.
A fake node and subscription stand in for rclpy; the messages are real.
"""

from collections import deque

import numpy as np
import pytest

from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.nodes.common import RateLimitedLogger
from visuomotor_ros.nodes.poses import (KinematicsParams, nearest_pose, next_paired,
                                        PoseBuffer, take_pending)

MS = 1_000_000


class FakeHandle:
    """A subscription handle: a queue of received messages, taken one by one."""

    def __init__(self):
        self.queue = deque()
        self.entered = 0
        self.takes = 0

    def __enter__(self):
        self.entered += 1
        return self

    def __exit__(self, *exc_info):
        return False

    def take_message(self, msg_type, raw):
        self.takes += 1
        assert raw is False
        if not self.queue:
            return None
        message = self.queue.popleft()
        assert isinstance(message, msg_type)
        return message, {'source_timestamp': 0}


class FakeSubscription:
    """What :func:`take_pending` needs of an rclpy subscription."""

    def __init__(self, msg_type, callback):
        self.handle, self.msg_type, self.raw, self.callback = FakeHandle(), msg_type, False, \
            callback


class FakeNode:
    """Records the subscription a :class:`PoseBuffer` creates."""

    def create_subscription(self, msg_type, topic, callback, qos):
        self.subscription = FakeSubscription(msg_type, callback)
        return self.subscription


class FakeLogNode:
    """What :class:`RateLimitedLogger` needs: a logger."""

    class Logger:
        def warning(self, text):
            pass

    def get_logger(self):
        return self.Logger()


def joint_states(stamp_ns, q=WAM_READY):
    return joint_state_from_positions(WAM_DH.names, q, stamp=stamp_from_nanoseconds(stamp_ns))


def pose_buffer(**overrides):
    node, notified = FakeNode(), []
    params = KinematicsParams(**overrides)
    buffer = PoseBuffer(node, params, RateLimitedLogger(FakeLogNode()), notified.append)
    return buffer, node.subscription, notified


def test_take_pending_takes_in_order_until_empty_or_the_limit():
    subscription = FakeSubscription(str, None)
    subscription.handle.queue.extend(['a', 'b', 'c', 'd'])
    assert take_pending(subscription, 3) == ['a', 'b', 'c']
    assert list(subscription.handle.queue) == ['d'], 'beyond the limit: left for later'
    assert take_pending(subscription, 3) == ['d']
    assert subscription.handle.takes == 3 + 2, 'stops at the first empty take'
    assert take_pending(subscription, 3) == []
    assert subscription.handle.entered == 3


def test_drain_stores_every_received_pose_without_notifying_and_counts_refusals():
    buffer, subscription, notified = pose_buffer()
    q = np.array(WAM_READY) + 0.05
    subscription.handle.queue.extend([joint_states(k * 33 * MS, q) for k in range(1, 6)])
    subscription.handle.queue.append(joint_state_from_positions(
        ['x'], [0.0], stamp=stamp_from_nanoseconds(200 * MS)))  # wrong names: refused
    assert buffer.drain() == 6
    assert sorted(buffer.poses) == [k * 33 * MS for k in range(1, 6)]
    np.testing.assert_allclose(buffer.poses[99 * MS], forward_kinematics(q, WAM_DH))
    assert buffer.drained == 6 and notified == []
    assert buffer.log.counts == {'poses_rejected': 1}
    assert buffer.drain() == 0


def test_drain_takes_at_most_the_buffer_of_poses():
    buffer, subscription, _ = pose_buffer(pose_buffer=4)
    subscription.handle.queue.extend([joint_states(k * MS) for k in range(1, 11)])
    assert buffer.drain() == 4 and len(subscription.handle.queue) == 6


def test_a_pose_received_but_not_taken_pairs_its_frame_at_once():
    buffer, subscription, _ = pose_buffer()
    for stamp in (33 * MS, 66 * MS):
        buffer._on_joints(joint_states(stamp))
    # The executor has not handed over these yet: frames 100 and 133 ms would have to wait.
    subscription.handle.queue.extend([joint_states(100 * MS), joint_states(133 * MS)])
    waiting = deque([(100 * MS, 'f100'), (133 * MS, 'f133')])
    assert buffer.lookup(100 * MS)[1] == 'wait'
    frame, pose, status = next_paired(waiting, buffer)
    assert frame == (100 * MS, 'f100') and status == 'ok' and pose.shape == (4, 4)
    assert buffer.drained == 2 and not subscription.handle.queue
    frame, pose, status = next_paired(waiting, buffer)
    assert frame == (133 * MS, 'f133') and status == 'ok'
    takes = subscription.handle.takes
    assert next_paired(waiting, buffer) is None
    assert subscription.handle.takes == takes, 'nothing waits: no drain'


def test_a_frame_whose_pose_has_not_come_keeps_waiting_after_one_drain():
    buffer, subscription, _ = pose_buffer()
    buffer._on_joints(joint_states(33 * MS))
    waiting = deque([(66 * MS, 'f66')])
    assert next_paired(waiting, buffer) is None
    assert list(waiting) == [(66 * MS, 'f66')]
    assert subscription.handle.takes == 1, 'one drain, then the frame waits'


@pytest.mark.parametrize('stamp, status', [(33 * MS + 4 * MS, 'ok'), (50 * MS, 'missing')])
def test_a_frame_between_poses_is_paired_within_the_tolerance_or_unpaired(stamp, status):
    buffer, subscription, _ = pose_buffer()
    for pose_stamp in (33 * MS, 66 * MS):
        buffer._on_joints(joint_states(pose_stamp))
    waiting = deque([(stamp, 'f')])
    frame, pose, got = next_paired(waiting, buffer)
    assert got == status and (pose is None) == (status == 'missing') and not waiting
    assert subscription.handle.takes == 0, 'decided without a drain'


def test_a_stamp_before_the_first_pose_received_is_told_apart_from_a_pose_evicted():
    buffer, _, _ = pose_buffer(pose_buffer=2)
    assert not buffer.before_first(10 * MS), 'no pose yet: the frame waits, not unpaired'
    buffer._on_joints(joint_states(33 * MS))
    assert buffer.before_first(10 * MS) and not buffer.before_first(40 * MS)
    for stamp in (66 * MS, 99 * MS):
        buffer._on_joints(joint_states(stamp))
    assert buffer.evicted == 1
    assert not buffer.before_first(40 * MS), 'its pose was received and evicted'


def test_lookup_received_drains_only_when_the_pose_is_not_stored_yet():
    buffer, subscription, _ = pose_buffer()
    buffer._on_joints(joint_states(33 * MS))
    subscription.handle.queue.extend([joint_states(66 * MS), joint_states(100 * MS)])
    assert buffer.lookup_received(33 * MS)[1] == 'ok'
    assert subscription.handle.takes == 0, 'stored already: no drain'
    assert buffer.lookup(100 * MS)[1] == 'wait'
    pose, status = buffer.lookup_received(100 * MS)
    assert status == 'ok' and pose.shape == (4, 4) and buffer.drained == 2
    assert buffer.lookup_received(200 * MS) == (None, 'wait'), 'not received: still waits'


def test_nearest_pose_takes_the_exact_stamp_else_the_nearest_within_the_tolerance():
    # Seeded random stamps and queries; the scan over all poses (numpy's argmin, the first of
    # equally near) is the reference. Most queries are exact stamps (as in the graph).
    rng = np.random.default_rng(5)
    reached = {'exact': 0, 'nearest': 0, 'none': 0}
    for _ in range(300):
        stamps = [int(s) for s in rng.choice(10 ** 6, size=int(rng.integers(1, 20)),
                                             replace=False)]
        poses = {s: np.eye(4) * (k + 1) for k, s in enumerate(stamps)}
        exact = bool(rng.random() < 0.5)
        stamp = int(rng.choice(stamps)) if exact else int(rng.integers(-1000, 10 ** 6 + 1000))
        tolerance = int(rng.integers(0, 200_000))
        gaps = np.abs(np.array(stamps) - stamp)
        k = int(np.argmin(gaps))
        expected = None if gaps[k] > tolerance else (stamps[k], poses[stamps[k]])
        found = nearest_pose(poses, stamp, tolerance)
        if expected is None:
            assert found is None
            reached['none'] += 1
        else:
            assert found[0] == expected[0] and found[1] is expected[1]
            reached['exact' if gaps[k] == 0 else 'nearest'] += 1
    print('nearest_pose cases reached: %s of 300' % reached)
    assert min(reached.values()) >= 30
    # Of two equally near, the first received; an empty buffer has none.
    assert nearest_pose({10: 'a', 30: 'b'}, 20, 10) == (10, 'a')
    assert nearest_pose({30: 'b', 10: 'a'}, 20, 10) == (30, 'b')
    assert nearest_pose({}, 20, 10) is None
