"""Tests of visuomotor_ros.tracking on images rendered by the simulated world.

Ground truth is the projection of the targets' centres through the world's
camera matrices. A sphere's image is an ellipse whose centre is not exactly
that projection (perspective); :func:`sphere_image_centres` gives the exact
centre of the ellipse, and the tests report both errors (the bias between the
two is below 0.1 px in this scene, and the 0.5 px bound holds against either).
"""

import cv2
import numpy as np
import pytest

from visuomotor_ros.core.geometry import invert_transform, rotation_from_rotvec, transform_from
from visuomotor_ros.tracking import (check_image, check_stereo_pair, ColourDetector,
                                     DetectorSettings, find_blob, hues_from_colours,
                                     quadratic_peak, refine_ssd, SCENE_HUES, stereo_features,
                                     StereoTemplateTracker, TemplateSettings, TemplateTracker)
from visuomotor_ros.simulation import SIDES, WamWorld

TOLERANCE = 0.5  # px


def sphere_image_centres(world, side):
    """Return the centres (N, 2) of the ellipses that are the targets' images in ``side``.

    The cone of rays tangent to a sphere (centre C, radius r, camera frame) is
    ``(x . C)^2 = (|C|^2 - r^2) |x|^2``: the conic ``Q = C C^T - (|C|^2 - r^2) I``
    in normalised coordinates, ``K^-T Q K^-1`` in pixels; its centre solves
    ``Q[:2, :2] c = -Q[:2, 2]``.
    """
    E = invert_transform(world.base_from_camera(side))
    K_inv = np.linalg.inv(world.intrinsics(side))
    centres = []
    for P, r in zip(world.target_positions(), world.target_radii()):
        C = E[:3, :3] @ P + E[:3, 3]
        Q = K_inv.T @ (np.outer(C, C) - (C @ C - r * r) * np.eye(3)) @ K_inv
        centres.append(-np.linalg.solve(Q[:2, :2], Q[:2, 2]))
    return np.array(centres)


def truth_of(world):
    """Return ground truth (N, 4) per target: projections of the centres, and ellipse centres."""
    projected = np.hstack([world.target_pixels(side) for side in SIDES])
    ellipse = np.hstack([sphere_image_centres(world, side) for side in SIDES])
    return projected, ellipse


def visible(world, margin=16):
    """Return whether each target's image lies well inside both images (N,) bool."""
    width, height = world.image_size
    inside = np.ones(len(world.target_names), dtype=bool)
    for side in SIDES:
        uv = world.target_pixels(side)
        inside &= ((uv[:, 0] > margin) & (uv[:, 0] < width - 1 - margin)
                   & (uv[:, 1] > margin) & (uv[:, 1] < height - 1 - margin))
    return inside


def run_to(world, goal, frames):
    """Move ``world`` to ``goal`` at 30 Hz, appending (left, right, projected, ellipse, label)."""
    status = world.move_to(goal)
    assert status.state == 'moving', status.reason
    while world.moving:
        world.step(1.0 / 30.0)
        frames.append(world.render_stereo() + truth_of(world) + (visible(world),))


@pytest.fixture(scope='module')
def sequence():
    """Frames of a motion: ready pose, 4 cm moves, rotations of 5-7 degrees, a grasp change.

    Returns a list of (left, right, projected (N, 4), ellipse (N, 4), visible (N,)).
    """
    with WamWorld() as world:
        frames = [world.render_stereo() + truth_of(world) + (visible(world),)]
        start = world.hand_pose()
        moves = [transform_from(np.eye(3), (0.04, 0.0, -0.03)),
                 transform_from(rotation_from_rotvec((0.0, 0.1, 0.05)), (0.0, 0.03, 0.0)),
                 transform_from(rotation_from_rotvec((0.09, 0.0, 0.0)), (0.0, 0.0, 0.0))]
        for move in moves:
            run_to(world, start @ move, frames)
        world.set_grasp(pan=0.05, tilt=-0.04, offset=(0.01, 0.0, 0.005))
        frames.append(world.render_stereo() + truth_of(world) + (visible(world),))
        run_to(world, start, frames)
        yield frames


def report(name, errors):
    errors = np.abs(np.asarray(errors))
    print('%s: %d coordinates, max %.3f px, mean %.3f px'
          % (name, errors.size, errors.max(), errors.mean()))
    return errors.max()


# -- colour detection ------------------------------------------------------------------------

