"""SE(3)/SO(3) helpers and the orientation error of Sec. VIII, against independent formulas."""

import numpy as np
import pytest

from visuomotor_ros.core import geometry
from visuomotor_ros.core.geometry import (
    check_rotation, check_transform, check_transforms, invert_transform, orientation_error,
    project_to_so3, quaternion_from_rotation, rotation_angle, rotation_from_quaternion,
    rotation_from_rotvec, rotvec_from_rotation, transform_from, transform_from_twist)


def expm_series(w):
    """Return exp([w]x) by its power series (independent of Rodrigues' formula)."""
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    result, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
        term = term @ K / k
        result = result + term
    return result


def random_rotvec(rng, angle):
    axis = rng.normal(size=3)
    return angle * axis / np.linalg.norm(axis)


ANGLES = [0.0, 1e-12, 1e-9, 1e-7, 1e-5, 1e-3, 0.1, 1.0, 2.0, 3.0,
          np.pi - 1e-3, np.pi - 1e-5, np.pi - 1e-8, np.pi]


def test_rotation_from_rotvec_matches_the_power_series():
    rng = np.random.default_rng(1)
    for angle in ANGLES:
        w = random_rotvec(rng, angle)
        np.testing.assert_allclose(rotation_from_rotvec(w), expm_series(w), atol=1e-14)


@pytest.mark.parametrize('angle', ANGLES)
def test_rotvec_round_trip(angle):
    rng = np.random.default_rng(2)
    for _ in range(50):
        w = random_rotvec(rng, angle)
        R = rotation_from_rotvec(w)
        back = rotvec_from_rotation(R)
        assert np.linalg.norm(back) <= np.pi + 1e-15
        np.testing.assert_allclose(rotation_from_rotvec(back), R, atol=1e-14)
        if angle < np.pi - 1e-7:
            np.testing.assert_allclose(back, w, atol=1e-13)
        else:
            # At pi, w and -w are the same rotation.
            assert min(np.abs(back - w).max(), np.abs(back + w).max()) < 1e-7
        assert rotation_angle(R) == pytest.approx(angle, abs=1e-14)


def test_rotation_angle_of_a_stack():
    rng = np.random.default_rng(3)
    angles = rng.uniform(0.0, np.pi, size=7)
    R = np.stack([rotation_from_rotvec(random_rotvec(rng, a)) for a in angles])
    np.testing.assert_allclose(rotation_angle(R), angles, atol=1e-13)


@pytest.mark.parametrize('angle', [0.0, 0.5, 2.0, 3.0, np.pi - 1e-6, np.pi])
def test_quaternion_round_trip(angle):
    rng = np.random.default_rng(4)
    for _ in range(50):
        w = random_rotvec(rng, angle)
        R = rotation_from_rotvec(w)
        q = quaternion_from_rotation(R)
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0.0
        np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-13)
        # Independent: q = (n sin(angle / 2), cos(angle / 2)), up to sign.
        n = w / angle if angle else np.zeros(3)
        expected = np.append(n * np.sin(angle / 2.0), np.cos(angle / 2.0))
        assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-7


