"""The visualizer node: the overlay picture and the markers, only while someone watches.

Publishes

- ``visuomotor/overlay`` (``sensor_msgs/Image``, bgr8): the left and right
  images side by side with every tracked target (id), the goal features, the
  features predicted after the servo's commanded step, the error vectors and
  a one-line status (:func:`visuomotor_ros.overlay.draw_overlay`); stamped
  with the images' stamp, in the left camera's frame;
- ``visuomotor/markers`` (``visualization_msgs/MarkerArray``, ``base_frame``):
  the hand (forward kinematics of the joint states), the servo's next step
  (an arrow to the ``goal_pose`` it sent, and that pose's axes), the goal
  hand pose the learned model implies (the servo's solve of Sec. VI without
  its step limits, from the learner's parameters and the servo's goal
  features; thick axes) and, with
  ``ground_truth`` (the simulation), the world's hand pose, cameras and
  targets in grey (``truth/*``: the bridge's ``ee_pose``, its rig parameters,
  read from the bridge and followed on ``/parameter_events``, and the scene
  file). The learner's own estimate (``learner/*``) is published on the same
  topic by the learner (:func:`visuomotor_ros.markers.publish_learner_markers`).

Cost-free when nobody subscribes: a steady timer checks each publisher's
subscription count first, and the node holds the input subscriptions of an
output (images, features, the servo's prediction and status for the overlay;
the hand, the goal and the truth for the markers) only while that output has
a subscriber: it subscribes when one appears and drops them, with what they
brought, when the last one leaves. Inputs are stored as they come and only
converted when drawn. Each output is published at most once per ``period``.
"""

from collections import OrderedDict
from dataclasses import dataclass

import cv2
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import GetParameters
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image, JointState, PointCloud2
from visualization_msgs.msg import MarkerArray

from visuomotor_ros.conversions import (array_from_image, image_from_array, InvalidMessage,
                                        marker_from_points, nanoseconds_from_stamp,
                                        transform_from_pose_stamped)
from visuomotor_ros.core.geometry import invert_transform
from visuomotor_ros.interfaces import (features_from_message, parameters_from_message,
                                       SERVO_PREDICTION, table_from_message)
from visuomotor_ros.markers import (axes_segments, axis_colours, COLOURS, rig_markers,
                                    step_geometry, transform_points)
from visuomotor_ros.nodes.common import param, RateLimitedLogger, run, SpecParameters
from visuomotor_ros.nodes.poses import dh_table_from_params, hand_pose_from_message, \
    KinematicsParams
from visuomotor_ros.nodes.servo import ServoParams
from visuomotor_ros.overlay import draw_overlay, status_line
from visuomotor_ros.servoing import servo_step

SIDES = ('left', 'right')
#: Images and features kept per input to pair them by stamp.
KEPT = 8
#: The bridge parameters that place the simulated cameras on the hand.
RIG_PARAMETERS = ('baseline', 'standoff', 'toe_in', 'tilt', 'grasp_pan', 'grasp_tilt',
                  'grasp_offset')


@dataclass(frozen=True)
class VisualizerParams(KinematicsParams):
    """The visualizer's parameters (the hand pose source is the learner's, same names)."""

    left_image_topic: str = param('stereo/left/image_raw', 'input: left image (rgb8, bgr8 '
                                  'or mono8), subscribed only while the overlay is watched')
    right_image_topic: str = param('stereo/right/image_raw', 'input: right image')
    features_topic: str = param('features', 'input: STEREO_FEATURES PointCloud2')
    prediction_topic: str = param('servo/predicted', "input: the servo's SERVO_PREDICTION "
                                  '(goal features and the features predicted after its step)')
    status_topic: str = param('servo/status', "input: the servo's DiagnosticStatus")
    goal_topic: str = param('goal_pose', "input: the servo's goal (PoseStamped, base_frame)")
    parameters_topic: str = param('visuomotor/parameters', "input: the learner's PARAMETERS "
                                  '(the goal hand pose the model implies, for the markers)')
    overlay_topic: str = param('visuomotor/overlay', 'output: the annotated stereo image '
                               '(bgr8)')
    markers_topic: str = param('visuomotor/markers', 'output: MarkerArray (base_frame)')
    period: float = param(0.1, 'seconds (steady clock) between overlays and between marker '
                          'arrays, at most', 0.01, 10.0)
    hand_frame: str = param('hand', 'frame of the hand-frame markers (no tf is published: '
                            'display them with a tf from base_frame to it)')
    ground_truth: bool = param(False, "simulation: also publish the world's truth (truth/* "
                               "markers) from the bridge's ee_pose, rig parameters and scene")
    truth_pose_topic: str = param('ee_pose', "input (ground_truth): the bridge's hand pose")
    bridge_node: str = param('/bridge', '(ground_truth) the bridge node whose rig parameters '
                             'place the cameras')


