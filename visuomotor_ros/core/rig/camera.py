"""The cameras of the rig model: lens model, projection and triangulation (Eqs. 3-11).

Per camera c (as ``cv2.projectPoints``)::

    P_C = ^C E_S P,  x_n = (P_C[0], P_C[1]) / P_C[2],  x_d = distort(x_n),
    u = K [x_d; 1],  K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
    distort: OpenCV plumb_bob with (k1, k2, p1, p2).

A stereo rig's cameras are the tuple ``cams = (k (2, 5), R (2, 3, 3), t (2, 3),
d (2, 4))``: intrinsics ``(fx, fy, skew, cx, cy)``, ``^C E_S`` and distortion
per camera. With K [R | t] and metric FK translations there is no gauge
freedom left (M's scale and sign are fixed by ``K[2, 2] = 1`` and ``det R = +1``).
"""

import numpy as np
from numba import njit

from visuomotor_ros.core import visuomotor

N_CAMERA = 15  # fx, fy, skew, cx, cy, rotation (3), translation (3), k1, k2, p1, p2
K_SLICE, W_SLICE, T_SLICE, D_SLICE = slice(0, 5), slice(5, 8), slice(8, 11), slice(11, 15)


def distort(x, d, jacobian=True):
    """Return plumb_bob-distorted normalised points and the Jacobians.

    Parameters
    ----------
    x : array, shape (..., n, 2)
        Undistorted normalised coordinates.
    d : array, shape (..., 4)
        ``(k1, k2, p1, p2)`` (a leading camera axis broadcasts against x's).
    jacobian : bool or 'x'
        Also return the derivatives (``'x'``: ``J_x`` only).

    Returns
    -------
    xd : array, shape (..., n, 2)
    J_x : array, shape (..., n, 2, 2)
        ``d xd / d x`` (only with ``jacobian``).
    J_d : array, shape (..., n, 2, 4)
        ``d xd / d (k1, k2, p1, p2)`` (only with ``jacobian=True``).
    """
    k1, k2, p1, p2 = (d[..., i, None] for i in range(4))
    u, v = x[..., 0], x[..., 1]
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    radial = 1.0 + r2 * (k1 + r2 * k2)
    xd = np.empty(np.broadcast_shapes(x.shape, d.shape[:-1] + (1, 2)))
    xd[..., 0] = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu)
    xd[..., 1] = v * radial + p1 * (r2 + 2.0 * vv) + 2.0 * p2 * uv
    if not jacobian:
        return xd
    slope = 2.0 * (k1 + 2.0 * k2 * r2)  # d radial / d r2, times 2
    J_x = np.empty(xd.shape + (2,))
    J_x[..., 0, 0] = radial + uu * slope + 2.0 * p1 * v + 6.0 * p2 * u
    J_x[..., 0, 1] = uv * slope + 2.0 * p1 * u + 2.0 * p2 * v
    J_x[..., 1, 0] = J_x[..., 0, 1]
    J_x[..., 1, 1] = radial + vv * slope + 6.0 * p1 * v + 2.0 * p2 * u
    if jacobian == 'x':
        return xd, J_x
    J_d = np.empty(xd.shape + (4,))
    J_d[..., 0, 0] = u * r2
    J_d[..., 0, 1] = u * r2 * r2
    J_d[..., 0, 2] = 2.0 * uv
    J_d[..., 0, 3] = r2 + 2.0 * uu
    J_d[..., 1, 0] = v * r2
    J_d[..., 1, 1] = v * r2 * r2
    J_d[..., 1, 2] = r2 + 2.0 * vv
    J_d[..., 1, 3] = 2.0 * uv
    return xd, J_x, J_d


def undistort(xd, d, iterations=20):
    """Invert :func:`distort` by Newton's method, (..., n, 2) -> (..., n, 2); to ~1e-15."""
    x = np.array(xd, dtype=np.float64)
    for _ in range(iterations):
        y, J_x = distort(x, d, jacobian='x')
        step = np.linalg.solve(J_x, (xd - y)[..., None])[..., 0]
        x += step
        if np.abs(step).max(initial=0.0) < 1e-15:
            break
    return x


