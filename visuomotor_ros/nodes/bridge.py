"""The bridge node: the pybullet WAM world as a robot on a ROS 2 graph.

Drives simulated time: every tick advances the world by exactly one camera
period, then publishes ``/clock``, the joint states, the hand pose and both
cameras' images and CameraInfo, all with that one stamp. A steady wall timer
paces the ticks to ``real_time_factor`` (0 = as fast as possible): a tick
the host delayed by up to ``max_catch_up_frames`` periods publishes the
frames the timer skipped back to back (:func:`frames_due`), so that
simulated time keeps to the wall clock; a tick delayed by more publishes as
many and lets simulated time fall behind by the rest (``frames_behind`` in its
diagnostics) instead of dropping frames. Goals
(``geometry_msgs/PoseStamped`` of the hand in the base frame) are executed by
IK and a joint-space motion; the motion's status goes out as a
``diagnostic_msgs/DiagnosticStatus`` (layout in
:func:`visuomotor_ros.interfaces.status_message`).

Goals are checked before the IK runs: NaN/Inf, a quaternion off unit norm, a
frame other than ``base_frame``, a stamp more than ``max_goal_age`` away from
simulated time (stale, or from the future: a client still on the clock of a
previous run), a stamp not newer than the last accepted goal's (out of order),
or a hand position outside the workspace box are ``rejected`` with the reason;
an IK failure (out of reach, joint limits, table) is ``unreachable``. Each kind
is logged at most once per second and counted; the counters go out on
``/diagnostics`` once per simulated second.

Lens distortion: each camera's plumb_bob coefficients (``left_distortion``,
``right_distortion``: k1, k2, p1, p2, k3) and the unmodelled warp (``warp_px``)
are rendered (see :class:`visuomotor_ros.simulation.Lens`), go out in
CameraInfo (D; the warp cannot be expressed there) and may change live, like
the focal lengths and the grasp: the on-set callback refuses (and counts) a
lens that is invalid or not one-to-one over the image, the post-set callback
applies the change to the world at once.

Transport: each stereo frame is 1.8 MB at 640x480, more than Fast DDS's
default shared-memory segment (512 KB) holds; the launch files and the
repo's graph start the bridge with ``config/fastdds.xml`` (a 16 MB segment)
named in its environment unless the deployment names a profile of its own
(:func:`visuomotor_ros.launch_params.node_environment`). The node itself
never touches the environment.

Every parameter, topic and frame is documented in the README section
"Simulation and the bridge node".
"""

from dataclasses import dataclass, replace
from typing import ClassVar

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMessage
from sensor_msgs.msg import CameraInfo, Image, JointState

from visuomotor_ros.conversions import (camera_info_from_intrinsics, image_from_array,
                                        joint_state_from_positions, nanoseconds_from_stamp,
                                        pose_stamped_from_transform, stamp_from_nanoseconds,
                                        transform_from_pose_stamped)
from visuomotor_ros.core.kinematics import WAM_READY
from visuomotor_ros.interfaces import format_stamp, status_message
from visuomotor_ros.nodes.common import (live_names, param, PARAMETERS_REFUSED, RateLimitedLogger,
                                         refusal_from, run, SpecParameters, workspace_refusal)
from visuomotor_ros.servo_machine import goal_key
from visuomotor_ros.servoing import in_box, WORKSPACE_MAX, WORKSPACE_MIN
from visuomotor_ros.simulation import (CameraSpec, DISTORTION_LIMITS, Grasp, intrinsics_matrix,
                                       Lens, MAX_WARP_PX, NO_DISTORTION, RigSpec, SIDES,
                                       WamWorld, WARP_PHASES, WorldConfig)

#: Frames simulated time fell behind the wall clock by: owed by ticks later than the catch-up.
FRAMES_BEHIND = 'frames_behind'
#: Kind of the rate-limited line a tick logs when frames are lost (each such tick counted).
LATE_TICKS = 'late_ticks'
#: Counted events (kinds of the rate-limited log), published on /diagnostics under these
#: keys: every goal received, then each reason to refuse one, refused parameter changes,
#: and the frames simulated time fell behind by (not a refusal).
COUNTERS = ('goals_received', 'goals_invalid', 'goals_wrong_frame', 'goals_stale',
            'goals_future_stamp', 'goals_out_of_order', 'goals_outside_workspace',
            'goals_unreachable', PARAMETERS_REFUSED, FRAMES_BEHIND)


