"""In-process tests of the pybullet world: URDF vs DH, projection, motion, runtime changes."""

from dataclasses import replace
import os

import numpy as np
import pybullet
from pybullet_utils import bullet_client
import pytest

from conftest import load_script
from visuomotor_ros.core.geometry import (invert_transform, random_transform, rotation_angle,
                                          transform_from)
from visuomotor_ros.core.kinematics import forward_kinematics, link_transforms, WAM_DH, WAM_READY
from visuomotor_ros.paths import share_file
from visuomotor_ros.simulation import (CameraSpec, Grasp, grey_texture, intrinsics_matrix,
                                       opengl_projection, opengl_view, project_points,
                                       RigSpec, SIDES, solve_ik, tga_bytes, WamWorld,
                                       WorldConfig)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def blob_centroids(image, colours, min_saturation=60):
    """Return the centroid (N, 2) and pixel count (N,) of each colour's blob in ``image``.

    A pixel belongs to a blob if it is saturated (max - min channel above
    ``min_saturation``; the table is grey) and its chromaticity is nearest that
    colour's. Centroids are (u, v) with pixel centres at integer coordinates.
    """
    pixels = image.astype(float)
    saturated = pixels.max(axis=2) - pixels.min(axis=2) > min_saturation
    v, u = np.nonzero(saturated)
    chroma = pixels[v, u] / pixels[v, u].sum(axis=1, keepdims=True)
    reference = np.asarray(colours, dtype=float)
    reference = reference / reference.sum(axis=1, keepdims=True)
    label = np.argmin(((chroma[:, None, :] - reference[None]) ** 2).sum(axis=2), axis=1)
    centroids = np.full((len(colours), 2), np.nan)
    counts = np.bincount(label, minlength=len(colours))
    for k in range(len(colours)):
        if counts[k]:
            centroids[k] = u[label == k].mean(), v[label == k].mean()
    return centroids, counts


def centroid_errors(world, side, margin=20):
    """Return rendered centroid minus ground-truth pixel (M, 2) for targets well inside."""
    centroids, counts = blob_centroids(world.render(side), world.target_colours())
    truth = world.target_pixels(side)
    width, height = world.image_size
    inside = ((truth[:, 0] > margin) & (truth[:, 0] < width - 1 - margin)
              & (truth[:, 1] > margin) & (truth[:, 1] < height - 1 - margin))
    assert np.all(counts[inside] > 20), counts
    return (centroids - truth)[inside]


@pytest.fixture(scope='module')
def world():
    """Return a default world, shared by the read-only tests."""
    with WamWorld() as shared:
        yield shared


def run_motion(world, dt=1.0 / 30.0, max_steps=2000):
    """Step ``world`` until its motion ends; return the joint positions at every step."""
    path = [world.joint_positions]
    for _ in range(max_steps):
        if not world.moving:
            break
        world.step(dt)
        path.append(world.joint_positions)
    assert not world.moving
    return np.array(path)


# -- the URDF ----------------------------------------------------------------------------------

def test_committed_urdf_is_the_generators_output():
    generator = load_script(os.path.join(ROOT, 'sim', 'generate_wam_urdf.py'),
                            'generate_wam_urdf')
    with open(share_file('sim', 'wam.urdf')) as stream:
        assert stream.read() == generator.urdf()


