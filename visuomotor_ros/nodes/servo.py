"""The servo node: exploration motions for the learner, and visual servoing to a taught view.

Modes (parameter ``mode``, live): ``idle`` sends nothing; ``explore`` sends
excitation motions around a home pose (:class:`visuomotor_ros.servoing.Explorer`),
the next one when the bridge reports the previous one reached (or after a
timeout); ``servo`` drives the stereo features to the goal features: from the
learner's parameters of the current states, ``solve_transform`` gives H
(Sec. VI) and the hand's goal ``^B E_S @ inv(H)``, step-limited, goes out on
``goal_pose``; it repeats after each motion, once features taken after it
arrived, until the image error is below ``tolerance``.

It holds (sends nothing, says why on ``servo/status`` and in a rate-limited
log) when features are missing or older than ``feature_timeout`` (node clock,
i.e. simulated time), when the confidence of the current states is below
``confidence_threshold``, or when the solve is degenerate. Topics, parameters
and services are documented in the README section "The node graph".
"""

from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from visuomotor_ros.conversions import (nanoseconds_from_stamp, pose_stamped_from_transform,
                                        stamp_from_nanoseconds, transform_from_pose)
from visuomotor_ros.interfaces import features_from_message, PARAMETERS, table_from_message
from visuomotor_ros.nodes.common import (add_validation, declare_params, param, RateLimitedLogger,
                                         run, updated)
from visuomotor_ros.nodes.learner import KinematicsParams, PoseBuffer
from visuomotor_ros.servoing import Explorer, HOLD_REASONS, servo_step
from visuomotor_ros.core.solver import LOSSES

MODES = ('idle', 'explore', 'servo')
#: Holds that are part of normal operation (not logged as warnings).
QUIET_HOLDS = ('idle', 'moving', 'settling', 'converged')


def _pose_values(values):
    if values and (len(values) != 7 or not all(np.isfinite(v) for v in values)):
        return 'give x, y, z, qx, qy, qz, qw (7 finite values) or nothing'
    return ''


def format_stamp(stamp):
    """Return a stamp as ``'sec.nanosec'`` (the bridge's ``goal_stamp`` key)."""
    return '%d.%09d' % (stamp.sec, stamp.nanosec)


def parameters_from_message(message):
    """Return ``{target_id: (state (4,), confidence, theta (2, 36))}`` of a PARAMETERS table."""
    ids, values = table_from_message(message, PARAMETERS)
    table = {}
    for i, row in zip(ids.tolist(), values):
        theta = np.stack([row[9:45], row[45:81]])
        table[int(i)] = (row[:4].copy(), float(row[4]), theta)
    return table


