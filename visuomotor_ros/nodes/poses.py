"""Hand poses on the ROS side: where they come from, and a buffer pairing them by stamp.

The learner, the servo and the visualizer take the hand pose ``^B E_S`` the
same way: forward kinematics of ``sensor_msgs/JointState`` with the DH table
given as parameters (:class:`KinematicsParams`, the same names in every
node), or a ``geometry_msgs/PoseStamped`` of the hand in ``base_frame``.
:func:`hand_pose_from_message` converts one message; :class:`PoseBuffer`
subscribes, keeps the recent poses by stamp and finds the one of a stamp.

An rclpy executor takes one message per subscription and wait: a node busy
for longer than a frame (the learner learning) would then take one pose per
frame while poses keep coming, so its poses lag the features by a growing
number of frames. :meth:`PoseBuffer.drain` (:func:`take_pending`) takes every
pose the subscription holds before a stamp is looked up.
"""

from dataclasses import dataclass
from typing import ClassVar

from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState

from visuomotor_ros.conversions import (InvalidMessage, nanoseconds_from_stamp,
                                        positions_from_joint_state, transform_from_pose_stamped)
from visuomotor_ros.core.kinematics import DHTable, forward_kinematics, WAM_DH
from visuomotor_ros.nodes.common import param, refusal_from

POSE_SOURCES = ('joint_states', 'pose')
#: Kinds of refused hand poses, counters ``poses_<kind>`` (``poses_rejected`` is their sum).
POSE_REJECTIONS = ('joint_count', 'joint_names', 'joint_limits', 'non_finite', 'quaternion',
                   'frame_id', 'layout', 'future_stamp')


def _finite(values):
    return '' if all(np.isfinite(v) for v in values) else 'values must be finite'


def dh_table_from_params(params):
    """Return the :class:`DHTable` of a :class:`KinematicsParams` (ValueError if inconsistent)."""
    try:
        return DHTable(a=tuple(params.dh_a), alpha=tuple(params.dh_alpha), d=tuple(params.dh_d),
                       offset=tuple(params.dh_offset), lower=tuple(params.joint_lower),
                       upper=tuple(params.joint_upper), base_height=params.base_height,
                       names=tuple(params.joint_names))
    except ValueError as error:
        raise ValueError('joint_names, dh_a, dh_alpha, dh_d, dh_offset, joint_lower, '
                         'joint_upper disagree: %s' % error) from None


#: Why the DH table of the values is inconsistent ('' if not): a check of combinations.
dh_refusal = refusal_from(dh_table_from_params)


@dataclass(frozen=True)
class KinematicsParams:
    """Where the hand pose comes from: FK of joint states (a DH table) or a pose topic."""

    pose_source: str = param('joint_states', "'joint_states': forward kinematics of the DH "
                             "table below; 'pose': a PoseStamped of the hand in base_frame",
                             choices=POSE_SOURCES)
    joint_states_topic: str = param('joint_states', 'JointState topic (pose_source '
                                    'joint_states)')
    pose_topic: str = param('ee_pose', 'hand pose topic (PoseStamped, pose_source pose)')
    base_frame: str = param('base_link', 'frame of hand poses (pose_source pose)')
    joint_names: tuple = param(WAM_DH.names, 'joint names of the DH rows, in order',
                               element=str)
    dh_a: tuple = param(WAM_DH.a, 'standard DH a per joint (m)', check=_finite)
    dh_alpha: tuple = param(WAM_DH.alpha, 'standard DH alpha per joint (rad)', check=_finite)
    dh_d: tuple = param(WAM_DH.d, 'standard DH d per joint (m)', check=_finite)
    dh_offset: tuple = param(WAM_DH.offset, 'standard DH theta offset per joint (rad)',
                             check=_finite)
    joint_lower: tuple = param(WAM_DH.lower, 'lower joint limits (rad)', check=_finite)
    joint_upper: tuple = param(WAM_DH.upper, 'upper joint limits (rad)', check=_finite)
    base_height: float = param(WAM_DH.base_height, 'height of the first joint frame above '
                               'the base frame (m)', -10.0, 10.0)
    pose_buffer: int = param(120, 'hand poses kept for pairing by stamp', 2, 10000)
    pair_tolerance: float = param(0.005, 'largest stamp difference (s) between features and '
                                  'the hand pose they are paired with', 0.0, 1.0)
    joint_limit_margin: float = param(0.05, 'joint states further than this (rad) outside '
                                      "the DH table's limits are refused", 0.0, 10.0)

    combinations: ClassVar[dict] = {
        'joint_names, dh_a, dh_alpha, dh_d, dh_offset, joint_lower, joint_upper: one entry '
        'per joint, joint_lower <= joint_upper': dh_refusal}