def test_urdf_link_frames_match_the_dh_table_over_1000_configurations():
    client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    try:
        robot = client.loadURDF(share_file('sim', 'wam.urdf'), useFixedBase=True)
        infos = [client.getJointInfo(robot, j) for j in range(client.getNumJoints(robot))]
        revolute = [i[0] for i in infos if i[2] == pybullet.JOINT_REVOLUTE]
        assert [infos[j][1].decode() for j in revolute] == list(WAM_DH.names)
        for j in revolute:
            assert infos[j][8:10] == pytest.approx((WAM_DH.lower[j], WAM_DH.upper[j]))
        masses = [client.getDynamicsInfo(robot, j)[0] for j in revolute]
        assert masses == pytest.approx([10.768, 3.875, 1.802, 2.173, 0.357, 0.409, 0.0755])
        hand = [i[0] for i in infos if i[12] == b'wam_hand'][0]
        rng = np.random.default_rng(42)
        worst_position = worst_angle = 0.0
        for q in rng.uniform(WAM_DH.lower, WAM_DH.upper, size=(1000, 7)):
            for j, value in zip(revolute, q):
                client.resetJointState(robot, j, value)
            dh = link_transforms(q)
            base = np.eye(4)
            base[2, 3] = WAM_DH.base_height
            previous = np.concatenate([base[None], dh[:-1]])
            # Link i's frame is DH frame i-1 turned by q_i; the hand is DH frame 7.
            expected = [previous[i] @ transform_from(_rz(q[i]), np.zeros(3)) for i in range(7)]
            expected.append(dh[-1])
            for index, E in zip(revolute + [hand], expected):
                state = client.getLinkState(robot, index, computeForwardKinematics=True)
                R = np.reshape(client.getMatrixFromQuaternion(state[5]), (3, 3))
                worst_position = max(worst_position, np.abs(np.array(state[4]) - E[:3, 3]).max())
                worst_angle = max(worst_angle, rotation_angle(R.T @ E[:3, :3]))
        print('URDF vs DH over 1000 configurations: %.2e m, %.2e rad'
              % (worst_position, worst_angle))
        assert worst_position < 1e-6 and worst_angle < 1e-6
    finally:
        client.disconnect()


def _rz(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_world_reports_pybullet_frames_that_match_forward_kinematics(world):
    frames = world.pybullet_link_frames()
    assert frames.shape == (8, 4, 4)
    np.testing.assert_allclose(frames[-1], forward_kinematics(WAM_READY), atol=1e-6)
    np.testing.assert_allclose(world.hand_pose(), forward_kinematics(WAM_READY), atol=1e-15)


# -- cameras and ground truth ------------------------------------------------------------------

def test_opengl_projection_follows_the_documented_pixel_convention():
    K = intrinsics_matrix((480.0, 470.0), 320, 240, (150.25, 130.75))
    P = opengl_projection(K, 320, 240, 0.05, 4.0)
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20),
                              rng.uniform(0.3, 3.0, 20)])
    pixels = project_points(np.hstack([K, np.zeros((3, 1))]), points)
    gl = np.column_stack([points[:, 0], -points[:, 1], -points[:, 2], np.ones(20)]) @ P.T
    ndc = gl[:, :3] / gl[:, 3:]
    window = np.column_stack([(ndc[:, 0] + 1.0) * 160.0, (ndc[:, 1] + 1.0) * 120.0])
    np.testing.assert_allclose(window, np.column_stack([pixels[:, 0], 239.0 - pixels[:, 1]]),
                               atol=1e-9)
    assert np.all((ndc[:, 2] > -1.0) & (ndc[:, 2] < 1.0))
    view = opengl_view(np.eye(4))
    np.testing.assert_array_equal(view, np.diag([1.0, -1.0, -1.0, 1.0]))


def test_ground_truth_matrices_are_consistent(world):
    for side in SIDES:
        K, S_C = world.intrinsics(side), world.hand_from_camera(side)
        M = world.camera_matrix(side)
        np.testing.assert_allclose(M, K @ invert_transform(S_C)[:3], atol=1e-12)
        np.testing.assert_allclose(world.base_from_camera(side), world.hand_pose() @ S_C,
                                   atol=1e-12)
        # c4, the depth of the hand frame's origin, is clearly nonzero (cameras ahead).
        assert M[2, 3] == pytest.approx(-0.1, abs=0.01)
        P_S = world.target_positions_in_hand()
        np.testing.assert_allclose(world.target_pixels(side), project_points(M, P_S))
    baseline = world.hand_from_camera('right')[:3, 3] - world.hand_from_camera('left')[:3, 3]
    assert np.linalg.norm(baseline) == pytest.approx(0.10)


