"""The stereo rig model (``core.rig``) against the exact synthetic rig."""

import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, rig as rig_module, visuomotor
from visuomotor_ros.core.rig import RigConfig, RigModel, RigStatus, RigStep

FAMILY = np.array([[-0.25, 0.05, 0.001, 0.001, 0.0]] * 2)
#: Outside the model: k3 and a thin prism (OpenCV's 12 coefficients), plus a 1 px warp.
UNMODELLED = np.array([[-0.25, 0.05, 0.001, 0.001, 0.3, 0.0, 0.0, 0.0,
                        0.004, 0.002, -0.003, 0.002]] * 2)


def scene(seed, n=4, noise=0.0, distortion=None, warp=0.0):
    """Return a seeded rig, home pose, targets and rng."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=noise, distortion=distortion, warp=warp)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=n)
    return rig, E_home, targets, rng


def explore(model, rig, rng, poses, targets):
    """Feed the poses; return the 1-based frame at which the model first became observable."""
    first = None
    for n, E in enumerate(poses):
        model.observe(rig.observe(E, targets, rng if rig.noise else None), E)
        if first is None and model.observable:
            first = n + 1
    return first


def held_out(rng, rig, E_home, targets, count):
    """Random states the arm never visited and random motions from them: (s1, H, s2)."""
    tests = []
    while len(tests) < count:
        E1 = E_home @ geometry.random_transform(rng, 0.3, 0.10)
        E2 = E1 @ geometry.random_transform(rng, 0.2, 0.05)
        s1, d1 = rig.project(E1, targets)
        s2, d2 = rig.project(E2, targets)
        ok = rig.visible(s1, d1) & rig.visible(s2, d2)
        if ok.any():
            j = int(np.flatnonzero(ok)[0])
            tests.append((s1[j], geometry.invert_transform(E2) @ E1, s2[j], E1, targets[j]))
    return tests


def prediction_errors(model, tests):
    return np.array([np.abs(model.predict(s1, H) - s2) for s1, H, s2, _, _ in tests])


def local_affine(K, d, P_C):
    """Independent derivation: the affine map of undistorted to distorted pixels at P_C."""
    def h(ut):
        xn = np.linalg.solve(K, np.append(ut, 1.0))[:2]
        return (K @ np.append(synthetic.distort(xn[None], d)[0], 1.0))[:2]
    u0 = (K @ (P_C / P_C[2]))[:2]
    J = np.empty((2, 2))
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-4
        J[:, k] = (h(u0 + e) - h(u0 - e)) / 2e-4
    A = np.eye(3)
    A[:2, :2] = J
    A[:2, 2] = h(u0) - J @ u0
    return A


# ------------------------------------------------------------------ projection
@pytest.mark.parametrize('coefficients', [FAMILY[0], UNMODELLED[0]])
def test_distortion_is_opencvs(coefficients):
    """The synthetic truth and the model's projection both equal cv2.projectPoints."""
    cv2 = pytest.importorskip('cv2')
    rng = np.random.default_rng(40)
    P = rng.uniform(-0.3, 0.3, (60, 3)) + [0.0, 0.0, 1.0]
    K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
    reference = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, coefficients)[0][:, 0]
    truth = synthetic.distort(P[:, :2] / P[:, 2:], coefficients) @ K[:2, :2].T + K[:2, 2]
    assert np.abs(truth - reference).max() < 1e-9
    if not np.any(coefficients[4:]):
        model = rig_module.project(np.array([500.0, 510.0, 0.0, 320.0, 240.0]), np.eye(3),
                                   np.zeros(3), coefficients[:4], P)[0]
        assert np.abs(model - reference).max() < 1e-9


