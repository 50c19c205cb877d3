"""Eqs. 3-12: the 36 parameters, the regressor rows and the prediction.

Independent ground truth: the pinhole projection itself, either written out
here (``project``) or the synthetic rig's :meth:`SyntheticRig.project`.
"""

import numpy as np
import pytest

from visuomotor_ros.core import geometry
from visuomotor_ros.core.visuomotor import (
    motion_features, normalisation_matrix, parameters_from_camera, PHI_IDENTITY, predict,
    prediction_jacobian, regressor)
from visuomotor_ros.synthetic import explore_poses, home_pose, scene_targets, SyntheticRig

RIG = SyntheticRig()
E_HOME = home_pose()


def project(M, P):
    """Return the pixel of hand-frame point P (3,) under camera M (3, 4): Eq. 5."""
    p = M @ np.append(P, 1.0)
    return p[:2] / p[2]


def random_camera(rng):
    """Return a random camera 3x4 ``K [R | t]`` looking along +z at points 0.4-0.8 m ahead."""
    K = np.array([[rng.uniform(300, 900), rng.uniform(-2, 2), rng.uniform(200, 400)],
                  [0.0, rng.uniform(300, 900), rng.uniform(150, 300)], [0.0, 0.0, 1.0]])
    E = geometry.random_transform(rng, 0.2, 0.1)
    E[2, 3] += rng.uniform(0.05, 0.2) * rng.choice([-1.0, 1.0])   # c4 well away from 0
    return K @ E[:3]


def rig_cases(rng, count, max_angle, max_translation):
    """Yield (theta (2, 36), x1 (4,), x2 (4,), H) for rig targets at explored poses."""
    P_B = scene_targets(rng, E_HOME, RIG, n=6)
    for E1 in explore_poses(rng, E_HOME, count, 0.2, 0.05, home_every=3):
        H = geometry.random_transform(rng, max_angle, max_translation)
        E2 = E1 @ geometry.invert_transform(H)
        x1, d1 = RIG.project(E1, P_B)
        x2, d2 = RIG.project(E2, P_B)
        for i in np.flatnonzero(np.all(d1 > 0.05, axis=1) & np.all(d2 > 0.05, axis=1)):
            yield RIG.true_parameters(E1, P_B[i]), x1[i], x2[i], H


def test_parameters_follow_their_definition():
    rng = np.random.default_rng(1)
    M = random_camera(rng)
    P = rng.normal(size=3)
    theta = parameters_from_camera(M, P)
    a, b, c = M[:, :3] / M[2, 3]
    expected = np.concatenate([P[0] * a, P[1] * a, P[2] * a, a, P[0] * b, P[1] * b, P[2] * b, b,
                               P[0] * c, P[1] * c, P[2] * c, c])
    np.testing.assert_allclose(theta, expected, rtol=1e-14)


def test_motion_features_and_identity():
    rng = np.random.default_rng(2)
    H = geometry.random_transform(rng, 1.0, 0.3)
    np.testing.assert_array_equal(motion_features(H),
                                  np.concatenate([H[:3, 0], H[:3, 1], H[:3, 2], H[:3, 3]]))
    np.testing.assert_array_equal(motion_features(np.eye(4)), PHI_IDENTITY)
    stack = np.stack([H, np.eye(4)])
    assert motion_features(stack).shape == (2, 12)


@pytest.mark.parametrize('max_angle, max_translation', [(0.3, 0.10), (0.8, 0.2)])
def test_regressor_satisfies_eq12_on_the_rig(max_angle, max_translation):
    rng = np.random.default_rng(3)
    count = 0
    for theta, x1, x2, H in rig_cases(rng, 30, max_angle, max_translation):
        for c in range(2):
            A = regressor(H, x1[2 * c:2 * c + 2], x2[2 * c:2 * c + 2])
            np.testing.assert_allclose(A @ theta[c], x2[2 * c:2 * c + 2] - x1[2 * c:2 * c + 2],
                                       atol=1e-9)
            count += 1
    assert count > 200


