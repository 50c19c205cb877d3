"""The learner node: stereo features + the hand's forward kinematics -> the visuomotor function.

Every stereo-features message is paired by stamp with a hand pose (forward
kinematics of ``sensor_msgs/JointState`` with the DH table given as
parameters, or a ``geometry_msgs/PoseStamped`` topic) and fed to
:class:`visuomotor_ros.core.learner.VisuomotorLearner`. Learning costs tens of
milliseconds per frame, so few frames wait: at most ``waiting_frames``
features messages wait for their pose (a pose may arrive just after the next
features), older ones are dropped (and counted).

For every processed frame it publishes, with the features' stamp:

- ``features/predicted`` (PREDICTED_FEATURES): this frame's features as
  predicted from the previous processed frame's states and the FK motion
  between the two frames, next to the measured ones (live prediction error);
- ``visuomotor/parameters`` (PARAMETERS): the parameters of every target's
  current state with their confidence, for the servo, published first (from
  the model before this frame is learned);

and periodically ``/diagnostics``. Topics, parameters and services are
documented in the README section "The node graph".

Bad input never changes the model: malformed, non-finite, out-of-image,
duplicate, empty, out-of-order or future-stamped features and bad poses are
refused with a rate-limited warning and counted per kind (``/diagnostics``).
Time jumping back (the simulation restarted: ``/clock`` or the stamps go back
by more than ``time_jump_threshold``) clears the pose buffer, the waiting
frame and the queue of visited states, and keeps every tile.
"""