def _reference_detect(detector, image):
    """Return the detector's blobs by its rules written per colour with numpy masks."""
    s = detector.settings
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    lowest = max(0.0, s.min_saturation - 0.5 * s.saturation_ramp)
    candidate = ((hsv[..., 1] >= np.floor(lowest)) & (hsv[..., 2] >= np.floor(s.min_value)))
    count, _, stats, _ = cv2.connectedComponentsWithStats(candidate.astype(np.uint8),
                                                          connectivity=8)
    height, width = image.shape[:2]
    found = {}
    for x, y, w, h, area in stats[1:count]:
        if area < s.min_area:
            continue
        u0, v0 = max(0, x - 2), max(0, y - 2)
        u1, v1 = min(width, x + w + 2), min(height, y + h + 2)
        window = cv2.cvtColor(image[v0:v1, u0:u1].astype(np.float32) * np.float32(1.0 / 255.0),
                              cv2.COLOR_RGB2HSV)
        window[..., 1:] *= np.float32(255.0)
        for target_id, hue in enumerate(s.hues):
            difference = np.abs((window[..., 0] - np.float32(hue) + 180.0) % 360.0 - 180.0)
            weight = np.clip((window[..., 1] - np.float32(s.min_saturation))
                             / np.float32(s.saturation_ramp) + np.float32(0.5), 0.0, 1.0)
            weight[(difference > s.hue_tolerance) | (window[..., 2] < s.min_value)] = 0.0
            blob = find_blob(weight, s, (u0, v0), (width, height))
            if blob is not None and (target_id not in found or blob.area > found[target_id].area):
                found[target_id] = blob
    return found


def test_detection_equals_the_per_colour_reference_bit_for_bit(sequence):
    """All colours' weights at once and the candidates by cv2.inRange: the same blobs exactly."""
    rng = np.random.default_rng(23)
    images = [image for frame in sequence[::4] for image in frame[:2]]
    for _ in range(20):  # noise, saturated specks and blocks of random colours
        image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) // 4
        for _ in range(6):
            u, v = rng.integers(0, 150), rng.integers(0, 110)
            image[v:v + rng.integers(2, 30), u:u + rng.integers(2, 30)] = rng.integers(0, 256, 3)
        images.append(image)
    settings = [DetectorSettings(), DetectorSettings(min_saturation=0.0, min_value=0.0,
                                                     saturation_ramp=200.0, min_area=1),
                DetectorSettings(min_saturation=255.0, min_value=255.0), DetectorSettings(hues=())]
    blobs = 0
    for setting in settings:
        detector = ColourDetector(setting)
        for image in images:
            got, want = detector.detect(image), _reference_detect(detector, image)
            assert sorted(got) == sorted(want)
            for i in want:
                assert np.array_equal(got[i].centre, want[i].centre)
                assert got[i].area == want[i].area
            blobs += len(want)
    print('blobs compared: %d over %d images and %d settings'
          % (blobs, len(images), len(settings)))
    assert blobs >= 200


def test_scene_hues_are_the_scenes_colours():
    with WamWorld() as world:
        hues = hues_from_colours(world.target_colours())
    np.testing.assert_allclose(hues, SCENE_HUES, atol=0.6)


def test_detects_every_target_at_the_ready_pose_to_sub_pixel(sequence):
    left, right, projected, ellipse, _ = sequence[0]
    features = ColourDetector().track(left, right)
    assert sorted(features) == list(range(6))
    found = np.array([features[i] for i in range(6)])
    print('perspective bias, ellipse centre vs projected centre: max %.3f px'
          % np.abs(ellipse - projected).max())
    assert report('ready pose, detect vs projection', found - projected) < TOLERANCE
    assert report('ready pose, detect vs ellipse centre', found - ellipse) < TOLERANCE


def test_detection_keeps_ids_over_motions_and_a_grasp_change(sequence):
    detector = ColourDetector()
    errors, ellipse_errors = [], []
    for left, right, projected, ellipse, inside in sequence:
        features = detector.track(left, right)
        # Every target well inside both images is found, under its own id.
        assert set(np.flatnonzero(inside)) <= set(features)
        for target_id, feature in features.items():
            errors.append(feature - projected[target_id])
            ellipse_errors.append(feature - ellipse[target_id])
    assert len(errors) >= 6 * len(sequence) - 6
    assert report('motion sequence (%d frames), detect vs projection' % len(sequence),
                  errors) < TOLERANCE
    report('motion sequence, detect vs ellipse centre', ellipse_errors)