def test_rotation_from_quaternion_rejections():
    with pytest.raises(ValueError, match='quaternion is zero'):
        rotation_from_quaternion([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match='not unit'):
        rotation_from_quaternion([0.0, 0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match='NaN'):
        rotation_from_quaternion([0.0, np.nan, 0.0, 1.0])
    with pytest.raises(ValueError, match=r'shape \(4,\)'):
        rotation_from_quaternion([0.0, 0.0, 1.0])
    # Slightly off unit (a float32 message) is accepted and normalised.
    R = rotation_from_quaternion([0.0, 0.0, 0.0, 1.0005])
    np.testing.assert_allclose(R, np.eye(3), atol=1e-15)


def test_project_to_so3():
    rng = np.random.default_rng(5)
    for _ in range(50):
        R = rotation_from_rotvec(random_rotvec(rng, rng.uniform(0, np.pi)))
        np.testing.assert_allclose(project_to_so3(R), R, atol=1e-13)
        np.testing.assert_allclose(project_to_so3(2.5 * R), R, atol=1e-13)
        A = R + rng.normal(scale=0.05, size=(3, 3))
        Q = project_to_so3(A)
        check_rotation(Q, tolerance=1e-12)
        # Nearest in the Frobenius norm: no nearby rotation is closer.
        for _ in range(20):
            other = rotation_from_rotvec(random_rotvec(rng, 0.02)) @ Q
            assert np.linalg.norm(A - Q) <= np.linalg.norm(A - other)
    # A reflection is taken to a proper rotation.
    assert np.linalg.det(project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_orientation_error():
    rng = np.random.default_rng(6)
    for _ in range(50):
        R = rotation_from_rotvec(random_rotvec(rng, rng.uniform(0, np.pi)))
        np.testing.assert_allclose(orientation_error(R, R), np.zeros(3), atol=1e-15)
        # R_true = exp(w) R_estimate: the error is sin(angle) n, ~w for small w.
        w = random_rotvec(rng, rng.uniform(0.0, 2.0))
        error = orientation_error(R, rotation_from_rotvec(w) @ R)
        angle = np.linalg.norm(w)
        np.testing.assert_allclose(error, np.sin(angle) * w / angle, atol=1e-14)
        small = random_rotvec(rng, 1e-4)
        error = orientation_error(R, rotation_from_rotvec(small) @ R)
        assert np.abs(error - small).max() < 1e-12
    # Stacks.
    R = np.stack([np.eye(3), rotation_from_rotvec([0.0, 0.0, 0.1])])
    np.testing.assert_allclose(orientation_error(np.stack([np.eye(3)] * 2), R),
                               [[0.0, 0.0, 0.0], [0.0, 0.0, np.sin(0.1)]], atol=1e-15)


def test_transforms_compose_and_invert():
    rng = np.random.default_rng(7)
    E = np.stack([geometry.random_transform(rng, 3.0, 1.0) for _ in range(5)])
    np.testing.assert_allclose(E @ invert_transform(E), np.broadcast_to(np.eye(4), E.shape),
                               atol=1e-14)
    np.testing.assert_allclose(invert_transform(E[0]), np.linalg.inv(E[0]), atol=1e-14)
    check_transforms(E)
    xi = np.array([0.1, -0.2, 0.3, 0.4, 0.5, -0.6])
    T = transform_from_twist(xi)
    np.testing.assert_allclose(T[:3, :3], expm_series(xi[3:]), atol=1e-14)
    np.testing.assert_array_equal(T[:3, 3], xi[:3])
    np.testing.assert_array_equal(transform_from(np.eye(3), [1.0, 2.0, 3.0])[:, 3],
                                  [1.0, 2.0, 3.0, 1.0])


def test_random_transform_stays_within_bounds():
    rng = np.random.default_rng(8)
    for _ in range(200):
        E = geometry.random_transform(rng, 0.3, 0.1)
        check_transform(E, tolerance=1e-12)
        assert rotation_angle(E[:3, :3]) <= 0.3 + 1e-12
        assert np.linalg.norm(E[:3, 3]) <= 0.1 + 1e-12


def test_check_transform_rejections():
    rng = np.random.default_rng(9)
    E = geometry.random_transform(rng, 1.0, 0.5)
    assert check_transform(E).dtype == np.float64
    check_transform(E.tolist())
    reflection = E @ np.diag([1.0, -1.0, 1.0, 1.0])
    scaled = E.copy()
    scaled[:3, :3] *= 1.001
    bottom = E.copy()
    bottom[3, 3] = 2.0
    with pytest.raises(ValueError, match='proper rotation'):
        check_transform(reflection)
    with pytest.raises(ValueError, match='proper rotation'):
        check_transform(scaled)
    with pytest.raises(ValueError, match=r'bottom row must be \[0, 0, 0, 1\]'):
        check_transform(bottom)
    with pytest.raises(ValueError, match='E contains NaN or Inf'):
        check_transform(np.where(E == E[0, 3], np.nan, E), name='E')
    with pytest.raises(ValueError, match=r'H must have shape \(4, 4\), got \(3, 4\)'):
        check_transform(E[:3])
    with pytest.raises(ValueError, match='must be numeric'):
        check_transform('not a matrix')
    for bad in (reflection, scaled, bottom):
        with pytest.raises(ValueError, match='not a stack of rigid transforms'):
            check_transforms(np.stack([E, bad]))
    with pytest.raises(ValueError, match=r'must have shape \(\.\.\., 4, 4\)'):
        check_transforms(np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match='not a proper rotation'):
        check_rotation(np.diag([1.0, 1.0, -1.0]))


def numpy_rigid_fault(E, tolerance):
    """Return the numpy reference of the compiled rigid test: 0 rigid, 1 bottom row, 2 rotation."""
    if np.abs(E[3] - [0.0, 0.0, 0.0, 1.0]).max() > tolerance:
        return 1
    R = E[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tolerance or np.linalg.det(R) < 0.0:
        return 2
    return 0


def layouts(array):
    """Yield ``array`` C-ordered, read only, Fortran-ordered, strided (writable, read only)."""
    yield array
    frozen = array.copy()
    frozen.flags.writeable = False
    yield frozen
    yield np.asfortranarray(array)
    wide = np.zeros(array.shape[:-1] + (2 * array.shape[-1],))
    wide[..., ::2] = array
    yield wide[..., ::2]
    frozen_view = wide[..., ::2]
    frozen_view.flags.writeable = False   # read only and not contiguous: numpy's way
    yield frozen_view


def test_compiled_checks_match_numpy():
    """all_finite and check_transform's compiled test decide as numpy does, in every layout.

    Perturbations of random rigid transforms at scales around the tolerance
    (so that both verdicts occur), a NaN or Inf at a random place; every
    layout the path meets (contiguous, read only, transposed, strided).
    """
    rng = np.random.default_rng(21)
    verdicts = {0: 0, 1: 0, 2: 0}
    finite_checked = not_finite = 0
    for trial in range(400):
        E = geometry.random_transform(rng, 3.0, 1.0)
        scale = 10.0 ** rng.uniform(-8, -4)
        where = rng.integers(0, 3)   # rotation, bottom row or both
        if where in (0, 2):
            E[:3, :3] += scale * rng.normal(size=(3, 3))
        if where in (1, 2):
            E[3] += scale * rng.normal(size=4)
        if trial % 7 == 0:
            E[:3, :3] = E[:3, :3] @ np.diag([1.0, 1.0, -1.0])   # a reflection
        expected = numpy_rigid_fault(E, geometry.RIGID_TOLERANCE)
        verdicts[expected] += 1
        for version in layouts(E):
            assert geometry._rigid_fault(np.ascontiguousarray(version),
                                         geometry.RIGID_TOLERANCE) == expected
            if expected:
                with pytest.raises(ValueError, match={1: 'bottom row', 2: 'proper rotation'}[
                        expected]):
                    check_transform(version)
            else:
                assert np.array_equal(check_transform(version), E)
        shape = [(5,), (3, 4), (2, 2, 36), (2, 1, 2, 3)][trial % 4]
        values = rng.normal(size=shape)
        if trial % 2:
            values.flat[rng.integers(values.size)] = [np.nan, np.inf, -np.inf][trial % 3]
        for version in layouts(values):
            finite = geometry.all_finite(version)
            assert finite == bool(np.isfinite(values).all())
            finite_checked += 1
            not_finite += not finite
    print('rigid verdicts (0 rigid, 1 bottom row, 2 rotation): %s; finiteness: %d arrays, '
          '%d not finite' % (verdicts, finite_checked, not_finite))
    assert min(verdicts.values()) >= 40 and 0 < not_finite < finite_checked