def test_regressor_and_prediction_on_random_cameras():
    # A camera unlike the rig's (skew, arbitrary mounting, c4 of either sign).
    rng = np.random.default_rng(4)
    for _ in range(200):
        M = random_camera(rng)
        P = geometry.random_transform(rng, 0.3, 0.1)[:3, :3] @ [0.0, 0.0, 0.6]
        H = geometry.random_transform(rng, 0.3, 0.1)
        theta = parameters_from_camera(M, P)
        x1, x2 = project(M, P), project(M, (H @ np.append(P, 1.0))[:3])
        np.testing.assert_allclose(regressor(H, x1, x2) @ theta, x2 - x1, atol=1e-9)
        np.testing.assert_allclose(predict(theta, H, x1), x2, atol=1e-9)


def test_a_wrong_motion_violates_eq12():
    # The property test above can fail: a perturbed motion leaves a residual.
    rng = np.random.default_rng(5)
    theta, x1, x2, H = next(rig_cases(rng, 1, 0.3, 0.1))
    H_wrong = geometry.transform_from_twist([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]) @ H
    assert np.abs(regressor(H_wrong, x1[:2], x2[:2]) @ theta[0] - (x2[:2] - x1[:2])).max() > 1.0
    assert np.abs(predict(theta[0], H_wrong, x1[:2]) - x2[:2]).max() > 1.0


def test_predict_equals_the_rig_projection():
    rng = np.random.default_rng(6)
    worst = 0.0
    for theta, x1, x2, H in rig_cases(rng, 30, 0.3, 0.1):
        predicted = predict(theta, np.stack([H, H]), x1.reshape(2, 2))
        worst = max(worst, np.abs(predicted.ravel() - x2).max())
    assert worst < 1e-9
    theta, x1, _, _ = next(rig_cases(rng, 1, 0.3, 0.1))
    np.testing.assert_allclose(predict(theta[0], np.eye(4), x1[:2]), x1[:2], atol=1e-12)


def test_stacked_inputs_equal_the_loop():
    rng = np.random.default_rng(7)
    cases = list(rig_cases(rng, 10, 0.3, 0.1))[:12]
    theta = np.stack([c[0] for c in cases])                       # (12, 2, 36)
    x1 = np.stack([c[1] for c in cases]).reshape(-1, 2, 2)
    x2 = np.stack([c[2] for c in cases]).reshape(-1, 2, 2)
    H = np.stack([np.stack([c[3], c[3]]) for c in cases])         # (12, 2, 4, 4)
    predicted = predict(theta, H, x1)
    A = regressor(H, x1, x2)
    assert predicted.shape == (12, 2, 2) and A.shape == (12, 2, 2, 36)
    for i in range(12):
        for c in range(2):
            np.testing.assert_allclose(predicted[i, c], predict(theta[i, c], H[i, c], x1[i, c]),
                                       rtol=0, atol=1e-12)
            np.testing.assert_array_equal(A[i, c], regressor(H[i, c], x1[i, c], x2[i, c]))
    # Broadcasting: one motion for every point.
    np.testing.assert_allclose(predict(theta, cases[0][3], x1)[0], predicted[0], atol=1e-12)


def test_prediction_jacobian_matches_finite_differences():
    rng = np.random.default_rng(8)
    theta, x1, _, H = next(rig_cases(rng, 1, 0.3, 0.1))
    theta, p1 = theta[0], x1[:2]
    phi = motion_features(H)
    p2, J, denominator = prediction_jacobian(theta, phi, p1)
    np.testing.assert_allclose(p2, predict(theta, H, p1), atol=1e-12)
    assert denominator == pytest.approx(1.0 + theta[24:] @ phi)
    assert J.shape == (2, 36)
    numeric = np.empty((2, 36))
    for k in range(36):
        h = 1e-6 * max(1.0, abs(theta[k]))
        step = np.zeros(36)
        step[k] = h
        numeric[:, k] = (predict(theta + step, H, p1) - predict(theta - step, H, p1)) / (2 * h)
    np.testing.assert_allclose(J, numeric, rtol=1e-6, atol=1e-6 * np.abs(J).max())
    # The rows are Eq. 12's regressor of the predicted point over the denominator.
    np.testing.assert_allclose(J * denominator, regressor(H, p1, p2), atol=1e-9)