def grasp_from_params(params):
    """Return the :class:`Grasp` of ``params`` (ValueError: pan, tilt or offset invalid)."""
    return Grasp(params.grasp_pan, params.grasp_tilt, tuple(params.grasp_offset))


#: Why the grasp change is invalid ('' if valid): the check :class:`Grasp` makes (pan and
#: tilt within limits, an offset of 3 values with norm <= 0.1 m), a check of combinations.
grasp_refusal = refusal_from(grasp_from_params)


def lens_refusal(params):
    """Return why the lenses of ``params`` are invalid ('' if they are valid): a combination.

    The check :class:`WamWorld` makes when the lenses change: coefficients
    (length 5, finite, within :data:`DISTORTION_LIMITS`) and invertibility over the image.
    """
    for side in SIDES:
        focal_length = getattr(params, side + '_focal_length')
        try:
            Lens(intrinsics_matrix(focal_length, params.width, params.height),
                 (params.width, params.height), getattr(params, side + '_distortion'),
                 params.warp_px, WARP_PHASES[side])
        except (ValueError, TypeError) as error:
            return '%s lens (focal length %g px): %s' % (side, focal_length, error)
    return ''


#: ``additional_constraints`` of the lens distortion parameters.
DISTORTION_CONSTRAINTS = ('5 finite values, |k1|, |k2|, |k3| <= %g, |p1|, |p2| <= %g; the lens '
                          'must be one-to-one over the image'
                          % (DISTORTION_LIMITS[0], DISTORTION_LIMITS[2]))
WORKSPACE_CONSTRAINTS = '3 finite values; workspace_min < workspace_max'