@dataclass(frozen=True)
class ServoParams(KinematicsParams):
    """The servo node's parameters (the hand pose source is the learner's, same names)."""

    mode: str = param('idle', "'idle': send nothing; 'explore': excitation motions around "
                      "the home pose; 'servo': drive the features to the goal", choices=MODES,
                      read_only=False)
    features_topic: str = param('features', 'input: STEREO_FEATURES PointCloud2')
    parameters_topic: str = param('visuomotor/parameters', "input: the learner's PARAMETERS")
    goal_features_topic: str = param('goal_features', 'input: goal STEREO_FEATURES')
    goal_topic: str = param('goal_pose', 'output: Cartesian hand goal (PoseStamped, '
                            'base_frame)')
    motion_status_topic: str = param('motion_status', "input: the robot's DiagnosticStatus "
                                     '(state reached / unreachable / rejected, goal_stamp)')
    status_topic: str = param('servo/status', 'output: DiagnosticStatus of the servo')
    tolerance: float = param(1.0, 'image error (mean absolute, px) under which the servo '
                             'stops', 0.001, 100.0, read_only=False)
    confidence_threshold: float = param(0.02, 'targets whose confidence (0..1) is below are '
                                        'not used; fewer than min_targets: hold', 0.0, 1.0,
                                        read_only=False)
    min_targets: int = param(3, 'targets needed by the solve', 3, 1000, read_only=False)
    feature_timeout: float = param(0.5, 'features older than this (s, node clock) stop the '
                                   'servo', 0.01, 60.0, read_only=False)
    max_translation: float = param(0.05, 'largest translation per servo step (m)', 0.001, 1.0,
                                   read_only=False)
    max_rotation: float = param(0.15, 'largest rotation per servo step (rad)', 0.001, 3.14,
                                read_only=False)
    loss: str = param('huber', 'loss of solve_transform on each target error', choices=LOSSES,
                      read_only=False)
    robust_scale: float = param(2.0, 'robust loss threshold (px)', 0.01, 1000.0,
                                read_only=False)
    motion_timeout: float = param(5.0, 'a motion not reported done after this (s) is given '
                                  'up', 0.1, 600.0, read_only=False)
    settle_time: float = param(0.0, 'after a motion, use only features stamped this much (s) '
                               'later', 0.0, 10.0, read_only=False)
    explore_max_rotation: float = param(0.3, 'largest rotation of an exploration motion '
                                        '(rad)', 0.0, 1.0, read_only=False)
    explore_max_translation: float = param(0.10, 'largest translation of an exploration '
                                           'motion (m)', 0.0, 0.5, read_only=False)
    explore_home_every: int = param(2, 'every n-th exploration goal is the home pose (0: '
                                    'never)', 0, 100)
    explore_dwell: float = param(0.3, 'time (s) the arm rests after each exploration motion',
                                 0.0, 60.0, read_only=False)
    explore_seed: int = param(0, 'seed of the exploration motions', 0, 2 ** 31 - 1)
    home_pose: tuple = param((), 'home of the exploration (x, y, z, qx, qy, qz, qw in '
                             'base_frame); empty: the hand pose when exploration starts',
                             check=_pose_values)
    control_period: float = param(0.05, 'period (s, node clock) of the control loop', 0.005,
                                  1.0)


