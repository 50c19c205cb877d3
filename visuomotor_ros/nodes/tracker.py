"""The tracker node: stereo images -> stereo features (id, Lx, Ly, Rx, Ry) per image pair.

Left and right images are paired by equal stamps (a small buffer per camera,
no message_filters); each pair goes through :mod:`visuomotor_ros.tracking`
(``method`` 'detect': the scene's coloured targets; 'ssd': template trackers
initialised on user-chosen points) and the targets found in both images go
out as one ``interfaces.STEREO_FEATURES`` table with the images' stamp.
Malformed images are refused with a rate-limited warning and counted per kind
(``/diagnostics``); stamps jumping back (a simulation restarted) clear the
buffers.

Topics and parameters are documented in the README section "Tracker node".
"""

from dataclasses import dataclass
from typing import ClassVar

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2

from visuomotor_ros.conversions import (array_from_image, InvalidMessage,
                                        nanoseconds_from_stamp, stamp_from_nanoseconds)
from visuomotor_ros.interfaces import features_from_message, features_message
from visuomotor_ros.nodes.common import (param, PARAMETERS_REFUSED, RateLimitedLogger,
                                         refusal_from, run, SpecParameters, TimeGuard, updated)
from visuomotor_ros.tracking import (ColourDetector, DetectorSettings, SCENE_HUES,
                                     StereoTemplateTracker, TemplateSettings)

SIDES = ('left', 'right')
#: Kinds of refused images, each a counter ``images_<kind>`` in the diagnostics.
IMAGE_REJECTIONS = ('encoding', 'step', 'data_size', 'empty', 'size_mismatch', 'out_of_order',
                    'future_stamp')
#: Kinds of images dropped from the pairing buffers (``frames_dropped`` is their sum).
IMAGE_DROPS = ('unpaired', 'buffer_full')


def _check_hues(hues):
    if not hues or not all(np.isfinite(h) for h in hues):
        return 'give at least one finite hue (degrees)'
    return ''


def _check_points(points):
    if len(points) % 4 or not all(np.isfinite(v) for v in points):
        return 'give finite Lx, Ly, Rx, Ry per target (a multiple of 4 values), got %d' % len(
            points)
    return ''


def _check_odd(value):
    return '' if value % 2 == 1 else 'must be odd'


def detector_settings(params):
    """Return the :class:`DetectorSettings` of ``params`` (ValueError if inconsistent)."""
    return DetectorSettings(tuple(params.target_hues), params.hue_tolerance,
                            params.min_saturation, params.min_value, params.saturation_ramp,
                            params.min_area, params.max_area, params.border_margin)


def template_settings(params):
    """Return the :class:`TemplateSettings` of ``params`` (ValueError if inconsistent)."""
    return TemplateSettings(params.template_size, params.search_radius, params.lost_threshold,
                            params.recover_threshold, params.refine_iterations)


#: '' if the detector's and templates' settings fit together (e.g. ``min_area`` <=
#: ``max_area``), else why not: the check of combinations of :class:`TrackerParams`.
settings_refusal = refusal_from(detector_settings, template_settings)