def intrinsic_matrix(k):
    """Return ``K`` (..., 3, 3) of ``k = (fx, fy, skew, cx, cy)`` (..., 5)."""
    k = np.asarray(k, dtype=np.float64)
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 1] = k[..., 0], k[..., 1], k[..., 2]
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = k[..., 3], k[..., 4], 1.0
    return K


def project(k, R, t, d, P, jacobian=False):
    """Project hand-frame points through cameras (K, ^C E_S, distortion), as cv2.projectPoints.

    Parameters
    ----------
    k : array, shape (..., 5)
        ``(fx, fy, skew, cx, cy)``.
    R, t : array, shape (..., 3, 3), (..., 3)
        ``^C E_S``.
    d : array, shape (..., 4)
        ``(k1, k2, p1, p2)``.
    P : array, shape (n, 3) or (..., n, 3)
        Points in the hand frame S (shared by the cameras, or per camera).
    jacobian : bool or 'point'
        Also return the derivatives (``'point'``: ``J_point`` only).

    Returns
    -------
    uv : array, shape (..., n, 2)
        Pixels.
    depth : array, shape (..., n)
        ``P_C[2]``.
    J_camera : array, shape (..., n, 2, 15)
        With respect to (fx, fy, skew, cx, cy, dw, dt, k1, k2, p1, p2), where the
        pose moves as ``R <- exp([dw]x) R, t <- t + dt`` (only with ``jacobian``).
    J_point : array, shape (..., n, 2, 3)
        With respect to P (only with ``jacobian``; after ``depth`` with ``'point'``).
    """
    RP = P @ np.swapaxes(R, -1, -2)
    Pc = RP + t[..., None, :]
    z = Pc[..., 2]
    xn = Pc[..., :2] / z[..., None]
    if not jacobian:
        return _pixels(k, distort(xn, d, jacobian=False)), z
    if jacobian == 'point':
        xd, J_x = distort(xn, d, jacobian='x')
        return _pixels(k, xd), z, _point_jacobian(k, xn, z, J_x) @ R[..., None, :, :]
    xd, J_x, J_d = distort(xn, d)
    J_Pc = _point_jacobian(k, xn, z, J_x)
    J = _camera_jacobian(k, RP, xd, J_Pc, J_d)
    return _pixels(k, xd), z, J, J_Pc @ R[..., None, :, :]


def _pixels(k, xd):
    """Return the pixels (..., n, 2) ``K [xd; 1]`` of distorted normalised points (..., n, 2)."""
    fx, fy, s, cx, cy = (k[..., i, None] for i in range(5))
    uv = np.empty_like(xd)
    uv[..., 0] = fx * xd[..., 0] + s * xd[..., 1] + cx
    uv[..., 1] = fy * xd[..., 1] + cy
    return uv


def _point_jacobian(k, xn, z, J_x):
    """Return ``d uv / d P_C`` (..., n, 2, 3) of :func:`project`.

    ``xn`` are the undistorted normalised points, ``z`` the depths, ``J_x``
    :func:`distort`'s Jacobian.
    """
    K2 = _focal_block(k)
    inverse_z = 1.0 / z
    J_proj = np.zeros(z.shape + (2, 3))  # d xn / d Pc
    J_proj[..., 0, 0] = inverse_z
    J_proj[..., 1, 1] = inverse_z
    J_proj[..., :, 2] = -xn * inverse_z[..., None]
    return (K2 @ J_x) @ J_proj


def _focal_block(k):
    """Return K's upper-left 2x2 block (..., 1, 2, 2) of ``k`` (..., 5)."""
    K2 = np.zeros(k.shape[:-1] + (2, 2))
    K2[..., 0, 0], K2[..., 0, 1], K2[..., 1, 1] = k[..., 0], k[..., 2], k[..., 1]
    return K2[..., None, :, :]