def test_scene_has_five_distinct_targets_in_front_of_both_cameras(world):
    assert len(world.target_names) >= 5 and len(set(world.target_names)) == len(
        world.target_names)
    colours = np.array(world.target_colours())
    chroma = colours / colours.sum(axis=1, keepdims=True)
    distances = np.linalg.norm(chroma[:, None] - chroma[None], axis=2)
    assert distances[np.triu_indices(len(colours), 1)].min() > 0.2
    for side in SIDES:
        depths = world.target_depths(side)
        assert np.all((depths > 0.4) & (depths < 0.9)), depths
        pixels = world.target_pixels(side)
        assert np.all((pixels > 40) & (pixels < (600, 440))), pixels


def test_table_is_textured_and_grey(world):
    image = world.render('left').astype(int)
    band = image[400:470]
    assert np.abs(band - band[:, :, :1]).max() <= 1  # r = g = b: no colour to confuse a tracker
    assert band.std() > 15  # a texture, not a void


def test_centroids_match_the_ground_truth_projection(world):
    errors = np.vstack([centroid_errors(world, side) for side in SIDES])
    print('centroid error, default world: max %.3f px, mean %s'
          % (np.abs(errors).max(), errors.mean(axis=0).round(3)))
    assert len(errors) == 2 * len(world.target_names)
    assert np.abs(errors).max() < 0.5


def test_centroids_match_over_poses_focal_lengths_and_resolutions():
    rng = np.random.default_rng(7)
    errors = []
    for k in range(4):
        q = np.array(WAM_READY) + rng.uniform(-0.12, 0.12, 7)
        camera = CameraSpec(width=(640, 320)[k % 2], height=(480, 240)[k % 2],
                            focal_length=rng.uniform(420.0, 560.0) / (1 + k % 2))
        with WamWorld(WorldConfig(start=tuple(q), camera=camera)) as w:
            for side in SIDES:
                errors.append(centroid_errors(w, side))
    errors = np.vstack(errors)
    print('centroid error over poses: max %.3f px' % np.abs(errors).max())
    assert len(errors) > 30 and np.abs(errors).max() < 0.5


@pytest.mark.parametrize('q', [WAM_READY,
                               # Poses whose cameras face the arm's links' bounding boxes.
                               (0.284, 0.228, -0.992, 2.433, 0.863, 0.961, -0.561),
                               (0.161, 0.838, -0.791, 2.428, -1.722, -1.174, -0.461)])
def test_raycast_table_and_object_window_match_tinyrenderer(q):
    camera = CameraSpec(width=320, height=240, focal_length=250.0)
    config = WorldConfig(start=tuple(q), camera=camera)
    with WamWorld(replace(config, table_renderer='tinyrenderer')) as reference, \
            WamWorld(config) as fast:
        for side in SIDES:
            difference = np.abs(reference.render(side).astype(int) - fast.render(side))
            assert difference.mean() < 1.0
            assert np.mean(difference > 30) < 1e-3


def numpy_table_cast(renderer, side, E):
    """Return the table cast in numpy, grey and hit: the reference the kernel must equal."""
    R, o = E[:3, :3], E[:3, 3]
    x, y = renderer._views[side].rays
    x0, y0, sx, sy = renderer._scene.table_box
    texture = renderer._shaded_texture
    size = texture.shape[0]
    height = renderer._scene.table_height - o[2]
    column_row = ((size / sx) * ((o[0] - x0) * R[2] + height * R[0]),
                  (size / sy) * ((sy - o[1] + y0) * R[2] - height * R[1]))

    def linear(c):
        c = c.astype(np.float32)
        return (c[0] * x)[None, :] + (c[1] * y + c[2])[:, None]
    dz = linear(R[2])
    with np.errstate(divide='ignore', invalid='ignore'):
        column, row = (linear(c) / dz for c in column_row)
        hit = ((dz * np.float32(height) > 0.0) & (column >= 0.0) & (column < size)
               & (row >= 0.0) & (row < size))
        index = np.clip(row.astype(np.int32), 0, size - 1) * size
        index += np.clip(column.astype(np.int32), 0, size - 1)
    return np.take(texture.ravel(), index), hit


