"""The live pictures: the overlay drawing, the marker geometry, the servo's prediction, the node.

Independent references: the synthetic rig's projection (the prediction after
a step), the transforms written out here (the marker geometry), the pixels
of the drawn picture. The node test runs the visualizer in-process: no work
and no image subscription while nobody watches, an overlay once someone does.
"""

import time

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image

from visuomotor_ros.conversions import (array_from_image, image_from_array, marker_from_points,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core import geometry
from visuomotor_ros.interfaces import (features_message, predicted_after, SERVO_PREDICTION,
                                       table_message)
from visuomotor_ros.markers import (axes_segments, frustum_segments, publish_learner_markers,
                                    rig_geometry, rig_markers, step_geometry, transform_points)
from visuomotor_ros.nodes.visualizer import newest_pair, VisualizerNode
from visuomotor_ros.overlay import BAND, COLOURS, draw_overlay, status_line
from visuomotor_ros.synthetic import home_pose, scene_targets, SyntheticRig

from conftest import node_of


def test_the_prediction_after_a_step_is_where_the_rig_sees_the_targets():
    rng = np.random.default_rng(4)
    rig, home = SyntheticRig(), home_pose()
    points = scene_targets(rng, home, rig, n=6)
    worst, checked = 0.0, 0
    for _ in range(20):
        D = geometry.random_transform(rng, 0.15, 0.04)
        x1, d1 = rig.project(home, points)
        x2, d2 = rig.project(home @ D, points)
        visible = np.flatnonzero(np.all(d1 > 0.05, axis=1) & np.all(d2 > 0.05, axis=1))
        table = {int(i): (x1[i], 1.0, rig.true_parameters(home, points[i])) for i in visible}
        goal = {int(i): x1[i] + 1.0 for i in visible}
        ids, rows = predicted_after(table, goal, D)
        assert ids == sorted(goal)
        np.testing.assert_array_equal(rows[:, 4:], np.array([goal[i] for i in ids]))
        worst = max(worst, np.abs(rows[:, :4] - x2[ids]).max())
        checked += len(ids)
    assert checked >= 60 and worst < 1e-9
    # Without parameters (NaN) a target is predicted nowhere, its goal still listed.
    ids, rows = predicted_after({0: (x1[0], 0.0, np.full((2, 36), np.nan))}, {0: x1[0]},
                                np.eye(4))
    assert ids == [0] and np.all(np.isnan(rows[0, :4])) and np.all(rows[0, 4:] == x1[0])


def _blank(height=120, width=160, value=90):
    return np.full((height, width, 3), value, dtype=np.uint8)


def test_the_overlay_puts_both_images_side_by_side_under_the_status_band():
    left, right = _blank(value=80), _blank(value=140)
    current = {3: (40.0, 50.0, 100.0, 60.0)}
    goal = {3: (60.0, 70.0, 120.0, 80.0)}
    predicted = {3: (50.0, 60.0, 110.0, 70.0)}
    canvas = draw_overlay(left, right, current, goal, predicted, 'servo servo: moving')
    assert canvas.shape == (120 + BAND, 320, 3) and canvas.dtype == np.uint8
    assert tuple(canvas[2, 300]) == COLOURS['band']
    # Untouched corners keep the images' pixels, left then right.
    assert tuple(canvas[-1, 0]) == (80, 80, 80) and tuple(canvas[-1, -1]) == (140, 140, 140)
    # The tracked target's dot sits on its features in each half.
    for x, y in ((40, 50), (160 + 100, 60)):
        assert tuple(canvas[BAND + y, x]) == COLOURS['current']
    # The goal's square passes through (x - 6, y) in each half.
    for x, y in ((60, 70), (160 + 120, 80)):
        patch = canvas[BAND + y - 1:BAND + y + 2, x - 7:x - 4].reshape(-1, 3)
        assert any(np.abs(p.astype(int) - COLOURS['goal']).max() < 60 for p in patch)
    # NaN features are skipped; images of two sizes are refused.
    draw_overlay(left, right, {1: (np.nan,) * 4}, None, {1: (np.nan,) * 4})
    with pytest.raises(ValueError, match='one size'):
        draw_overlay(left, _blank(width=100))


def test_the_status_line_says_mode_state_error_and_iteration():
    assert status_line({}) == 'servo: no status yet'
    line = status_line({'mode': 'servo', 'state': 'holding', 'hold': 'low_confidence',
                        'image_error_px': '3.2100', 'iteration': '4', 'targets': '5',
                        'goal_targets': '6'})
    assert line == ('servo (servo mode): holding (low_confidence) | error 3.2100 px | '
                    'iteration 4 | targets 5/6')


def test_the_overlay_draws_the_newest_pair_preferring_one_with_features():
    assert newest_pair([1, 2, 3], [2, 3], [2]) == 2
    assert newest_pair([1, 2, 3], [2, 3], []) == 3
    assert newest_pair([1], [2], [1, 2]) is None


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 2 ** 31 - 1))
def test_marker_geometry_in_the_base_frame_is_the_hand_frame_geometry_moved_by_the_hand(seed):
    rng = np.random.default_rng(seed)
    cameras = np.stack([geometry.random_transform(rng, 0.5, 0.1) for _ in range(2)])
    points = rng.normal(size=(5, 3))
    hand = geometry.random_transform(rng, 3.0, 1.0)
    in_hand, p_hand = rig_geometry(cameras, points, None)
    in_base, p_base = rig_geometry(cameras, points, hand)
    np.testing.assert_allclose(in_base, in_hand @ hand[:3, :3].T + hand[:3, 3], atol=1e-12)
    np.testing.assert_allclose(p_base, points @ hand[:3, :3].T + hand[:3, 3], atol=1e-12)
    # Each camera: a frustum whose four edges leave its optical centre towards +z (16 points),
    # then its axes (6 points).
    for k, E in enumerate(cameras):
        frustum = in_hand[22 * k:22 * k + 16]
        np.testing.assert_allclose(frustum[0:8:2], np.tile(E[:3, 3], (4, 1)), atol=1e-12)
        depth = (frustum[1:8:2] - E[:3, 3]) @ E[:3, 2]
        np.testing.assert_allclose(depth, 0.05, atol=1e-12)
        axes = in_hand[22 * k + 16:22 * k + 22]
        np.testing.assert_allclose(axes[1::2] - axes[0::2], 0.03 * E[:3, :3].T, atol=1e-12)