@dataclass(frozen=True)
class BridgeParams:
    """The bridge's parameters, their defaults, ranges and descriptions (one spec)."""

    camera_rate: float = param(30.0, 'camera frame rate (Hz of simulated time); each frame '
                               'advances simulated time by 1 / camera_rate', 1.0, 120.0)
    real_time_factor: float = param(1.0, 'simulated seconds per wall-clock second the bridge '
                                    'aims for; 0 = as fast as possible', 0.0, 20.0,
                                    read_only=False)
    max_catch_up_frames: int = param(2, 'a tick delayed by the host publishes up to this many '
                                     'of the frames it owes at once (simulated time keeps to '
                                     'real_time_factor); the rest are lost and simulated time '
                                     'falls behind (frames_behind); 0: never catch up', 0, 10,
                                     read_only=False)
    width: int = param(640, 'image width (pixels)', 16, 4096)
    height: int = param(480, 'image height (pixels)', 16, 4096)
    left_focal_length: float = param(500.0, 'left camera focal length fx = fy (pixels)',
                                     20.0, 5000.0, read_only=False)
    right_focal_length: float = param(500.0, 'right camera focal length fx = fy (pixels)',
                                      20.0, 5000.0, read_only=False)
    left_distortion: tuple = param(NO_DISTORTION, 'left camera lens distortion, plumb_bob '
                                   '(k1, k2, p1, p2, k3) as in its CameraInfo D; all 0: a '
                                   'pinhole', read_only=False,
                                   constraints=DISTORTION_CONSTRAINTS)
    right_distortion: tuple = param(NO_DISTORTION, 'right camera lens distortion, plumb_bob '
                                    '(k1, k2, p1, p2, k3) as in its CameraInfo D; all 0: a '
                                    'pinhole', read_only=False,
                                    constraints=DISTORTION_CONSTRAINTS)
    warp_px: float = param(0.0, 'amplitude (px) of a smooth image warp both cameras add after '
                           'their plumb_bob distortion: an unmodelled distortion that '
                           'CameraInfo cannot express; 0: none', 0.0, MAX_WARP_PX,
                           read_only=False)
    noise_std: float = param(0.0, 'std of Gaussian pixel noise (grey levels)', 0.0, 64.0,
                             read_only=False)
    seed: int = param(0, 'seed of the pixel noise and of the IK restarts', 0, 2 ** 31 - 1)
    start_configuration: tuple = param(
        tuple(float(v) for v in WAM_READY),
        'initial joint positions J1..J7 (rad), within the joint limits; the ready pose',
        constraints='7 values within the WAM joint limits')
    velocity_limit: float = param(1.0, 'joint speed limit of the motions (rad/s, all joints)',
                                  0.05, 5.0)
    baseline: float = param(0.10, 'distance between the optical centres (m)', 0.01, 0.5)
    standoff: float = param(0.10, 'rig distance ahead of the flange along the tool axis (m)',
                            0.02, 0.5)
    toe_in: float = param(float(np.radians(3.0)), 'toe-in of each camera (rad)', -0.35, 0.35)
    tilt: float = param(float(np.radians(2.0)), 'downward pitch of both cameras (rad)',
                        -0.35, 0.35)
    grasp_pan: float = param(0.0, 'grasp change: pan of the rig about its vertical axis (rad)',
                             -0.5235987755982988, 0.5235987755982988, read_only=False)
    grasp_tilt: float = param(0.0, 'grasp change: tilt of the rig about its horizontal axis '
                              '(rad)', -0.5235987755982988, 0.5235987755982988,
                              read_only=False)
    grasp_offset: tuple = param((0.0, 0.0, 0.0), 'grasp change: shift of the rig (m, rig '
                                'frame: x right, y down, z forward), norm <= 0.1',
                                read_only=False, constraints='3 values, norm <= 0.1 m')
    base_frame: str = param('base_link', 'frame of the base (mounting plane); goals must use '
                            'it')
    hand_frame: str = param('hand', 'name of the hand frame (flange, DH frame 7) that ee_pose '
                            'and goal_pose place; no tf is published')
    left_frame: str = param('left_camera_optical', 'optical frame of the left camera')
    right_frame: str = param('right_camera_optical', 'optical frame of the right camera')
    left_image_topic: str = param('stereo/left/image_raw', 'left image topic (rgb8)')
    left_info_topic: str = param('stereo/left/camera_info', 'left CameraInfo topic')
    right_image_topic: str = param('stereo/right/image_raw', 'right image topic (rgb8)')
    right_info_topic: str = param('stereo/right/camera_info', 'right CameraInfo topic')
    joint_states_topic: str = param('joint_states', 'JointState topic')
    ee_pose_topic: str = param('ee_pose', 'ground-truth hand pose topic (PoseStamped)')
    goal_topic: str = param('goal_pose', 'Cartesian goal topic (PoseStamped, base frame)')
    status_topic: str = param('motion_status', 'motion status topic (DiagnosticStatus)')
    workspace_min: tuple = param(WORKSPACE_MIN, 'lower corner (x, y, z in base_frame, m) of the '
                                 "box the hand frame's origin must stay in: a goal outside is "
                                 "refused ('rejected', with the reason)", read_only=False,
                                 constraints=WORKSPACE_CONSTRAINTS)
    workspace_max: tuple = param(WORKSPACE_MAX, 'upper corner (x, y, z in base_frame, m) of the '
                                 'workspace box', read_only=False,
                                 constraints=WORKSPACE_CONSTRAINTS)
    max_goal_age: float = param(5.0, 'goals stamped more than this (s) before or after the '
                                "simulated time are refused ('rejected': stale, or from "
                                'another run of the clock); 0 accepts any stamp', 0.0, 3600.0,
                                read_only=False)

    combinations: ClassVar[dict] = {
        'grasp_pan, grasp_tilt, grasp_offset: a grasp change within its limits': grasp_refusal,
        'workspace_min < workspace_max on every axis': workspace_refusal,
        'each lens (its focal length, distortion and warp_px, at width x height) one-to-one '
        'over the image': lens_refusal}


