"""Lens distortion in the simulation: the model, its inverse, the rendered images, the truth.

The plumb_bob model is checked against OpenCV's ``cv2.projectPoints`` (an
independent implementation); the rendered images against the ground truth
through the colour tracker, which sees the distorted images as a tracker node
would; the harness's named worlds against the same.
"""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from visuomotor_ros.core.geometry import random_transform, transform_from
from visuomotor_ros.experiments.harness import lens_options, SimulatedRobot
from visuomotor_ros.simulation import (CameraSpec, check_distortion, DISTORTION_LIMITS,
                                       DISTORTION_WORLDS,
                                       distort_normalised, intrinsics_matrix, Lens,
                                       NO_DISTORTION, project_points, SIDES, WamWorld,
                                       WARP_CYCLES, WARP_PHASES, WorldConfig)
from visuomotor_ros.tracking import ColourDetector

K = intrinsics_matrix(500.0, 640, 480)
SIZE = (640, 480)
#: The brief's distortion of the rig model's own family (issue 10).
MODEL_FAMILY = (-0.25, 0.05, 0.001, 0.001, 0.0)


def world_of(name, **config):
    """Return a world of one of the named distortion worlds."""
    return WamWorld(WorldConfig(**lens_options(name), **config))


def random_coefficients(rng, scale=0.5):
    """Return plumb_bob coefficients drawn within ``scale`` of the limits."""
    return rng.uniform(-1.0, 1.0, 5) * scale * np.array(DISTORTION_LIMITS) * (
        1.0, 0.3, 1.0, 1.0, 0.1)


def tracking_errors(world, rng, poses=8, max_angle=0.15, max_translation=0.05):
    """Return tracked minus true stereo points (M, 4) over random poses, and the poses' states."""
    detector = ColourDetector()
    home = world.hand_pose()
    errors, states = [], []
    for k in range(poses):
        if k:
            assert world.move_to(home @ random_transform(rng, max_angle, max_translation)
                                 ).state == 'moving'
            while world.moving:
                world.step(0.1)
        features = detector.track(*world.render_stereo())
        truth = np.hstack([world.target_pixels(side) for side in SIDES])
        for target, feature in features.items():
            errors.append(feature - truth[target])
            states.append(truth[target])
    return np.array(errors), np.array(states)


# -- the model --------------------------------------------------------------------------------

def test_plumb_bob_is_opencvs_project_points():
    rng = np.random.default_rng(21)
    checked = 0
    for _ in range(60):
        D = random_coefficients(rng)
        points = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50),
                                  rng.uniform(0.5, 1.5, 50)])
        try:
            lens = Lens(K, SIZE, D)
        except ValueError:
            continue  # a folding lens: refused, see below
        expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)
        np.testing.assert_allclose(lens.project(points), expected[:, 0], atol=1e-9)
        checked += 1
    print('plumb_bob vs cv2.projectPoints: %d of 60 lenses checked' % checked)
    assert checked >= 30


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(22)
    lens = Lens(K, SIZE, (-0.25, 0.05, 0.001, 0.001, 0.01), 1.5, WARP_PHASES['left'])
    xy = rng.uniform(-0.5, 0.5, (40, 2))
    _, J_d = distort_normalised(xy, lens.distortion, jacobian=True)
    _, J = lens.pixels_from_normalised(xy, jacobian=True)
    h = 1e-6
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        d_numeric = (distort_normalised(xy + step, lens.distortion)
                     - distort_normalised(xy - step, lens.distortion)) / (2 * h)
        np.testing.assert_allclose(J_d[:, :, axis], d_numeric, atol=1e-7)
        p_numeric = (lens.pixels_from_normalised(xy + step)
                     - lens.pixels_from_normalised(xy - step)) / (2 * h)
        np.testing.assert_allclose(J[:, :, axis], p_numeric, rtol=1e-6, atol=1e-4)


def test_warp_has_its_documented_amplitude_and_gradient():
    lens = Lens(K, SIZE, NO_DISTORTION, 1.0, WARP_PHASES['right'])
    v, u = np.mgrid[0:480:2, 0:640:2]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    w, J = lens.warp(pixels, jacobian=True)
    print('warp: peak %s px, largest gradient %.4f px/px' % (np.abs(w).max(axis=0).round(3),
                                                             np.abs(J).max()))
    assert np.all(np.abs(w).max(axis=0) <= 1.0) and np.all(np.abs(w).max(axis=0) > 0.98)
    bound = 2.0 * np.pi * max(WARP_CYCLES[0] / 640, WARP_CYCLES[1] / 480)
    assert np.abs(J).max() <= bound and np.abs(J).max() > 0.9 * bound
    assert np.abs(lens.warp(pixels) - Lens(K, SIZE, NO_DISTORTION, 1.0, WARP_PHASES['left'])
                  .warp(pixels)).max() > 0.5  # other phases in the other camera


