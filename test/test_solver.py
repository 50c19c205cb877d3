"""Sec. VI: the transform that takes the targets' stereo points to their goals.

Ground truth is the synthetic rig: exact camera matrices give the exact 36
parameters of each target, and the motion that produced the goal images is
known. ``H = ^{S2}E_{S1}`` means a hand pose ``E`` becomes ``E @ inv(H)``.
"""

import numpy as np
import pytest

from visuomotor_ros.core import geometry, kernels, solver, visuomotor
from visuomotor_ros.core.solver import linear_system, solve_transform
from visuomotor_ros.synthetic import home_pose, scene_targets, SyntheticRig

RIG = SyntheticRig()
E_HOME = home_pose()


def scenario(rng, n, max_angle=0.3, max_translation=0.10, targets=None):
    """Return thetas (n, 2, 36), current, goal (n, 4) and the true motion H."""
    P_B = scene_targets(rng, E_HOME, RIG, n=n) if targets is None else targets
    H = geometry.random_transform(rng, max_angle, max_translation)
    current, _ = RIG.project(E_HOME, P_B)
    goal, depth = RIG.project(E_HOME @ geometry.invert_transform(H), P_B)
    assert np.all(depth > 0.05)
    thetas = np.stack([RIG.true_parameters(E_HOME, p) for p in P_B])
    return thetas, current, goal, H


def errors(H_hat, H):
    """Return (rotation error, rad; translation error, m); rotation via Sec. VIII's measure."""
    return (np.linalg.norm(geometry.orientation_error(H_hat[:3, :3], H[:3, :3])),
            np.linalg.norm(H_hat[:3, 3] - H[:3, 3]))