from collections import deque
from dataclasses import dataclass
import glob
import os

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from visuomotor_ros.conversions import (InvalidMessage, nanoseconds_from_stamp,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core.consistency import mistracked, mistracked_targets
from visuomotor_ros.core.geometry import invert_transform
from visuomotor_ros.core.learner import LearnerConfig, MODES, VisuomotorLearner
from visuomotor_ros.core.rig import RigConfig
from visuomotor_ros.interfaces import (features_from_message, PARAMETERS, PREDICTED_FEATURES,
                                       STEREO_FEATURES, table_bytes, table_message,
                                       unpack_table)
from visuomotor_ros.markers import publish_learner_markers
from visuomotor_ros.nodes.common import (param, PARAMETERS_REFUSED, RateLimitedLogger, run,
                                         SpecParameters, TimeGuard, updated, Worker)
from visuomotor_ros.nodes.poses import (KinematicsParams, next_paired, POSE_REJECTIONS,
                                        PoseBuffer)

#: Kinds of refused features, each a counter ``features_<kind>`` in the diagnostics
#: (``features_rejected`` is their sum); ``learner_refused``: by the core learner.
FEATURE_REJECTIONS = ('layout', 'non_finite', 'outside_image', 'duplicate_ids', 'empty',
                      'too_many', 'out_of_order', 'future_stamp', 'learner_refused')


def _positive_widths(widths):
    if len(widths) != 4 or min(widths) <= 0.0:
        return 'give 4 positive tile widths (px), one per coordinate Lx, Ly, Rx, Ry'
    return ''


@dataclass(frozen=True)
class LearnerParams(KinematicsParams):
    """The learner node's parameters: the learner's settings, topics, checkpoints."""

    tile_widths: tuple = param((128.0, 128.0, 128.0, 128.0), 'tile width per stereo coordinate '
                               '(px; Eq. 17)', check=_positive_widths)
    tilings: int = param(8, 'number of tilings per camera (Eq. 18)', 1, 64)
    capacity: int = param(8192, 'most tiles held (least recently used evicted); a frame '
                          'needs about targets x tilings x 2 tiles at once', 256, 1000000)
    queue_length: int = param(48, 'visited states kept for pairing (Sec. VII)', 2, 1000)
    budget: int = param(4000, 'rank-1 updates per frame, at most', 0, 10000000)
    min_pixel_change: float = param(2.0, 'pairs moving a target less than this (px) are '
                                    'skipped', 0.0, 100.0)
    forgetting: float = param(1.0, 'exponential forgetting factor per rank-1 update', 0.5, 1.0)
    mode: str = param(LearnerConfig.mode, "'hybrid': the global rig model with an image "
                      "residual field; 'rig': the rig model alone; 'extended': tiles only, RLS "
                      "on the prediction error; 'paper': tiles only, the paper's RLS on Eq. 12",
                      choices=MODES)
    rig_window: int = param(RigConfig.window, 'rig model: keyframes kept in its window', 8,
                            1000)
    rig_max_targets: int = param(RigConfig.max_targets, 'rig model: targets it estimates at '
                                 'most', 1, 1000)
    rig_loss: str = param(RigConfig.loss, 'rig model: robust loss of its fit',
                          choices=('linear', 'huber', 'cauchy'))
    rig_distortion: bool = param(RigConfig.distortion, 'rig model: estimate the lens '
                                 'distortion (k1, k2, p1, p2)')
    rig_max_sigma_px: float = param(RigConfig.max_sigma_px, 'rig model: observable once its '
                                    'predicted pixel deviation is below this (px)', 1e-3, 100.0)
    rig_change_threshold: float = param(RigConfig.change_threshold, 'rig model: a grasp or '
                                        'camera change is raised when the innovations exceed '
                                        'this many times the residual level', 1.5, 1000.0)
    residual_width: float = param(LearnerConfig.residual_width, 'hybrid: tile width (px) of '
                                  'the earlier tile-coded residual field, for its checkpoints '
                                  'only (the B-spline field: core.rig_learner.FIELD_*)',
                                  4.0, 1024.0)
    residual_tilings: int = param(LearnerConfig.residual_tilings, 'hybrid: tilings of the '
                                  'earlier tile-coded residual field (its checkpoints only)',
                                  1, 64)
    residual_weight: float = param(LearnerConfig.residual_weight, 'hybrid: prior weight of a '
                                   'tile of the earlier residual field (its checkpoints only)',
                                   1e-3, 1e6)
    residual_gate_px: float = param(LearnerConfig.residual_gate_px, 'hybrid: residuals above '
                                    'this (px) are not learned', 0.01, 100.0)
    image_width: int = param(640, 'image width (px), for normalisation and checks', 16, 8192)
    image_height: int = param(480, 'image height (px)', 16, 8192)
    features_topic: str = param('features', 'input: STEREO_FEATURES PointCloud2')
    parameters_topic: str = param('visuomotor/parameters', 'output: PARAMETERS PointCloud2')
    predicted_topic: str = param('features/predicted', 'output: PREDICTED_FEATURES PointCloud2')
    checkpoint_path: str = param('', 'learner file (.npz) loaded at start and saved '
                                 "periodically, on ~/save and on shutdown; '' for none")
    checkpoint_period: float = param(60.0, 'seconds (node clock) between checkpoints; 0 for '
                                     'none', 0.0, 86400.0, read_only=False)
    diagnostics_period: float = param(1.0, 'seconds (node clock) between diagnostics', 0.05,
                                      60.0)
    error_window: int = param(200, 'predicted points (of targets that moved by at least '
                              'min_pixel_change) over which the live prediction error is '
                              'averaged', 1, 100000)
    max_targets: int = param(64, 'features messages with more targets are refused', 1, 10000)
    waiting_frames: int = param(3, 'features messages kept waiting for their hand pose or '
                                'for the learning of the frame before (in stamp order; '
                                'beyond it the oldest is dropped, counted as '
                                'frames_dropped)', 1, 100)
    learning_niceness: int = param(10, 'the learning of a frame, once its parameters are '
                                   'published, runs on a thread this much nicer than the '
                                   "node's (Linux): the other nodes' work takes the CPU "
                                   'first; 0: the same priority', 0, 19)
    time_jump_threshold: float = param(1.0, 'a stamp this many seconds before the newest one, '
                                       'or the node clock going back this far, is a time jump '
                                       '(simulation restarted): buffers and the queue are '
                                       'cleared, the model kept', 0.001, 3600.0)


def learner_config(params):
    """Return the :class:`LearnerConfig` of ``params`` (ValueError if inconsistent)."""
    return LearnerConfig(tile_widths=tuple(params.tile_widths), tilings=params.tilings,
                         capacity=params.capacity, queue_length=params.queue_length,
                         budget=params.budget, min_pixel_change=params.min_pixel_change,
                         forgetting=params.forgetting, mode=params.mode,
                         image_size=(params.image_width, params.image_height),
                         rig=RigConfig(image_size=(params.image_width, params.image_height),
                                       window=params.rig_window,
                                       max_targets=params.rig_max_targets,
                                       loss=params.rig_loss, distortion=params.rig_distortion,
                                       max_sigma_px=params.rig_max_sigma_px,
                                       change_threshold=params.rig_change_threshold),
                         residual_width=params.residual_width,
                         residual_tilings=params.residual_tilings,
                         residual_weight=params.residual_weight,
                         residual_gate_px=params.residual_gate_px)


def predicted_rows(learner, previous, features, motion):
    """Return ids and PREDICTED_FEATURES rows (n, 8) of ``features`` predicted from ``previous``.

    Parameters
    ----------
    learner : VisuomotorLearner
    previous, features : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}`` of the previous and this frame.
    motion : array, shape (4, 4)
        ``H = ^{S_k}E_{S_k-1}``, the hand's motion between the frames.

    Targets missing in either frame, or without tiles in their previous state, are left out.
    """
    ids, rows = [], []
    for i in sorted(set(previous) & set(features)):
        try:
            predicted = learner.predict(previous[i], motion)
        except ValueError:
            continue
        ids.append(i)
        rows.append(np.concatenate([predicted, features[i]]))
    return ids, np.array(rows).reshape(len(ids), 8)


def parameter_rows(learner, features, pose=None):
    """Return ids, PARAMETERS rows (n, 81) for the states ``features`` and the mis-tracked ids.

    With the hand ``pose`` (4, 4) of the features, a target the rig model
    images far from where it is tracked (:func:`core.consistency.mistracked`
    of its tracking residual: a jump, a wrong id) is rated with confidence 0,
    so that the servo leaves it out of its solve; its ids are the third
    value. Rig modes rate every target, and check it, in one compiled pass
    (:meth:`VisuomotorLearner.rig_rating`).
    """
    ids = sorted(features)
    states = np.array([features[i] for i in ids], dtype=float).reshape(len(ids), 4)
    if learner.rig is not None and len(ids):
        # one rig-model call for all, as arrays: (theta, sigma_px, value, _, residuals)
        theta, sigma_px, value, _, residuals = learner.rig_rating(states, ids, pose)
        tiles = np.zeros((len(ids), 2))
        wrong = (np.zeros(len(ids), dtype=bool) if pose is None
                 else mistracked(residuals, learner.config.residual_gate_px))
    else:
        confidences = [learner.confidence(s) for s in states]  # with the parameters
        theta = np.reshape([c.parameters for c in confidences], (len(ids), 2, 36))
        sigma_px = np.reshape([c.sigma_px for c in confidences], (len(ids), 2))
        value = np.array([c.value for c in confidences])
        tiles = np.reshape([c.tiles for c in confidences], (len(ids), 2))
        wrong = (np.zeros(len(ids), dtype=bool) if pose is None
                 else mistracked_targets(learner, ids, states, pose))
    # PARAMETERS' columns: state, confidence (0 if mis-tracked), tiles, sigma_px, theta
    rows = np.empty((len(ids), 81))
    rows[:, :4], rows[:, 4], rows[:, 5:7], rows[:, 7:9] = states, value, tiles, sigma_px
    rows[:, 9:] = theta.reshape(len(ids), 2 * 36)
    flagged = [i for i, w in zip(ids, wrong.tolist()) if w]
    if flagged:
        rows[wrong, 4] = 0.0
    return ids, rows, flagged


#: The line of a frame dropped from the waiting features: load shed, not bad input, so at
#: info (at most one a second), that a run tells when its drops came.
DROPPED = ('features at %d ns dropped: more than waiting_frames (%d) waited for their pose or '
           'for the learning (%d dropped in all)')


def rejection_values(counts, time_jumps):
    """Return the diagnostics counters of refused input, from the log's ``counts`` by kind.

    ``features_rejected`` and ``poses_rejected`` are the sums of the
    ``features_<kind>`` (:data:`FEATURE_REJECTIONS`) and ``poses_<kind>``
    (:data:`POSE_REJECTIONS`) counters, which follow them.
    """
    features = {'features_' + k: counts.get('features_' + k, 0) for k in FEATURE_REJECTIONS}
    poses = {'poses_' + k: counts.get('poses_' + k, 0) for k in POSE_REJECTIONS}
    return {'features_rejected': sum(features.values()), 'poses_rejected': sum(poses.values()),
            'features_unpaired': counts.get('features_unpaired', 0), **features, **poses,
            'time_jumps': time_jumps, 'targets_mistracked': counts.get('targets_mistracked', 0),
            PARAMETERS_REFUSED: counts.get(PARAMETERS_REFUSED, 0)}


def tile_diagnostics(learner):
    """Return the diagnostics values of the learner's tile store and queue (``tiles_*``)."""
    held, boot = learner.tile_counts()
    return {'tiles_held': held, 'tiles_capacity': learner.config.capacity,
            'tiles_evicted': learner.store.evictions,
            'samples_over_capacity': learner.tile_learner.samples_over_capacity,
            'tiles_bootstrapped_left': int(boot[0]), 'tiles_bootstrapped_right': int(boot[1]),
            'queue_length': len(learner.queue), 'queue_capacity': learner.config.queue_length}


def rig_diagnostics(learner):
    """Return the rig model's diagnostics values (``rig_*`` keys; none without a rig model)."""
    if learner.rig is None:
        return {}
    status = learner.rig.status()
    return {
        'rig_observable': status.observable,
        'rig_reason': status.reason,
        'rig_frames': status.frames,
        'rig_rows': status.rows,
        'rig_reprojection_rms_px': '%.4f' % status.reprojection_rms_px,
        'rig_sigma_px': '%.4f' % status.sigma_px,
        'rig_change_alarms': status.alarms,
        'rig_refits': status.refits,
    }


def learner_readiness(learner):
    """Return whether the learner's model is usable yet, and a message saying why (or not)."""
    if learner.rig is not None:
        if learner.rig.observable:
            return True, 'rig model observable'
        return False, 'rig model not observable yet: %s' % learner.rig.status().reason
    _, boot = learner.tile_counts()
    if boot.min() > 0:
        return True, 'learning'
    return False, 'no bootstrapped tile yet'


def load_checkpoint(learner, path, logger):
    """Load the learner file ``path`` if it exists; return True if it was refused.

    A refused file is kept as ``<path>.refused`` and the learner starts
    fresh. Temporary files left by a write that was killed are removed first.
    """
    if not path:
        return False
    for leftover in glob.glob(os.path.join(os.path.dirname(os.path.abspath(path)),
                                           '.%s.*.tmp' % glob.escape(os.path.basename(path)))):
        try:
            os.unlink(leftover)
        except OSError as error:
            logger.warning('cannot remove %s: %s' % (leftover, error))
            continue
        logger.warning('removed %s, left by a checkpoint write that was interrupted' % leftover)
    if not os.path.exists(path):
        return False
    try:
        learner.load(path)
    except (ValueError, OSError) as error:
        aside = path + '.refused'
        try:
            os.replace(path, aside)
        except OSError:
            aside = None
        logger.error('checkpoint not loaded, starting fresh: %s%s' % (
            error, ' (kept as %s)' % aside if aside else ''))
        return True
    held, boot = learner.tile_counts()
    logger.info('checkpoint %s loaded: %d tiles, %s bootstrapped' % (path, held, boot.tolist()))
    return False


class LearnerNode(SpecParameters, Node):
    """Pairs stereo features with hand poses, learns, publishes parameters and predictions."""

    def __init__(self, **kwargs):
        super().__init__('learner', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(LearnerParams)
        p = self.params
        self.learner = VisuomotorLearner(learner_config(p))
        self.errors = deque(maxlen=p.error_window)
        self.waiting = deque()  # (stamp, features, header), oldest first
        self.previous = None
        self.counts = {'frames': 0, 'checkpoints': 0, 'checkpoints_refused': 0}
        self._last_diag = None
        self._saved_updates = None
        self._load_checkpoint()
        # Learning follows the parameters on its own thread; every callback that touches
        # the learner, self.previous or self.errors first waits for it (self.learning.wait).
        # Features that come meanwhile wait in self.waiting; once the frame is learned the
        # guard condition has the executor take them up (_try_waiting).
        self.newest_taken = None  # stamp (ns) of the newest frame handed to the learning
        self.learned = self.create_guard_condition(self._try_waiting)
        self.learning = Worker('learning', p.learning_niceness, self.learned.trigger)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.time = TimeGuard(self, p.time_jump_threshold, self._on_time_jump)
        self.parameters_pub = self.create_publisher(PointCloud2, p.parameters_topic, 10)
        self.predicted_pub = self.create_publisher(PointCloud2, p.predicted_topic, 10)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.markers_pub = self.create_publisher(MarkerArray, 'visuomotor/markers', 10)
        self.poses = PoseBuffer(self, p, self.log, self._on_pose, self.time, detailed=True)
        # While a frame is learned from, at most waiting_frames features messages wait
        # (here, and for their hand pose). Taken serialized: unpack_table reads the table
        # without a Python object per field.
        self.create_subscription(PointCloud2, p.features_topic, self._on_features,
                                 QoSProfile(depth=p.waiting_frames), raw=True)
        self.create_service(Trigger, '~/save', self._on_save)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        self.checkpoint_timer = None
        self._set_checkpoint_timer()
        self.get_logger().info('learning with %d tilings of widths %s px, budget %d, poses '
                               'from %s' % (p.tilings, list(p.tile_widths), p.budget,
                                            p.pose_source))

    # -- callbacks ---------------------------------------------------------------------------
    def _on_features(self, message):
        """Check the features (a PointCloud2 or its bytes), then learn once their pose is known."""
        try:
            message = unpack_table(message, STEREO_FEATURES)
        except InvalidMessage as error:
            self._refuse(error.kind, 0, error)
            return
        stamp = nanoseconds_from_stamp(message.header.stamp)
        try:
            features = features_from_message(message, self.params.image_width,
                                             self.params.image_height)
        except InvalidMessage as error:
            self._refuse(error.kind, stamp, error)
            return
        if not features:
            self._refuse('empty', stamp, 'no targets, nothing to learn')
            return
        if len(features) > self.params.max_targets:
            self._refuse('too_many', stamp, '%d targets, max_targets is %d'
                         % (len(features), self.params.max_targets))
            return
        if self.time.check(stamp, 'features') == 'future':
            self._refuse('future_stamp', stamp, 'stamp ahead of the clock (sent before a time '
                         'jump?)')
            return
        taken = [] if self.newest_taken is None else [self.newest_taken]
        newest = max([stamp - 1] + taken + [f[0] for f in self.waiting])
        if stamp <= newest:
            self._refuse('out_of_order', stamp, 'not newer than the last frame (%d ns)' % newest)
            return
        self.waiting.append((stamp, features, message.header))
        while len(self.waiting) > self.params.waiting_frames:
            dropped, total = self.waiting.popleft()[0], self.log.counts.get('frames_dropped', 0)
            # The log counts the drops (frames_dropped): this one with the line.
            self.log.info('frames_dropped', DROPPED % (dropped, self.params.waiting_frames,
                                                       total + 1))
        self._try_waiting()

    def _refuse(self, kind, stamp, why):
        self.log.warn('features_' + kind, 'features at %d ns rejected: %s' % (stamp, why))

    def _on_time_jump(self, reason):
        """Time went back (simulation restarted): forget poses, the waiting frame, the queue."""
        self.learning.wait()
        self.poses.poses.clear()
        self.waiting.clear()
        self.previous = self.newest_taken = None
        self.learner.clear_queue()
        self.log.warn('time_jumps', 'time jumped back (%s): pose buffer, waiting features and '
                      'the queue of visited states cleared, the model kept' % reason)

    def _on_pose(self, stamp):
        if self.waiting:
            self._try_waiting()

    def _on_save(self, request, response):
        self.learning.wait()
        response.success, response.message = self.save_checkpoint()
        return response

    def _on_reset(self, request, response):
        self.learning.wait()
        self.learner.reset()
        self.errors.clear()
        self.previous = self.newest_taken = None
        self.waiting.clear()
        response.success, response.message = True, 'learner reset'
        self.get_logger().info('learner reset: every tile and the queue forgotten')
        return response

    def _apply_parameters(self, parameters):
        self.params = updated(self.params, parameters)
        if any(q.name == 'checkpoint_period' for q in parameters):
            self._set_checkpoint_timer()

    # -- learning ----------------------------------------------------------------------------
    def _try_waiting(self):
        """Learn from the waiting features, oldest first, while their hand poses are known.

        Nothing is taken while a frame is being learned: the learning thread's
        guard condition (``self.learned``) calls this again once it is learned.
        A frame whose pose is not stored yet first takes every pose already
        received (:func:`poses.next_paired`, :meth:`PoseBuffer.drain`): the
        executor alone hands over one per wait, so the poses of a learner busy
        for longer than a frame would lag its features by more and more frames.
        """
        while not self.learning.busy:
            paired = next_paired(self.waiting, self.poses)
            if paired is None:
                return  # nothing waits, or the oldest features wait for their pose still
            (stamp, features, header), pose, status = paired
            if status == 'missing':
                # Older than the first pose received: start-up (normal), counted all the same.
                start_up = self.poses.before_first(stamp)
                (self.log.info if start_up else self.log.warn)(
                    'features_unpaired', 'features at %d ns dropped: no hand pose within %g s%s'
                    % (stamp, self.params.pair_tolerance,
                       ' (before the first pose received)' if start_up else ''))
                continue
            self.process(stamp, features, pose, header)

    def process(self, stamp, features, pose, header):
        """Publish this frame's parameters, then learn from it on the learning thread.

        The parameters come from the model as it stands before this frame is
        learned, so the servo gets them without waiting for the learning (tens
        of milliseconds): the latency from features to a servo goal is one
        tile lookup, not one learning step. The learning (:meth:`learn`) runs
        at the learning thread's lower priority; the next frame waits for it.
        """
        self.learning.wait()
        if self.previous is not None and stamp <= self.previous[0]:
            self.learner.clear_queue()  # time went back: the queue's poses are void
            self.previous = None
        self.newest_taken = stamp
        ros_stamp = stamp_from_nanoseconds(stamp)
        ids, rows, mistracked = parameter_rows(self.learner, features, pose)
        # Serialized here (table_bytes): rclpy would convert a PointField object per field.
        self.parameters_pub.publish(table_bytes(PARAMETERS, ids, rows, ros_stamp,
                                                header.frame_id))
        if mistracked:
            self.log.warn('targets_mistracked', 'targets %s at %d ns are far from where the rig '
                          'model images them (a jump or a wrong id): rated with confidence 0'
                          % (mistracked, stamp))
        self.learning.submit(self.learn, stamp, features, pose, ros_stamp, header.frame_id)

    def learn(self, stamp, features, pose, ros_stamp, frame_id):
        """Predict this frame from the previous one (features/predicted), then learn from it."""
        if self.previous is not None:
            motion = invert_transform(pose) @ self.previous[2]
            ids, rows = predicted_rows(self.learner, self.previous[1], features, motion)
            if ids:
                # Only targets that moved count: a still arm is predicted trivially.
                before = np.array([self.previous[1][i] for i in ids])
                moved = np.abs(rows[:, 4:] - before).max(axis=1) >= max(
                    self.params.min_pixel_change, 0.5)
                self.errors.extend(np.abs(rows[moved, :4] - rows[moved, 4:]))
            self.predicted_pub.publish(table_message(PREDICTED_FEATURES, ids, rows, ros_stamp,
                                                     frame_id))
        over = self.learner.tile_learner.samples_over_capacity
        try:
            self.learner.observe(features, pose)
        except ValueError as error:
            self._refuse('learner_refused', stamp, 'refused by the learner: %s' % error)
            return
        over = self.learner.tile_learner.samples_over_capacity - over
        if over:
            self.log.warn('tiles_over_capacity', 'features at %d ns: %d samples left out, the '
                          'frame needs more tiles than capacity (%d) holds'
                          % (stamp, over, self.learner.config.capacity))
        self.counts['frames'] += 1
        self.previous = (stamp, features, pose)
        self._publish_rig_markers(ros_stamp, features, pose)

    def _publish_rig_markers(self, stamp, features, pose):
        """Publish the rig model's cameras and targets on visuomotor/markers, if watched."""
        publish_learner_markers(self.markers_pub, getattr(self.learner, 'rig', None), features,
                                pose, stamp, self.params.base_frame)

    # -- checkpoints -------------------------------------------------------------------------
    def _load_checkpoint(self):
        if load_checkpoint(self.learner, self.params.checkpoint_path, self.get_logger()):
            self.counts['checkpoints_refused'] += 1

    def save_checkpoint(self):
        """Save the learner to ``checkpoint_path``; return (success, message)."""
        path = self.params.checkpoint_path
        if not path:
            return False, 'no checkpoint_path set'
        try:
            self.learner.save(path)
        except OSError as error:
            self.log.warn('checkpoints_failed', 'cannot save %s: %s' % (path, error))
            return False, 'cannot save %s: %s' % (path, error)
        self.counts['checkpoints'] += 1
        self._saved_updates = self.learner.stats.rank1_updates
        return True, 'saved %s' % path

    def _set_checkpoint_timer(self):
        if self.checkpoint_timer is not None:
            self.destroy_timer(self.checkpoint_timer)
            self.checkpoint_timer = None
        if self.params.checkpoint_path and self.params.checkpoint_period > 0.0:
            self.checkpoint_timer = self.create_timer(self.params.checkpoint_period,
                                                      self._periodic_checkpoint)

    def _periodic_checkpoint(self):
        self.learning.wait()
        if self.learner.stats.rank1_updates != self._saved_updates:
            self.save_checkpoint()

    def destroy_node(self):
        """Finish the frame being learned, checkpoint (if anything was learned), destroy."""
        error = self.learning.close()
        if error is not None:
            # A publish interrupted by the shutdown (SIGINT) is not reported, as in run().
            if self.context.ok():
                self.get_logger().error('the learning of the last frame ended in an error: %r'
                                        % error)
            else:
                self.get_logger().info('the learning of the last frame ended in an error (the '
                                       'node was shutting down): %r' % error)
        if self.params.checkpoint_path and self.learner.stats.frames:
            self.save_checkpoint()
        self.time.destroy()
        return super().destroy_node()

    # -- diagnostics -------------------------------------------------------------------------
    def diagnostics(self):
        """Return the learner's ``DiagnosticStatus`` (once the frame being learned is learned)."""
        self.learning.wait()
        stats = self.learner.stats
        now = self.get_clock().now().nanoseconds
        rate = 0.0
        if self._last_diag is not None and now > self._last_diag[0]:
            rate = (stats.rank1_updates - self._last_diag[1]) / ((now - self._last_diag[0]) / 1e9)
        self._last_diag = (now, stats.rank1_updates)
        errors = np.array(self.errors).reshape(-1, 4)
        mean = errors.mean(axis=0) if len(errors) else np.full(4, np.nan)
        values = {
            'updates_per_second': '%.1f' % rate,
            'rank1_updates': stats.rank1_updates,
            'frames_learned': self.counts['frames'],
            'frames_dropped': self.log.counts.get('frames_dropped', 0),
            'pending_features': len(self.waiting),
            'pose_buffer_length': len(self.poses.poses),
            'pose_buffer_capacity': self.params.pose_buffer,
            'poses_evicted': self.poses.evicted,
            'poses_drained': self.poses.drained,
            **tile_diagnostics(self.learner),
            'prediction_error_px': '%.4f' % float(np.mean(mean)),
            'prediction_error_lx_ly_rx_ry_px': ' '.join('%.4f' % v for v in mean),
            'prediction_samples': len(errors),
            **rejection_values(self.log.counts, self.time.jumps),
            'checkpoints_saved': self.counts['checkpoints'],
            'checkpoints_failed': self.log.counts.get('checkpoints_failed', 0),
            'checkpoints_refused': self.counts['checkpoints_refused'],
            'tilings': self.learner.config.tilings,
            'tile_widths': ' '.join('%g' % w for w in self.learner.config.tile_widths),
            'budget': self.learner.config.budget,
            'mode': self.learner.config.mode,
            **rig_diagnostics(self.learner),
        }
        ready, message = learner_readiness(self.learner)
        level = DiagnosticStatus.OK if ready else DiagnosticStatus.WARN
        return DiagnosticStatus(
            level=level, name='%s: visuomotor learner' % self.get_fully_qualified_name(),
            message=message,
            hardware_id='visuomotor', values=[KeyValue(key=k, value=str(v))
                                              for k, v in values.items()])

    def _publish_diagnostics(self):
        array = DiagnosticArray(status=[self.diagnostics()])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)


def main(args=None):
    """Run the learner until SIGINT; exit code 2 if a parameter is refused at start-up."""
    run(LearnerNode, args)


if __name__ == '__main__':
    main()
