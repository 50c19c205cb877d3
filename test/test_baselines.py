"""The servo benchmark's baselines: calibrated stereo IBVS and Broyden servoing (pure numpy).

Ground truth is the synthetic projective rig (``visuomotor_ros.synthetic``):
its intrinsics, hand-eye mountings and depths are exact, so the IBVS
interaction matrix can be checked against finite differences of the true
projection, and both control laws can be run on exact features.
"""

import numpy as np
import pytest

from visuomotor_ros import baselines
from visuomotor_ros.core import geometry
from visuomotor_ros.synthetic import home_pose, scene_targets, SyntheticRig


def scene(seed, n=5):
    """Return the rig, the home pose and n targets (base frame) seen from it."""
    rig = SyntheticRig()
    home = home_pose()
    return rig, home, scene_targets(np.random.default_rng(seed), home, rig, n=n)


def features(rig, pose, targets):
    """Return the exact stereo points (n, 4) and depths (n, 2) at hand pose ``pose``."""
    return rig.project(pose, targets)


def ibvs_motion(rig, pose, targets, goal, gain):
    """Return the IBVS hand motion at ``pose`` with the rig's exact calibration."""
    s, depth = features(rig, pose, targets)
    return baselines.ibvs_step(s, goal, depth, [rig.K, rig.K], rig.mounts, gain)


def test_exp_and_log_of_twists_are_inverse_and_exact():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = np.r_[rng.uniform(-0.2, 0.2, 3), rng.uniform(-1.0, 1.0, 3)]
        D = baselines.exp_twist(xi)
        geometry.check_transform(D, tolerance=1e-12)
        np.testing.assert_allclose(baselines.log_motion(D), xi, atol=1e-12)
        # A constant twist held for 1 s is two twists held for 0.5 s.
        half = baselines.exp_twist(xi / 2.0)
        np.testing.assert_allclose(half @ half, D, atol=1e-12)


def test_adjoint_carries_a_twist_through_a_transform():
    rng = np.random.default_rng(1)
    E = geometry.random_transform(rng, 2.0, 0.5)
    xi = rng.normal(size=6) * 1e-3
    left = E @ baselines.exp_twist(xi) @ geometry.invert_transform(E)
    np.testing.assert_allclose(left, baselines.exp_twist(baselines.adjoint(E) @ xi), atol=1e-12)


def test_interaction_matrix_matches_finite_differences_of_the_true_projection():
    for seed in range(3):
        rig, home, targets = scene(seed)
        pose = home @ geometry.random_transform(np.random.default_rng(seed + 10), 0.1, 0.03)
        s, depth = features(rig, pose, targets)
        L = baselines.stereo_interaction_matrix(s, depth, [rig.K, rig.K], rig.mounts)
        assert L.shape == (4 * len(targets), 6)
        numeric = np.empty_like(L)
        h = 1e-6
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = h
            plus = features(rig, pose @ baselines.exp_twist(xi), targets)[0].ravel()
            minus = features(rig, pose @ baselines.exp_twist(-xi), targets)[0].ravel()
            numeric[:, k] = (plus - minus) / (2.0 * h)
        # Pixels per metre / radian are ~1e3: the central difference is exact to ~1e-5.
        np.testing.assert_allclose(L, numeric, atol=1e-4 * np.abs(numeric).max())


def test_interaction_matrix_refuses_points_behind_the_camera():
    with pytest.raises(ValueError, match='depths'):
        baselines.point_interaction_matrix([0.0], [0.0], [-0.5])
    with pytest.raises(ValueError, match='6 degrees'):
        baselines.control_law(np.ones((8, 6)), np.ones(8), 1.0)


def test_ibvs_converges_on_exact_features():
    for seed in range(3):
        rig, home, targets = scene(seed)
        goal = features(rig, home, targets)[0]
        rng = np.random.default_rng(seed + 20)
        pose = home @ geometry.random_transform(rng, np.radians(15.0), 0.10)
        errors = []
        for _ in range(12):
            s = features(rig, pose, targets)[0]
            errors.append(np.abs(s - goal).mean())
            pose = pose @ ibvs_motion(rig, pose, targets, goal, gain=1.0)
        errors.append(np.abs(features(rig, pose, targets)[0] - goal).mean())
        assert errors[0] > 10.0
        assert errors[-1] < 1e-6, errors
        # The taught pose is reached, not merely an image match.
        assert np.linalg.norm(pose[:3, 3] - home[:3, 3]) < 1e-8
        assert geometry.rotation_angle(home[:3, :3].T @ pose[:3, :3]) < 1e-8