def assert_proper(H):
    assert H.shape == (4, 4)
    np.testing.assert_allclose(H[:3, :3].T @ H[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(H[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(H[3], [0.0, 0.0, 0.0, 1.0])


def residuals(thetas, current, goal, H):
    """Return predicted minus goal (4 n,), through the public predict."""
    n = len(thetas)
    predicted = visuomotor.predict(thetas, np.broadcast_to(H, (n, 2, 4, 4)),
                                   current.reshape(n, 2, 2))
    return (predicted - goal.reshape(n, 2, 2)).ravel()


def test_linear_system_holds_for_the_true_motion():
    # Eq. 12 rearranged: A phi(H) = b, row 4 i + 2 c + k for coordinate k of camera c.
    rng = np.random.default_rng(1)
    for _ in range(20):
        thetas, current, goal, H = scenario(rng, 5, 0.5, 0.15)
        A, b = linear_system(thetas, current, goal)
        assert A.shape == (20, 12) and b.shape == (20,)
        np.testing.assert_allclose(A @ visuomotor.motion_features(H), b, atol=1e-9)
        # Row by row against the regressor (an independent arrangement of Eq. 12):
        # regressor(H, x1, x2) @ theta = x2 - x1 must give the same residual.
        for i in range(5):
            for c in range(2):
                R = visuomotor.regressor(H, current[i, 2 * c:2 * c + 2], goal[i, 2 * c:2 * c + 2])
                delta = goal[i, 2 * c:2 * c + 2] - current[i, 2 * c:2 * c + 2]
                np.testing.assert_allclose(R @ thetas[i, c], delta, atol=1e-9)


def test_linear_system_rank_needs_four_non_coplanar_targets():
    # With exact parameters each row is kron(P~, a - x2 c) / c4: 3 targets span rank 9.
    rng = np.random.default_rng(2)
    thetas, current, goal, _ = scenario(rng, 3)
    assert np.linalg.matrix_rank(linear_system(thetas, current, goal)[0]) == 9
    thetas, current, goal, _ = scenario(rng, 4)
    assert np.linalg.matrix_rank(linear_system(thetas, current, goal)[0]) == 12


@pytest.mark.parametrize('n', [3, 4, 6, 10])
def test_recovers_the_motion_exactly_without_noise(n):
    rng = np.random.default_rng(10 + n)
    worst = np.zeros(3)
    for _ in range(40):
        thetas, current, goal, H = scenario(rng, n)
        H_hat, residual = solve_transform(thetas, current, goal)
        assert_proper(H_hat)
        worst = np.maximum(worst, errors(H_hat, H) + (residual,))
    print('n=%d worst rotation %.1e rad, translation %.1e m, residual %.1e px'
          % ((n,) + tuple(worst)))
    assert worst[0] < 1e-6 and worst[1] < 1e-6 and worst[2] < 1e-6


def test_recovers_large_motions():
    rng = np.random.default_rng(20)
    for _ in range(20):
        thetas, current, goal, H = scenario(rng, 5, 0.7, 0.15)
        H_hat, residual = solve_transform(thetas, current, goal)
        assert max(errors(H_hat, H)) < 1e-6 and residual < 1e-6


def test_coplanar_targets_use_the_identity_start():
    # 4 coplanar targets: the linear system has rank 9, the rigid motion is still fixed.
    rng = np.random.default_rng(21)
    P_S = np.array([[-0.1, -0.05, 0.5], [0.1, -0.05, 0.55], [0.1, 0.08, 0.6], [-0.1, 0.08, 0.55]])
    P_S[3] = P_S[0] + P_S[2] - P_S[1]                  # a parallelogram: exactly coplanar
    P_B = (E_HOME @ np.c_[P_S, np.ones(4)].T).T[:, :3]
    thetas, current, goal, H = scenario(rng, 4, targets=P_B)
    assert solver.linear_solution(thetas, current, goal, np.ones(4)) is None
    H_hat, _ = solve_transform(thetas, current, goal)
    assert max(errors(H_hat, H)) < 1e-6


def test_restarts_from_the_identity_when_the_linear_start_is_poor():
    rng = np.random.default_rng(22)
    thetas, current, goal, H = scenario(rng, 5)
    arrays = [np.ascontiguousarray(a, dtype=np.float64) for a in (thetas, current, goal)]
    poor_start = geometry.transform_from(geometry.rotation_from_rotvec([0.0, 0.0, 1.2]),
                                         [0.0, 0.0, 0.02])

    def refine(restart_px):
        # The refinement solve_transform runs (kernels.solver_solve), from the poor start.
        return kernels.solver_solve(*arrays, np.ones(4 * len(thetas)), poor_start, True,
                                    solver.LOSSES.index('linear'), 1.0, 3, 1e-12, restart_px)

    # From the poor start alone the refinement stays far off (restart disabled) ...
    H_stuck, residual_stuck = refine(np.inf)
    assert residual_stuck > 1.0
    # ... with the restart the identity start wins.
    H_hat, residual = refine(0.5)
    assert residual < residual_stuck
    H_hat, residual = solve_transform(thetas, current, goal)
    assert max(errors(H_hat, H)) < 1e-6 and residual < 1e-6


def test_noise_error_is_bounded_and_the_solution_is_optimal():
    # 0.25 px Gaussian noise on every coordinate of current and goal, 5 targets.
    rng = np.random.default_rng(30)
    n, sigma = 5, 0.25
    rotation, translation, residual_ratio = [], [], []
    for _ in range(60):
        thetas, current, goal, H = scenario(rng, n)
        noisy_current = current + rng.normal(scale=sigma, size=current.shape)
        noisy_goal = goal + rng.normal(scale=sigma, size=goal.shape)
        H_hat, residual = solve_transform(thetas, noisy_current, noisy_goal)
        assert_proper(H_hat)
        # Least squares: no worse than the truth, and a stationary point.
        r_hat = residuals(thetas, noisy_current, noisy_goal, H_hat)
        r_true = residuals(thetas, noisy_current, noisy_goal, H)
        assert r_hat @ r_hat <= r_true @ r_true
        assert residual == pytest.approx(np.sqrt(np.mean(r_hat ** 2)), rel=1e-12)
        for k in range(6):
            xi = np.zeros(6)
            xi[k] = 1e-6
            for sign in (1.0, -1.0):
                r = residuals(thetas, noisy_current, noisy_goal,
                              geometry.transform_from_twist(sign * xi) @ H_hat)
                assert r @ r >= r_hat @ r_hat - 1e-9
        e = errors(H_hat, H)
        rotation.append(e[0])
        translation.append(e[1])
        # The fit residual of 4n coordinates with 6 unknowns: sigma sqrt(2 (1 - 6 / 4n)).
        residual_ratio.append(residual / (sigma * np.sqrt(2.0 * (1.0 - 6.0 / (4 * n)))))
    rotation, translation = np.degrees(rotation), 1e3 * np.array(translation)
    print('0.25 px noise, 5 targets: rotation median %.2f max %.2f deg, translation median '
          '%.1f max %.1f mm, residual / expected %.2f'
          % (np.median(rotation), rotation.max(), np.median(translation), translation.max(),
             np.mean(residual_ratio)))
    assert np.median(rotation) < 0.5 and rotation.max() < 3.0
    assert np.median(translation) < 5.0 and translation.max() < 40.0
    assert 0.8 < np.mean(residual_ratio) < 1.2


def test_more_targets_reduce_the_noise_error():
    rng = np.random.default_rng(31)
    median = {}
    for n in (4, 12):
        error = []
        for _ in range(40):
            thetas, current, goal, H = scenario(rng, n)
            noisy_current = current + rng.normal(scale=0.25, size=current.shape)
            noisy_goal = goal + rng.normal(scale=0.25, size=goal.shape)
            H_hat, _ = solve_transform(thetas, noisy_current, noisy_goal)
            error.append(errors(H_hat, H)[1])
        median[n] = np.median(error)
    assert median[12] < 0.75 * median[4]


def corrupt(rng, goal, size=20.0):
    """Return ``goal`` with one random target moved ``size`` px (a 4-D jump) and its index."""
    goal = goal.copy()
    j = int(rng.integers(len(goal)))
    direction = rng.normal(size=4)
    goal[j] += size * direction / np.linalg.norm(direction)
    return goal, j


def test_robust_losses_survive_one_mistracked_target():
    rng = np.random.default_rng(40)
    results = {'clean': [], 'linear': [], 'huber': [], 'cauchy': []}
    for _ in range(40):
        thetas, current, goal, H = scenario(rng, 5)
        current = current + rng.normal(scale=0.25, size=current.shape)
        goal = goal + rng.normal(scale=0.25, size=goal.shape)
        results['clean'].append(errors(solve_transform(thetas, current, goal)[0], H))
        bad_goal, _ = corrupt(rng, goal)
        for loss in ('linear', 'huber', 'cauchy'):
            H_hat, _ = solve_transform(thetas, current, bad_goal, loss=loss, scale=1.0)
            assert_proper(H_hat)
            results[loss].append(errors(H_hat, H))
    median = {k: np.median(v, axis=0) for k, v in results.items()}
    print('one of 5 targets 20 px off, median (rotation deg, translation mm): '
          + ', '.join('%s %.2f %.1f' % (k, np.degrees(m[0]), 1e3 * m[1])
                      for k, m in median.items()))
    assert np.all(median['huber'] < 0.4 * median['linear'])
    assert np.all(median['cauchy'] < 0.2 * median['linear'])
    assert np.all(median['cauchy'] < 2.0 * median['clean'])


def test_cauchy_all_but_ignores_a_wrong_identity():
    # A target's goal is another target's (a wrong id): noise-free, the rest fit exactly.
    rng = np.random.default_rng(41)
    for _ in range(10):
        thetas, current, goal, H = scenario(rng, 6)
        goal[0] = goal[1] + [30.0, -20.0, 30.0, -20.0]
        H_hat, residual = solve_transform(thetas, current, goal, loss='cauchy', scale=1.0)
        H_linear, _ = solve_transform(thetas, current, goal)
        # Cauchy's influence decays as scale^2 / m, it does not vanish: ~1e-4 here.
        assert max(errors(H_hat, H)) < 1e-3
        assert max(errors(H_linear, H)) > 30.0 * max(errors(H_hat, H))


def test_zero_weight_removes_a_target():
    rng = np.random.default_rng(42)
    thetas, current, goal, H = scenario(rng, 5)
    bad_goal, j = corrupt(rng, goal)
    weights = np.ones(5)
    weights[j] = 0.0
    H_hat, residual = solve_transform(thetas, current, bad_goal, weights=weights)
    assert max(errors(H_hat, H)) < 1e-6
    # residual_px is unweighted: the corrupted target's 20 px show in it.
    assert residual == pytest.approx(20.0 / np.sqrt(20.0), rel=1e-3)
    # Uniform weights change nothing.
    H_one, _ = solve_transform(thetas, current, goal)
    H_three, _ = solve_transform(thetas, current, goal, weights=np.full(5, 3.0))
    np.testing.assert_allclose(H_one, H_three, atol=1e-9)


def test_features_jacobian_matches_finite_differences():
    rng = np.random.default_rng(50)
    thetas, current, goal, H = scenario(rng, 4)
    r, predicted, denominator = solver._residual(thetas, current, goal, H)
    J = solver._jacobian(thetas, predicted, denominator, H)
    h = 1e-6
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        plus = solver._residual(thetas, current, goal, geometry.transform_from_twist(xi) @ H)[0]
        minus = solver._residual(thetas, current, goal, geometry.transform_from_twist(-xi) @ H)[0]
        np.testing.assert_allclose(J[:, k], (plus - minus) / (2 * h), rtol=1e-5,
                                   atol=1e-6 * np.abs(J).max())


@pytest.mark.parametrize('change, message', [
    (lambda t, c, g: (t[:2], c[:2], g[:2]), 'at least 3 targets'),
    (lambda t, c, g: (t, c[:4], g), 'same targets'),
    (lambda t, c, g: (t[:, 0], c, g), r'thetas must have shape \(n, 2, 36\)'),
    (lambda t, c, g: (t, c[:, :2], g), r'current must have shape \(n, 4\)'),
    (lambda t, c, g: (t, c, np.where(np.arange(4) == 1, np.nan, g)), 'goal contains NaN'),
    (lambda t, c, g: (np.where(t == t.max(), np.inf, t), c, g), 'thetas contains NaN or Inf'),
    (lambda t, c, g: (np.zeros_like(t), c, g), 'degenerate configuration'),
    (lambda t, c, g: (np.repeat(t[:1], 5, 0), np.repeat(c[:1], 5, 0), g), 'degenerate'),
])
def test_bad_inputs_raise(change, message):
    rng = np.random.default_rng(60)
    thetas, current, goal, _ = scenario(rng, 5)
    with pytest.raises(ValueError, match=message):
        solve_transform(*change(thetas, current, goal))


def test_collinear_targets_are_degenerate():
    # Rotation about the line through the targets moves no image point.
    rng = np.random.default_rng(61)
    start = np.array([-0.1, -0.05, 0.5])
    P_S = start + np.outer(np.linspace(0.0, 1.0, 5), [0.2, 0.1, 0.15])
    P_B = (E_HOME @ np.c_[P_S, np.ones(5)].T).T[:, :3]
    thetas, current, goal, _ = scenario(rng, 5, targets=P_B)
    with pytest.raises(ValueError, match='only 5 of the 6 degrees of freedom'):
        solve_transform(thetas, current, goal)


def test_bad_options_raise():
    rng = np.random.default_rng(62)
    thetas, current, goal, _ = scenario(rng, 4)
    with pytest.raises(ValueError, match='loss must be one of linear, huber, cauchy'):
        solve_transform(thetas, current, goal, loss='tukey')
    with pytest.raises(ValueError, match='scale must be a positive'):
        solve_transform(thetas, current, goal, loss='huber', scale=0.0)
    with pytest.raises(ValueError, match='weights must be non-negative'):
        solve_transform(thetas, current, goal, weights=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r'weights must have shape \(4,\)'):
        solve_transform(thetas, current, goal, weights=np.ones(3))
    with pytest.raises(ValueError, match='degenerate configuration'):
        solve_transform(thetas, current, goal, weights=[1.0, 1.0, 0.0, 0.0])
    bad = thetas.copy()
    bad[0, 0, 24:36] = 0.0
    bad[0, 0, 24] = -1.0                              # theta_c . phi(I) = -1: 1 + w1 = 0
    with pytest.raises(ValueError, match='denominator'):
        solve_transform(bad, current, goal)


# -- the compiled refinement against a numpy reference -----------------------------------------

def reference_refinement(thetas, current, goal, weights, loss, scale, restart_px=0.5,
                         max_iterations=50, tolerance=1e-12):
    """Return the best motion (4, 4) as solve_transform's refinement did in numpy.

    Each run is ``kernels.solver_refine``, its rotation projected by the SVD
    (``geometry.project_to_so3``); Cauchy runs from the start and from the
    Huber solution; the identity is tried when the linear start is missing,
    puts a point behind a camera, or ends above ``restart_px``; lower cost wins.
    """
    from visuomotor_ros.core import kernels
    row_weights = np.sqrt(np.repeat(weights, 4))

    def refine(H, name):
        H, cost = kernels.solver_refine(thetas, current, goal, row_weights, H,
                                        solver.LOSSES.index(name), scale, max_iterations,
                                        tolerance)
        H = H.copy()
        H[:3, :3] = geometry.project_to_so3(H[:3, :3])
        return H, cost

    def solve_from(H):
        if loss != 'cauchy':
            return refine(H, loss)
        return min(refine(H, loss), refine(refine(H, 'huber')[0], loss), key=lambda x: x[1])

    def rms(H):
        return np.sqrt(np.mean(solver._residual(thetas, current, goal, H)[0] ** 2))

    start = solver.linear_solution(thetas, current, goal, weights)
    front = solver._residual(thetas, current, goal, np.eye(4))[2]
    best = None
    if start is not None and np.all(solver._residual(thetas, current, goal, start)[2]
                                    * front > 0.0):
        best = solve_from(start)
    if best is None or rms(best[0]) > restart_px:
        other = solve_from(np.eye(4))
        if best is None or other[1] < best[1]:
            best = other
    return best[0]


def test_compiled_refinement_equals_the_numpy_reference():
    # Noisy goals with a target 30 px off in every third problem, 3 to 8 targets, every loss
    # and restart: measured worst 1.0e-8 (m, or rotation entries) here, the size of the
    # reference's own sensitivity (it moves by up to 1.7e-8 when the goals change by 1e-16
    # relative: Cauchy's flat minima); the bound is ten times that.
    rng = np.random.default_rng(50)
    worst, compared = 0.0, 0
    for k in range(60):
        thetas, current, goal, _ = scenario(rng, int(rng.integers(3, 9)))
        thetas = thetas * (1.0 + rng.normal(scale=0.01, size=thetas.shape))
        goal = goal + rng.normal(scale=0.3, size=goal.shape)
        if k % 3 == 0:
            goal[0] += 30.0
        for loss in solver.LOSSES:
            for restart_px in (0.5, 0.0, np.inf):
                try:
                    H_hat, residual = solve_transform(thetas, current, goal, loss=loss,
                                                      scale=2.0, restart_px=restart_px)
                except ValueError:
                    continue
                H_ref = reference_refinement(thetas, current, goal, np.ones(len(goal)), loss,
                                             2.0, restart_px)
                assert_proper(H_hat)
                assert residual == pytest.approx(
                    np.sqrt(np.mean(residuals(thetas, current, goal, H_hat) ** 2)), rel=1e-9)
                worst = max(worst, np.abs(H_hat - H_ref).max())
                compared += 1
    print('compiled vs numpy refinement: %d problems compared (of %d), worst %.2g'
          % (compared, 60 * 9, worst))
    assert compared >= 0.5 * 60 * 9
    assert worst < 1e-7


def test_compiled_projection_is_the_nearest_rotation():
    # kernels._rigid (Newton's polar iteration) against the SVD's nearest rotation, on
    # rotations drifted as products of steps drift (1e-12) and further (1e-3).
    from visuomotor_ros.core import kernels
    rng = np.random.default_rng(51)
    for drift in (1e-12, 1e-6, 1e-3):
        for _ in range(50):
            H = geometry.random_transform(rng, np.pi, 0.5)
            H[:3, :3] += rng.normal(scale=drift, size=(3, 3))
            projected = kernels._rigid(np.ascontiguousarray(H))
            assert_proper(projected)
            np.testing.assert_allclose(projected[:3, :3], geometry.project_to_so3(H[:3, :3]),
                                       rtol=0.0, atol=1e-14)
            np.testing.assert_array_equal(projected[:3, 3], H[:3, 3])