def test_projection_jacobians_match_finite_differences():
    rng = np.random.default_rng(41)
    k = np.array([480.0, 490.0, 0.5, 320.0, 240.0])
    R = geometry.random_rotation(rng, 0.2)
    t = np.array([0.05, -0.02, 0.1])
    d = np.array([-0.25, 0.05, 0.001, -0.002])
    P = rng.uniform(-0.2, 0.2, (5, 3)) + [0.0, 0.0, 0.6]
    uv, _, J, JP = rig_module.project(k, R, t, d, P, jacobian=True)
    h = 1e-6
    for i in range(15):
        step = np.zeros(15)
        step[i] = h
        moved = [k + step[:5], geometry.rotation_from_rotvec(step[5:8]) @ R, t + step[8:11],
                 d + step[11:]]
        numeric = (rig_module.project(*moved, P)[0] - uv) / h
        assert np.abs(numeric - J[:, :, i]).max() < 1e-3 * max(1.0, np.abs(J[:, :, i]).max())
    for i in range(3):
        numeric = (rig_module.project(k, R, t, d, P + h * np.eye(3)[i])[0] - uv) / h
        assert np.abs(numeric - JP[:, :, i]).max() < 1e-3 * np.abs(JP).max()


# ------------------------------------------------------------------ settings
@pytest.mark.parametrize('settings_', [
    {'window': 2}, {'recent': 0}, {'loss': 'l1'}, {'max_sigma_px': 0.0},
    {'change_threshold': 1.0}, {'image_size': (0, 480)}, {'image_size': 'big'},
    {'min_frames': 100}, {'max_condition': float('nan')}, {'distortion': 'yes'},
    {'iterations': 0}, {'consistency_gate': True}])
def test_bad_settings_are_refused(settings_):
    with pytest.raises(ValueError, match='image_size|invalid rig setting'):
        RigConfig(**settings_)


def test_config_or_settings_not_both():
    with pytest.raises(ValueError, match='either'):
        RigModel(RigConfig(), window=10)


def test_before_the_start_nothing_confident():
    model = RigModel()
    status = model.status()
    assert isinstance(status, RigStatus) and not status.observable and status.reason
    assert np.all(np.isinf(model.sigma_px(np.full((3, 4), 300.0))))
    for call in (model.cameras, model.intrinsics, model.distortion, model.camera_poses):
        with pytest.raises(ValueError, match='not initialised'):
            call()
    with pytest.raises(ValueError, match='not initialised'):
        model.parameters(np.full((1, 4), 300.0))
    with pytest.raises(ValueError, match='not initialised'):
        model.predict(np.full((1, 4), 300.0), np.eye(4))
    step = model.observe({}, np.eye(4))
    assert step == RigStep(False, 0, (), 0.0, False)


# ---------------------------------------------------------------- noise-free
@pytest.fixture(scope='module')
def noise_free_family():
    rig, E_home, targets, rng = scene(20, distortion=FAMILY)
    model = RigModel()
    first = explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 60), targets)
    return model, rig, E_home, targets, first


def test_noise_free_recovers_the_cameras_and_distortion(noise_free_family, capsys):
    model, rig, E_home, targets, first = noise_free_family
    with capsys.disabled():
        print('\nnoise-free, distortion family, 4 targets: observable at frame %s' % first)
    assert first is not None and first <= 30
    K, E_CS, D = rig.true_cameras()
    M_true = np.einsum('cij,cjk->cik', K, E_CS[:, :3])
    assert np.abs(model.cameras() - M_true).max() < 1e-6 * np.abs(M_true).max()
    assert np.abs(model.intrinsics() - K).max() < 1e-6 * np.abs(K).max()
    assert np.abs(model.distortion() - D[:, :4]).max() < 1e-6 * np.abs(D).max()
    poses = model.camera_poses()
    assert np.abs(poses - np.stack(rig.mounts)).max() < 1e-6
    status = model.status()
    assert status.observable and status.reason == '' and status.reprojection_rms_px < 1e-6
    assert status.distortion_free and math.isfinite(status.condition)


