"""SE(3) and SO(3) helpers, and the orientation error of Sec. VIII.

Conventions: a transform ``E`` is a 4x4 homogeneous matrix; ``^A E_B`` maps
coordinates in frame B to coordinates in frame A. Quaternions are ``(x, y, z,
w)``, as in ``geometry_msgs/Quaternion``.
"""

import math

from numba import njit, types
import numpy as np

RIGID_TOLERANCE = 1e-6


def float_array_types(ndims):
    """Return float64 array types of ``ndims`` dimensions: contiguous (writable or not) or any.

    Not a read-only array of any layout too: numba could not choose between it
    and the writable one for a writable array of another layout (a transpose).
    """
    return [types.Array(types.float64, n, layout, readonly=readonly)
            for n in ndims for layout, readonly in (('C', False), ('C', True), ('A', False))]


#: The exponent bits of a float64: all set in NaN and +-Inf, and only there.
_EXPONENT = np.uint64(0x7FF0000000000000)


@njit([types.boolean(a) for a in float_array_types((1, 2, 3))], cache=True)
def finite_compiled(values):
    """Compiled: whether every value is finite (compiled callers; Python calls :func:`all_finite`).

    The largest exponent field of the values' bits is below all ones: a
    reduction without an early exit, which the compiler vectorises (a test
    per value with an early exit it does not), over an indexed loop (an
    iterator over the array compiles to a slower loop). A layout that is not
    contiguous is first copied (``ravel``).
    """
    bits = values.ravel().view(np.uint64)
    largest = np.uint64(0)
    for i in range(bits.shape[0]):
        exponent = bits[i] & _EXPONENT
        if exponent > largest:
            largest = exponent
    return largest != _EXPONENT


def compiled_check(kernel, array, *args):
    """Return ``kernel(array, *args)`` for a kernel typed by :func:`float_array_types`.

    A read-only array that is not contiguous has no signature there: the
    kernel then gets a contiguous copy of it.
    """
    try:
        return kernel(array, *args)
    except TypeError:
        return kernel(np.ascontiguousarray(array), *args)


def all_finite(values):
    """Return whether every value of the float64 array ``values`` is finite.

    ``np.isfinite(values).all()``, compiled for 1 to 3 dimensions: a check on
    the path of a message runs cold (its node idled before it), where each
    numpy call costs tens of microseconds and one compiled call a few.
    """
    if 1 <= values.ndim <= 3:
        return compiled_check(finite_compiled, values)
    return bool(np.isfinite(values).all())