def test_a_target_seen_by_one_camera_only_is_no_stereo_feature():
    with WamWorld() as world:
        # Sideways by 0.2 m: the green target is cut by the left image's border, not the right's.
        goal = transform_from(np.eye(3), (0.0, 0.2, 0.0)) @ world.hand_pose()
        frames = []
        run_to(world, goal, frames)
        left, right, projected, _, _ = frames[-1]
    detector = ColourDetector()
    width = left.shape[1]
    assert projected[1, 0] > width - 12 and projected[1, 2] < width - 20
    in_left, in_right = detector.points(left), detector.points(right)
    assert 1 not in in_left and 1 in in_right
    features = detector.track(left, right)
    assert 1 not in features and 0 in features
    np.testing.assert_allclose(features[0], projected[0], atol=TOLERANCE)


def test_blobs_cut_by_the_border_too_small_or_too_large_are_rejected(sequence):
    left = sequence[0][0]
    projected = sequence[0][2]
    detector = ColourDetector()
    u, v = np.rint(projected[0, :2]).astype(int)  # the red target
    cut = left[:, u:]  # the red blob is cut in half by the left border
    assert 0 not in detector.points(cut)
    assert 0 in detector.points(left[:, u - 20:])
    small = ColourDetector(DetectorSettings(min_area=1000))
    assert small.points(left) == {}
    large = ColourDetector(DetectorSettings(max_area=100))
    assert large.points(left) == {}


def test_weighted_centroid_of_an_antialiased_disc_is_sub_pixel():
    rng = np.random.default_rng(4)
    detector = ColourDetector(DetectorSettings(hues=(0.0,)))
    errors = []
    for _ in range(10):
        image = np.full((120, 160, 3), 128, np.uint8)
        centre = rng.uniform((30.0, 30.0), (130.0, 90.0))
        shift = 4  # cv2 draws at 1/16 px
        cv2.circle(image, tuple(int(c) for c in np.rint(centre * 2 ** shift)),
                   int(8.3 * 2 ** shift), (220, 20, 20), -1, cv2.LINE_AA, shift)
        errors.append(detector.points(image)[0] - centre)
    assert report('anti-aliased discs', errors) < 0.15


def test_find_blob_picks_the_largest_and_maps_the_window():
    weight = np.zeros((40, 50), np.float32)
    weight[5:9, 5:9] = 1.0
    weight[20:30, 30:40] = 1.0
    blob = find_blob(weight, DetectorSettings(min_area=4), origin=(100, 200),
                     image_size=(400, 400))
    assert blob.area == 100
    np.testing.assert_allclose(blob.centre, (134.5, 224.5))
    assert find_blob(np.zeros((5, 5), np.float32), DetectorSettings()) is None


@pytest.mark.parametrize('settings, match', [
    (dict(hues=(np.nan,)), 'hues'), (dict(hue_tolerance=0.0), 'hue_tolerance'),
    (dict(min_saturation=300.0), 'min_saturation'), (dict(saturation_ramp=0.0), 'ramp'),
    (dict(min_area=50, max_area=10), 'min_area'), (dict(border_margin=-1), 'border')])
def test_detector_settings_are_checked(settings, match):
    with pytest.raises(ValueError, match=match):
        DetectorSettings(**settings)


def test_images_are_checked():
    with pytest.raises(ValueError, match='uint8'):
        check_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match='shape'):
        check_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match='differ in size'):
        check_stereo_pair(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8))
    assert check_image(np.zeros((4, 4), np.uint8), channels=1).shape == (4, 4, 1)
    assert stereo_features({1: np.zeros(2), 2: np.ones(2)}, {2: np.ones(2)}).keys() == {2}


# -- template (SSD) tracking -----------------------------------------------------------------

def test_quadratic_peak_finds_a_parabolas_vertex():
    v, u = np.mgrid[0:5, 0:5]
    scores = -((u - 2.3) ** 2) - 2.0 * (v - 1.8) ** 2
    np.testing.assert_allclose(quadratic_peak(scores, 2, 2), (0.3, -0.2), atol=1e-12)
    np.testing.assert_allclose(quadratic_peak(scores, 0, 2), (0.3, 0.0), atol=1e-12)  # edge row