@pytest.mark.parametrize('lens', ['pinhole', 'distorted'])
def test_the_compiled_table_cast_equals_the_numpy_reference_pixel_for_pixel(lens):
    rng = np.random.default_rng(11)
    camera = CameraSpec(width=640, height=480, focal_length=500.0)
    compared = misses = 0
    with WamWorld(WorldConfig(camera=camera)) as w:
        if lens == 'distorted':
            w.set_lens('left', 500.0, (-0.2, 0.05, 0.001, -0.001, 0.0), 1.0)
        for k in range(12):
            # Poses about the ready pose, and some tilted towards the horizon (misses).
            E = w.base_from_camera('left') @ random_transform(rng, 0.15 * k, 0.05)
            grey, hit, missed = w.renderer._cast_table('left', E)
            reference, reference_hit = numpy_table_cast(w.renderer, 'left', E)
            np.testing.assert_array_equal(hit, reference_hit)
            np.testing.assert_array_equal(grey[hit], reference[hit])
            assert missed == np.count_nonzero(~hit)
            compared += np.count_nonzero(hit)
            misses += missed
    print('%d table pixels equal, %d misses' % (compared, misses))
    assert compared > 12 * 0.5 * hit.size and misses > 0


def test_render_is_reused_only_while_nothing_moves():
    camera = CameraSpec(width=160, height=120, focal_length=125.0)
    with WamWorld(WorldConfig(camera=camera)) as w:
        before = w.render('left')
        w.render('left')[...] = 0  # a copy: the cache is untouched
        np.testing.assert_array_equal(w.render('left'), before)
        w.set_grasp(pan=0.05)
        assert np.any(w.render('left') != before)
        w.set_grasp()
        np.testing.assert_array_equal(w.render('left'), before)
        w.move_to(w.hand_pose() @ transform_from(np.eye(3), (0.0, 0.02, 0.0)))
        w.step(0.2)
        assert np.any(w.render('left') != before)


def test_noise_is_seeded_and_of_the_requested_size():
    camera = CameraSpec(width=160, height=120, focal_length=125.0, noise_std=4.0)
    with WamWorld(WorldConfig(camera=camera, seed=5)) as a, \
            WamWorld(WorldConfig(camera=camera, seed=5)) as b, \
            WamWorld(WorldConfig(camera=camera, seed=6)) as c:
        first = a.render('left')
        np.testing.assert_array_equal(first, b.render('left'))
        assert np.any(first != c.render('left'))
        a.set_noise(0.0)
        clean = a.render('left').astype(float)
        assert np.std(first - clean) == pytest.approx(4.0, rel=0.15)
        with pytest.raises(ValueError, match='>= 0'):
            a.set_noise(-1.0)


def test_several_worlds_are_independent():
    with WamWorld() as a, WamWorld() as b:
        goal = a.hand_pose() @ transform_from(np.eye(3), (0.0, 0.0, 0.03))
        a.move_to(goal)
        run_motion(a)
        np.testing.assert_array_equal(b.joint_positions, WAM_READY)
        assert np.any(a.render('left') != b.render('left'))


# -- motion ------------------------------------------------------------------------------------

def test_goals_are_reached_continuously_within_limits():
    rng = np.random.default_rng(11)
    dt = 1.0 / 30.0
    with WamWorld() as w:
        limits = np.array(w.config.velocity_limits)
        start = w.hand_pose()
        for k in range(6):
            goal = start @ random_transform(rng, 0.35, 0.12)
            status = w.move_to(goal, goal_id=k)
            assert status.state == 'moving' and status.goal_id == k and status.duration > 0
            assert w.moving and w.status.state == 'moving'
            time_before = w.time_ns
            path = run_motion(w, dt)
            steps = np.abs(np.diff(path, axis=0))
            assert np.all(steps <= limits * dt * (1 + 1e-9) + 1e-12)
            assert np.all(path >= np.array(WAM_DH.lower)) and np.all(path <= WAM_DH.upper)
            assert len(path) >= 2 and w.time_ns > time_before
            E = w.hand_pose()
            assert w.status.state == 'reached' and w.status.goal_id == k
            assert np.linalg.norm(E[:3, 3] - goal[:3, 3]) < 1e-6
            assert rotation_angle(E[:3, :3].T @ goal[:3, :3]) < np.radians(1e-4)
            assert w.status.position_error < 1e-6 and w.status.angle_error < 1e-6
            np.testing.assert_array_equal(w.joint_velocities, np.zeros(7))


