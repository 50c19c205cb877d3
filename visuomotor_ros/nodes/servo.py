"""The servo node: exploration motions for the learner, and visual servoing to a taught view.

Modes (parameter ``mode``, live): ``idle`` sends nothing; ``explore`` sends
excitation motions around a home pose (:class:`visuomotor_ros.servoing.Explorer`),
the next one when the bridge reports the previous one reached (or after a
timeout); ``servo`` drives the stereo features to the goal features: from the
learner's parameters of the current states, ``solve_transform`` gives H
(Sec. VI) and the hand's goal ``^B E_S @ inv(H)``, step-limited, goes out on
``goal_pose``; it repeats after each motion, once features taken after it
arrived, until the image error is below ``tolerance``.

Convergence is robust (:func:`visuomotor_ros.servoing.convergence`): the
servo is at its goal when the *inlier* targets (within ``outlier_threshold``
or three times the median error) are within ``tolerance`` on average; the
outliers (a mis-tracked target, a wrong id) are reported on ``servo/status``
(``outliers``: ``id:px`` pairs) and ignored. Converged is a state: it is held,
sending nothing and needing neither parameters nor hand poses, until the
inliers' features move away from where they converged by more than
``tolerance`` (then the servo steps again).

It holds (sends nothing, says why on ``servo/status`` and in a rate-limited
log) when features are missing or older than ``feature_timeout`` (node clock,
i.e. simulated time), when the confidence of the current states is below
``confidence_threshold``, or when the solve is degenerate. Waits that are part
of normal operation (no features or parameters yet, a confidence still too low,
a hand pose not yet received for the parameters' stamp) are logged at level info, not as
warnings, and counted (``servo/status`` and ``/diagnostics``). Topics, parameters
and services are documented in the README section "The node graph".

Bad input never stops the node: a malformed table, NaN/Inf, coordinates outside
the images, duplicate ids, a wrong frame, a stale, future or out-of-order stamp
is dropped with a rate-limited warning and counted (the counters are values of
``servo/status``). The node clock going back (the simulation restarted) forgets
the features, parameters, poses and the motion in flight, keeping the goal view
and the exploration's home. Goals the robot refuses (unreachable, rejected,
timed out) back off exponentially. Goals leave the node only within the
per-step limits and, in servo mode, clamped into the workspace box (exploration
goals outside it are refused and the next one drawn).
"""

from dataclasses import dataclass
from typing import ClassVar

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from visuomotor_ros.conversions import (nanoseconds_from_stamp, pose_stamped_from_transform,
                                        stamp_from_nanoseconds, transform_from_pose)
from visuomotor_ros.core.geometry import rotation_angle
from visuomotor_ros.core.solver import LOSSES
from visuomotor_ros.interfaces import (corner_refusal, features_from_message, format_stamp,
                                       parameters_from_message, pose_values_refusal,
                                       predicted_after, SERVO_PREDICTION, table_message)
from visuomotor_ros.nodes.common import (param, PARAMETERS_REFUSED, RateLimitedLogger, run,
                                         SpecParameters, updated, workspace_refusal)
from visuomotor_ros.nodes.poses import KinematicsParams, PoseBuffer
from visuomotor_ros.servoing import (backoff_delay, clamp_to_workspace,
                                     convergence, converged_detail, Explorer, format_outliers,
                                     HOLD_REASONS, in_box, moved_away, servo_step,
                                     WORKSPACE_MAX, WORKSPACE_MIN)