def hand_pose_from_message(message, dh, params):
    """Return the hand pose ``^B E_S`` (4, 4) of a ``JointState`` (FK) or ``PoseStamped``.

    Parameters
    ----------
    message : sensor_msgs.msg.JointState or geometry_msgs.msg.PoseStamped
    dh : DHTable
        Of ``params`` (:func:`dh_table_from_params`).
    params : KinematicsParams

    Raises
    ------
    visuomotor_ros.conversions.InvalidMessage
        A ``ValueError`` with the kind (one of :data:`POSE_REJECTIONS`).
    """
    if isinstance(message, JointState):
        q = positions_from_joint_state(message, dh.names, dh.lower, dh.upper,
                                       params.joint_limit_margin)
        return forward_kinematics(q, dh)
    return transform_from_pose_stamped(message, params.base_frame)


def take_pending(subscription, limit):
    """Return the messages ``subscription`` has received that no callback took yet, oldest first.

    The take rclpy's executors (and ``rclpy.wait_for_message``) make, here
    until the subscription's queue is empty or ``limit`` messages are taken.

    Parameters
    ----------
    subscription : rclpy.subscription.Subscription
        Its ``handle`` (a context manager with ``take_message(msg_type, raw)``,
        which returns ``(message, info)`` or None), ``msg_type`` and ``raw``.
    limit : int
        Most messages taken in one call (a flood cannot hold the caller).
    """
    messages = []
    with subscription.handle:
        while len(messages) < limit:
            taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
            if taken is None:
                break
            messages.append(taken[0])
    return messages


def next_paired(waiting, buffer):
    """Pop the oldest waiting frame once its hand pose is decided; None while it must wait.

    Parameters
    ----------
    waiting : collections.deque
        Frames ``(stamp_ns, ...)`` in stamp order, oldest first.
    buffer : PoseBuffer
        Its :meth:`PoseBuffer.lookup_received`: a frame whose pose is not
        stored yet first drains the buffer (takes every pose already
        received) and looks again.

    Returns
    -------
    tuple or None
        ``(frame, pose, status)`` with status 'ok' (pose (4, 4)) or 'missing'
        (no pose within the tolerance: the frame is unpaired); None when no
        frame waits or the oldest one still waits for its pose.
    """
    if not waiting:
        return None
    pose, status = buffer.lookup_received(waiting[0][0])
    if status == 'wait':
        return None
    return waiting.popleft(), pose, status


def nearest_pose(poses, stamp, tolerance):
    """Return ``(stamp, pose)`` of the pose nearest ``stamp`` (ns) within ``tolerance`` (ns).

    ``poses`` is ``{stamp ns: pose}`` in the order received; of two equally
    near, the first received. None when none is that near. A pose of exactly
    ``stamp`` (the bridge stamps a frame's pose and images alike) is found
    without a scan.
    """
    pose = poses.get(stamp)
    if pose is not None:
        return stamp, pose
    if not poses:
        return None
    nearest = min(poses, key=lambda s: abs(s - stamp))
    if abs(nearest - stamp) > tolerance:
        return None
    return nearest, poses[nearest]