def test_noise_free_predicts_triangulates_and_linearises(noise_free_family):
    model, rig, E_home, targets, _ = noise_free_family
    tests = held_out(np.random.default_rng(21), rig, E_home, targets, 40)
    assert prediction_errors(model, tests).max() < 1e-6
    K, E_CS, D = rig.true_cameras()
    M_true = np.einsum('cij,cjk->cik', K, E_CS[:, :3])
    for s1, _, _, E1, X in tests[:10]:
        P = (geometry.invert_transform(E1) @ np.append(X, 1.0))[:3]
        assert np.abs(model.triangulate(s1) - P).max() < 1e-8
        theta = model.parameters(s1[None])[0]
        for c in range(2):
            A = local_affine(K[c], D[c], (E_CS[c] @ np.append(P, 1.0))[:3])
            truth = visuomotor.parameters_from_camera(A @ M_true[c], P)
            # The reference Jacobian is a central difference: ~1e-8 relative.
            assert np.abs(theta[c] - truth).max() < 1e-6 * np.abs(truth).max()


def test_noise_free_pinhole_parameters_are_eq11_of_the_truth():
    rig, E_home, targets, rng = scene(22)
    model = RigModel()
    first = explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 40), targets)
    assert first is not None
    assert np.abs(model.distortion()).max() < 1e-9
    for s1, _, _, E1, X in held_out(np.random.default_rng(23), rig, E_home, targets, 10):
        truth = rig.true_parameters(E1, X)
        theta = model.parameters(s1)
        assert np.abs(theta - truth).max() < 1e-6 * np.abs(truth).max()


# --------------------------------------------------------------------- noise
@pytest.mark.parametrize('noise, distortion, limit', [(0.25, None, 0.026),
                                                      (0.1, FAMILY, 0.016)])
def test_noisy_prediction_at_held_out_states(noise, distortion, limit, capsys):
    rig, E_home, targets, rng = scene(24, noise=noise, distortion=distortion)
    model = RigModel()
    first = explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 300), targets)
    errors = prediction_errors(model, held_out(np.random.default_rng(25), rig, E_home,
                                               targets, 120))
    sigma = model.status().sigma_px
    with capsys.disabled():
        print('\nnoise %.2f px, %s: observable at frame %s; held-out MAE %.4f px, '
              'max %.3f px; sigma_px %.4f' % (noise, 'distorted' if distortion is not None
                                              else 'pinhole', first, errors.mean(),
                                              errors.max(), sigma))
    # Measured: observable at frame 17 (both); MAE 0.0161 px (pinhole, 0.25 px noise) and
    # 0.0062 px (distorted, 0.1 px noise). Limits: 40 frames; MAE + 0.01 px.
    assert first is not None and first <= 40
    assert errors.mean() < limit
    assert model.observable


def test_sigma_px_is_calibrated(capsys):
    """The predicted std matches the true error of the reference motions' predictions."""
    ratios = []
    for seed in range(4):
        rig, E_home, targets, rng = scene(60 + seed, noise=0.25, distortion=FAMILY)
        model = RigModel()
        explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 50), targets)
        assert model.observable
        states = rig.project(E_home, targets)[0]
        sigma = model.sigma_px(states)
        errors = []
        for H in rig_module.reference_transforms():
            truth = rig.project(E_home @ geometry.invert_transform(H), targets)[0]
            errors.append(model.predict(states, H) - truth)
        rms = np.sqrt(np.mean(np.array(errors).reshape(12, -1, 2, 2) ** 2, axis=(0, 3)))
        ratios.append((rms / sigma).ravel())
    ratios = np.concatenate(ratios)
    with capsys.disabled():
        print('\nsigma_px calibration (true RMS / sigma_px, 16 target-cameras): median %.2f, '
              'max %.2f' % (np.median(ratios), ratios.max()))
    # Measured: median 0.85-0.95, max < 2 over seeds; limits: median in [0.5, 1.5], max < 3.
    assert 0.5 < np.median(ratios) < 1.5 and ratios.max() < 3.0


# -------------------------------------------------------------- degeneracies
def _rotations_about(axis, rng, count):
    for k in range(count):
        yield geometry.transform_from(
            geometry.rotation_from_rotvec(np.asarray(axis) * rng.uniform(-0.3, 0.3)),
            rng.uniform(-0.05, 0.05, 3))


