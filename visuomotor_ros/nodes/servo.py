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

The node is plumbing: every decision above is made by the state machine of
:mod:`visuomotor_ros.servo_machine` (its states, input events and outputs, one
pure transition function ``step``); the callbacks turn messages into its events
and publish and log what it returns.
"""

from dataclasses import dataclass, replace
from typing import ClassVar

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from visuomotor_ros.conversions import (nanoseconds_from_stamp, pose_stamped_bytes,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core.solver import LOSSES
from visuomotor_ros.interfaces import (corner_refusal, features_from_message, PARAMETERS,
                                       parameters_from_message, pose_values_refusal,
                                       predicted_after, SERVO_PREDICTION, STEREO_FEATURES,
                                       table_message, unpack_table)
from visuomotor_ros.nodes.common import (param, PARAMETERS_REFUSED, RateLimitedLogger, run,
                                         SpecParameters, updated, workspace_refusal)
from visuomotor_ros.nodes.poses import KinematicsParams, PoseBuffer
# EXPLORE_DRAWS and WAIT_HOLDS are imported from here too.
from visuomotor_ros.servo_machine import (CaptureGoal, Clock, EXPLORE_DRAWS,  # noqa: F401
                                          FeaturesIn, GoalIn, HandPose, initial_state, Inputs,
                                          MotionReport, ParametersIn, ParametersSet, SetGoal,
                                          status_values, step, Tick, WAIT_HOLDS)
from visuomotor_ros.servoing import WORKSPACE_MAX, WORKSPACE_MIN

MODES = ('idle', 'explore', 'servo')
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


class StateView:
    """A field of the servo machine's state shown as the node's own attribute (``node.motion``).

    Reading gives the field of ``node.state``, setting replaces the state with
    the field changed (for tests and tools that look at or stage the servo).
    """

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, node, owner=None):
        return self if node is None else getattr(node.state, self.name)

    def __set__(self, node, value):
        node.state = replace(node.state, **{self.name: value})


class ServoNode(SpecParameters, Node):
    """Explores for the learner or servos the features to a taught goal view.

    The decisions are :func:`visuomotor_ros.servo_machine.step`'s: each callback
    turns its message into an event, steps the machine and publishes what it
    returns. The machine's state is ``state``; its fields can be read on the
    node (:class:`StateView`).
    """

    features = StateView()
    parameters = StateView()
    goal = StateView()
    motion = StateView()
    motion_done = StateView()
    last_goal_ns = StateView()
    sent_goal = StateView()
    failures = StateView()
    iteration = StateView()
    converged = StateView()

    def __init__(self, **kwargs):
        super().__init__('servo', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(ServoParams)
        p = self.params
        self.state = initial_state()
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.goal_pub = self.create_publisher(PoseStamped, p.goal_topic, 10)
        self.status_pub = self.create_publisher(DiagnosticStatus, p.status_topic, 10)
        self.predicted_pub = self.create_publisher(PointCloud2, 'servo/predicted', 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.poses = PoseBuffer(self, p, self.log)
        # Features and parameters are taken serialized: unpack_table reads a table without a
        # Python object per field (the parameters have 82).
        self.create_subscription(PointCloud2, p.features_topic, self._on_features,
                                 QoSProfile(depth=5), raw=True)
        self.create_subscription(PointCloud2, p.parameters_topic, self._on_parameters,
                                 QoSProfile(depth=5), raw=True)
        self.create_subscription(PointCloud2, p.goal_features_topic, self._on_goal_features,
                                 QoSProfile(depth=5))
        self.create_subscription(
            DiagnosticStatus, p.motion_status_topic, self._on_motion_status,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.create_service(Trigger, '~/capture_goal', self._on_capture_goal)
        self.tick_timer = self.create_timer(p.control_period, self._on_tick)
        self.get_logger().info('servo ready, mode %s' % p.mode)

    # -- the machine -------------------------------------------------------------------------
    def _now(self):
        """Return the node clock (ns), stepping the machine with it (a jump back forgets)."""
        now = self.get_clock().now().nanoseconds
        self._step(Clock(), now)
        return now

    def _step(self, event, now):
        """Step the machine with ``event`` at ``now`` (ns); carry out its output."""
        hand_pose, newest = HandPose(), None
        if isinstance(event, (Tick, ParametersIn)):
            stamp = event.stamp if isinstance(event, ParametersIn) else (
                self.state.parameters[0] if self.state.parameters else None)
            if stamp is not None:
                pose, status = self.poses.lookup_received(stamp)
                if status == 'missing' and self.poses.before_first(stamp):
                    # Start-up: the pose of a stamp older than the first one received never
                    # comes, and newer parameters follow; a wait (info), as in the learner.
                    status = 'wait'
                hand_pose = HandPose(pose, status)
            newest = self.poses.newest()
            newest = newest and newest[1]
        self.state, out = step(self.state, Inputs(event, now, self.params, hand_pose, newest))
        if out.forget_poses_after is not None:
            self.poses.forget_after(out.forget_poses_after)
        for line in out.logs:
            if not line.kind:
                self.get_logger().info(line.text)
            elif line.level == 'warn':
                self.log.warn(line.kind, line.text)
            else:
                self.log.info(line.kind, line.text)
        if out.command is not None:  # serialized here: publish takes the bytes as they are
            self.goal_pub.publish(pose_stamped_bytes(
                out.command.pose, stamp_from_nanoseconds(out.command.stamp_ns),
                self.params.base_frame))
        if out.prediction is not None:
            self._publish_predicted(out.prediction)
        if out.status is not None:
            self._publish_status(out.status, out.diagnostics, now)
        return out

    def _publish_predicted(self, prediction):
        """Publish the goal and the features predicted after the step, if anyone listens."""
        if self.predicted_pub.get_subscription_count():
            ids, rows = predicted_after(prediction.table, self.goal, prediction.motion)
            self.predicted_pub.publish(table_message(SERVO_PREDICTION, ids, rows,
                                                     stamp_from_nanoseconds(prediction.stamp),
                                                     self.params.features_frame))

    # -- inputs ------------------------------------------------------------------------------
    def _apply_parameters(self, parameters):
        old_mode = self.params.mode
        self.params = updated(self.params, parameters)
        self._step(ParametersSet(old_mode), self.get_clock().now().nanoseconds)

    def _on_features(self, message):
        p = self.params
        try:
            message = unpack_table(message, STEREO_FEATURES)   # a PointCloud2 or its bytes
            features = features_from_message(message, p.image_width, p.image_height)
        except ValueError as error:
            self.log.warn('rejected features', 'features rejected: %s' % error)
            return
        header = message.header
        self._step(FeaturesIn(nanoseconds_from_stamp(header.stamp), header.frame_id, features),
                   self._now())

    def _on_parameters(self, message):
        p = self.params
        try:
            message = unpack_table(message, PARAMETERS)        # a PointCloud2 or its bytes
            table = parameters_from_message(message, p.image_width, p.image_height)
        except ValueError as error:
            self.log.warn('rejected parameters', 'parameters rejected: %s' % error)
            return
        header = message.header
        self._step(ParametersIn(nanoseconds_from_stamp(header.stamp), header.frame_id, table),
                   self._now())

    def _on_goal_features(self, message):
        p = self.params
        try:
            goal = features_from_message(message, p.image_width, p.image_height)
        except ValueError as error:
            self.log.warn('rejected goal features', 'goal features rejected: %s' % error)
            return
        self._step(GoalIn(message.header.frame_id, goal), self.get_clock().now().nanoseconds)

    def _on_capture_goal(self, request, response):
        response.success, response.message = self._step(CaptureGoal(), self._now()).response
        return response

    def set_goal(self, goal):
        """Take ``{id: (Lx, Ly, Rx, Ry)}`` as the goal view; restart the iteration count."""
        self._step(SetGoal(goal), self.get_clock().now().nanoseconds)

    def _on_motion_status(self, message):
        now = self._now()
        values = {kv.key: kv.value for kv in message.values}
        self._step(MotionReport(values.get('goal_stamp'), values.get('state', message.message),
                                values.get('reason', '')), now)

    def _on_tick(self):
        self._step(Tick(), self._now())

    # -- status ------------------------------------------------------------------------------
    def counters(self):
        """Return the counted events: ``{status key: count}`` (see :data:`COUNTERS`)."""
        counts = self.log.counts
        return {key: counts.get(kind, 0) for kind, key in COUNTERS.items()}

    def status(self, status=None):
        """Return the ``DiagnosticStatus`` of the machine's ``status`` (default: as it is now)."""
        state, warn, values = status or status_values(self.state, self.params.mode)
        values = dict(values)
        values.update({'pose_buffer_length': len(self.poses.poses),
                       'pose_buffer_capacity': self.params.pose_buffer,
                       'poses_evicted': self.poses.evicted, 'poses_drained': self.poses.drained})
        values.update(self.counters())
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        name = '%s: visual servo' % self.get_fully_qualified_name()
        return DiagnosticStatus(level=level, name=name, message=state, hardware_id='visuomotor',
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_status(self, status, diagnostics, now):
        status = self.status(status)
        self.status_pub.publish(status)
        if diagnostics:
            array = DiagnosticArray(status=[status])
            array.header.stamp = stamp_from_nanoseconds(now)
            self.diagnostics_pub.publish(array)


def main(args=None):
    """Run the servo until SIGINT; exit code 2 if a parameter is refused at start-up."""
    run(ServoNode, args)


if __name__ == '__main__':
    main()