def test_velocities_are_the_derivative_of_the_motion():
    with WamWorld() as w:
        w.move_to(w.hand_pose() @ random_transform(np.random.default_rng(2), 0.3, 0.1))
        w.step(0.2)
        q0, qd = w.joint_positions, w.joint_velocities
        w.step(1e-4)
        np.testing.assert_allclose((w.joint_positions - q0) / 1e-4, qd, rtol=1e-2, atol=1e-6)


@pytest.mark.parametrize('shift, reason', [
    ((1.0, 0.0, 0.0), 'out of reach'),
    ((0.0, 0.0, -0.5), 'hit the table'),
])
def test_unreachable_goals_are_reported_and_the_arm_stays_put(shift, reason):
    with WamWorld() as w:
        goal = w.hand_pose()
        goal[:3, 3] += shift
        status = w.move_to(goal, goal_id='g')
        assert status.state == 'unreachable' and status.goal_id == 'g'
        assert reason in status.reason
        for _ in range(10):
            w.step(0.1)
        np.testing.assert_array_equal(w.joint_positions, WAM_READY)
        assert w.status.state == 'unreachable' and not w.moving


def test_an_unreachable_goal_does_not_disturb_a_motion():
    with WamWorld() as w:
        goal = w.hand_pose() @ transform_from(np.eye(3), (0.05, 0.0, 0.0))
        w.move_to(goal, goal_id=1)
        w.step(0.1)
        far = w.hand_pose()
        far[0, 3] += 2.0
        assert w.move_to(far, goal_id=2).state == 'unreachable'
        run_motion(w)
        assert w.status.state == 'reached' and w.status.goal_id == 1


def test_a_new_goal_replaces_the_motion_without_a_jump():
    with WamWorld() as w:
        start = w.hand_pose()
        w.move_to(start @ transform_from(np.eye(3), (0.08, 0.0, 0.0)))
        w.step(0.3)
        q_mid = w.joint_positions
        w.move_to(start, goal_id='back')
        w.step(1e-3)
        assert np.abs(w.joint_positions - q_mid).max() < 1e-3
        run_motion(w)
        assert w.status.goal_id == 'back'
        np.testing.assert_allclose(w.hand_pose(), start, atol=1e-6)
        w.stop()
        assert not w.moving


def test_invalid_goals_raise():
    with WamWorld() as w:
        bad = w.hand_pose()
        bad[0, 0] = np.nan
        with pytest.raises(ValueError, match='NaN'):
            w.move_to(bad)
        with pytest.raises(ValueError, match='rigid'):
            w.move_to(np.diag([2.0, 1.0, 1.0, 1.0]))
        assert w.status.state == 'idle'
        with pytest.raises(ValueError, match='> 0'):
            w.step(0.0)


def test_solve_ik_respects_limits_and_is_deterministic():
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rng.uniform(WAM_DH.lower, WAM_DH.upper)
        goal = forward_kinematics(q)
        first = solve_ik(goal, WAM_READY, seed=3)
        second = solve_ik(goal, WAM_READY, seed=3)
        np.testing.assert_array_equal(first.q, second.q)
        if first.success:
            E = forward_kinematics(first.q)
            assert np.linalg.norm(E[:3, 3] - goal[:3, 3]) < 1e-6
        assert np.all(first.q >= WAM_DH.lower) and np.all(first.q <= WAM_DH.upper)
    failed = solve_ik(forward_kinematics(WAM_READY), WAM_READY, accept=lambda q: 'vetoed')
    assert not failed.success and failed.reason == 'vetoed'


# -- runtime changes ---------------------------------------------------------------------------