MODES = ('idle', 'explore', 'servo')
#: Holds that are part of normal operation (not logged as warnings).
QUIET_HOLDS = ('idle', 'moving', 'settling', 'converged')
#: Waits of normal operation: logged at level info (rate-limited) and counted.
WAIT_HOLDS = ('no_features', 'no_parameters', 'low_confidence', 'pose_wait')
#: Counted events: ``{kind of the rate-limited log: key in servo/status}``, 0 until it
#: happens. Keys name what was counted, then what happened to it (as in every node); the
#: waits are counted under the name of their hold.
COUNTERS = {'rejected features': 'features_rejected',
            'rejected parameters': 'parameter_tables_rejected',
            'rejected goal features': 'goal_features_rejected',
            'poses_rejected': 'poses_rejected',
            'wrong frame': 'messages_wrong_frame', 'stale messages': 'messages_stale',
            'future stamps': 'messages_future_stamp', 'out of order': 'messages_out_of_order',
            'empty features': 'features_empty', 'time jumps': 'time_jumps',
            PARAMETERS_REFUSED: PARAMETERS_REFUSED, 'failed motions': 'motions_failed',
            'motion timeouts': 'motions_timed_out', 'workspace clamped': 'goals_clamped',
            'workspace refused': 'goals_outside_workspace',
            'low_confidence': 'low_confidence', 'no_features': 'no_features',
            'no_parameters': 'no_parameters', 'pose_wait': 'pose_wait'}
#: Exploration goals drawn per control tick at most when they fall outside the workspace.
EXPLORE_DRAWS = 10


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
    features_frame: str = param('left_camera_optical', 'frame id the features, parameters and '
                                'goal features must carry (the left image frame); other '
                                "frames are refused; '' accepts any")
    image_width: int = param(640, 'image width (px): features, parameter states and goal '
                             'features outside the images are refused', 16, 8192)
    image_height: int = param(480, 'image height (px)', 16, 8192)
    tolerance: float = param(1.0, 'image error (mean absolute over the inlier targets, px) '
                             'under which the servo stops; it servos again when the features '
                             'move away by more than this', 0.001, 100.0, read_only=False)
    outlier_threshold: float = param(5.0, 'a target whose mean absolute error (px) exceeds '
                                     'this and three times the median over the targets is an '
                                     'outlier: ignored by the stop rule, reported on '
                                     'servo/status', 0.01, 1000.0, read_only=False)
    confidence_threshold: float = param(0.02, "targets whose confidence (the learner's "
                                        'Confidence.value: min over cameras of coverage / '
                                        '(1 + sigma_px^2), 0..1) is below are not used; fewer '
                                        'than min_targets: hold low_confidence, no command',
                                        0.0, 1.0, read_only=False)
    min_targets: int = param(3, 'targets needed by the solve', 3, 1000, read_only=False)
    feature_timeout: float = param(0.5, 'features or parameters older than this (s, node '
                                   'clock) stop the servo; those stamped this much ahead of '
                                   'the clock are refused', 0.01, 60.0, read_only=False)
    max_translation: float = param(0.05, 'largest translation per servo step (m); a longer '
                                   'step is scaled down (clamped), keeping its direction',
                                   0.001, 1.0, read_only=False)
    max_rotation: float = param(0.15, 'largest rotation per servo step (rad); a larger step '
                                'is scaled down (clamped), keeping its direction', 0.001, 3.14,
                                read_only=False)
    workspace_min: tuple = param(WORKSPACE_MIN, 'lower corner (x, y, z in base_frame, m) of '
                                 "the box the hand frame's origin must stay in: servo goals "
                                 'are clamped into it, exploration goals outside it refused',
                                 check=corner_refusal, read_only=False)
    workspace_max: tuple = param(WORKSPACE_MAX, 'upper corner (x, y, z in base_frame, m) of '
                                 'the workspace box', check=corner_refusal, read_only=False)
    loss: str = param('cauchy', 'loss of solve_transform on each target error (cauchy '
                      'rejects a target mis-tracked by tens of px, huber only gross outliers: '
                      'see the README servo benchmark)', choices=LOSSES,
                      read_only=False)
    robust_scale: float = param(2.0, 'robust loss threshold (px)', 0.01, 1000.0,
                                read_only=False)
    motion_timeout: float = param(5.0, 'a motion not reported done after this (s) is given '
                                  'up', 0.1, 600.0, read_only=False)
    retry_backoff: float = param(0.5, 'after n goals refused in a row (unreachable, rejected, '
                                 'timed out) wait retry_backoff * 2^(n-1) s before the next '
                                 '(0: no wait)', 0.0, 60.0, read_only=False)
    retry_backoff_max: float = param(8.0, 'longest wait (s) between refused goals', 0.0,
                                     600.0, read_only=False)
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
                             check=pose_values_refusal)
    control_period: float = param(0.05, 'period (s, node clock) of the control loop', 0.005,
                                  1.0)
    diagnostics_period: float = param(1.0, 'seconds (node clock) between two copies of the '
                                      'status on /diagnostics', 0.05, 60.0)

    combinations: ClassVar[dict] = {
        **KinematicsParams.combinations,
        'workspace_min < workspace_max on every axis': workspace_refusal}