@dataclass(frozen=True)
class TrackerParams:
    """The tracker's parameters, their defaults, ranges and descriptions (one spec)."""

    method: str = param('detect', "'detect': find the scene's coloured targets (ids = colour "
                        "indices); 'ssd': track templates of the points given by initial_points "
                        'or the init topic', choices=('detect', 'ssd'))
    left_image_topic: str = param('stereo/left/image_raw', 'left image topic (rgb8, bgr8; '
                                  'mono8 for ssd)')
    right_image_topic: str = param('stereo/right/image_raw', 'right image topic')
    features_topic: str = param('features', 'output: STEREO_FEATURES PointCloud2')
    init_topic: str = param('features/init', 'ssd: STEREO_FEATURES PointCloud2 of the points '
                            'to track from the next image pair on (replaces all targets)')
    qos_depth: int = param(5, 'history depth of the image subscriptions', 1, 100)
    qos_reliability: str = param('best_effort', 'reliability of the image subscriptions '
                                 '(best_effort = sensor-data QoS)',
                                 choices=('best_effort', 'reliable'))
    pair_buffer: int = param(6, 'images kept per camera while waiting for the image of the '
                             'other camera with the same stamp', 1, 100)
    target_hues: tuple = param(SCENE_HUES, 'detect: hue of each target (degrees, HSV); its '
                               'index is the target id', check=_check_hues)
    hue_tolerance: float = param(15.0, 'detect: hue tolerance (degrees)', 1.0, 90.0,
                                 read_only=False)
    min_saturation: float = param(80.0, 'detect: minimum saturation of a target pixel (0-255)',
                                  0.0, 255.0, read_only=False)
    min_value: float = param(40.0, 'detect: minimum value (brightness) of a target pixel '
                             '(0-255)', 0.0, 255.0, read_only=False)
    saturation_ramp: float = param(40.0, 'detect: saturation over which edge pixels go from '
                                   'weight 0 to 1 in the centroid', 1.0, 255.0, read_only=False)
    min_area: int = param(12, 'detect: smallest blob (pixels)', 1, 1000000, read_only=False)
    max_area: int = param(40000, 'detect: largest blob (pixels)', 1, 10000000,
                          read_only=False)
    border_margin: int = param(1, 'detect: blobs within this many pixels of the border are '
                               'rejected (partly outside the image)', 0, 100, read_only=False)
    template_size: int = param(31, 'ssd: side of the square templates (pixels, odd)', 5, 101,
                               check=_check_odd)
    search_radius: int = param(24, 'ssd: search window half-size around the predicted '
                               'position (pixels)', 1, 1000, read_only=False)
    lost_threshold: float = param(0.7, 'ssd: a match with a lower normalised correlation '
                                  'loses the target', -1.0, 1.0, read_only=False)
    recover_threshold: float = param(0.85, 'ssd: a lost target is found again where the whole '
                                     'image matches at least this well', -1.0, 1.0,
                                     read_only=False)
    refine_iterations: int = param(5, 'ssd: Lucas-Kanade steps refining each match', 0, 20,
                                   read_only=False)
    initial_points: tuple = param((), 'ssd: Lx, Ly, Rx, Ry of each target to track (ids 0, '
                                  '1, ...), taken in the first image pair; empty: wait for '
                                  'the init topic', constraints='a multiple of 4 values',
                                  check=_check_points)
    diagnostics_period: float = param(1.0, 'seconds (node clock) between diagnostics', 0.05,
                                      60.0)
    time_jump_threshold: float = param(1.0, 'an image stamp this many seconds before the newest '
                                       'one, or the node clock going back this far, is a time '
                                       'jump (simulation restarted): the buffers are cleared',
                                       0.001, 3600.0)

    combinations: ClassVar[dict] = {
        'min_area <= max_area, lost_threshold <= recover_threshold (the detector and template '
        'settings)': settings_refusal}


def image_qos(params):
    """Return the QoS of the image subscriptions (sensor data unless overridden)."""
    reliability = (ReliabilityPolicy.BEST_EFFORT if params.qos_reliability == 'best_effort'
                   else ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=params.qos_depth,
                      reliability=reliability, durability=DurabilityPolicy.VOLATILE)