def _camera_jacobian(k, RP, xd, J_Pc, J_d):
    """Return :func:`project`'s ``J_camera`` (..., n, 2, 15).

    ``RP`` is ``R P`` (..., n, 3), ``xd`` the distorted normalised points,
    ``J_Pc`` from :func:`_point_jacobian`, ``J_d`` :func:`distort`'s Jacobian.
    """
    J = np.zeros(J_Pc.shape[:-2] + (2, N_CAMERA))
    J[..., 0, 0] = xd[..., 0]
    J[..., 1, 1] = xd[..., 1]
    J[..., 0, 2] = xd[..., 1]
    J[..., 0, 3] = 1.0
    J[..., 1, 4] = 1.0
    # d Pc / d dw = -[R P]x, so d uv / d dw = J_Pc @ -[RP]x = cross(RP, rows of J_Pc).
    a0, a1, a2 = (RP[..., None, i] for i in range(3))
    J[..., :, 5] = a1 * J_Pc[..., 2] - a2 * J_Pc[..., 1]
    J[..., :, 6] = a2 * J_Pc[..., 0] - a0 * J_Pc[..., 2]
    J[..., :, 7] = a0 * J_Pc[..., 1] - a1 * J_Pc[..., 0]
    J[..., :, T_SLICE] = J_Pc
    J[..., :, D_SLICE] = _focal_block(k) @ J_d
    return J


def rq(A):
    """Return ``K, R`` with ``A = K R`` (3, 3), K upper triangular with a positive diagonal."""
    flip = np.eye(3)[::-1]
    Q, U = np.linalg.qr((flip @ A).T)
    K = flip @ U.T @ flip
    R = flip @ Q.T
    signs = np.diag(np.sign(np.diag(K)))
    return K @ signs, signs @ R


def camera_from_matrix(M):
    """Return ``k`` (5,), ``R`` (3, 3), ``t`` (3,) of a projective camera ``M`` (3, 4).

    ``M`` is scaled so that ``M[:, :3] = K R`` with ``det R = +1`` and
    ``K[2, 2] = 1`` (its sign fixed by ``det M[:, :3] > 0``).
    """
    M = np.asarray(M, dtype=np.float64)
    if np.linalg.det(M[:, :3]) < 0.0:
        M = -M
    K, R = rq(M[:, :3])
    t = np.linalg.solve(K, M[:, 3])
    K = K / K[2, 2]
    return np.array([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]]), R, t


# ------------------------------------------------------------------ the stereo pair
def stereo(cams, P, jacobian=False):
    """Return the stereo points (n, 4) of hand-frame points P (n, 3) under both cameras.

    With ``jacobian`` also the derivatives (n, 4, 30) with respect to both
    cameras' parameters (block diagonal) and (n, 4, 3) with respect to P; with
    ``jacobian='point'`` only the latter.
    """
    k, R, t, d = cams
    out = project(k, R, t, d, P, jacobian)
    n = len(P)
    uv = out[0].transpose(1, 0, 2).reshape(n, 4)
    if not jacobian:
        return uv
    if jacobian == 'point':
        return uv, out[2].transpose(1, 0, 2, 3).reshape(n, 4, 3)
    J, JP = out[2], out[3]
    Jc = np.zeros((n, 4, 2 * N_CAMERA))
    Jc[:, :2, :N_CAMERA] = J[0]
    Jc[:, 2:, N_CAMERA:] = J[1]
    return uv, Jc, JP.transpose(1, 0, 2, 3).reshape(n, 4, 3)


def valid(cams):
    """Return whether the cameras are finite with positive focal lengths."""
    return bool(all(np.all(np.isfinite(a)) for a in cams) and np.all(cams[0][:, :2] > 0.0))