def test_grasp_change_moves_the_targets_as_the_new_matrices_predict():
    with WamWorld() as w:
        before = {side: w.target_pixels(side) for side in SIDES}
        old_matrix = w.camera_matrix('left')
        w.set_grasp(pan=np.radians(4.0), tilt=np.radians(-3.0), offset=(0.01, 0.0, 0.005))
        assert w.grasp.pan == pytest.approx(np.radians(4.0))
        assert np.abs(w.camera_matrix('left') - old_matrix).max() > 1.0
        for side in SIDES:
            assert np.linalg.norm(w.target_pixels(side) - before[side], axis=1).min() > 10.0
            assert np.abs(centroid_errors(w, side)).max() < 0.5
        w.set_grasp()
        np.testing.assert_allclose(w.camera_matrix('left'), old_matrix, atol=1e-12)


def test_focal_length_change_is_rendered():
    with WamWorld() as w:
        w.set_focal_length('right', 560.0)
        assert w.intrinsics('right')[0, 0] == w.intrinsics('right')[1, 1] == 560.0
        assert w.intrinsics('left')[0, 0] == 500.0
        assert np.abs(centroid_errors(w, 'right')).max() < 0.5
        with pytest.raises(ValueError, match='> 0'):
            w.set_focal_length('left', -5.0)
        with pytest.raises(ValueError, match="'left' or 'right'"):
            w.intrinsics('middle')


@pytest.mark.parametrize('make, match', [
    (lambda: Grasp(pan=1.0), 'within'),
    (lambda: Grasp(offset=(0.2, 0.0, 0.0)), 'within 0.1 m'),
    (lambda: Grasp(offset=(0.0, 0.0)), 'shape'),
    (lambda: CameraSpec(width=10), 'width'),
    (lambda: CameraSpec(focal_length=0.0), 'focal_length'),
    (lambda: CameraSpec(near=1.0, far=0.5), 'far'),
    (lambda: CameraSpec(noise_std=-1.0), 'noise_std'),
    (lambda: RigSpec(baseline=2.0), 'baseline'),
    (lambda: RigSpec(standoff=0.0), 'standoff'),
    (lambda: RigSpec(toe_in=1.0), 'toe_in'),
    (lambda: WorldConfig(start=(0.0,) * 6), 'shape'),
    (lambda: WorldConfig(start=(3.0,) + (0.0,) * 6), 'joint limits'),
    (lambda: WorldConfig(velocity_limits=(0.0,) * 7), 'velocity'),
    (lambda: WorldConfig(seed=-1), 'seed'),
    (lambda: WorldConfig(table_renderer='opengl'), 'table_renderer'),
])
def test_invalid_settings_are_refused(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_texture_helpers():
    texture = grey_texture(64, 0.01, 0.1, (80, 180), seed=1)
    assert texture.shape == (64, 64, 3) and texture.dtype == np.uint8
    assert 80 <= texture.min() and texture.max() <= 180
    np.testing.assert_array_equal(texture, grey_texture(64, 0.01, 0.1, (80, 180), seed=1))
    data = tga_bytes(texture)
    assert len(data) == 18 + texture.size and data[2] == 2 and data[16] == 24


def test_solve_ik_reports_joint_limits_when_no_solution_fits():
    tight = replace(WAM_DH, lower=tuple(v - 0.05 for v in WAM_READY),
                    upper=tuple(v + 0.05 for v in WAM_READY))
    goal = forward_kinematics(WAM_READY) @ transform_from(np.eye(3), (0.0, 0.0, 0.2))
    result = solve_ik(goal, WAM_READY, dh=tight, restarts=2)
    assert not result.success and 'no solution within the joint limits' in result.reason
    assert np.all(result.q >= tight.lower) and np.all(result.q <= tight.upper)


def test_a_camera_facing_nothing_sees_the_background():
    camera = CameraSpec(width=80, height=60, focal_length=60.0)
    with WamWorld(WorldConfig(start=(0.0,) * 7, camera=camera)) as w:  # straight up
        assert np.all(w.render('left') == 255)