@pytest.mark.parametrize('name', ['model_family', 'unmodeled'])
def test_source_maps_invert_the_lens_at_every_pixel(name):
    world = DISTORTION_WORLDS[name]
    lens = Lens(K, SIZE, world['left'], world['warp_px'], WARP_PHASES['left'])
    map_u, map_v = lens.source_maps()
    xy = np.linalg.solve(K[:2, :2], (np.column_stack([map_u.ravel(), map_v.ravel()])
                                     - K[:2, 2]).T).T
    v, u = np.mgrid[0:480, 0:640]
    error = np.abs(lens.pixels_from_normalised(xy) - np.column_stack([u.ravel(), v.ravel()]))
    print('%s: maps reproject to %.2g px; the corners see %.0f px beyond the image'
          % (name, error.max(), -map_u.min()))
    assert error.max() < 1e-4  # the maps' tolerance; cv2.remap resolves 1/32 px
    assert map_u.min() < -50.0  # barrel: the image sees beyond the pinhole's field of view


@pytest.mark.parametrize('coefficients, warp, match', [
    ((0.0,) * 4, 0.0, 'shape'),
    ((np.nan, 0.0, 0.0, 0.0, 0.0), 0.0, 'NaN'),
    ((2.0, 0.0, 0.0, 0.0, 0.0), 0.0, 'k1 = 2 is beyond'),
    ((0.0, 0.0, 0.2, 0.0, 0.0), 0.0, 'p1 = 0.2 is beyond'),
    ((-0.6, 0.0, 0.0, 0.0, 0.0), 0.0, 'not invertible'),
    ((-0.25, 0.0, 0.0, 0.0, 0.0), 0.0, 'not invertible'),  # folds before the corners
    ((-1.0, 0.3, 0.0, 0.0, 0.2), 0.0, 'folds back'),
    (NO_DISTORTION, 6.0, 'warp amplitude'),
    (NO_DISTORTION, -1.0, 'warp amplitude'),
])
def test_invalid_lenses_are_refused(coefficients, warp, match):
    with pytest.raises(ValueError, match=match):
        Lens(K, SIZE, coefficients, warp)
    if match in ('shape', 'NaN') or 'beyond' in match:
        with pytest.raises(ValueError, match=match):
            check_distortion(coefficients)


# -- the world --------------------------------------------------------------------------------

def test_zero_coefficients_reproduce_the_pinhole_images_exactly():
    camera = dict(start=tuple(np.array(WorldConfig().start) + 0.02))
    with WamWorld(WorldConfig(**camera)) as pinhole, \
            WamWorld(WorldConfig(left_distortion=NO_DISTORTION, warp_px=0.0, **camera)) as zero:
        for side in SIDES:
            np.testing.assert_array_equal(zero.render(side), pinhole.render(side))
            np.testing.assert_allclose(zero.target_pixels(side),
                                       project_points(zero.camera_matrix(side),
                                                      zero.target_positions_in_hand()),
                                       atol=1e-9)
        before = zero.render('left')
        zero.set_distortion('left', MODEL_FAMILY)
        assert np.abs(zero.render('left').astype(int) - before).max() > 100
        zero.set_distortion('left', NO_DISTORTION)
        np.testing.assert_array_equal(zero.render('left'), before)


@pytest.mark.parametrize('name, max_error, mean_error', [
    # Measured (8 poses, 6 targets, both cameras): pinhole max 0.18 / mean 0.05 px,
    # model_family 0.26 / 0.07, unmodeled 0.29 / 0.07; bounds: + ~0.1 max, + 0.03 mean.
    ('pinhole', 0.3, 0.08),
    ('model_family', 0.4, 0.1),
    ('unmodeled', 0.4, 0.1),
])
def test_tracked_targets_land_where_the_ground_truth_says(name, max_error, mean_error):
    with world_of(name) as world:
        rng = np.random.default_rng(23)
        errors, states = tracking_errors(world, rng)
        # The same poses through the pinhole: how far the lens moves the targets.
        shifts = []
        for side in SIDES:
            pinhole = project_points(world.camera_matrix(side), world.target_positions_in_hand())
            shifts.append(np.abs(world.target_pixels(side) - pinhole).max())
    print('%s: tracked vs true over %d stereo points: max %.3f px, mean %.3f px '
          '(the lens moves the targets of the last pose by up to %.1f px)'
          % (name, len(errors), np.abs(errors).max(), np.abs(errors).mean(), max(shifts)))
    assert len(errors) >= 8 * 6 - 4
    assert np.abs(errors).max() < max_error and np.abs(errors).mean() < mean_error
    if name != 'pinhole':
        assert max(shifts) > 3.0  # far more than the tolerance: a lens ignored would fail


def test_both_table_renderers_agree_through_a_lens():
    camera = CameraSpec(width=320, height=240, focal_length=250.0)
    config = WorldConfig(camera=camera, **lens_options('unmodeled'))
    with WamWorld(replace(config, table_renderer='tinyrenderer')) as reference, \
            WamWorld(config) as fast:
        for side in SIDES:
            difference = np.abs(reference.render(side).astype(int) - fast.render(side))
            # Measured 1.9 grey levels: the reference's table is supersampled too.
            assert difference.mean() < 2.5 and np.mean(difference > 30) < 1e-3