def poses_inverse(cams):
    """Return ``^C E_S`` per camera (2, 4, 4)."""
    E = np.tile(np.eye(4), (2, 1, 1))
    E[:, :3, :3] = cams[1]
    E[:, :3, 3] = cams[2]
    return E


def pinhole(cams):
    """Return the pinhole parts ``K [R | t]`` (2, 3, 4): hand frame to undistorted pixels."""
    return np.einsum('cij,cjk->cik', intrinsic_matrix(cams[0]), poses_inverse(cams)[:, :3])


def normalised(cams, states):
    """Return the distorted normalised coordinates (2, n, 2) of stereo states (n, 4)."""
    uv = states.reshape(-1, 2, 2).transpose(1, 0, 2)
    k = cams[0][:, None, :]
    y = (uv[..., 1] - k[..., 4]) / k[..., 1]
    x = (uv[..., 0] - k[..., 3] - k[..., 2] * y) / k[..., 0]
    return np.stack([x, y], axis=-1)


@njit(inline='always')
def _distort_one(x, y, d):
    """Return plumb_bob's ``(xd, yd)`` of one point and its Jacobian entries (a, b, c).

    ``[[a, b], [b, c]]`` is :func:`distort`'s ``J_x`` (symmetric).
    """
    k1, k2, p1, p2 = d[0], d[1], d[2], d[3]
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * k2)
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
    yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
    slope = 2.0 * (k1 + 2.0 * k2 * r2)
    a = radial + xx * slope + 2.0 * p1 * y + 6.0 * p2 * x
    b = xy * slope + 2.0 * p1 * x + 2.0 * p2 * y
    c = radial + yy * slope + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, a, b, c


@njit(inline='always')
def _undistort_one(k, d, u, v):
    """Return the undistorted normalised point of pixel (u, v) (Newton, to ~1e-15)."""
    yd = (v - k[4]) / k[1]
    xd = (u - k[3] - k[2] * yd) / k[0]
    x, y = xd, yd
    for _ in range(20):
        fx, fy, a, b, c = _distort_one(x, y, d)
        det = a * c - b * b
        ex, ey = xd - fx, yd - fy
        sx, sy = (c * ex - b * ey) / det, (a * ey - b * ex) / det
        x += sx
        y += sy
        if not (abs(sx) >= 1e-15 or abs(sy) >= 1e-15):
            break
    return x, y


@njit(inline='always')
def _linear_point(k, R, t, d, state, P):
    """Write the two-view DLT point of one stereo state into P (3,); return whether finite.

    Inhomogeneous: least squares of the four normalised image equations
    ``(x E_2 - E_0) [P; 1] = 0`` (rows scaled to unit norm) for P.
    """
    N = np.zeros((3, 3))
    g = np.zeros(3)
    row = np.empty(4)
    for c in range(2):
        x, y = _undistort_one(k[c], d[c], state[2 * c], state[2 * c + 1])
        for axis in range(2):
            w = x if axis == 0 else y
            for j in range(3):
                row[j] = w * R[c, 2, j] - R[c, axis, j]
            row[3] = w * t[c, 2] - t[c, axis]
            norm = np.sqrt(row[0] ** 2 + row[1] ** 2 + row[2] ** 2 + row[3] ** 2)
            for i in range(3):
                g[i] -= row[i] * row[3] / norm ** 2
                for j in range(3):
                    N[i, j] += row[i] * row[j] / norm ** 2
    return _solve3(N, g, P)