class ServoNode(SpecParameters, Node):
    """Explores for the learner or servos the features to a taught goal view."""

    def __init__(self, **kwargs):
        super().__init__('servo', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(ServoParams)
        p = self.params
        self.features = None        # (stamp ns, {id: (4,)})
        self.parameters = None      # (stamp ns, {id: (state, confidence, theta)})
        self.goal = None
        self.motion = None          # (goal stamp key, sent at ns, kind)
        self.motion_done = None     # node time (ns) when the last motion ended
        self.last_goal_ns = -1
        self.sent_goal = None       # the last goal pose sent (4, 4)
        self.clock_ns = None        # the node clock at the last callback (time jumps)
        self.latest = {}            # newest accepted stamp per input (out-of-order stamps)
        self.failures = 0           # goals refused in a row (backoff)
        self.explorer = None
        self.explore_view = None
        self.iteration = 0
        self.converged = None       # (features {id: (4,)}, inlier ids) while converged
        self.last_diagnostics_ns = None
        self.last = {'hold': 'idle', 'detail': '', 'error': float('nan'),
                     'residual': float('nan'), 'scale': 1.0, 'targets': 0, 'outcome': '',
                     'outcome_reason': '', 'outliers': {}, 'inliers': 0}
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.goal_pub = self.create_publisher(PoseStamped, p.goal_topic, 10)
        self.status_pub = self.create_publisher(DiagnosticStatus, p.status_topic, 10)
        self.predicted_pub = self.create_publisher(PointCloud2, 'servo/predicted', 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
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
        self.tick_timer = self.create_timer(p.control_period, self._on_tick)
        self.get_logger().info('servo ready, mode %s' % p.mode)

    # -- parameters ---------------------------------------------------------------------------
    def _apply_parameters(self, parameters):
        old_mode = self.params.mode
        self.params = updated(self.params, parameters)
        if self.params.mode != old_mode:
            self.explorer = None
            if self.motion is not None:  # its goal may be replaced: do not wait for it
                self._motion_ended()
            self.iteration = 0
            self.failures = 0
            self.converged = None
            self.get_logger().info('mode %s -> %s' % (old_mode, self.params.mode))

    # -- time --------------------------------------------------------------------------------
    def _now(self):
        """Return the node clock (ns); forget the old timeline if it went back."""
        now = self.get_clock().now().nanoseconds
        if self.clock_ns is not None and now < self.clock_ns:
            self._time_jump(now)
        self.clock_ns = now
        return now

    def _time_jump(self, now):
        self.log.warn('time jumps', 'the clock went back %.3f s (the simulation restarted?): '
                      'features, parameters, hand poses and the motion in flight are '
                      'forgotten' % ((self.clock_ns - now) / 1e9))
        self.features = self.parameters = None
        self.motion = self.motion_done = None
        self.last_goal_ns = -1
        self.latest.clear()
        self.failures = 0
        self.poses.forget_after(now)  # poses of the old timeline

    def _admit(self, kind, message):
        """Return the stamp (ns) of ``message`` if its frame and stamp are acceptable, else None.

        ``kind`` names the input ('features', 'parameters') for the out-of-order check.
        """
        now = self._now()
        p = self.params
        stamp = nanoseconds_from_stamp(message.header.stamp)
        frame = message.header.frame_id
        if p.features_frame and frame != p.features_frame:
            self.log.warn('wrong frame', '%s in frame %r refused, expected %r'
                          % (kind, frame, p.features_frame))
            return None
        timeout = int(p.feature_timeout * 1e9)
        if stamp > now + timeout:
            self.log.warn('future stamps', '%s stamped %.3f s ahead of the clock refused'
                          % (kind, (stamp - now) / 1e9))
            return None
        if now - stamp > timeout:
            self.log.warn('stale messages', '%s %.3f s old refused (feature_timeout %g s)'
                          % (kind, (now - stamp) / 1e9, p.feature_timeout))
            return None
        if stamp < self.latest.get(kind, -1):
            self.log.warn('out of order', '%s stamped %.3f s before the previous ones refused'
                          % (kind, (self.latest[kind] - stamp) / 1e9))
            return None
        self.latest[kind] = stamp
        return stamp

    # -- inputs ------------------------------------------------------------------------------
    def _on_features(self, message):
        p = self.params
        try:
            features = features_from_message(message, p.image_width, p.image_height)
        except ValueError as error:
            self.log.warn('rejected features', 'features rejected: %s' % error)
            return
        stamp = self._admit('features', message)
        if stamp is None:
            return
        if not features:
            self.log.warn('empty features', 'features without any target')
        self.features = (stamp, features)

    def _on_parameters(self, message):
        p = self.params
        try:
            table = parameters_from_message(message, p.image_width, p.image_height)
        except ValueError as error:
            self.log.warn('rejected parameters', 'parameters rejected: %s' % error)
            return
        stamp = self._admit('parameters', message)
        if stamp is None:
            return
        self.parameters = (stamp, table)
        # Event-driven: decide at once (the tick stays for timeouts, holds and status).
        if p.mode == 'servo' and self.motion is None:
            self._servo(self.clock_ns)

    def _on_goal_features(self, message):
        p = self.params
        try:
            goal = features_from_message(message, p.image_width, p.image_height)
            if p.features_frame and message.header.frame_id != p.features_frame:
                self.log.warn('wrong frame', 'goal features in frame %r refused, expected %r'
                              % (message.header.frame_id, p.features_frame))
                return
            if not goal:
                raise ValueError('no target in the goal view')
        except ValueError as error:
            self.log.warn('rejected goal features', 'goal features rejected: %s' % error)
            return
        self.set_goal(goal)

    def _on_capture_goal(self, request, response):
        now = self._now()
        if self.features is None or not self.features[1] or not self._fresh(
                self.features[0], now):
            response.success = False
            response.message = 'no features with targets newer than %g s to capture' % (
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
        self.converged = None
        self.get_logger().info('goal view: %d targets' % len(self.goal))

    def _on_motion_status(self, message):
        self._now()
        if self.motion is None:
            return
        values = {kv.key: kv.value for kv in message.values}
        if values.get('goal_stamp') != self.motion[0]:
            return
        state = values.get('state', message.message)
        if state in ('reached', 'unreachable', 'rejected', 'preempted'):
            reason = values.get('reason', '')
            if state in ('unreachable', 'rejected'):
                self.failures += 1
                self.log.warn('failed motions', '%s goal %s %s: %s' % (
                    self.motion[2], self.motion[0], state, reason))
            elif state == 'reached':
                self.failures = 0
            self.last['outcome'], self.last['outcome_reason'] = state, reason
            self._motion_ended()

    # -- control -----------------------------------------------------------------------------
    def _motion_ended(self):
        self.motion = None
        self.motion_done = self.get_clock().now().nanoseconds

    def _on_tick(self):
        now = self._now()
        mode = self.params.mode
        if mode == 'idle':
            self._hold('idle')
        elif self.motion is not None:
            if now - self.motion[1] > self.params.motion_timeout * 1e9:
                self.log.warn('motion timeouts', '%s goal %s not done after %g s; going on'
                              % (self.motion[2], self.motion[0], self.params.motion_timeout))
                self.last['outcome'], self.last['outcome_reason'] = 'timeout', ''
                self.failures += 1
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

    def _backing_off(self, now):
        """Hold 'backoff' (and return True) while the wait after refused goals lasts."""
        p = self.params
        delay = backoff_delay(self.failures, p.retry_backoff, p.retry_backoff_max)
        if not delay or self.motion_done is None:
            return False
        left = delay - (now - self.motion_done) / 1e9
        if left <= 0.0:
            return False
        self._hold('backoff', '%d goals refused in a row (last %s: %s); next in %.2f s' % (
            self.failures, self.last['outcome'], self.last['outcome_reason'], left))
        return True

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
            if self._backing_off(now):
                return
            if self.features is None or not self._fresh(self.features[0], now):
                return self._hold('stale_features' if self.features else 'no_features')
            seen = set(self.features[1])
            if self.last['outcome'] in ('unreachable', 'rejected'):
                pass  # the arm did not move: nothing to learn about the motion's size
            elif self.explorer.last_was_home:
                self.explore_view = seen
            elif self.explore_view is not None:
                self.explorer.report(self.explore_view <= seen)
        for _ in range(EXPLORE_DRAWS):
            goal = self.explorer.next_goal()
            if in_box(goal[:3, 3], p.workspace_min, p.workspace_max):
                self._send(goal, 'exploration', now)
                return self._hold('moving')
            self.log.warn('workspace refused', 'exploration goal at %s outside the workspace '
                          'box %s..%s refused' % (np.round(goal[:3, 3], 3).tolist(),
                                                  list(p.workspace_min), list(p.workspace_max)))
        self._hold('workspace', 'the last %d exploration goals lay outside the workspace box'
                   % EXPLORE_DRAWS)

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
        if self._hold_converged(after):
            return
        if self.parameters is None or not self._fresh(self.parameters[0], now):
            return self._hold('no_parameters')
        stamp, table = self.parameters
        if stamp <= after:
            return self._hold('settling')
        if self._backing_off(now):
            return
        pose, status = self.poses.lookup(stamp)
        if pose is None:
            return self._hold('pose_wait' if status == 'wait' else 'no_pose',
                              'no hand pose at %d ns (%s)' % (stamp, status))
        step = servo_step(pose, table, self.goal, p.tolerance, p.confidence_threshold,
                          p.max_translation, p.max_rotation, p.min_targets, p.loss,
                          p.robust_scale, p.outlier_threshold)
        self.last.update(error=step.error, residual=step.residual, scale=step.scale,
                         targets=step.targets, outliers=step.outliers,
                         inliers=len(step.inliers))
        if step.hold == 'converged':
            return self._enter_converged({i: table[i][0] for i in step.inliers}, step.detail)
        if step.hold:
            return self._hold(step.hold, step.detail)
        goal, clamped = clamp_to_workspace(pose, step.goal_pose, p.workspace_min,
                                           p.workspace_max, p.max_translation, p.max_rotation)
        if clamped:
            D = np.linalg.solve(pose, goal)
            if np.linalg.norm(D[:3, 3]) < 1e-4 and rotation_angle(D[:3, :3]) < 1e-4:
                return self._hold('workspace', 'the step leads out of the workspace box '
                                  '%s..%s' % (list(p.workspace_min), list(p.workspace_max)))
            self.log.warn('workspace clamped', 'servo goal clamped into the workspace box')
        self.iteration += 1
        self._send(goal, 'servo', now)
        self._publish_predicted(stamp, table, np.linalg.solve(pose, goal))
        self._hold('moving')

    def _publish_predicted(self, stamp, table, motion):
        """Publish the goal and the features predicted after ``motion``, if anyone listens."""
        if self.predicted_pub.get_subscription_count():
            ids, rows = predicted_after(table, self.goal, motion)
            self.predicted_pub.publish(table_message(SERVO_PREDICTION, ids, rows,
                                                     stamp_from_nanoseconds(stamp),
                                                     self.params.features_frame))

    def _hold_converged(self, after):
        """Hold 'converged' (and return True) while the features stay where they converged.

        Entered from features taken after the last motion (``after``, ns) that
        meet the stop rule, or from the control step's verdict; left when the
        inliers' features move away by more than ``tolerance``.
        """
        p = self.params
        stamp, features = self.features
        if self.converged is not None:
            reference, inliers = self.converged
            if not moved_away(features, reference, inliers, p.tolerance):
                self._hold('converged', self.last['detail'] if self.last['hold'] == 'converged'
                           else '')
                return True
            self.get_logger().info('the features moved away from the converged view by more '
                                   'than %g px: servoing again' % p.tolerance)
            self.converged = None
            return False
        if stamp <= after:
            return False
        verdict = convergence(features, self.goal, p.tolerance, p.outlier_threshold,
                              p.min_targets)
        if not verdict.converged:
            return False
        self.last.update(error=verdict.error, outliers=verdict.outliers,
                         inliers=len(verdict.inliers), targets=0)
        self._enter_converged({i: features[i] for i in verdict.inliers},
                              converged_detail(verdict, p.tolerance))
        return True

    def _enter_converged(self, reference, detail):
        self.converged = ({i: np.asarray(v, float).copy() for i, v in reference.items()},
                          tuple(reference))
        self.get_logger().info('converged after %d steps: %s' % (self.iteration, detail))
        self._hold('converged', detail)

    def _send(self, pose, kind, now):
        stamp_ns = max(now, self.last_goal_ns + 1)
        self.last_goal_ns = stamp_ns
        stamp = stamp_from_nanoseconds(stamp_ns)
        self.goal_pub.publish(pose_stamped_from_transform(pose, stamp, self.params.base_frame))
        self.motion = (format_stamp(stamp), now, kind)
        self.sent_goal = pose

    def _hold(self, reason, detail=''):
        self.last['hold'], self.last['detail'] = reason, detail or HOLD_REASONS[reason]
        text = 'servo holds (%s mode): %s' % (self.params.mode, self.last['detail'])
        if reason in WAIT_HOLDS:
            self.log.info(reason, text)
        elif reason not in QUIET_HOLDS:
            self.log.warn(reason, text)

    def counters(self):
        """Return the counted events: ``{status key: count}`` (see :data:`COUNTERS`)."""
        counts = self.log.counts
        return {key: counts.get(kind, 0) for kind, key in COUNTERS.items()}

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
            'inliers': last['inliers'], 'outliers': format_outliers(last['outliers']),
            'last_motion': last['outcome'], 'last_motion_reason': last['outcome_reason'],
            'refused_in_a_row': self.failures,
            'explore_motions': self.explorer.count if self.explorer else 0,
            'explore_rejected': self.explorer.rejected if self.explorer else 0,
            'pose_buffer_length': len(self.poses.poses),
            'pose_buffer_capacity': self.params.pose_buffer,
            'poses_evicted': self.poses.evicted,
        }
        values.update(self.counters())
        warn = state == 'holding' and hold not in WAIT_HOLDS
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        name = '%s: visual servo' % self.get_fully_qualified_name()
        return DiagnosticStatus(level=level, name=name, message=state, hardware_id='visuomotor',
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_status(self):
        status = self.status()
        self.status_pub.publish(status)
        now = self.clock_ns
        if self.last_diagnostics_ns is None or now < self.last_diagnostics_ns or (
                now - self.last_diagnostics_ns >= self.params.diagnostics_period * 1e9):
            self.last_diagnostics_ns = now
            array = DiagnosticArray(status=[status])
            array.header.stamp = stamp_from_nanoseconds(now)
            self.diagnostics_pub.publish(array)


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