def check_shape(name, value, shape=None):
    """Return ``value`` as a float64 array, checking that it is of ``shape`` (not its values).

    ``shape`` may hold ``None`` for a free dimension. Raises ``ValueError``
    (:func:`check_finite`'s, before it tests the values).
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError('%s must be numeric: %s' % (name, error)) from None
    if shape is not None:
        if array.ndim != len(shape) or any(
                want is not None and have != want for have, want in zip(array.shape, shape)):
            wanted = str(tuple('n' if s is None else s for s in shape)).replace("'", '')
            raise ValueError('%s must have shape %s, got %s' % (name, wanted, array.shape))
    return array


def check_finite(name, value, shape=None):
    """Return ``value`` as a float64 array, checking that it is finite and of ``shape``.

    ``shape`` may hold ``None`` for a free dimension. Raises ``ValueError``.
    """
    array = check_shape(name, value, shape)
    if not all_finite(array):
        raise ValueError('%s contains NaN or Inf' % name)
    return array


def check_rotation(R, name='R', tolerance=RIGID_TOLERANCE):
    """Return ``R`` as float64 after checking it is a proper rotation (R^T R = I, det = +1)."""
    R = check_finite(name, R, (3, 3))
    if np.abs(R.T @ R - np.eye(3)).max() > tolerance or np.linalg.det(R) < 0.0:
        raise ValueError('%s is not a proper rotation matrix (orthonormal, det +1)' % name)
    return R


def check_transform(E, name='H', tolerance=RIGID_TOLERANCE):
    """Return ``E`` as float64 after checking it is a rigid transform, shape (4, 4).

    Raises ``ValueError`` naming the problem (shape, NaN/Inf, bottom row,
    non-orthonormal or reflecting rotation).
    """
    E = check_finite(name, E, (4, 4))
    fault = compiled_check(_rigid_fault, E, float(tolerance))
    if fault == 1:
        raise ValueError('%s is not a rigid transform: bottom row must be [0, 0, 0, 1]' % name)
    if fault == 2:
        raise ValueError('%s is not a rigid transform: its rotation block is not a proper '
                         'rotation (orthonormal, det +1)' % name)
    return E


@njit([types.int64(a, types.float64) for a in float_array_types((2,))], cache=True)
def _rigid_fault(E, tolerance):
    """Compiled test of a finite (4, 4) ``E``: 0 rigid, 1 bottom row, 2 rotation block.

    The bottom row is within ``tolerance`` of [0, 0, 0, 1]; ``R^T R`` within
    it of the identity, entry by entry; and ``det R`` (by the rule of Sarrus:
    only its sign is read) is not negative.
    """
    for j in range(4):
        if abs(E[3, j] - (1.0 if j == 3 else 0.0)) > tolerance:
            return 1
    for i in range(3):
        for j in range(3):
            gram = E[0, i] * E[0, j] + E[1, i] * E[1, j] + E[2, i] * E[2, j]
            if abs(gram - (1.0 if i == j else 0.0)) > tolerance:
                return 2
    det = (E[0, 0] * (E[1, 1] * E[2, 2] - E[1, 2] * E[2, 1])
           - E[0, 1] * (E[1, 0] * E[2, 2] - E[1, 2] * E[2, 0])
           + E[0, 2] * (E[1, 0] * E[2, 1] - E[1, 1] * E[2, 0]))
    return 2 if det < 0.0 else 0


def check_transforms(E, name='H', tolerance=RIGID_TOLERANCE):
    """Vectorised :func:`check_transform` for a stack, shape (..., 4, 4)."""
    E = check_finite(name, E)
    if E.ndim < 2 or E.shape[-2:] != (4, 4):
        raise ValueError('%s must have shape (..., 4, 4), got %s' % (name, E.shape))
    R = E[..., :3, :3]
    gram = np.einsum('...ji,...jk->...ik', R, R)
    if E.size and (np.abs(E[..., 3, :] - (0.0, 0.0, 0.0, 1.0)).max() > tolerance
                   or np.abs(gram - np.eye(3)).max() > tolerance
                   or np.linalg.det(R).min() < 0.0):
        raise ValueError('%s is not a stack of rigid transforms' % name)
    return E


def transform_from(R, t):
    """Return the 4x4 transform with rotation ``R`` (3, 3) and translation ``t`` (3,)."""
    E = np.eye(4)
    E[:3, :3] = R
    E[:3, 3] = t
    return E


def invert_transform(E):
    """Return the inverse of rigid transform(s) ``E``, shape (..., 4, 4)."""
    E = np.asarray(E, dtype=np.float64)
    inverse = np.zeros_like(E)
    Rt = np.swapaxes(E[..., :3, :3], -1, -2)
    inverse[..., :3, :3] = Rt
    inverse[..., :3, 3:] = -(Rt @ E[..., :3, 3:])   # matmul: no einsum parse per call
    inverse[..., 3, 3] = 1.0
    return inverse


def skew(w):
    """Return the cross-product matrix [w]x of ``w`` (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_from_rotvec(w):
    """Return the rotation of the rotation vector ``w`` (3,) (Rodrigues' formula)."""
    w = np.asarray(w, dtype=np.float64)
    angle = np.linalg.norm(w)
    K = skew(w)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return (np.eye(3) + np.sin(angle) / angle * K
            + (1.0 - np.cos(angle)) / angle ** 2 * K @ K)


def rotvec_from_rotation(R):
    """Return the rotation vector (3,) of rotation ``R`` (3, 3); angle in [0, pi].

    The angle is ``atan2(sin, cos)`` of the antisymmetric part and the trace,
    accurate near 0 and pi alike (``arccos`` of the trace alone loses half the
    digits near both).
    """
    R = np.asarray(R, dtype=np.float64)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_angle = (np.trace(R) - 1.0) / 2.0
    angle = np.arctan2(math.sqrt(axis @ axis) / 2.0, cos_angle)   # np.linalg.norm's bits
    if angle < 1e-6:
        return 0.5 * axis
    if cos_angle < -0.5:
        # Near pi the antisymmetric part vanishes: read the axis off the
        # symmetric part, (R + R^T) / 2 - cos I = (1 - cos) n n^T, exactly.
        B = (R + R.T) / 2.0 - cos_angle * np.eye(3)
        column = np.argmax(np.diag(B))
        v = B[:, column] / np.linalg.norm(B[:, column])
        if axis @ v < 0.0:
            v = -v
        return angle * v
    return angle / (2.0 * np.sin(angle)) * axis


def rotation_angle(R):
    """Return the angle (rad) of rotation(s) ``R``, shape (..., 3, 3), accurate near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R, axis1=-2, axis2=-1)
    antisymmetric = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                              R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(antisymmetric, axis=-1) / 2.0, (trace - 1.0) / 2.0)


def transform_from_twist(xi):
    """Return ``exp`` of the twist ``xi = (v, w)`` (6,) as a 4x4 transform.

    Uses the first-order convention ``R = exp([w]x)``, ``t = v``: adequate for
    the small Gauss-Newton steps it serves and exactly invertible.
    """
    xi = np.asarray(xi, dtype=np.float64)
    return transform_from(rotation_from_rotvec(xi[3:]), xi[:3])


def project_to_so3(A):
    """Return the rotation nearest to ``A`` (3, 3) in the Frobenius norm (SVD, det +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def orientation_error(R_estimate, R_true):
    """Return the orientation error ``1/2 sum_i r_hat_i x r_i`` of Sec. VIII, shape (3,).

    ``r_i`` are the columns of the rotations; for small errors this is the
    rotation vector taking ``R_estimate`` to ``R_true``.
    """
    R_estimate = np.asarray(R_estimate, dtype=np.float64)
    R_true = np.asarray(R_true, dtype=np.float64)
    return 0.5 * np.cross(R_estimate, R_true, axisa=-2, axisb=-2).sum(axis=-2)


def quaternion_from_rotation(R):
    """Return the unit quaternion ``(x, y, z, w)`` of rotation ``R`` (3, 3), with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R)
    if trace > 0.0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= math.sqrt(q @ q)   # np.linalg.norm's bits
    return -q if q[3] < 0.0 else q


def rotation_from_quaternion(q, tolerance=1e-3):
    """Return the rotation of quaternion ``q = (x, y, z, w)``.

    Raises ``ValueError`` for NaN/Inf, a zero quaternion, or one whose norm is
    further than ``tolerance`` from 1 (a message that is not a rotation).
    """
    q = check_finite('quaternion', q, (4,))
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        raise ValueError('quaternion is zero')
    if abs(norm - 1.0) > tolerance:
        raise ValueError('quaternion is not unit (norm %.6f)' % norm)
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_rotation(rng, max_angle):
    """Return a rotation about a uniformly random axis by an angle uniform in [0, max_angle]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotation_from_rotvec(axis * rng.uniform(0.0, max_angle))


def random_transform(rng, max_angle, max_translation):
    """Return a random rigid transform within ``max_angle`` (rad) and ``max_translation`` (m).

    The translation is uniform in the ball of radius ``max_translation``.
    """
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    t = direction * max_translation * rng.uniform() ** (1.0 / 3.0)
    return transform_from(random_rotation(rng, max_angle), t)