@pytest.mark.parametrize('case', ['translation', 'one_axis', 'few_frames'])
def test_degenerate_exploration_stays_unobservable(case):
    rig, E_home, targets, rng = scene(26, noise=0.1)
    model = RigModel()
    if case == 'translation':
        poses = [E_home @ geometry.transform_from(np.eye(3), rng.uniform(-0.1, 0.1, 3))
                 for _ in range(120)]
    elif case == 'one_axis':
        poses = [E_home @ D for D in _rotations_about([0.0, 0.0, 1.0], rng, 120)]
    else:
        poses = list(synthetic.explore_poses(rng, E_home, 6))
    for E in poses:
        model.observe(rig.observe(E, targets, rng), E)
        status = model.status()
        assert not model.observable and status.reason
        assert not any(isinstance(v, float) and math.isnan(v) for v in status.__dict__.values())
    sigma = model.sigma_px(rig.project(E_home, targets)[0])
    assert not np.any(np.isnan(sigma))
    assert np.all(sigma > model.config.max_sigma_px) or not model.initialised


def test_one_target_seen_from_many_poses_is_observable(capsys):
    """Its hand-frame points sweep 3-D space: the rig is fixed by one target (measured 25)."""
    rig, E_home, targets, rng = scene(50, n=1, noise=0.1)
    model = RigModel()
    first = explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 200), targets)
    errors = prediction_errors(model, held_out(np.random.default_rng(51), rig, E_home,
                                               targets, 100))
    with capsys.disabled():
        print('\none target: observable at frame %s, held-out MAE %.4f px' % (first,
                                                                              errors.mean()))
    # Measured: frame 25, MAE 0.0253 px; limits 40 frames, 0.04 px.
    assert first is not None and first <= 40 and errors.mean() < 0.04


def _slow_dense_poses(rng, E_home, count, rate=30.0):
    """Yield a slow smooth exploration sampled at ``rate`` Hz (the demo's first seconds).

    The hand translates along three axes (3 cm, under 4 cm/s) from the start,
    rotations (up to 0.1 rad about all axes) ramp in after 2 s, as the graph's
    exploration does: the rotations stay small while the rotation-spread gate
    first passes.
    """
    phase = rng.uniform(0.0, 2.0 * math.pi, 6)
    for n in range(count):
        t = n / rate
        p = 0.03 * np.sin(np.array([0.9, 1.3, 0.7]) * t + phase[:3])
        r = max(t - 2.0, 0.0)
        w = 0.1 * min(r / 3.0, 1.0) * np.sin(np.array([0.8, 1.1, 0.6]) * r + phase[3:])
        yield E_home @ geometry.transform_from(geometry.rotation_from_rotvec(w), p)


def test_slow_dense_motion_starts_at_the_rotation_gate(capsys):
    """30 Hz frames of a slow motion: the start succeeds as soon as the rotations allow.

    The lifted linear start only sees the motions' second-order effects; on
    these frames it refined to wrong or invalid cameras for ~4 s after the
    gate (measured on the lifted start alone: gate at frame 179, start 295).
    """
    rig, E_home, targets, rng = scene(0, n=6, noise=0.05)
    model = RigModel()
    gate = start = first = None
    for n, E in enumerate(_slow_dense_poses(rng, E_home, 400)):
        model.observe(rig.observe(E, targets, rng), E)
        if gate is None and model._excited():
            gate = n + 1
        if start is None and model.initialised:
            start = n + 1
        if model.observable:
            first = n + 1
            break
    K = model.intrinsics() if first else None
    errors = prediction_errors(model, held_out(np.random.default_rng(1), rig, E_home,
                                               targets, 100)) if first else np.inf
    with capsys.disabled():
        print('\nslow dense motion: gate at frame %s, start %s, observable %s, held-out MAE '
              '%.4f px' % (gate, start, first, np.mean(errors)))
    # Measured: gate 179, start 179, observable 182, MAE 0.044 px; limits: start within 3
    # frames of the gate, observable within 10, focal lengths within 1 %, MAE 0.08 px.
    assert gate is not None and start is not None and start <= gate + 3
    assert first is not None and first <= gate + 10
    assert np.allclose(K[:, [0, 1], [0, 1]], rig.K[[0, 1], [0, 1]], rtol=0.01)
    assert np.mean(errors) < 0.08