def test_normalisation_matrix_gives_the_normalised_camera():
    rng = np.random.default_rng(9)
    for _ in range(20):
        M = random_camera(rng)
        P = np.array([0.0, 0.0, 0.6]) + rng.normal(scale=0.1, size=3)
        centre, scale = rng.uniform(100, 400, size=2), rng.uniform(100, 600)
        N = np.array([[1 / scale, 0, -centre[0] / scale], [0, 1 / scale, -centre[1] / scale],
                      [0, 0, 1]])
        T = normalisation_matrix(centre, scale)
        np.testing.assert_allclose(T @ parameters_from_camera(M, P),
                                   parameters_from_camera(N @ M, P), rtol=1e-12, atol=1e-15)
        # Normalised parameters predict normalised coordinates.
        H = geometry.random_transform(rng, 0.3, 0.1)
        x1 = project(M, P)
        u2 = predict(T @ parameters_from_camera(M, P), H, (x1 - centre) / scale)
        np.testing.assert_allclose(u2 * scale + centre, project(M, (H @ np.append(P, 1))[:3]),
                                   atol=1e-9)


def test_bad_inputs_raise():
    rng = np.random.default_rng(10)
    M = random_camera(rng)
    P = np.array([0.0, 0.0, 0.6])
    theta = parameters_from_camera(M, P)
    H = geometry.random_transform(rng, 0.3, 0.1)
    p1 = project(M, P)
    with pytest.raises(ValueError, match='c4'):
        parameters_from_camera(np.c_[np.eye(3), np.zeros(3)] * 500.0, P)
    with pytest.raises(ValueError, match=r'M must have shape \(3, 4\)'):
        parameters_from_camera(M[:, :3], P)
    with pytest.raises(ValueError, match=r'P must have shape \(3,\)'):
        parameters_from_camera(M, np.ones(4))
    with pytest.raises(ValueError, match='M contains NaN or Inf'):
        parameters_from_camera(np.where(M == M[0, 0], np.nan, M), P)
    with pytest.raises(ValueError, match='P contains NaN or Inf'):
        parameters_from_camera(M, [0.0, np.inf, 0.6])
    with pytest.raises(ValueError, match=r'theta must have shape \(\.\.\., 36\)'):
        predict(theta[:35], H, p1)
    with pytest.raises(ValueError, match='theta contains NaN'):
        predict(np.full(36, np.nan), H, p1)
    with pytest.raises(ValueError, match=r'p1 must have shape \(\.\.\., 2\)'):
        predict(theta, H, np.ones(3))
    with pytest.raises(ValueError, match=r'p2 must have shape \(\.\.\., 2\)'):
        regressor(H, p1, np.ones(3))
    with pytest.raises(ValueError, match=r'H must have shape \(\.\.\., 4, 4\)'):
        predict(theta, H[:3], p1)
    with pytest.raises(ValueError, match='p1 contains NaN'):
        regressor(H, [np.nan, 0.0], p1)
    scaled = H.copy()
    scaled[:3, :3] *= 1.01
    reflected = H @ np.diag([1.0, 1.0, -1.0, 1.0])
    bottom = H.copy()
    bottom[3, 0] = 0.1
    for bad in (scaled, reflected, bottom):
        with pytest.raises(ValueError, match='rigid'):
            predict(theta, bad, p1)
        with pytest.raises(ValueError, match='rigid'):
            regressor(bad, p1, p1)


def test_predict_refuses_a_point_behind_the_camera():
    theta = RIG.true_parameters(E_HOME, (E_HOME @ [0.0, 0.0, 0.6, 1.0])[:3])
    x1, _ = RIG.project(E_HOME, (E_HOME @ [0.0, 0.0, 0.6, 1.0])[:3][None])
    away = geometry.transform_from(np.eye(3), [0.0, 0.0, -1.0])    # point to z = -0.4 in S
    with pytest.raises(ValueError, match='behind the camera'):
        predict(theta[0], away, x1[0, :2])
    nearer = geometry.transform_from(np.eye(3), [0.0, 0.0, -0.3])  # still in front
    assert np.all(np.isfinite(predict(theta[0], nearer, x1[0, :2])))