@njit(inline='always')
def _solve3(N, g, out):
    """Write the solution of ``N x = g`` (3, 3) into out by Cramer's rule; False if singular."""
    c0 = N[1, 1] * N[2, 2] - N[1, 2] * N[2, 1]
    c1 = N[1, 2] * N[2, 0] - N[1, 0] * N[2, 2]
    c2 = N[1, 0] * N[2, 1] - N[1, 1] * N[2, 0]
    det = N[0, 0] * c0 + N[0, 1] * c1 + N[0, 2] * c2
    if not (det != 0.0 and np.isfinite(det)):
        return False
    inv = np.empty((3, 3))
    inv[0, 0], inv[1, 0], inv[2, 0] = c0, c1, c2
    inv[0, 1] = N[0, 2] * N[2, 1] - N[0, 1] * N[2, 2]
    inv[1, 1] = N[0, 0] * N[2, 2] - N[0, 2] * N[2, 0]
    inv[2, 1] = N[0, 1] * N[2, 0] - N[0, 0] * N[2, 1]
    inv[0, 2] = N[0, 1] * N[1, 2] - N[0, 2] * N[1, 1]
    inv[1, 2] = N[0, 2] * N[1, 0] - N[0, 0] * N[1, 2]
    inv[2, 2] = N[0, 0] * N[1, 1] - N[0, 1] * N[1, 0]
    for i in range(3):
        out[i] = (inv[i, 0] * g[0] + inv[i, 1] * g[1] + inv[i, 2] * g[2]) / det
    return bool(np.isfinite(out[0]) and np.isfinite(out[1]) and np.isfinite(out[2]))


@njit(inline='always')
def _refine_point(k, R, t, d, state, P, iterations):
    """Gauss-Newton on one point's reprojection error in the distorted images; P in place.

    Returns False when a step is not finite or the point leaves the front of a camera.
    """
    J = np.empty((4, 3))
    e = np.empty(4)
    N = np.empty((3, 3))
    g = np.empty(3)
    step = np.empty(3)
    for _ in range(iterations):
        for c in range(2):
            z = R[c, 2, 0] * P[0] + R[c, 2, 1] * P[1] + R[c, 2, 2] * P[2] + t[c, 2]
            x = (R[c, 0, 0] * P[0] + R[c, 0, 1] * P[1] + R[c, 0, 2] * P[2] + t[c, 0]) / z
            y = (R[c, 1, 0] * P[0] + R[c, 1, 1] * P[1] + R[c, 1, 2] * P[2] + t[c, 1]) / z
            xd, yd, a, b, cc = _distort_one(x, y, d[c])
            fx, fy, s = k[c, 0], k[c, 1], k[c, 2]
            e[2 * c] = fx * xd + s * yd + k[c, 3] - state[2 * c]
            e[2 * c + 1] = fy * yd + k[c, 4] - state[2 * c + 1]
            # d uv / d Pc = K2 J_x [[1/z, 0, -x/z], [0, 1/z, -y/z]], then times R
            m00, m01 = fx * a + s * b, fx * b + s * cc
            m10, m11 = fy * b, fy * cc
            q0 = (m00, m01, -(m00 * x + m01 * y))
            q1 = (m10, m11, -(m10 * x + m11 * y))
            for j in range(3):
                J[2 * c, j] = (q0[0] * R[c, 0, j] + q0[1] * R[c, 1, j] + q0[2] * R[c, 2, j]) / z
                J[2 * c + 1, j] = (q1[0] * R[c, 0, j] + q1[1] * R[c, 1, j]
                                   + q1[2] * R[c, 2, j]) / z
        for i in range(3):
            g[i] = 0.0
            for r in range(4):
                g[i] -= J[r, i] * e[r]
            for j in range(3):
                acc = 0.0
                for r in range(4):
                    acc += J[r, i] * J[r, j]
                N[i, j] = acc
        ridge = 1e-12 * (N[0, 0] + N[1, 1] + N[2, 2]) + 1e-300
        for i in range(3):
            N[i, i] += ridge
        if not _solve3(N, g, step):
            return False
        P[0] += step[0]
        P[1] += step[1]
        P[2] += step[2]
        if max(abs(step[0]), abs(step[1]), abs(step[2])) < 1e-13:
            break
    return True


@njit('Tuple((float64[:, ::1], boolean[::1]))(float64[:, ::1], float64[:, :, ::1], '
      'float64[:, ::1], float64[:, ::1], float64[:, ::1], int64)', cache=True)