def frames_due(next_call_ns, period_ns, schedule, max_catch_up):
    """Return how many frames a tick publishes, the schedule after it, and the frames lost.

    The tick timer calls at the points of a grid one period apart and skips
    the points a late call missed; ``next_call_ns`` (its next call) tells how
    many points have passed since the first tick, hence the frames due. A
    tick publishes its own frame and up to ``max_catch_up`` of those it owes;
    the rest are lost: simulated time falls behind the wall clock by them for
    good (the grid stays, so the next late tick owes only its own).

    Parameters
    ----------
    next_call_ns : int
        Steady wall time of the timer's next call (ns), read in the tick.
    period_ns : int
        Wall-clock period of a frame (``1 / (camera_rate real_time_factor)``);
        0: as fast as possible, one frame per tick.
    schedule : tuple or None
        ``(anchor_ns, accounted)``: ``next_call_ns`` of the first tick and the
        grid points since that were published or lost; None on the first tick
        or after the pace changed.
    max_catch_up : int
        Frames owed beyond this tick's own that are published at once.

    Returns
    -------
    frames : int
        At least 1, at most ``1 + max_catch_up``.
    schedule : tuple
    lost : int
        Frames owed beyond those (0 when paced by nothing).
    """
    if schedule is None or period_ns <= 0:
        return 1, (next_call_ns, 1), 0
    anchor_ns, accounted = schedule
    owed = int(round((next_call_ns - anchor_ns) / period_ns)) + 1 - accounted
    frames = min(max(1, owed), 1 + max_catch_up)
    lost = max(0, owed - frames)
    return frames, (anchor_ns, accounted + frames + lost), lost


def late_tick_text(frames, lost, period_ns, behind, max_catch_up):
    """Return the line a tick logs when it lost ``lost`` frames (``frames`` published).

    The tick came ``frames + lost - 1`` periods late: the host held the
    bridge for about that long; ``behind`` is the total ``frames_behind``.
    """
    late = frames + lost - 1
    return ('tick %d periods (about %.0f ms) late: %d frames published at once '
            '(max_catch_up_frames %d), %d lost; simulated time is now %d frames behind the '
            'wall clock' % (late, late * period_ns / 1e6, frames, max_catch_up, lost, behind))


def world_config_from_params(params):
    """Return the :class:`WorldConfig` the bridge builds from ``params`` (also for tests)."""
    camera = CameraSpec(width=params.width, height=params.height,
                        focal_length=params.left_focal_length, noise_std=params.noise_std)
    rig = RigSpec(baseline=params.baseline, standoff=params.standoff, toe_in=params.toe_in,
                  tilt=params.tilt)
    return WorldConfig(camera=camera, rig=rig, start=tuple(params.start_configuration),
                       velocity_limits=(params.velocity_limit,) * 7, seed=params.seed)


def world_from_params(params):
    """Return the :class:`WamWorld` the bridge runs for ``params``, live settings applied."""
    world = WamWorld(world_config_from_params(params))
    apply_live_params(world, params)
    return world


def apply_live_params(world, params):
    """Apply the live parameters of ``params`` to ``world`` (lenses, grasp, noise).

    Each lens changes at once (focal length, distortion, warp together); an
    unchanged lens costs nothing.
    """
    for side in SIDES:
        world.set_lens(side, getattr(params, side + '_focal_length'),
                       getattr(params, side + '_distortion'), params.warp_px)
    world.set_grasp(params.grasp_pan, params.grasp_tilt, params.grasp_offset)
    world.set_noise(params.noise_std)


def goal_refusal(message, params, now, last_goal_ns):
    """Return the goal (4, 4) of a ``PoseStamped`` and why it is refused, if it is.

    Parameters
    ----------
    message : geometry_msgs.msg.PoseStamped
    params : BridgeParams
    now, last_goal_ns : int
        Simulated time and the stamp of the last accepted goal (ns).

    Returns
    -------
    goal : array, shape (4, 4) or None
    refusal : tuple or None
        ``(counter kind, reason)`` (see :data:`COUNTERS`); None: the goal is accepted.
    """
    p, stamp = params, nanoseconds_from_stamp(message.header.stamp)
    try:
        goal = transform_from_pose_stamped(message)
    except ValueError as error:
        goal, invalid = None, ('goals_invalid', str(error))
    else:
        invalid = None
    if message.header.frame_id != p.base_frame:
        return goal, ('goals_wrong_frame', 'pose is in frame %r, expected %r' % (
            message.header.frame_id, p.base_frame))
    if p.max_goal_age > 0.0 and now - stamp > p.max_goal_age * 1e9:
        return goal, ('goals_stale', 'stale: stamped %.3f s before the simulated time '
                      '(max_goal_age %g s)' % ((now - stamp) / 1e9, p.max_goal_age))
    if p.max_goal_age > 0.0 and stamp - now > p.max_goal_age * 1e9:
        return goal, ('goals_future_stamp', 'stamped %.3f s after the simulated time '
                      '(max_goal_age %g s; a client on the clock of an earlier run?)'
                      % ((stamp - now) / 1e9, p.max_goal_age))
    if stamp <= last_goal_ns:
        return goal, ('goals_out_of_order', 'out of order: not newer than the last accepted '
                      'goal %s' % goal_key(last_goal_ns))
    if invalid is not None:
        return goal, invalid
    if not in_box(goal[:3, 3], p.workspace_min, p.workspace_max):
        return goal, ('goals_outside_workspace', 'hand position %s outside the workspace box '
                      '%s..%s' % (np.round(goal[:3, 3], 4).tolist(), list(p.workspace_min),
                                  list(p.workspace_max)))
    return goal, None