def test_axes_frustum_and_step_shapes_and_refusals():
    E = geometry.transform_from(geometry.rotation_from_rotvec([0.0, 0.0, np.pi / 2]),
                                [1.0, 2.0, 3.0])
    np.testing.assert_allclose(axes_segments(E, 1.0)[1], [1.0, 3.0, 3.0], atol=1e-12)
    assert frustum_segments(E).shape == (16, 3)
    arrow, axes = step_geometry(np.eye(4), E)
    np.testing.assert_allclose(arrow, [[0, 0, 0], [1, 2, 3]])
    assert axes.shape == (6, 3)
    np.testing.assert_allclose(transform_points(E, [[1.0, 0.0, 0.0]]), [[1.0, 3.0, 3.0]],
                               atol=1e-12)
    with pytest.raises(ValueError, match=r'shape \(2, 4, 4\)'):
        rig_geometry(np.eye(4), np.zeros((1, 3)))
    with pytest.raises(ValueError, match='even number'):
        marker_from_points('a', 0, 'lines', np.zeros((3, 3)), (1, 1, 1, 1), 'base_link')
    with pytest.raises(ValueError, match='kind must be'):
        marker_from_points('a', 0, 'cubes', np.zeros((2, 3)), (1, 1, 1, 1), 'base_link')


class _Rig:
    observable = True

    def camera_poses(self):
        return np.stack([np.eye(4), geometry.transform_from(np.eye(3), [0.1, 0.0, 0.0])])

    def triangulate(self, states):
        if np.any(states[:, 0] < 0):   # as the rig model: a state behind a camera fails all
            raise ValueError('states triangulate behind a camera')
        return np.column_stack([states[:, 0] / 1000.0, states[:, 1] / 1000.0,
                                np.full(len(states), 0.5)])


class _Publisher:
    def __init__(self, subscribers):
        self.subscribers, self.published = subscribers, []

    def get_subscription_count(self):
        return self.subscribers

    def publish(self, message):
        self.published.append(message)


def test_the_learner_publishes_its_rig_only_when_watched_and_observable():
    features = {2: (100.0, 200.0, 90.0, 200.0), 5: (-1.0, 3.0, -2.0, 3.0)}
    hand = geometry.transform_from(np.eye(3), [0.5, 0.0, 0.4])
    quiet = _Publisher(0)
    assert not publish_learner_markers(quiet, _Rig(), features, hand, None)
    unobservable = _Rig()
    unobservable.observable = False
    watched = _Publisher(1)
    assert not publish_learner_markers(watched, unobservable, features, hand, None)
    assert publish_learner_markers(watched, _Rig(), features, hand, None)
    (array,) = watched.published
    by_ns = {(m.ns, m.id): m for m in array.markers}
    targets = by_ns[('learner/targets', 0)]
    assert targets.header.frame_id == 'base_link' and len(targets.points) == 1
    assert (targets.points[0].x, targets.points[0].z) == pytest.approx((0.6, 0.9))
    assert by_ns[('learner/targets_hand', 0)].header.frame_id == 'hand'
    assert by_ns[('learner/ids', 0)].text == '2'
    assert len(by_ns[('learner/cameras', 0)].points) == 44