def test_ssd_refinement_converges_on_a_shifted_texture():
    rng = np.random.default_rng(2)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (80, 80, 3)).astype(np.float32), (0, 0), 2.0)
    template = cv2.getRectSubPix(image, (21, 21), (40.37, 38.81)).reshape(21, 21, 3)
    found = refine_ssd(image, template, np.array([40.0, 39.0]), 10)
    np.testing.assert_allclose(found, (40.37, 38.81), atol=0.02)


def test_ssd_tracks_user_points_over_motions_and_recovers_after_a_jump(sequence):
    left, right, projected, _, _ = sequence[0]
    tracker = StereoTemplateTracker()
    tracker.initialise(left, right, {10 + i: projected[i] for i in range(6)})
    errors, lost_frames, recovered = [], 0, []
    for left, right, projected, _, inside in sequence[1:]:
        features = tracker.track(left, right)
        assert set(features) <= set(range(10, 16))
        lost_frames += len(features) < 6
        for target_id, feature in features.items():
            (recovered if lost_frames else errors).append(feature - projected[target_id - 10])
    # The grasp change jumps the targets by ~36 px, beyond the search window: lost,
    # then found again by the whole-image search of the stored templates.
    assert lost_frames <= 5
    assert len(features) == 6
    assert report('ssd over the motions before the grasp change', errors) < TOLERANCE
    # After the jump the arm returns: the views are furthest from the templates' and the
    # fixed templates' shading and background differ most (a view-dependent bias).
    assert report('ssd after the grasp change and recovery', recovered) < 1.5 * TOLERANCE


def test_ssd_loses_an_occluded_target_and_recovers_it(sequence):
    left, right, projected, _, _ = sequence[0]
    tracker = StereoTemplateTracker()
    tracker.initialise(left, right, {i: projected[i] for i in range(6)})
    occluded = left.copy()
    u, v = np.rint(projected[2, :2]).astype(int)  # blue: cover it with a grey card
    occluded[v - 25:v + 25, u - 25:u + 25] = 150
    features = tracker.track(occluded, right)
    assert 2 not in features and 2 in tracker.left.lost and len(features) == 5
    assert tracker.left.scores[2] < tracker.settings.lost_threshold
    features = tracker.track(left, right)
    assert 2 in features and not tracker.left.lost
    np.testing.assert_allclose(features[2], projected[2], atol=TOLERANCE)


def test_ssd_recovers_a_target_that_left_the_view():
    with WamWorld() as world:
        left, right = world.render_stereo()
        projected, _ = truth_of(world)
        tracker = StereoTemplateTracker()
        tracker.initialise(left, right, {i: projected[i] for i in range(6)})
        start = world.hand_pose()
        frames = []
        run_to(world, transform_from(np.eye(3), (0.0, 0.25, 0.0)) @ start, frames)
        run_to(world, start, frames)
    gone, errors = [], []
    for left, right, projected, _, inside in frames:
        features = tracker.track(left, right)
        if 1 not in features:
            gone.append(True)
        for target_id, feature in features.items():
            errors.append(feature - projected[target_id])
    assert gone, 'the green target never left the view'
    assert sorted(features) == list(range(6))  # all back once the arm returned
    np.testing.assert_allclose(features[1], projected[1], atol=TOLERANCE)
    # Up to ~240 px from where the templates were cut, their shading and background
    # no longer match the view: a bias up to ~0.6 px (reported, bounded at 0.75 px).
    errors = np.abs(np.array(errors))
    assert report('ssd while leaving and re-entering the view', errors) < 1.5 * TOLERANCE
    assert np.mean(errors < TOLERANCE) > 0.99


def test_template_points_must_fit_and_have_texture():
    image = np.zeros((60, 60, 3), np.uint8)
    tracker = TemplateTracker(TemplateSettings(template_size=11))
    with pytest.raises(ValueError, match='does not fit'):
        tracker.initialise(image, {0: (3.0, 30.0)})
    with pytest.raises(ValueError, match='uniform'):
        tracker.initialise(image, {0: (30.0, 30.0)})


@pytest.mark.parametrize('settings, match', [
    (dict(template_size=20), 'odd'), (dict(search_radius=0), 'search_radius'),
    (dict(lost_threshold=0.95, recover_threshold=0.9), 'lost_threshold'),
    (dict(refine_iterations=50), 'refine')])
def test_template_settings_are_checked(settings, match):
    with pytest.raises(ValueError, match=match):
        TemplateSettings(**settings)