class TrackerNode(SpecParameters, Node):
    """Pairs stereo images by stamp, finds the targets, publishes stereo features."""

    def __init__(self, **kwargs):
        super().__init__('tracker', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(TrackerParams)
        p = self.params
        self.detector = ColourDetector(detector_settings(p))
        self.ssd = StereoTemplateTracker(template_settings(p))
        values = np.asarray(p.initial_points, dtype=float).reshape(-1, 4)
        self._pending_init = {i: v for i, v in enumerate(values)} if len(values) else None
        self.encodings = ('rgb8', 'bgr8', 'mono8') if p.method == 'ssd' else ('rgb8', 'bgr8')
        self.buffers = {side: {} for side in SIDES}
        self.lost = {side: 0 for side in SIDES}  # reported by the middleware, per camera
        self.pairs = 0
        self.last_pair = None  # stamp (ns) of the newest processed pair
        self.time = TimeGuard(self, p.time_jump_threshold, self._on_time_jump)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self.features_pub = self.create_publisher(PointCloud2, p.features_topic,
                                                  QoSProfile(depth=10))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        topics = {'left': p.left_image_topic, 'right': p.right_image_topic}
        for side in SIDES:
            self.create_subscription(
                Image, topics[side], lambda message, side=side: self._on_image(side, message),
                image_qos(p), event_callbacks=SubscriptionEventCallbacks(
                    message_lost=lambda info, side=side: self._on_lost(side, info)))
        if p.method == 'ssd':
            self.create_subscription(PointCloud2, p.init_topic, self._on_init,
                                     QoSProfile(depth=10))
        self.get_logger().info('tracking with %s on %s and %s'
                               % (p.method, p.left_image_topic, p.right_image_topic))

    # -- callbacks ---------------------------------------------------------------------------
    def _on_image(self, side, message):
        """Decode an image, buffer it, and process the pair once both stamps match."""
        stamp = nanoseconds_from_stamp(message.header.stamp)
        try:
            image = self._decode(message)
        except InvalidMessage as error:
            self.log.warn('images_' + error.kind, '%s image at %d ns rejected: %s'
                          % (side, stamp, error))
            return
        if self.time.check(stamp) == 'future':
            self.log.warn('images_future_stamp', '%s image at %d ns rejected: stamp ahead of '
                          'the clock (sent before a time jump?)' % (side, stamp))
            return
        if self.last_pair is not None and stamp <= self.last_pair:
            self.log.warn('images_out_of_order', '%s image at %d ns rejected: not newer than '
                          'the last pair (%d ns)' % (side, stamp, self.last_pair))
            return
        other = 'right' if side == 'left' else 'left'
        partner = self.buffers[other].pop(stamp, None)
        if partner is None:
            self.buffers[side][stamp] = (image, message.header.frame_id)
            self._trim(side)
            return
        pair = {side: (image, message.header.frame_id), other: partner}
        self._drop_older(stamp)
        self._process(stamp, pair['left'], pair['right'][0])

    def _on_lost(self, side, info):
        """Count the images the middleware reports lost in transport (never delivered)."""
        self.lost[side] = info.total_count
        self.log.warn('images_lost', '%d %s images lost in transport (%d in all on this topic)'
                      % (info.total_count_change, side, info.total_count))

    def _on_init(self, message):
        """Take the points of a STEREO_FEATURES message as the next targets to track."""
        try:
            features = features_from_message(message)
        except InvalidMessage as error:
            self.log.warn('init_' + error.kind, 'init features rejected: %s' % error)
            return
        self._pending_init = features
        self.get_logger().info('ssd: %d targets to initialise on the next image pair'
                               % len(features))

    def _on_time_jump(self, reason):
        """Time went back (simulation restarted): forget buffered images and the last pair."""
        for side in SIDES:
            self.buffers[side].clear()
        self.last_pair = None
        self.log.warn('time_jumps', 'time jumped back (%s): image buffers cleared' % reason)

    def _apply_parameters(self, parameters):
        """Apply accepted runtime changes to the detector and the template trackers."""
        self.params = updated(self.params, parameters)
        self.detector.settings = detector_settings(self.params)
        settings = template_settings(self.params)
        self.ssd.settings = self.ssd.left.settings = self.ssd.right.settings = settings

    # -- helpers -----------------------------------------------------------------------------
    def _decode(self, message):
        """Return the RGB pixels (H, W, 3) of an image message, or raise ValueError."""
        if message.encoding not in self.encodings:
            raise InvalidMessage('encoding', 'unsupported encoding %r (%s takes %s)' % (
                message.encoding, self.params.method, ', '.join(self.encodings)))
        image = array_from_image(message, message.encoding)
        if message.encoding == 'bgr8':
            return np.ascontiguousarray(image[..., ::-1])
        if message.encoding == 'mono8':
            return np.repeat(image[..., None], 3, axis=2)
        return image

    def _trim(self, side):
        """Drop the oldest buffered images of ``side`` beyond ``pair_buffer``."""
        buffer = self.buffers[side]
        while len(buffer) > self.params.pair_buffer:
            oldest = min(buffer)
            del buffer[oldest]
            self.log.warn('images_buffer_full', '%s image at %d ns dropped: %d images wait for '
                          'their partner already' % (side, oldest, self.params.pair_buffer))

    def _drop_older(self, stamp):
        """Drop buffered images older than ``stamp``: their partner will not come.

        Before the first pair (start-up: one camera's subscription may match
        after the other's first images) a drop is logged at info, later a
        warning; both are counted as ``images_unpaired``.
        """
        start_up = self.last_pair is None
        log = self.log.info if start_up else self.log.warn
        for side in SIDES:
            other = 'right' if side == 'left' else 'left'
            for old in [s for s in self.buffers[side] if s < stamp]:
                del self.buffers[side][old]
                log('images_unpaired', '%s image at %d ns dropped: no %s image with the same '
                    'stamp%s' % (side, old, other, ' (before the first pair)' if start_up else ''))

    def _process(self, stamp, left, right_image):
        """Track the targets in a stamped pair and publish the stereo features."""
        left_image, frame_id = left
        self.last_pair = stamp
        if left_image.shape != right_image.shape:
            self.log.warn('images_size_mismatch', 'image pair at %d ns rejected: left %s, right '
                          '%s' % (stamp, left_image.shape[1::-1], right_image.shape[1::-1]))
            return
        if self.params.method == 'detect':
            features = self.detector.track(left_image, right_image)
        else:
            features = self._track_ssd(left_image, right_image)
            if features is None:
                return
        self.pairs += 1
        # Serialized here: rclpy would convert a PointField object per field.
        self.features_pub.publish(features_message(features, stamp_from_nanoseconds(stamp),
                                                   frame_id, serialized=True))

    def _track_ssd(self, left, right):
        """Initialise on pending points if any, then track; None before any initialisation."""
        if self._pending_init is not None:
            points, self._pending_init = self._pending_init, None
            try:
                self.ssd.initialise(left, right, points)
                self.get_logger().info('ssd: tracking %d targets' % len(points))
            except ValueError as error:
                self.log.warn('init_refused', 'ssd initialisation refused: %s' % error)
        if not self.ssd.initialised:
            return None
        return self.ssd.track(left, right)

    # -- diagnostics -------------------------------------------------------------------------
    def diagnostics(self):
        """Return the tracker's ``DiagnosticStatus``: counters and buffer sizes."""
        counts = self.log.counts
        values = {'pairs_processed': self.pairs,
                  'pending_left': len(self.buffers['left']),
                  'pending_right': len(self.buffers['right']),
                  'pair_buffer': self.params.pair_buffer,
                  'frames_dropped': sum(counts.get('images_' + k, 0) for k in IMAGE_DROPS),
                  'images_rejected': sum(counts.get('images_' + k, 0)
                                         for k in IMAGE_REJECTIONS)}
        for kind in IMAGE_REJECTIONS + IMAGE_DROPS:
            values['images_' + kind] = counts.get('images_' + kind, 0)
        values['images_lost'] = sum(self.lost.values())
        values['init_rejected'] = self.log.total('init_')
        values['time_jumps'] = self.time.jumps
        values[PARAMETERS_REFUSED] = counts.get(PARAMETERS_REFUSED, 0)
        return DiagnosticStatus(
            level=DiagnosticStatus.OK, name='%s: stereo tracker' % self.get_fully_qualified_name(),
            message='%s, %d pairs' % (self.params.method, self.pairs), hardware_id='visuomotor',
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_diagnostics(self):
        array = DiagnosticArray(status=[self.diagnostics()])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)

    def destroy_node(self):
        """Unregister the clock's jump callback, then destroy the node."""
        self.time.destroy()
        return super().destroy_node()


def main(args=None):
    """Run the tracker until SIGINT; exit code 2 if a parameter is refused at start-up."""
    run(TrackerNode, args)


if __name__ == '__main__':
    main()