def newest_pair(left, right, features):
    """Return the stamp to draw: the newest with both images, preferring one with features.

    ``left``, ``right``, ``features`` are collections of stamps (ns). The
    newest stamp held by both images and the features wins; without one, the
    newest stamp of both images (drawn without features); None without a pair.
    """
    both = set(left) & set(right)
    if not both:
        return None
    tracked = both & set(features)
    return max(tracked) if tracked else max(both)


def bgr_from_image(message):
    """Return the pixels of an rgb8, bgr8 or mono8 ``sensor_msgs/Image`` as BGR (H, W, 3)."""
    encoding = message.encoding
    if encoding not in ('rgb8', 'bgr8', 'mono8'):
        raise InvalidMessage('encoding', 'cannot draw on a %r image' % encoding)
    array = array_from_image(message, encoding)
    if encoding == 'rgb8':
        return cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    if encoding == 'mono8':
        return cv2.cvtColor(array, cv2.COLOR_GRAY2BGR)
    return array


def truth_camera_poses(values):
    """Return ``^S E_C`` (2, 4, 4) of the simulated cameras from the bridge's rig parameters."""
    from visuomotor_ros.simulation import Grasp, RigSpec
    rig = RigSpec(baseline=values['baseline'], standoff=values['standoff'],
                  toe_in=values['toe_in'], tilt=values['tilt'])
    grasp = Grasp(values['grasp_pan'], values['grasp_tilt'], tuple(values['grasp_offset']))
    mount = rig.hand_from_rig() @ grasp.transform()
    return np.stack([mount @ rig.rig_from_camera(side) for side in SIDES])


def _keep(buffer, stamp, message):
    buffer[stamp] = message
    while len(buffer) > KEPT:
        buffer.popitem(last=False)