class ServoNode(Node):
    """Explores for the learner or servos the features to a taught goal view."""

    def __init__(self, **kwargs):
        super().__init__('servo', **kwargs)
        self.params = declare_params(self, ServoParams)
        p = self.params
        self.log = RateLimitedLogger(self)
        self.features = None        # (stamp ns, {id: (4,)})
        self.parameters = None      # (stamp ns, {id: (state, confidence, theta)})
        self.goal = None
        self.motion = None          # (goal stamp key, sent at ns, kind)
        self.motion_done = None     # node time (ns) when the last motion ended
        self.last_goal_ns = -1
        self.explorer = None
        self.explore_view = None
        self.iteration = 0
        self.last = {'hold': 'idle', 'detail': '', 'error': float('nan'),
                     'residual': float('nan'), 'scale': 1.0, 'targets': 0, 'outcome': ''}
        add_validation(self, ServoParams)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.goal_pub = self.create_publisher(PoseStamped, p.goal_topic, 10)
        self.status_pub = self.create_publisher(DiagnosticStatus, p.status_topic, 10)
        self.poses = PoseBuffer(self, p, self.log)
        self.create_subscription(PointCloud2, p.features_topic, self._on_features,
                                 QoSProfile(depth=5))
        self.create_subscription(PointCloud2, p.parameters_topic, self._on_parameters,
                                 QoSProfile(depth=5))
        self.create_subscription(PointCloud2, p.goal_features_topic, self._on_goal_features,
                                 QoSProfile(depth=5))
        self.create_subscription(
            DiagnosticStatus, p.motion_status_topic, self._on_motion_status,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.create_service(Trigger, '~/capture_goal', self._on_capture_goal)
        self.create_timer(p.control_period, self._on_tick)
        self.get_logger().info('servo ready, mode %s' % p.mode)

    # -- inputs ------------------------------------------------------------------------------
    def _on_features(self, message):
        try:
            features = features_from_message(message)
        except ValueError as error:
            self.log.warn('rejected features', 'features rejected: %s' % error)
            return
        self.features = (nanoseconds_from_stamp(message.header.stamp), features)

    def _on_parameters(self, message):
        try:
            table = parameters_from_message(message)
        except ValueError as error:
            self.log.warn('rejected parameters', 'parameters rejected: %s' % error)
            return
        self.parameters = (nanoseconds_from_stamp(message.header.stamp), table)

    def _on_goal_features(self, message):
        try:
            goal = features_from_message(message)
        except ValueError as error:
            self.log.warn('rejected goals', 'goal features rejected: %s' % error)
            return
        self.set_goal(goal)

    def _on_capture_goal(self, request, response):
        now = self.get_clock().now().nanoseconds
        if self.features is None or now - self.features[0] > self.params.feature_timeout * 1e9:
            response.success = False
            response.message = 'no features newer than %g s to capture' % (
                self.params.feature_timeout)
            return response
        self.set_goal(self.features[1])
        response.success = True
        response.message = 'goal captured: %d targets at %d ns' % (len(self.goal),
                                                                   self.features[0])
        return response

    def set_goal(self, goal):
        """Take ``{id: (Lx, Ly, Rx, Ry)}`` as the goal view; restart the iteration count."""
        self.goal = {int(i): np.asarray(v, dtype=float).copy() for i, v in goal.items()}
        self.iteration = 0
        self.get_logger().info('goal view: %d targets' % len(self.goal))

    def _on_motion_status(self, message):
        if self.motion is None:
            return
        values = {kv.key: kv.value for kv in message.values}
        if values.get('goal_stamp') != self.motion[0]:
            return
        state = values.get('state', message.message)
        if state in ('reached', 'unreachable', 'rejected'):
            if state != 'reached':
                self.log.warn('failed motions', '%s goal %s: %s' % (
                    self.motion[2], self.motion[0], values.get('reason', '')))
            self.last['outcome'] = state
            self._motion_ended()

    def _apply_parameters(self, parameters):
        old_mode = self.params.mode
        self.params = updated(self.params, parameters)
        if self.params.mode != old_mode:
            self.explorer = None
            if self.motion is not None:  # its goal may be replaced: do not wait for it
                self._motion_ended()
            self.iteration = 0
            self.get_logger().info('mode %s -> %s' % (old_mode, self.params.mode))

    # -- control -----------------------------------------------------------------------------
    def _motion_ended(self):
        self.motion = None
        self.motion_done = self.get_clock().now().nanoseconds

    def _on_tick(self):
        now = self.get_clock().now().nanoseconds
        mode = self.params.mode
        if mode == 'idle':
            self._hold('idle')
        elif self.motion is not None:
            if now - self.motion[1] > self.params.motion_timeout * 1e9:
                self.log.warn('motion timeouts', '%s goal %s not done after %g s; going on'
                              % (self.motion[2], self.motion[0], self.params.motion_timeout))
                self.last['outcome'] = 'timeout'
                self._motion_ended()
            else:
                self._hold('moving')
        elif mode == 'explore':
            self._explore(now)
        else:
            self._servo(now)
        self._publish_status()

    def _fresh(self, stamp, now):
        return now - stamp <= self.params.feature_timeout * 1e9

    def _explore(self, now):
        p = self.params
        if self.explorer is None:
            if p.home_pose:
                home = transform_from_pose(_pose_message(p.home_pose))
            else:
                newest = self.poses.newest()
                if newest is None:
                    return self._hold('no_pose')
                home = newest[1]
            self.explorer = Explorer(home, p.explore_max_rotation, p.explore_max_translation,
                                     p.explore_seed, p.explore_home_every)
            self.explore_view = None
        elif self.motion_done is not None:
            if now - self.motion_done < p.explore_dwell * 1e9:
                return self._hold('settling')
            if self.features is None or not self._fresh(self.features[0], now):
                return self._hold('stale_features' if self.features else 'no_features')
            seen = set(self.features[1])
            if self.explorer.last_was_home:
                self.explore_view = seen
            elif self.explore_view is not None:
                self.explorer.report(self.explore_view <= seen)
        self._send(self.explorer.next_goal(), 'exploration', now)
        self._hold('moving')

    def _servo(self, now):
        p = self.params
        if self.goal is None:
            return self._hold('no_goal')
        if self.features is None:
            return self._hold('no_features')
        if not self._fresh(self.features[0], now):
            return self._hold('stale_features', 'newest features are %.3f s old'
                              % ((now - self.features[0]) / 1e9))
        after = -1 if self.motion_done is None else self.motion_done + int(p.settle_time * 1e9)
        if self.parameters is None or not self._fresh(self.parameters[0], now):
            return self._hold('no_parameters')
        stamp, table = self.parameters
        if stamp <= after:
            return self._hold('settling')
        pose, status = self.poses.lookup(stamp)
        if pose is None:
            return self._hold('no_pose', 'no hand pose at %d ns (%s)' % (stamp, status))
        step = servo_step(pose, table, self.goal, p.tolerance, p.confidence_threshold,
                          p.max_translation, p.max_rotation, p.min_targets, p.loss,
                          p.robust_scale)
        self.last.update(error=step.error, residual=step.residual, scale=step.scale,
                         targets=step.targets)
        if step.hold:
            return self._hold(step.hold, step.detail)
        self.iteration += 1
        self._send(step.goal_pose, 'servo', now)
        self._hold('moving')

    def _send(self, pose, kind, now):
        stamp_ns = max(now, self.last_goal_ns + 1)
        self.last_goal_ns = stamp_ns
        stamp = stamp_from_nanoseconds(stamp_ns)
        self.goal_pub.publish(pose_stamped_from_transform(pose, stamp, self.params.base_frame))
        self.motion = (format_stamp(stamp), now, kind)

    def _hold(self, reason, detail=''):
        self.last['hold'], self.last['detail'] = reason, detail or HOLD_REASONS[reason]
        if reason not in QUIET_HOLDS:
            self.log.warn(reason, 'servo holds (%s mode): %s' % (
                self.params.mode, self.last['detail']))

    def status(self):
        """Return the servo's ``DiagnosticStatus``."""
        last, hold = self.last, self.last['hold']
        state = {'converged': 'converged', 'moving': 'moving', 'settling': 'moving',
                 'idle': 'idle'}.get(hold, 'holding')
        values = {
            'mode': self.params.mode, 'state': state, 'hold': hold, 'reason': last['detail'],
            'image_error_px': '%.4f' % last['error'], 'iteration': self.iteration,
            'residual_px': '%.4f' % last['residual'], 'step_scale': '%.3f' % last['scale'],
            'targets': last['targets'], 'goal_targets': len(self.goal or ()),
            'last_motion': last['outcome'],
            'explore_motions': self.explorer.count if self.explorer else 0,
            'explore_rejected': self.explorer.rejected if self.explorer else 0,
        }
        level = DiagnosticStatus.OK if state != 'holding' else DiagnosticStatus.WARN
        name = '%s: visual servo' % self.get_fully_qualified_name()
        return DiagnosticStatus(level=level, name=name, message=state, hardware_id='visuomotor',
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_status(self):
        self.status_pub.publish(self.status())


def _pose_message(values):
    pose = PoseStamped().pose
    pose.position.x, pose.position.y, pose.position.z = values[:3]
    o = pose.orientation
    o.x, o.y, o.z, o.w = values[3:]
    return pose


def main(args=None):
    """Run the servo until SIGINT; exit code 2 if a parameter is refused at start-up."""
    run(ServoNode, args)


if __name__ == '__main__':
    main()