def test_ground_truth_is_project_points_then_the_warp():
    world_lens = DISTORTION_WORLDS['unmodeled']
    with world_of('unmodeled') as world:
        world.set_distortion('right', (0.1, -0.05, -0.002, 0.001, 0.0))
        for side in SIDES:
            E = np.linalg.inv(world.base_from_camera(side))
            points = world.target_positions() @ E[:3, :3].T + E[:3, 3]
            D = world.distortion(side)
            expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3),
                                            world.intrinsics(side), D)
            expected = expected[:, 0]
            expected += Lens(K, SIZE, NO_DISTORTION, world_lens['warp_px'],
                             WARP_PHASES[side]).warp(expected)
            np.testing.assert_allclose(world.target_pixels(side), expected, atol=1e-9)
        np.testing.assert_array_equal(world.distortion('left'), world_lens['left'])
        assert world.warp_px == 1.0


def test_lens_changes_are_validated_and_rendered():
    with world_of('model_family') as world:
        lens = world.lens('left')
        image = world.render('left')
        with pytest.raises(ValueError, match='not invertible'):
            world.set_distortion('left', (-0.6, 0.0, 0.0, 0.0, 0.0))
        with pytest.raises(ValueError, match='shape'):
            world.set_distortion('left', (0.1, 0.0))
        with pytest.raises(ValueError, match='warp amplitude'):
            world.set_warp(10.0)
        assert world.lens('left') == lens  # refused changes change nothing
        np.testing.assert_array_equal(world.render('left'), image)
        world.set_lens('left', focal_length=540.0, warp_px=0.5)
        assert world.intrinsics('left')[0, 0] == 540.0 and world.lens('left').warp_px == 0.5
        errors, _ = tracking_errors(world, np.random.default_rng(24), poses=1)
        assert np.abs(errors).max() < 0.4


def test_a_grasp_change_moves_the_distorted_targets_as_the_truth_says():
    # The demo's live change: 3 deg pan, 3 deg tilt, 1 cm.
    with world_of('model_family') as world:
        detector = ColourDetector()
        before = detector.track(*world.render_stereo())
        world.set_grasp(pan=np.radians(3.0), tilt=np.radians(3.0), offset=(0.01, 0.0, 0.0))
        after = detector.track(*world.render_stereo())
        truth = np.hstack([world.target_pixels(side) for side in SIDES])
        moved = [np.abs(after[i] - before[i]).max() for i in after]
        errors = np.array([after[i] - truth[i] for i in after])
    print('grasp change: the features moved %.1f-%.1f px; tracked vs true max %.3f px'
          % (min(moved), max(moved), np.abs(errors).max()))
    assert len(after) == 6 and min(moved) > 10.0 and np.abs(errors).max() < 0.4


# -- the harness ------------------------------------------------------------------------------

def test_harness_worlds_and_their_ground_truth():
    assert lens_options(None) == lens_options('pinhole') == {
        'left_distortion': NO_DISTORTION, 'right_distortion': NO_DISTORTION, 'warp_px': 0.0}
    assert lens_options({'left': MODEL_FAMILY})['left_distortion'] == MODEL_FAMILY
    assert lens_options('model_family')['right_distortion'] == MODEL_FAMILY
    assert lens_options('unmodeled')['warp_px'] == 1.0
    with pytest.raises(ValueError, match='unknown distortion world'):
        lens_options('fisheye')
    with pytest.raises(ValueError, match='keys'):
        lens_options({'k1': -0.2})
    robot = SimulatedRobot(seed=2, distortion='model_family')
    try:
        rng = np.random.default_rng(25)
        pose = robot.home @ random_transform(rng, 0.2, 0.05)
        states = robot.true_state([0, 1, 2], pose)
        assert states.shape == (3, 4)
        np.testing.assert_array_equal(states[1], robot.true_state(1, pose))
        # The truth at a pose the arm never visited is where the tracker finds it there.
        for frame in robot.move(pose):
            pass
        for target, feature in frame.features.items():
            np.testing.assert_allclose(feature, robot.true_state(target, pose), atol=0.4)
        p = robot.world.camera_matrix('left') @ robot.targets_in_hand(pose)[:, :3]
        pinhole = (p[:2] / p[2]).T
        assert np.abs(states[:, :2] - pinhole).max() > 3.0  # through the lens, not the pinhole
        # pose_for_state works through the lens: back to a state of a nearby pose.
        goal = robot.true_state(0, pose @ random_transform(rng, 0.02, 0.01))
        np.testing.assert_allclose(robot.true_state(0, robot.pose_for_state(0, goal, pose)),
                                   goal, atol=1e-3)
        assert robot.visible_at(pose)
        for shift in ((0.3, 0.0, 0.0), (0.0, 0.0, 1.0)):  # out of the images, behind the cameras
            assert not robot.visible_at(pose @ transform_from(np.eye(3), shift))
    finally:
        robot.close()