# ------------------------------------------------------------------ outliers
def _run_with(faults, seed=27, frames=120):
    rig, E_home, targets, rng = scene(seed, n=5, noise=0.1)
    model = RigModel()
    rejected = 0
    for n, E in enumerate(synthetic.explore_poses(rng, E_home, frames)):
        features = rig.observe(E, targets, rng)
        faults(n, features)
        step = model.observe(features, E)
        rejected += len(step.rejected_ids)
        assert not step.alarm
    return model, rejected, rig, E_home, targets


def test_mis_tracked_targets_do_not_corrupt_the_model(capsys):
    clean, _, rig, E_home, targets = _run_with(lambda n, f: None)

    def faults(n, features):
        # One swap during the start, then mis-tracking in one frame out of five.
        if (n == 5 or n > 40 and n % 10 == 3) and 0 in features and 1 in features:
            features[0], features[1] = features[1], features[0]  # wrong ids: a swap
        if (n == 9 or n > 40 and n % 10 == 7) and 2 in features:  # a 20 px jump
            features[2] = features[2] + np.array([20.0, -5.0, 20.0, -5.0])
    faulty, rejected, _, _, _ = _run_with(faults)
    tests = held_out(np.random.default_rng(28), rig, E_home, targets, 100)
    e_clean = prediction_errors(clean, tests).mean()
    e_faulty = prediction_errors(faulty, tests).mean()
    with capsys.disabled():
        print('\nmis-tracking: %d target observations gated; held-out MAE clean %.4f px, '
              'with faults %.4f px' % (rejected, e_clean, e_faulty))
    assert faulty.observable and rejected > 0
    assert e_faulty < e_clean + 0.01


def test_a_wrong_id_swap_among_three_targets_is_not_a_change():
    """Two of three targets jumping is a majority: the mounting fit must refuse it."""
    rig, E_home, targets, rng = scene(35, n=3, noise=0.1)
    model = RigModel()
    poses = list(synthetic.explore_poses(rng, E_home, 120))
    explore(model, rig, rng, poses[:80], targets)
    assert model.observable
    before = model.cameras()
    for n, E in enumerate(poses[80:]):
        features = rig.observe(E, targets, rng)
        swap = n % 6 == 1 and len(features) == 3
        if swap:
            features[0], features[1] = features[1], features[0]
        step = model.observe(features, E)
        assert not step.alarm
        if swap:
            assert set(step.rejected_ids) == {0, 1}
    assert model.status().alarms == 0 and model.observable
    assert np.abs(model.cameras() - before).max() < 1e-3 * np.abs(before).max()


def test_a_camera_change_restarts_the_model(capsys):
    """A focal change is no mounting change: after persist_frames frames, a fresh start."""
    rig, E_home, targets, rng = scene(36, n=5, noise=0.1)
    model = RigModel()
    poses = list(synthetic.explore_poses(rng, E_home, 160))
    explore(model, rig, rng, poses[:80], targets)
    assert model.observable
    rig.K = rig.K @ np.diag([1.1, 1.1, 1.0]) + np.diag([0.0, 0.0, 0.0])
    rig.K[:2, 2] = [(rig.width - 1) / 2.0, (rig.height - 1) / 2.0]
    lost, back = None, None
    for n, E in enumerate(poses[80:]):
        model.observe(rig.observe(E, targets, rng), E)
        if lost is None and not model.observable:
            lost = n
        if lost is not None and back is None and model.observable:
            back = n
    status = model.status()
    with capsys.disabled():
        print('\ncamera change (focal x 1.1): %d alarm(s); unobservable from frame %s after '
              'it, observable again at frame %s' % (status.alarms, lost, back))
    assert status.alarms == 1 and lost <= 2 and back is not None and model.observable
    assert np.abs(model.intrinsics()[:, 0, 0] - 550.0).max() < 1.0