class BridgeNode(SpecParameters, Node):
    """Publishes the simulated WAM's clock, images and joint states; executes goals."""

    def __init__(self, **kwargs):
        super().__init__('bridge', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(BridgeParams)
        self.world = world_from_params(self.params)
        self.period = 1.0 / self.params.camera_rate
        self._last_status = None
        self._last_goal_ns = -1
        self._ticks = 0
        self._schedule = None  # of the ticks (frames_due)
        p = self.params
        reliable = QoSProfile(depth=10)
        self.clock_pub = self.create_publisher(ClockMessage, '/clock', reliable)
        self.image_pubs = {
            'left': self.create_publisher(Image, p.left_image_topic, QoSProfile(depth=2)),
            'right': self.create_publisher(Image, p.right_image_topic, QoSProfile(depth=2))}
        self.info_pubs = {
            'left': self.create_publisher(CameraInfo, p.left_info_topic, reliable),
            'right': self.create_publisher(CameraInfo, p.right_info_topic, reliable)}
        self.joint_pub = self.create_publisher(JointState, p.joint_states_topic, reliable)
        self.pose_pub = self.create_publisher(PoseStamped, p.ee_pose_topic, reliable)
        self.status_pub = self.create_publisher(
            DiagnosticStatus, p.status_topic,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', reliable)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.create_subscription(PoseStamped, p.goal_topic, self._on_goal, reliable)
        # A steady clock: the bridge makes simulated time, it must not wait for it.
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.timer = self.create_timer(self._wall_period(p.real_time_factor), self._on_timer,
                                       clock=self.steady)
        self._publish_status(status_message('idle', ''))
        self.get_logger().info(
            'simulating the WAM at %g Hz, %dx%d, real-time factor %g'
            % (p.camera_rate, p.width, p.height, p.real_time_factor))

    def _wall_period(self, real_time_factor):
        """Return the wall-clock period of the tick timer (0: as fast as possible)."""
        return 0.0 if real_time_factor == 0.0 else self.period / real_time_factor

    # -- callbacks ---------------------------------------------------------------------------
    def _on_timer(self):
        """Publish the frames due at this tick (one, or those a late tick owes)."""
        next_call = self.steady.now().nanoseconds + self.timer.time_until_next_call()
        count, self._schedule, lost = frames_due(next_call, self.timer.timer_period_ns,
                                                 self._schedule, self.params.max_catch_up_frames)
        if lost:
            self.log.counts[FRAMES_BEHIND] = self.log.counts.get(FRAMES_BEHIND, 0) + lost
            self.log.warn(LATE_TICKS, late_tick_text(
                count, lost, self.timer.timer_period_ns, self.log.counts[FRAMES_BEHIND],
                self.params.max_catch_up_frames))
        for _ in range(count):
            self._on_tick()

    def _on_tick(self):
        """Advance one camera period, then publish everything with the new stamp."""
        self.world.step(self.period)
        stamp = stamp_from_nanoseconds(self.world.time_ns)
        self.clock_pub.publish(ClockMessage(clock=stamp))
        self.publish_frame(stamp)
        self._publish_world_status()
        self._ticks += 1
        if self._ticks % max(1, int(round(self.params.camera_rate))) == 0:
            self._publish_diagnostics(stamp)

    def _on_goal(self, message):
        """Validate a goal pose and hand it to the world; report the outcome."""
        goal_stamp = format_stamp(message.header.stamp)
        self.log.counts['goals_received'] = self.log.counts.get('goals_received', 0) + 1
        goal, refusal = goal_refusal(message, self.params, self.world.time_ns,
                                     self._last_goal_ns)
        if refusal is not None:
            kind, reason = refusal
            self.log.warn(kind, 'goal %s rejected (%s), the arm holds still: %s'
                          % (goal_stamp, kind, reason))
            self._publish_status(status_message('rejected', goal_stamp, reason))
            return
        self._last_goal_ns = nanoseconds_from_stamp(message.header.stamp)
        previous = self.world.status if self.world.moving else None
        status = self.world.move_to(goal, goal_id=goal_stamp)
        if status.state == 'unreachable':
            self.log.warn('goals_unreachable', 'goal %s unreachable, the arm stays put: %s'
                          % (goal_stamp, status.reason))
        elif previous is not None and previous.goal_id != goal_stamp:
            # The old goal ends here: say so, so that a client waiting for it does not hang.
            self._publish_status(status_message('preempted', previous.goal_id,
                                                'replaced by goal %s' % goal_stamp))
        self._publish_world_status()

    def _apply_parameters(self, parameters):
        """Apply accepted live changes to the world and the timer."""
        changes = {p.name: (tuple(p.value) if isinstance(getattr(self.params, p.name), tuple)
                            else p.value)
                   for p in parameters if p.name in live_names(BridgeParams)}
        if not changes:
            return
        self.params = replace(self.params, **changes)
        p = self.params
        apply_live_params(self.world, p)
        period_ns = int(self._wall_period(p.real_time_factor) * 1e9)
        if period_ns != self.timer.timer_period_ns:
            self.timer.timer_period_ns = period_ns
            self._schedule = None  # a new pace: the schedule starts again
        self.get_logger().info('parameters changed: %s' % changes)

    # -- publishing --------------------------------------------------------------------------
    def counters(self):
        """Return the counted events ``{key: count}`` (see :data:`COUNTERS`)."""
        return {kind: self.log.counts.get(kind, 0) for kind in COUNTERS}

    def diagnostics(self):
        """Return the bridge's ``DiagnosticStatus``: the counters and the simulated time."""
        values = dict(self.counters(), sim_time='%.3f' % self.world.time,
                      motion=self.world.status.state)
        refused = sum(v for k, v in values.items() if k not in (
            'goals_received', FRAMES_BEHIND, 'sim_time', 'motion'))
        return DiagnosticStatus(
            level=DiagnosticStatus.OK if not refused else DiagnosticStatus.WARN,
            name='%s: wam_sim bridge' % self.get_fully_qualified_name(),
            message='%d goals received, %d inputs refused' % (values['goals_received'], refused),
            hardware_id='wam_sim', values=[KeyValue(key=k, value=str(v))
                                           for k, v in values.items()])

    def _publish_diagnostics(self, stamp):
        array = DiagnosticArray(status=[self.diagnostics()])
        array.header.stamp = stamp
        self.diagnostics_pub.publish(array)

    def publish_frame(self, stamp):
        """Publish the joint states, the hand pose and both cameras, all stamped ``stamp``."""
        p, world = self.params, self.world
        joints = joint_state_from_positions(world.joint_names, world.joint_positions,
                                            world.joint_velocities, stamp)
        self.joint_pub.publish(joints)
        self.pose_pub.publish(pose_stamped_from_transform(world.hand_pose(), stamp,
                                                          p.base_frame))
        frames = {'left': p.left_frame, 'right': p.right_frame}
        width, height = world.image_size
        for side in SIDES:
            image = world.render(side)
            self.image_pubs[side].publish(image_from_array(image, 'rgb8', stamp, frames[side]))
            self.info_pubs[side].publish(camera_info_from_intrinsics(
                world.intrinsics(side), width, height, stamp, frames[side],
                world.distortion(side)))

    def _publish_world_status(self):
        """Publish the world's motion status if it changed."""
        s = self.world.status
        if s.state == 'idle':
            return
        self._publish_status(status_message(s.state, s.goal_id, s.reason, s.position_error,
                                            s.angle_error, s.duration))

    def _publish_status(self, message):
        """Publish ``message`` unless it repeats the last one."""
        key = (message.message, tuple((v.key, v.value) for v in message.values))
        if key != self._last_status:
            self._last_status = key
            self.status_pub.publish(message)

    def destroy_node(self):
        """Close the world, then destroy the node."""
        self.world.close()
        return super().destroy_node()


def main(args=None):
    """Run the bridge until SIGINT (the jazzy idiom); exit code 2 if a parameter is refused."""
    run(BridgeNode, args)


if __name__ == '__main__':
    main()
