"""The solver's compiled system, linear start and rank checks equal the numpy code replaced.

``kernels.solver_system``, ``kernels.solver_start``, ``kernels.solver_rank`` and
``kernels.solver_image_rank`` (Jacobi SVDs, no LAPACK) against the numpy
reference below (LAPACK's SVDs, the solver's code before it was compiled):
the same starts to 1e-10, the same ranks, the same refusals; and
``solve_transform`` through them equal to the motion from the reference start.
"""

import numpy as np
import pytest

from visuomotor_ros.core import geometry, kernels, solver, visuomotor
from visuomotor_ros.synthetic import home_pose, scene_targets, SyntheticRig

RIG = SyntheticRig()
E_HOME = home_pose()


def reference_system(thetas, current, goal):
    """Return Eq. 12's ``A`` (4 n, 12) and ``b`` (4 n,) in numpy (the code replaced)."""
    n = len(thetas)
    x1 = current.reshape(n, 2, 2)
    x2 = goal.reshape(n, 2, 2)
    blocks = np.stack([thetas[..., 0:12], thetas[..., 12:24]], axis=2)   # (n, 2, 2, 12)
    theta_c = thetas[..., None, 24:36]                                   # (n, 2, 1, 12)
    A = blocks - x2[..., None] * theta_c
    b = (x2 - x1 + blocks @ visuomotor.PHI_IDENTITY
         - x1 * (theta_c @ visuomotor.PHI_IDENTITY))
    return A.reshape(4 * n, 12), b.reshape(4 * n)


def reference_start(thetas, current, goal, weights):
    """Return the numpy (LAPACK) linear start of the solver, or None (the code replaced)."""
    A, b = reference_system(thetas, current, goal)
    row_weights = np.sqrt(np.repeat(weights, 4))
    A = A * row_weights[:, None]
    b = b * row_weights
    scale = np.linalg.norm(A, axis=0)
    if np.any(scale == 0.0):
        return None
    U, s, Vt = np.linalg.svd(A / scale, full_matrices=False)
    if s[-1] <= solver.RANK_TOLERANCE * s[0]:
        return None
    phi = (Vt.T @ ((U.T @ b) / s)) / scale
    H34 = phi.reshape(4, 3).T
    return geometry.transform_from(geometry.project_to_so3(H34[:, :3]), H34[:, 3])


def reference_rank(J):
    """Return the numpy (LAPACK) rank of the column-scaled ``J`` (the code replaced)."""
    scale = np.linalg.norm(J, axis=0)
    if np.any(scale == 0.0):
        return int(np.count_nonzero(scale))
    s = np.linalg.svd(J / scale, compute_uv=False)
    return int(np.count_nonzero(s > solver.RANK_TOLERANCE * s[0]))


def case(rng, kind):
    """Return thetas (n, 2, 36), current, goal (n, 4), weights (n,) of a random case."""
    n = int(rng.integers(3, 12))
    P_B = scene_targets(rng, E_HOME, RIG, n=n)
    if kind == 'coplanar':
        P_S = (geometry.invert_transform(E_HOME) @ np.c_[P_B, np.ones(n)].T).T[:, :3]
        P_S[:, 2] = 0.55
        P_B = (E_HOME @ np.c_[P_S, np.ones(n)].T).T[:, :3]
    if kind == 'collinear':
        line = np.outer(np.linspace(0.0, 1.0, n), [0.2, 0.1, 0.15])
        P_S = np.array([-0.1, -0.05, 0.5]) + line
        P_B = (E_HOME @ np.c_[P_S, np.ones(n)].T).T[:, :3]
    H = geometry.random_transform(rng, 0.3, 0.1)
    current, _ = RIG.project(E_HOME, P_B)
    goal, _ = RIG.project(E_HOME @ geometry.invert_transform(H), P_B)
    thetas = np.stack([RIG.true_parameters(E_HOME, p) for p in P_B])
    if kind == 'learned':    # estimated parameters: not exactly of a rig
        thetas = thetas * (1.0 + 0.05 * rng.standard_normal(thetas.shape))
        goal = goal + rng.normal(0.0, 2.0, goal.shape)
    weights = rng.uniform(0.2, 2.0, n)
    if kind == 'zero weight' and n > 3:
        weights[0] = 0.0
    return thetas, current, goal, weights


KINDS = ('exact', 'learned', 'coplanar', 'collinear', 'zero weight')


@pytest.mark.parametrize('kind', KINDS)
def test_compiled_start_equals_the_numpy_start(kind):
    rng = np.random.default_rng(KINDS.index(kind) + 900)
    compared = 0
    for _ in range(60):
        thetas, current, goal, weights = case(rng, kind)
        want = reference_start(thetas, current, goal, weights)
        got = solver.linear_solution(thetas, current, goal, weights)
        assert (got is None) == (want is None)
        if want is not None:
            compared += 1
            np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-10 * max(
                1.0, np.abs(want).max()))
            assert geometry.check_transform(got) is not None
    # Coplanar and collinear targets (and 3 targets) leave the system rank deficient: None
    # both ways; the other cases reach the comparison (n from 3 to 11: 55 of 60 here).
    if kind in ('coplanar', 'collinear'):
        assert compared == 0
    else:
        assert compared >= 30