class VisualizerNode(SpecParameters, Node):
    """Draws the overlay and the markers while someone subscribes to them."""

    def __init__(self, **kwargs):
        super().__init__('visualizer', **kwargs)
        self.log = RateLimitedLogger(self)
        self.params = self.declare_spec(VisualizerParams)
        p = self.params
        self.dh = dh_table_from_params(p)
        self.images = {side: OrderedDict() for side in SIDES}
        self.features = OrderedDict()
        self.prediction = self.status = self.goal = self.hand = self.truth = None
        self.parameters = self.goal_features = None
        self.hands = OrderedDict()  # recent hand messages by stamp
        self.rig_values, self.scene = {}, None
        self.last_overlay = -1
        self.counts = {'overlays': 0, 'marker_arrays': 0}
        self.held = {'overlay': None, 'markers': None}  # the input subscriptions of each
        self.overlay_pub = self.create_publisher(Image, p.overlay_topic, QoSProfile(depth=2))
        self.markers_pub = self.create_publisher(MarkerArray, p.markers_topic, 10)
        if p.ground_truth:
            self.bridge_client = self.create_client(GetParameters,
                                                    p.bridge_node + '/get_parameters')
        self.bridge_request = None
        self.create_timer(p.period, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _inputs(self, output):
        """Return the subscriptions ``output`` ('overlay' or 'markers') needs, as created."""
        p, depth = self.params, QoSProfile(depth=10)

        def store(name):
            return lambda message: setattr(self, name, message)
        if output == 'overlay':
            # Reliable, as the tracker's images in the configuration: on a loaded host
            # best-effort 640x480 images lose fragments, and a lost image is a lost overlay.
            return [self.create_subscription(Image, topic,
                                             lambda m, side=side: self._on_image(side, m),
                                             QoSProfile(depth=2))
                    for side, topic in (('left', p.left_image_topic),
                                        ('right', p.right_image_topic))] + [
                self.create_subscription(PointCloud2, p.features_topic, self._on_features,
                                         depth),
                self.create_subscription(PointCloud2, p.prediction_topic, store('prediction'),
                                         depth),
                self.create_subscription(DiagnosticStatus, p.status_topic, store('status'),
                                         depth)]
        hand = (JointState, p.joint_states_topic) if p.pose_source == 'joint_states' else (
            PoseStamped, p.pose_topic)
        inputs = [self.create_subscription(hand[0], hand[1], self._on_hand, depth),
                  self.create_subscription(PoseStamped, p.goal_topic, store('goal'), depth),
                  self.create_subscription(PointCloud2, p.parameters_topic,
                                           store('parameters'), depth),
                  self.create_subscription(PointCloud2, p.prediction_topic,
                                           store('goal_features'), depth)]
        if p.ground_truth:
            inputs += [self.create_subscription(PoseStamped, p.truth_pose_topic,
                                                store('truth'), depth),
                       self.create_subscription(ParameterEvent, '/parameter_events',
                                                self._on_parameter_event, QoSProfile(depth=50))]
        return inputs

    def _hold_inputs(self, output, wanted):
        """Hold the inputs of ``output`` exactly while it has a subscriber; forget them after."""
        if wanted and self.held[output] is None:
            self.held[output] = self._inputs(output)
        elif not wanted and self.held[output] is not None:
            for subscription in self.held[output]:
                self.destroy_subscription(subscription)
            self.held[output] = None
            if output == 'overlay':
                self.images = {side: OrderedDict() for side in SIDES}
                self.features.clear()
                self.prediction = self.status = None
            else:
                self.hand = self.goal = self.truth = self.bridge_request = None
                self.parameters = self.goal_features = None
                self.hands.clear()
                self.rig_values = {}

    # -- inputs ------------------------------------------------------------------------------
    def _on_image(self, side, message):
        _keep(self.images[side], nanoseconds_from_stamp(message.header.stamp), message)

    def _on_hand(self, message):
        self.hand = message
        _keep(self.hands, nanoseconds_from_stamp(message.header.stamp), message)

    def _on_features(self, message):
        _keep(self.features, nanoseconds_from_stamp(message.header.stamp), message)

    def _on_parameter_event(self, event):
        if event.node != self.params.bridge_node:
            return
        for parameter in list(event.new_parameters) + list(event.changed_parameters):
            if parameter.name in RIG_PARAMETERS:
                self.rig_values[parameter.name] = parameter_value_to_python(parameter.value)

    def _ask_bridge(self):
        """Ask the bridge for its rig parameters once its service is there (ground truth)."""
        if self.bridge_request is None and self.bridge_client.service_is_ready():
            request = GetParameters.Request(names=list(RIG_PARAMETERS))
            self.bridge_request = self.bridge_client.call_async(request)
            self.bridge_request.add_done_callback(self._on_bridge_parameters)

    def _on_bridge_parameters(self, future):
        response = future.result()
        if response is None or len(response.values) != len(RIG_PARAMETERS):
            self.bridge_request = None  # ask again
            return
        for name, value in zip(RIG_PARAMETERS, response.values):
            self.rig_values.setdefault(name, parameter_value_to_python(value))

    # -- outputs -----------------------------------------------------------------------------
    def _on_timer(self):
        overlay = self.overlay_pub.get_subscription_count() > 0
        markers = self.markers_pub.get_subscription_count() > 0
        self._hold_inputs('overlay', overlay)
        self._hold_inputs('markers', markers)
        if overlay:
            self.publish_overlay()
        if markers:
            if self.params.ground_truth:
                self._ask_bridge()
            self.publish_markers()

    def _status_values(self):
        return {kv.key: kv.value for kv in self.status.values} if self.status else {}

    def overlay_image(self):
        """Return the overlay's pixels (BGR) and the left image message drawn, or None."""
        stamp = newest_pair(self.images['left'], self.images['right'], self.features)
        if stamp is None or stamp <= self.last_overlay:
            return None
        left, right = self.images['left'][stamp], self.images['right'][stamp]
        current = goal = predicted = None
        try:
            pixels = [bgr_from_image(left), bgr_from_image(right)]
            if stamp in self.features:
                current = features_from_message(self.features[stamp])
            if self.prediction is not None:
                ids, rows = table_from_message(self.prediction, SERVO_PREDICTION)
                goal = {int(i): r[4:] for i, r in zip(ids, rows)}
                predicted = {int(i): r[:4] for i, r in zip(ids, rows)}
        except ValueError as error:
            self.log.warn('inputs_rejected', 'overlay input rejected: %s' % error)
            self.last_overlay = stamp
            return None
        values = self._status_values()
        if values.get('mode') != 'servo':
            predicted = None  # a prediction is about the step in flight, in servo mode only
        canvas = draw_overlay(pixels[0], pixels[1], current, goal, predicted,
                              status_line(values))
        self.last_overlay = stamp
        return canvas, left

    def publish_overlay(self):
        """Draw and publish the overlay of the newest stereo pair not drawn yet."""
        drawn = self.overlay_image()
        if drawn is None:
            return
        canvas, left = drawn
        self.overlay_pub.publish(image_from_array(canvas, 'bgr8', left.header.stamp,
                                                  left.header.frame_id))
        self.counts['overlays'] += 1

    def hand_pose(self, message=None):
        """Return the hand pose ``^B E_S`` (4, 4) of a joint state (or pose), or None.

        Default: the newest one received.
        """
        message = message or self.hand
        if message is None:
            return None
        try:
            return hand_pose_from_message(message, self.dh, self.params)
        except InvalidMessage as error:
            self.log.warn('inputs_rejected', 'hand pose rejected: %s' % error)
            return None

    def marker_array(self):
        """Return the servo's (and, with ground truth, the world's) markers as a MarkerArray."""
        p = self.params
        array = MarkerArray()
        pose = self.hand_pose()
        if pose is None:
            return array
        stamp = self.hand.header.stamp
        colour = COLOURS['servo']
        hand_axes = axes_segments(pose, 0.08)
        array.markers.append(marker_from_points('servo/hand', 0, 'lines', hand_axes, colour,
                                                p.base_frame, stamp, 0.004,
                                                axis_colours(hand_axes)))
        if self.goal is not None:
            try:
                goal = transform_from_pose_stamped(self.goal, p.base_frame)
                arrow, goal_axes = step_geometry(pose, goal)
                array.markers.append(marker_from_points('servo/step', 0, 'arrow', arrow, colour,
                                                        p.base_frame, stamp, 0.004))
                array.markers.append(marker_from_points('servo/goal', 0, 'lines', goal_axes,
                                                        colour, p.base_frame, stamp, 0.004,
                                                        axis_colours(goal_axes)))
            except ValueError as error:
                self.log.warn('inputs_rejected', 'goal pose rejected: %s' % error)
        goal_hand = self.goal_hand_pose()
        if goal_hand is not None:
            axes = axes_segments(goal_hand, 0.08)
            array.markers.append(marker_from_points('servo/goal_hand', 0, 'lines', axes, colour,
                                                    p.base_frame, stamp, 0.008,
                                                    axis_colours(axes)))
        if p.ground_truth:
            array.markers.extend(self._truth_markers(stamp))
        return array

    def goal_hand_pose(self):
        """Return the hand pose the learned model puts the goal view at, or None.

        The servo's own step (:func:`visuomotor_ros.servoing.servo_step`, with
        its default confidence threshold and loss) without step limits: the
        hand pose at the parameters' stamp times ``inv(H)`` of Sec. VI.
        """
        if self.parameters is None or self.goal_features is None:
            return None
        defaults = ServoParams()
        try:
            table = parameters_from_message(self.parameters)
            ids, rows = table_from_message(self.goal_features, SERVO_PREDICTION)
            stamp = nanoseconds_from_stamp(self.parameters.header.stamp)
            if not self.hands:
                return None
            nearest = min(self.hands, key=lambda s: abs(s - stamp))
            pose = self.hand_pose(self.hands[nearest])
            if pose is None:
                return None
            step = servo_step(pose, table, {int(i): r[4:] for i, r in zip(ids, rows)}, 0.0,
                              defaults.confidence_threshold, 1e6, 1e6, defaults.min_targets,
                              defaults.loss, defaults.robust_scale, defaults.outlier_threshold)
        except ValueError as error:
            self.log.warn('inputs_rejected', 'goal hand pose not estimated: %s' % error)
            return None
        return step.goal_pose

    def _truth_markers(self, stamp):
        if self.truth is None or any(name not in self.rig_values for name in RIG_PARAMETERS):
            return []
        try:
            pose = transform_from_pose_stamped(self.truth, self.params.base_frame)
            cameras = truth_camera_poses(self.rig_values)
            if self.scene is None:
                from visuomotor_ros.simulation import load_scene
                self.scene = np.array([t['position'] for t in load_scene()['targets']])
            points = transform_points(invert_transform(pose), self.scene)
        except (ValueError, OSError) as error:
            self.log.warn('inputs_rejected', 'ground truth not drawn: %s' % error)
            return []
        return rig_markers(cameras, list(range(len(points))), points, pose, stamp,
                           self.params.base_frame, self.params.hand_frame, 'truth').markers

    def publish_markers(self):
        """Publish the marker array (nothing before a hand pose is known)."""
        array = self.marker_array()
        if array.markers:
            self.markers_pub.publish(array)
            self.counts['marker_arrays'] += 1


def main(args=None):
    """Run the visualizer until SIGINT; exit code 2 if a parameter is refused at start-up."""
    run(VisualizerNode, args)


if __name__ == '__main__':
    main()