class PoseBuffer:
    """Hand poses by stamp (ns), from joint states (FK) or pose messages, for pairing.

    At most ``params.pose_buffer`` poses are kept (the oldest evicted, counted
    in ``evicted``). :meth:`drain` stores the poses received but not yet taken
    by the executor (counted in ``drained``).

    Parameters
    ----------
    node : rclpy.node.Node
        Subscribes on it; ``on_pose(stamp_ns)`` is called after each pose is stored.
    params : KinematicsParams
    log : RateLimitedLogger
        Counts (and logs) rejected pose messages: as 'poses_rejected', or with
        ``detailed`` per kind as ``poses_<kind>`` (see :data:`POSE_REJECTIONS`).
    on_pose : callable, optional
    guard : TimeGuard, optional
        Checks each stamp (a jump back is the guard's owner's business, a
        stamp ahead of the clock is refused). Without it, a stamp older than
        every stored pose clears the buffer (time went back).
    detailed : bool
    """

    def __init__(self, node, params, log, on_pose=None, guard=None, detailed=False):
        self.params, self.log, self.on_pose = params, log, on_pose
        self.guard, self.detailed = guard, detailed
        self.dh = dh_table_from_params(params)
        self.poses = {}
        self.evicted = self.drained = 0
        if params.pose_source == 'joint_states':
            self.subscription = node.create_subscription(
                JointState, params.joint_states_topic, self._on_joints, QoSProfile(depth=50))
        else:
            self.subscription = node.create_subscription(
                PoseStamped, params.pose_topic, self._on_pose, QoSProfile(depth=50))

    def _refuse(self, kind, text):
        self.log.warn('poses_' + kind if self.detailed else 'poses_rejected', text)

    def _on_joints(self, message):
        self._take(message, 'joint states')

    def _on_pose(self, message):
        self._take(message, 'hand pose')

    def _take(self, message, what, notify=True):
        """Store the hand pose of ``message`` (refused and counted if invalid)."""
        try:
            pose = hand_pose_from_message(message, self.dh, self.params)
        except InvalidMessage as error:
            self._refuse(error.kind, '%s rejected: %s' % (what, error))
            return
        self._store(nanoseconds_from_stamp(message.header.stamp), pose, notify)

    def drain(self):
        """Store every pose the subscription received but no callback took yet; return how many.

        Call it before :meth:`lookup` in a callback that runs long or often:
        without it the executor hands over one pose per wait. ``on_pose`` is
        not called for these (the caller is about to look up).
        """
        what = 'joint states' if self.params.pose_source == 'joint_states' else 'hand pose'
        messages = take_pending(self.subscription, self.params.pose_buffer)
        for message in messages:
            self._take(message, what, notify=False)
        self.drained += len(messages)
        return len(messages)

    def _store(self, stamp, pose, notify=True):
        if self.guard is not None:
            if self.guard.check(stamp, 'poses') == 'future':
                self._refuse('future_stamp', 'hand pose at %d ns rejected: stamp ahead of the '
                             'clock (sent before a time jump?)' % stamp)
                return
        elif self.poses and stamp < min(self.poses):
            self.poses.clear()  # time went back (simulation restarted)
        self.poses[stamp] = pose
        while len(self.poses) > self.params.pose_buffer:
            del self.poses[min(self.poses)]
            self.evicted += 1
        if notify and self.on_pose is not None:
            self.on_pose(stamp)

    def before_first(self, stamp):
        """Return whether ``stamp`` (ns) is older than every pose received (none evicted yet).

        The pose of such a stamp never arrived: at start-up the pose
        subscription may match only after the first frames were sent.
        """
        return self.evicted == 0 and bool(self.poses) and stamp < min(self.poses)

    def forget_after(self, stamp):
        """Drop the poses stamped after ``stamp`` (ns), of a timeline the clock went back from."""
        for later in [s for s in self.poses if s > stamp]:
            del self.poses[later]

    def newest(self):
        """Return the newest stamp (ns) and pose (4, 4) as a pair, or None."""
        if not self.poses:
            return None
        stamp = max(self.poses)
        return stamp, self.poses[stamp]

    def lookup_received(self, stamp):
        """:meth:`lookup`; on 'wait' first :meth:`drain` the poses received, then look again.

        What a callback that needs the pose of ``stamp`` now calls: the pose
        may be in the subscription already, behind others the executor has not
        handed over (one per wait).
        """
        pose, status = self.lookup(stamp)
        if status == 'wait' and self.drain():
            pose, status = self.lookup(stamp)
        return pose, status

    def lookup(self, stamp):
        """Return the pose nearest ``stamp`` within the tolerance, and a status.

        ``status`` is 'ok', 'wait' (no pose that recent yet: it may still come)
        or 'missing' (poses around ``stamp`` exist, none close enough).
        """
        tolerance = int(self.params.pair_tolerance * 1e9)
        found = nearest_pose(self.poses, stamp, tolerance)
        if found is not None:
            return found[1], 'ok'
        if not self.poses or max(self.poses) < stamp + tolerance:
            return None, 'wait'
        return None, 'missing'