def test_rig_markers_of_the_truth_use_their_own_namespaces():
    array = rig_markers(np.stack([np.eye(4)] * 2), [0], np.zeros((1, 3)), np.eye(4), None,
                        set_name='truth')
    assert {m.ns for m in array.markers} == {'truth/cameras', 'truth/targets', 'truth/ids',
                                             'truth/cameras_hand', 'truth/targets_hand',
                                             'truth/ids_hand'}


def _spin(executor, until, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not until():
        executor.spin_once(timeout_sec=0.05)
    return until()


def test_the_visualizer_does_no_work_unwatched_and_draws_once_watched():
    context, node = node_of(VisualizerNode, period=0.05)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    watcher = rclpy.create_node('overlay_watcher', context=context)
    try:
        stamp = stamp_from_nanoseconds(2_000_000_000)
        height, width = 480, 640
        rng = np.random.default_rng(0)
        pixels = {side: rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
                  for side in ('left', 'right')}
        executor.spin_once(timeout_sec=0.1)
        node._on_timer()
        assert node.held == {'overlay': None, 'markers': None} and node.counts['overlays'] == 0
        received = []
        watcher.create_subscription(Image, 'visuomotor/overlay', received.append, 5)
        assert _spin(executor, lambda: node.held['overlay'] is not None)
        for side in ('left', 'right'):
            node._on_image(side, image_from_array(pixels[side], 'rgb8', stamp,
                                                  '%s_camera_optical' % side))
        node.features[2_000_000_000] = features_message({1: (100.0, 120.0, 90.0, 120.0)},
                                                        stamp, 'left_camera_optical')
        node.prediction = table_message(SERVO_PREDICTION, [1], [[101.0, 121.0, 91.0, 121.0,
                                                                 110.0, 130.0, 100.0, 130.0]],
                                        stamp, 'left_camera_optical')
        watcher_executor = SingleThreadedExecutor(context=context)
        watcher_executor.add_node(watcher)
        assert _spin(executor, lambda: node.counts['overlays'] == 1)
        assert _spin(watcher_executor, lambda: received)
        picture = array_from_image(received[0], 'bgr8')
        assert picture.shape == (height + BAND, 2 * width, 3)
        assert received[0].header.stamp == stamp
        # Drawn once per stereo pair: nothing new, nothing drawn.
        node._on_timer()
        assert node.counts['overlays'] == 1
        # The cost of one overlay of two 640 x 480 images (printed, not asserted).
        started = time.perf_counter()
        for k in range(20):
            node.last_overlay = -1
            node.publish_overlay()
        print('\noverlay: %.2f ms per frame (2 x 640 x 480 rgb8 in, bgr8 out)'
              % ((time.perf_counter() - started) / 20 * 1e3))
        # The last watcher leaves: the image subscriptions go, the buffers are emptied.
        watcher.destroy_node()
        assert _spin(executor, lambda: node.held['overlay'] is None)
        assert not node.images['left'] and not node.images['right']
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_the_markers_show_the_hand_the_step_and_the_worlds_truth():
    from visuomotor_ros.conversions import joint_state_from_positions, pose_stamped_from_transform
    from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
    from visuomotor_ros.nodes.bridge import BridgeParams
    from visuomotor_ros.nodes.visualizer import RIG_PARAMETERS, truth_camera_poses
    from visuomotor_ros.simulation import WamWorld, WorldConfig
    context, node = node_of(VisualizerNode, ground_truth=True)
    try:
        assert node.marker_array().markers == []   # no hand pose yet: nothing to show
        stamp = stamp_from_nanoseconds(5)
        hand = forward_kinematics(np.asarray(WAM_READY), WAM_DH)
        goal = hand @ geometry.transform_from(np.eye(3), [0.0, 0.0, 0.03])
        node.hand = joint_state_from_positions(WAM_DH.names, WAM_READY, stamp=stamp)
        node.goal = pose_stamped_from_transform(goal, stamp, 'base_link')
        array = node.marker_array()
        by_ns = {m.ns: m for m in array.markers}
        assert set(by_ns) == {'servo/hand', 'servo/step', 'servo/goal'}
        step = by_ns['servo/step']
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in step.points],
                                   [hand[:3, 3], goal[:3, 3]], atol=1e-12)
        # The truth, once the bridge's rig parameters and ee_pose are known.
        defaults = BridgeParams()
        node.rig_values = {name: getattr(defaults, name) for name in RIG_PARAMETERS}
        node.truth = pose_stamped_from_transform(hand, stamp, 'base_link')
        by_ns = {}
        for marker in node.marker_array().markers:
            by_ns.setdefault(marker.ns, []).append(marker)
        assert len(by_ns['truth/ids']) == 6 and len(by_ns['truth/targets'][0].points) == 6
        with WamWorld(WorldConfig()) as world:
            cameras = np.stack([world.hand_from_camera(side) for side in ('left', 'right')])
            targets = world.target_positions()
        np.testing.assert_allclose(truth_camera_poses(node.rig_values), cameras, atol=1e-12)
        np.testing.assert_allclose([[p.x, p.y, p.z] for p in by_ns['truth/targets'][0].points],
                                   targets, atol=1e-6)
        centre = by_ns['truth/cameras'][0].points[0]
        np.testing.assert_allclose([centre.x, centre.y, centre.z],
                                   (hand @ cameras[0])[:3, 3], atol=1e-6)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_the_learner_node_publishes_its_rig_estimate_once_watched():
    from visualization_msgs.msg import MarkerArray
    from visuomotor_ros.nodes.learner import LearnerNode
    context, node = node_of(LearnerNode)
    watcher = rclpy.create_node('markers_watcher', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(watcher)
    try:
        features = {2: (100.0, 200.0, 90.0, 200.0)}
        stamp = stamp_from_nanoseconds(7)
        node._publish_rig_markers(stamp, features, np.eye(4))   # no rig model: nothing
        node.learner.rig_learner.rig = _Rig()  # (the learner reads its rig from there)
        received = []
        watcher.create_subscription(MarkerArray, 'visuomotor/markers', received.append, 5)
        assert _spin(executor, lambda: node.markers_pub.get_subscription_count() > 0)
        node._publish_rig_markers(stamp, features, np.eye(4))
        assert _spin(executor, lambda: received)
        assert {m.ns for m in received[0].markers} >= {'learner/cameras', 'learner/targets'}
    finally:
        executor.shutdown()
        watcher.destroy_node()
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_the_servo_publishes_its_prediction_only_when_watched():
    from visuomotor_ros.interfaces import table_from_message
    from visuomotor_ros.nodes.servo import ServoNode
    from visuomotor_ros.servo_machine import Prediction
    context, node = node_of(ServoNode, mode='idle')
    try:
        node.goal = {1: np.array([10.0, 20.0, 30.0, 40.0])}
        table = {1: (np.array([12.0, 22.0, 32.0, 42.0]), 1.0, np.full((2, 36), np.nan))}
        node.predicted_pub = _Publisher(0)
        step = Prediction(5, table, np.eye(4), np.eye(4))
        node._publish_predicted(step)
        assert node.predicted_pub.published == []
        node.predicted_pub = _Publisher(1)
        node._publish_predicted(step)
        (message,) = node.predicted_pub.published
        ids, rows = table_from_message(message, SERVO_PREDICTION)
        assert ids.tolist() == [1] and np.all(np.isnan(rows[0, :4]))
        assert rows[0, 4:].tolist() == [10.0, 20.0, 30.0, 40.0]
        assert message.header.frame_id == 'left_camera_optical'
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_the_goal_hand_pose_the_model_implies_is_where_the_goal_view_was_taken():
    from visuomotor_ros.conversions import pose_stamped_from_transform
    from visuomotor_ros.interfaces import PARAMETERS
    rng = np.random.default_rng(11)
    rig, home = SyntheticRig(), home_pose()
    points = scene_targets(rng, home, rig, n=6)
    goal_pose = home @ geometry.random_transform(rng, 0.1, 0.03)
    x1, _ = rig.project(home, points)
    x2, _ = rig.project(goal_pose, points)
    rows = [np.concatenate([x1[i], [1.0, 8, 8, 0.1, 0.1],
                            rig.true_parameters(home, points[i]).ravel()])
            for i in range(len(points))]
    stamp = stamp_from_nanoseconds(3_000_000_000)
    context, node = node_of(VisualizerNode)
    try:
        assert node.goal_hand_pose() is None
        node.parameters = table_message(PARAMETERS, range(len(points)), rows, stamp)
        node.goal_features = table_message(SERVO_PREDICTION, range(len(points)),
                                           np.hstack([x1, x2]), stamp)
        node.hands[3_000_000_000] = pose_stamped_from_transform(home, stamp, 'base_link')
        estimate = node.goal_hand_pose()
        np.testing.assert_allclose(estimate, goal_pose, atol=1e-7)
        node.hand = node.hands[3_000_000_000]
        names = {m.ns for m in node.marker_array().markers}
        assert 'servo/goal_hand' in names
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_a_refused_parameter_change_is_counted_as_in_every_node():
    from rclpy.parameter import Parameter
    context, node = node_of(VisualizerNode)
    try:
        result = node.set_parameters([Parameter('period', value=0.5)])[0]
        assert not result.successful and 'read-only' in result.reason
        assert node.log.counts == {'parameters_refused': 1}
        assert 'period' in node.log.lines['parameters_refused']
        assert node.params.period == 0.1
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