def test_one_bad_hand_pose_is_no_change():
    """A glitch of FK moves every target like a mounting change, for one frame only."""
    rig, E_home, targets, rng = scene(37, n=4, noise=0.1)
    model = RigModel()
    poses = list(synthetic.explore_poses(rng, E_home, 120))
    explore(model, rig, rng, poses[:80], targets)
    before = model.cameras()
    for n, E in enumerate(poses[80:]):
        features = rig.observe(E, targets, rng)
        if n % 10 == 5:  # the pixels of E, reported with a pose 2 cm / 2 deg off
            E = E @ geometry.transform_from(geometry.rotation_from_rotvec([0.0, 0.035, 0.0]),
                                            [0.02, 0.0, 0.0])
        step = model.observe(features, E)
        assert not step.alarm
    assert model.status().alarms == 0 and model.observable
    assert np.abs(model.cameras() - before).max() < 1e-3 * np.abs(before).max()


def test_a_target_that_moved_is_reinitialised():
    rig, E_home, targets, rng = scene(29, n=4, noise=0.1)
    model = RigModel()
    poses = list(synthetic.explore_poses(rng, E_home, 140))
    explore(model, rig, rng, poses[:80], targets)
    assert model.observable
    moved = targets.copy()
    moved[3] += np.array([0.02, 0.0, 0.0])
    alarms = model.status().alarms
    explore(model, rig, rng, poses[80:], moved)
    status = model.status()
    assert status.reinitialised >= 1 and status.alarms == alarms and model.observable


@pytest.mark.parametrize('bad', [
    ({0: (1.0, 2.0, float('nan'), 4.0)}, None),
    ({0: (1.0, 2.0, 3.0)}, None),
    ({'a': (1.0, 2.0, 3.0, 4.0)}, None),
    ([(1.0, 2.0, 3.0, 4.0)], None),
    (None, np.diag([1.0, 1.0, 2.0, 1.0])),
    (None, np.eye(3)),
    (None, np.full((4, 4), np.inf)),
])
def test_a_refused_frame_leaves_the_model_unchanged(bad, noise_free_family):
    model, rig, E_home, targets, _ = noise_free_family
    features, pose = bad
    features = rig.observe(E_home, targets) if features is None else features
    pose = E_home if pose is None else pose
    before = model.get_state()
    with pytest.raises(ValueError):
        model.observe(features, pose)
    after = model.get_state()
    assert before.keys() == after.keys()
    assert all(np.array_equal(before[k], after[k]) for k in before)


# -------------------------------------------------------------------- change
def _grasp_change(rig, pan=3.0, tilt=3.0, shift=0.01):
    G = geometry.transform_from(
        geometry.rotation_from_rotvec([0.0, np.radians(pan), 0.0])
        @ geometry.rotation_from_rotvec([np.radians(tilt), 0.0, 0.0]), [shift, 0.0, 0.0])
    rig.mounts = [G @ m for m in rig.mounts]