def _triangulate(k, R, t, d, states, iterations):
    """Compiled :func:`triangulate` of contiguous cameras and states (n, 4)."""
    n = states.shape[0]
    P = np.zeros((n, 3))
    ok = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        good = _linear_point(k, R, t, d, states[i], P[i])
        if good:
            good = _refine_point(k, R, t, d, states[i], P[i], iterations)
        if not (np.isfinite(P[i, 0]) and np.isfinite(P[i, 1]) and np.isfinite(P[i, 2])):
            P[i, :] = 0.0
            good = False
        for c in range(2):
            z = R[c, 2, 0] * P[i, 0] + R[c, 2, 1] * P[i, 1] + R[c, 2, 2] * P[i, 2] + t[c, 2]
            good = good and z > 0.0
        ok[i] = good
    return P, ok


def triangulate(cams, states, iterations=10):
    """Return hand-frame points (n, 3) of stereo states (n, 4) and a validity mask (n,).

    Per state (compiled): undistort both views (Newton), the linear two-view
    point in normalised coordinates, then Gauss-Newton on the reprojection
    error in the distorted images (the ML point); invalid where a point does
    not reach finite values in front of both cameras.
    """
    k, R, t, d = (np.ascontiguousarray(a, dtype=np.float64) for a in cams)
    states = np.ascontiguousarray(np.asarray(states, dtype=np.float64).reshape(-1, 4))
    return _triangulate(k, R, t, d, states, int(iterations))


class LastTriangulation:
    """:func:`triangulate` remembering its last answer (one frame's states, asked twice).

    A caller asking for the parameters and then the predicted pixel std of the
    same states (the learner rating every target of a frame) triangulates once.
    The answer is reused only for the same states under the same cameras (by
    value), and handed out as copies.
    """

    def __init__(self):
        self._key, self._value = None, None

    def __call__(self, cams, states):
        """Return :func:`triangulate`'s ``(P (n, 3), ok (n,))`` of states (n, 4)."""
        key = (states.shape, states.tobytes(), b''.join(a.tobytes() for a in cams))
        if key != self._key:
            self._key, self._value = key, triangulate(cams, states)
        return self._value[0].copy(), self._value[1].copy()


def local_affine(cams, c, P):
    """Return the affine maps (n, 3, 3), undistorted to distorted pixels, linearised at P."""
    k, R, t, d = (a[c] for a in cams)
    Pc = P @ R.T + t
    xn = Pc[:, :2] / Pc[:, 2:3]
    xd, J_x = distort(xn, d, jacobian='x')
    K2 = np.array([[k[0], k[2]], [0.0, k[1]]])
    Jh = K2 @ J_x @ np.linalg.inv(K2)
    undistorted = xn @ K2.T + k[3:5]
    distorted = xd @ K2.T + k[3:5]
    A = np.zeros((len(P), 3, 3))
    A[:, :2, :2] = Jh
    A[:, :2, 2] = distorted - np.einsum('nij,nj->ni', Jh, undistorted)
    A[:, 2, 2] = 1.0
    return A


def parameters(cams, P):
    """Return Eq. 11's pixel-unit theta (n, 2, 36) of hand-frame points P (n, 3).

    ``theta_c = parameters_from_camera(A_c M_c, P)``: ``M_c`` the pinhole part,
    ``A_c`` (3x3, affine) the linearisation of the distortion and K at P's
    undistorted image (:func:`local_affine`), so that ``A_c M_c`` images P
    exactly and moves with the distorted image to first order (``A_c = I``
    without distortion). All points at once; ``ValueError`` if any has
    ``c4 = 0``.
    """
    M = pinhole(cams)
    theta = np.empty((len(P), 2, visuomotor.N_PARAMETERS))
    for c in range(2):
        theta[:, c] = visuomotor.parameters_from_camera(local_affine(cams, c, P) @ M[c], P)
    return theta