def test_ibvs_error_decreases_exponentially_with_the_gain():
    rig, home, targets = scene(3)
    goal = features(rig, home, targets)[0]
    pose = home @ geometry.random_transform(np.random.default_rng(4), 0.02, 0.005)
    gain = 0.3
    errors = []
    for _ in range(6):
        s = features(rig, pose, targets)[0]
        errors.append(np.linalg.norm(s - goal))
        pose = pose @ ibvs_motion(rig, pose, targets, goal, gain)
    ratios = np.array(errors[1:]) / np.array(errors[:-1])
    # Near the goal the error decays by (1 - lambda) per unit time step.
    np.testing.assert_allclose(ratios, 1.0 - gain, atol=0.02)


def test_broyden_update_satisfies_the_secant_equation_and_changes_least():
    rng = np.random.default_rng(5)
    J = rng.normal(size=(20, 6))
    estimator = baselines.BroydenEstimator(J, length=0.1)
    dx = np.r_[rng.normal(size=3) * 0.02, rng.normal(size=3) * 0.1]
    ds = rng.normal(size=20)
    assert estimator.update(dx, ds)
    np.testing.assert_allclose(estimator.J @ dx, ds, atol=1e-12)
    # Rank one, and directions W-orthogonal to dx are mapped as before.
    change = estimator.J - J
    assert np.linalg.matrix_rank(change, tol=1e-9) == 1
    W = np.diag(estimator.metric)
    other = rng.normal(size=6)
    other -= (other @ W @ dx) / (dx @ W @ dx) * dx
    np.testing.assert_allclose(estimator.J @ other, J @ other, atol=1e-12)
    # A motion below the threshold and a NaN row (target not tracked) leave J alone there.
    assert not estimator.update(np.zeros(6), ds)
    ds[3] = np.nan
    before = estimator.J.copy()
    assert estimator.update(-dx, ds)
    np.testing.assert_array_equal(estimator.J[3], before[3])
    np.testing.assert_allclose(np.delete(estimator.J, 3, 0) @ -dx, np.delete(ds, 3), atol=1e-12)


def test_jacobian_from_probes_recovers_a_linear_map_and_needs_six_directions():
    rng = np.random.default_rng(6)
    J = rng.normal(size=(12, 6))
    twists = rng.normal(size=(9, 6))
    np.testing.assert_allclose(baselines.jacobian_from_probes(twists, twists @ J.T), J,
                               atol=1e-10)
    with pytest.raises(ValueError, match='span'):
        baselines.jacobian_from_probes(twists[:, :5] @ rng.normal(size=(5, 6)),
                                       np.zeros((9, 12)))


def test_broyden_servo_converges_on_a_smooth_map():
    """Exact stereo projection as the unknown map; J starts from probes at the goal."""
    for seed in range(3):
        rig, home, targets = scene(seed)
        goal = features(rig, home, targets)[0]
        twists, changes = [], []
        for k in range(6):
            for sign in (1.0, -1.0):
                xi = np.zeros(6)
                xi[k] = sign * (0.01 if k < 3 else 0.02)
                twists.append(xi)
                changes.append((features(rig, home @ baselines.exp_twist(xi), targets)[0]
                                - goal).ravel())
        estimator = baselines.BroydenEstimator(
            baselines.jacobian_from_probes(np.array(twists), np.array(changes)))
        rng = np.random.default_rng(seed + 30)
        pose = home @ geometry.random_transform(rng, np.radians(10.0), 0.06)
        s = features(rig, pose, targets)[0]
        start = np.abs(s - goal).mean()
        for _ in range(25):
            D = estimator.step(s, goal)
            pose = pose @ D
            new = features(rig, pose, targets)[0]
            estimator.update(baselines.log_motion(D), (new - s).ravel())
            s = new
        assert start > 10.0
        assert np.abs(s - goal).mean() < 1e-6
        assert estimator.updates > 0