def test_grasp_change_alarms_and_reconverges(capsys):
    """3 deg pan, 3 deg tilt, 1 cm on both mounts after 200 frames (4 targets, 0.1 px noise)."""
    rig, E_home, targets, rng = scene(30, n=4, noise=0.1, distortion=FAMILY)
    model = RigModel()
    poses = list(synthetic.explore_poses(rng, E_home, 260))
    explore(model, rig, rng, poses[:200], targets)
    assert model.observable and model.status().alarms == 0
    before = prediction_errors(model, held_out(np.random.default_rng(31), rig, E_home,
                                               targets, 100)).mean()
    _grasp_change(rig)
    tests = held_out(np.random.default_rng(31), rig, E_home, targets, 100)
    frames, alarm_at, curve = None, None, {}
    for n, E in enumerate(poses[200:]):
        step = model.observe(rig.observe(E, targets, rng), E)
        if step.alarm and alarm_at is None:
            alarm_at = n
        if alarm_at is not None and frames is None and model.observable:
            frames = n - alarm_at + 1
        if n + 1 in (1, 2, 4, 10, 30, 60):
            curve[n + 1] = prediction_errors(model, tests).mean()
        if n == 0:
            assert not model.observable, 'confident on the first frame after the change'
    with capsys.disabled():
        print('\ngrasp change: alarm at frame %s after it, observable again %s frames later;'
              ' held-out MAE before %.4f px, after (frames: px) %s' % (
                  alarm_at, frames, before,
                  ', '.join('%d: %.4f' % item for item in curve.items())))
    # Measured: alarm at frame 1 (confirm_frames = 2), observable 4 frames after it; MAE
    # 0.0092 px before, 0.0152 at 4, 0.0126 at 10, 0.0107 at 60 frames after the change.
    # Limits: 10 frames; 0.025 px from 4 frames on.
    assert alarm_at == model.config.confirm_frames - 1 and model.status().alarms == 1
    assert frames is not None and frames <= 10
    assert max(curve[4], curve[10], curve[30], curve[60]) < 0.025


@pytest.mark.parametrize('world, limit', [('pinhole', 0), ('family', 0), ('unmodelled', 2)])
def test_no_false_alarms_in_a_long_clean_run(world, limit, capsys):
    """Measured: no alarm in any of the three worlds (residual RMS 0.71 px unmodelled)."""
    distortion = {'pinhole': None, 'family': FAMILY, 'unmodelled': UNMODELLED}[world]
    rig, E_home, targets, rng = scene(32, n=6, noise=0.1, distortion=distortion,
                                      warp=1.0 if world == 'unmodelled' else 0.0)
    model = RigModel()
    explore(model, rig, rng, synthetic.explore_poses(rng, E_home, 400), targets)
    status = model.status()
    with capsys.disabled():
        print('\n%s distortion, 400 frames: %d alarms, %d gated, residual RMS %.3f px'
              % (world, status.alarms, status.rejected, status.reprojection_rms_px))
    assert status.alarms <= limit


# --------------------------------------------------------------- checkpoints
def test_state_round_trip_gives_identical_predictions(noise_free_family, tmp_path):
    model, rig, E_home, targets, _ = noise_free_family
    np.savez(tmp_path / 'rig.npz', **model.get_state())  # a checkpoint file
    copy = RigModel()
    with np.load(tmp_path / 'rig.npz') as arrays:
        copy.set_state(arrays)
    states = rig.project(E_home, targets)[0]
    H = geometry.random_transform(np.random.default_rng(33), 0.1, 0.03)
    assert np.array_equal(copy.predict(states, H), model.predict(states, H))
    assert np.array_equal(copy.parameters(states), model.parameters(states))
    assert np.array_equal(copy.sigma_px(states), model.sigma_px(states))
    assert copy.status() == model.status()
    # Both continue identically.
    E = E_home @ geometry.random_transform(np.random.default_rng(34), 0.2, 0.05)
    features = rig.observe(E, targets)
    a, b = RigModel(), RigModel()
    a.set_state(model.get_state())
    b.set_state(model.get_state())
    assert a.observe(features, E) == b.observe(features, E)


def test_set_state_refuses_a_window_larger_than_its_own(noise_free_family):
    with pytest.raises(ValueError, match='at most 20'):
        RigModel(window=20).set_state(noise_free_family[0].get_state())


@pytest.mark.parametrize('change', ['missing', 'extra', 'nan', 'shape', 'rotation',
                                    'unknown_target', 'phase', 'sizes'])