def test_compiled_system_equals_the_numpy_system():
    rng = np.random.default_rng(899)
    for kind in KINDS:
        for _ in range(20):
            thetas, current, goal, _ = case(rng, kind)
            A, b = solver.linear_system(thetas, current, goal)
            want_A, want_b = reference_system(thetas, current, goal)
            np.testing.assert_array_equal(A, want_A)       # one product and one difference
            np.testing.assert_allclose(b, want_b, rtol=0.0, atol=1e-10 * np.abs(want_b).max())


@pytest.mark.parametrize('kind', KINDS)
def test_compiled_ranks_equal_the_numpy_ranks(kind):
    rng = np.random.default_rng(KINDS.index(kind) + 950)
    seen = set()
    for _ in range(60):
        thetas, current, goal, weights = case(rng, kind)
        row_weights = np.sqrt(np.repeat(weights, 4))
        _, predicted, denominator = solver._residual(thetas, current, goal, np.eye(4))
        J = solver._jacobian(thetas, predicted, denominator, np.eye(4)) * row_weights[:, None]
        want = reference_rank(J)
        assert kernels.solver_rank(J, solver.RANK_TOLERANCE) == want
        assert kernels.solver_image_rank(thetas, current, goal, row_weights,
                                         solver.RANK_TOLERANCE) == want
        seen.add(want)
        J[:, rng.integers(6)] = 0.0      # a zero column: the others count
        assert kernels.solver_rank(J, solver.RANK_TOLERANCE) == reference_rank(J)
    assert seen == ({5} if kind == 'collinear' else {6})


def test_nearest_rotation_equals_the_numpy_projection():
    rng = np.random.default_rng(990)
    for _ in range(300):
        M = rng.standard_normal((3, 3)) * rng.uniform(0.01, 100.0)
        np.testing.assert_allclose(kernels._nearest_rotation(M), geometry.project_to_so3(M),
                                   rtol=0.0, atol=1e-10)
        R = geometry.random_rotation(rng, np.pi)
        np.testing.assert_allclose(kernels._nearest_rotation(R), R, rtol=0.0, atol=1e-14)


@pytest.mark.parametrize('kind, atol', [
    ('exact', 1e-10), ('coplanar', 1e-10), ('learned', 1e-7)])
def test_solve_transform_equals_the_solve_from_the_numpy_start(kind, atol):
    """The refinement from the compiled start ends where it ends from the numpy start.

    Exact parameters: to 1e-10 (measured 1.4e-15). Noisy ones ('learned': 2 px
    noise, parameters off by 5 %) leave the refinement's cost flat at its
    minimum: moving the numpy start by 1e-13 m moves the end by up to 5.7e-9
    (the refinement's own spread, measured), the compiled start (within 2.3e-13
    of the numpy one) by up to 1.1e-8; bound 1e-7. The RMS to 1e-6 (relative,
    measured 3.7e-8).
    """
    rng = np.random.default_rng(995 + KINDS.index(kind))
    for loss in solver.LOSSES:
        for _ in range(10):
            thetas, current, goal, weights = case(rng, kind)
            H, residual = solver.solve_transform(thetas, current, goal, weights, loss, 2.0)
            start = reference_start(thetas, current, goal, weights)
            want, want_residual = kernels.solver_solve(
                thetas, current, goal, np.sqrt(np.repeat(weights, 4)),
                np.eye(4) if start is None else start, start is not None,
                solver.LOSSES.index(loss), 2.0, 50, 1e-12, 0.5)
            np.testing.assert_allclose(H, want, rtol=0.0, atol=atol)
            assert residual == pytest.approx(want_residual, rel=1e-6, abs=1e-12)


def test_rank_deficient_systems_are_refused_with_the_same_errors():
    rng = np.random.default_rng(996)
    thetas, current, goal, _ = case(rng, 'collinear')
    with pytest.raises(ValueError, match='only 5 of the 6 degrees of freedom'):
        solver.solve_transform(thetas, current, goal)
    with pytest.raises(ValueError, match='constrain only 0 of the 6'):
        solver.solve_transform(np.zeros_like(thetas), current, goal)
    with pytest.raises(ValueError, match='the Jacobian constrain only 3'):
        solver.check_rank(np.c_[np.eye(3), np.zeros((3, 3))], 'the Jacobian')


def test_camera_plane_check_matches_numpy():
    """The compiled Eq. 12 denominator test refuses exactly what the numpy one refused.

    One camera of one target is tuned so that ``1 + theta_c . phi(I)`` lands
    on zero, within or just beyond 1e-12 of it, or far; the rest are random.
    """
    rng = np.random.default_rng(64)
    refused = 0
    offsets = [0.0, 5e-13, -5e-13, 5e-12, -5e-12, 0.3]
    for trial in range(300):
        thetas = rng.normal(size=(int(rng.integers(3, 7)), 2, 36))
        i, camera = rng.integers(len(thetas)), rng.integers(2)
        dot = thetas[i, camera, 24:36] @ visuomotor.PHI_IDENTITY
        thetas[i, camera, 24] -= 1.0 + dot - offsets[trial % len(offsets)]   # phi(I)[0] = 1
        expected = bool(np.any(np.abs(1.0 + thetas[..., 24:36] @ visuomotor.PHI_IDENTITY)
                               < 1e-12))
        refused += expected
        assert solver._in_camera_plane(thetas, visuomotor.PHI_IDENTITY) == expected
    print('%d of 300 parameter sets in the camera plane' % refused)
    assert 100 <= refused <= 200