def test_set_state_refuses_bad_arrays(change, noise_free_family):
    model = noise_free_family[0]
    arrays = model.get_state()
    if change == 'missing':
        del arrays['intrinsics']
    elif change == 'extra':
        arrays['junk'] = np.zeros(1)
    elif change == 'nan':
        arrays['target_points'] = arrays['target_points'] * np.nan
    elif change == 'shape':
        arrays['distortion'] = np.zeros((2, 5))
    elif change == 'rotation':
        arrays['rotations'] = arrays['rotations'] * 2.0
    elif change == 'unknown_target':
        arrays['observation_ids'] = arrays['observation_ids'] + 1000
    elif change == 'phase':
        arrays['phase'] = np.array(7)
    else:
        arrays['frame_sizes'] = arrays['frame_sizes'] + 1
    before = model.get_state()
    target = RigModel()
    target.set_state(before)
    with pytest.raises(ValueError, match='rig state|must have shape|NaN'):
        target.set_state(arrays)
    after = target.get_state()
    assert all(np.array_equal(before[k], after[k]) for k in before)


# ---------------------------------------------------------------------- fuzz
_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                    st.just(300.0), st.text(max_size=2), st.none())
_features = st.one_of(
    st.dictionaries(st.one_of(st.integers(-3, 3), st.text(max_size=1), st.floats()),
                    st.lists(_values, min_size=0, max_size=5), max_size=4),
    st.lists(st.floats(), max_size=4), st.none(), st.text(max_size=3))
_poses = st.one_of(st.lists(st.lists(st.floats(allow_nan=True), min_size=4, max_size=4),
                            min_size=3, max_size=5),
                   st.just('pose'), st.none(),
                   st.builds(lambda s: np.diag([1.0, 1.0, s, 1.0]), st.floats(-2.0, 2.0)))


def test_fuzz_observe_refuses_bad_input_without_changing_state(noise_free_family, capsys):
    model = noise_free_family[0]
    arrays = model.get_state()
    counts = {'refused': 0, 'total': 0}

    @settings(max_examples=150, derandomize=True, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(features=_features, pose=_poses)
    def fuzz(features, pose):
        copy = RigModel()
        copy.set_state(arrays)
        counts['total'] += 1
        try:
            step = copy.observe(features, pose)
        except ValueError:
            after = copy.get_state()
            counts['refused'] += 1
            assert all(np.array_equal(arrays[k], after[k]) for k in arrays)
            return
        assert isinstance(step, RigStep)

    fuzz()
    with capsys.disabled():
        print('\nfuzz: %d of %d inputs refused and checked unchanged'
              % (counts['refused'], counts['total']))
    assert counts['refused'] >= 0.5 * counts['total']


def test_fuzz_valid_but_wild_sequences_never_raise(capsys):
    """Valid frames (rigid poses, finite pixels) never raise, and the status holds no NaN.

    Sequences mix a real rig's frames with random pixels, random poses, repeated
    poses and dropped targets.
    """
    rig, E_home, targets, _ = scene(70, n=4, noise=0.1)
    counts = {'frames': 0, 'sequences': 0}

    @settings(max_examples=40, derandomize=True, deadline=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(seed=st.integers(0, 2 ** 31),
           kinds=st.lists(st.integers(0, 4), min_size=5, max_size=40))
    def fuzz(seed, kinds):
        rng = np.random.default_rng(seed)
        model = RigModel()
        counts['sequences'] += 1
        E = E_home
        for kind in kinds:
            if kind != 3:  # 3: the same pose again
                E = E_home @ geometry.random_transform(rng, 0.3, 0.1)
            features = rig.observe(E, targets, rng)
            if kind == 1:  # random pixels
                features = {i: rng.uniform(0.0, 640.0, 4) for i in range(int(rng.integers(6)))}
            elif kind == 2:  # random pose for the real pixels
                E = geometry.random_transform(rng, 3.0, 2.0)
            elif kind == 4 and features:  # drop a target
                features.pop(next(iter(features)))
            step = model.observe(features, E)
            counts['frames'] += 1
            status = model.status()
            assert isinstance(step, RigStep) and math.isfinite(step.innovation_px)
            assert not any(isinstance(v, float) and math.isnan(v)
                           for v in status.__dict__.values())
            assert not np.any(np.isnan(model.sigma_px(np.full((1, 4), 300.0))))

    fuzz()
    with capsys.disabled():
        print('\nfuzz of valid sequences: %d sequences, %d frames, none raised'
              % (counts['sequences'], counts['frames']))
    assert counts['frames'] >= 100
