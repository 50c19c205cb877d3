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
def _project_one(k, R, t, d, c, P, slot, uv, Jc, JP, mode):
    """Project one hand-frame point P (3,) through camera c; write its rows; return its depth.

    ``uv`` gets the pixels in its entries ``2 slot, 2 slot + 1``; with ``mode``
    1 also ``JP`` those rows of ``d uv / d P`` (3 columns), with ``mode`` 2 also
    ``Jc`` the block of those rows and columns ``15 slot ..`` of ``d uv / d``
    (fx, fy, skew, cx, cy, dw, dt, k1, k2, p1, p2), where the pose moves as
    ``R <- exp([dw]x) R, t <- t + dt``.
    """
    a0 = R[c, 0, 0] * P[0] + R[c, 0, 1] * P[1] + R[c, 0, 2] * P[2]     # R P
    a1 = R[c, 1, 0] * P[0] + R[c, 1, 1] * P[1] + R[c, 1, 2] * P[2]
    a2 = R[c, 2, 0] * P[0] + R[c, 2, 1] * P[1] + R[c, 2, 2] * P[2]
    z = a2 + t[c, 2]
    u, v = (a0 + t[c, 0]) / z, (a1 + t[c, 1]) / z                       # x_n
    xd, yd, jxx, jxy, jyy = _distort_one(u, v, d[c])                   # J_x symmetric
    fx, fy, s = k[c, 0], k[c, 1], k[c, 2]
    uv[2 * slot] = fx * xd + s * yd + k[c, 3]
    uv[2 * slot + 1] = fy * yd + k[c, 4]
    if mode == 0:
        return z
    m00, m01 = fx * jxx + s * jxy, fx * jxy + s * jyy                    # K2 J_x
    m10, m11 = fy * jxy, fy * jyy
    iz = 1.0 / z
    q0 = (m00 * iz, m01 * iz, m00 * (-u * iz) + m01 * (-v * iz))          # d uv / d P_C
    q1 = (m10 * iz, m11 * iz, m10 * (-u * iz) + m11 * (-v * iz))
    r0 = 2 * slot
    for j in range(3):
        JP[r0, j] = q0[0] * R[c, 0, j] + q0[1] * R[c, 1, j] + q0[2] * R[c, 2, j]
        JP[r0 + 1, j] = q1[0] * R[c, 0, j] + q1[1] * R[c, 1, j] + q1[2] * R[c, 2, j]
    if mode == 1:
        return z
    o = N_CAMERA * slot
    for row in range(2):
        # d P_C / d dw = -[R P]x: d uv / d dw = cross(R P, the row of d uv / d P_C)
        r, q = r0 + row, q0 if row == 0 else q1
        Jc[r, o + 5] = a1 * q[2] - a2 * q[1]
        Jc[r, o + 6] = a2 * q[0] - a0 * q[2]
        Jc[r, o + 7] = a0 * q[1] - a1 * q[0]
        Jc[r, o + 8], Jc[r, o + 9], Jc[r, o + 10] = q[0], q[1], q[2]
    Jc[r0, o + 0], Jc[r0, o + 2], Jc[r0, o + 3] = xd, yd, 1.0
    Jc[r0 + 1, o + 1], Jc[r0 + 1, o + 4] = yd, 1.0
    # K2 times d x_d / d (k1, k2, p1, p2)
    uu, vv, w = u * u, v * v, u * v
    r2 = uu + vv
    dx = (u * r2, u * r2 * r2, 2.0 * w, r2 + 2.0 * uu)
    dy = (v * r2, v * r2 * r2, r2 + 2.0 * vv, 2.0 * w)
    for j in range(4):
        Jc[r0, o + 11 + j] = fx * dx[j] + s * dy[j]
        Jc[r0 + 1, o + 11 + j] = fy * dy[j]
    return z


@njit('Tuple((float64[:, :, ::1], float64[:, ::1], float64[:, :, :, ::1], '
      'float64[:, :, :, ::1]))(float64[:, ::1], float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1], float64[:, :, ::1], int64)', cache=True, error_model='numpy')
def _project(k, R, t, d, P, mode):
    """Compiled :func:`project` of m cameras (m, ...) and their points P (m, n, 3)."""
    m, n = P.shape[0], P.shape[1]
    uv, z = np.empty((m, n, 2)), np.empty((m, n))
    J = np.zeros((m, n if mode == 2 else 0, 2, N_CAMERA))
    JP = np.zeros((m, n if mode >= 1 else 0, 2, 3))
    jc, jp = np.zeros((2, N_CAMERA)), np.zeros((2, 3))     # rows not asked for
    for c in range(m):
        for i in range(n):
            z[c, i] = _project_one(k, R, t, d, c, P[c, i], 0, uv[c, i],
                                   J[c, i] if mode == 2 else jc,
                                   JP[c, i] if mode >= 1 else jp, mode)
    return uv, z, J, JP


def project(k, R, t, d, P, jacobian=False):
    """Project hand-frame points through cameras (K, ^C E_S, distortion), as cv2.projectPoints.

    Compiled, per camera and point: ``P_C = R P + t``, ``x_n = P_C[:2] /
    P_C[2]``, ``u = K [distort(x_n); 1]``.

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
    k = np.asarray(k, dtype=np.float64)
    lead = k.shape[:-1]
    P = np.asarray(P, dtype=np.float64)
    n = P.shape[-2]
    P = np.array(np.broadcast_to(P, lead + (n, 3)), order='C').reshape(-1, n, 3)
    cams = [np.ascontiguousarray(a, dtype=np.float64).reshape((-1,) + shape)
            for a, shape in ((k, (5,)), (R, (3, 3)), (t, (3,)), (d, (4,)))]
    mode = 1 if jacobian == 'point' else 2 if jacobian else 0
    uv, z, J, JP = _project(*cams, P, mode)
    uv, z = uv.reshape(lead + (n, 2)), z.reshape(lead + (n,))
    if not jacobian:
        return uv, z
    JP = JP.reshape(lead + (n, 2, 3))
    if jacobian == 'point':
        return uv, z, JP
    return uv, z, J.reshape(lead + (n, 2, N_CAMERA)), JP


# ------------------------------------------------------------------ the stereo pair
@njit('Tuple((float64[:, ::1], float64[:, :, ::1], float64[:, :, ::1]))(float64[:, ::1], '
      'float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1], int64)',
      cache=True, error_model='numpy')
def _stereo(k, R, t, d, P, mode):
    """Compiled :func:`stereo` of contiguous cameras and points (n, 3); ``mode`` 0, 1 or 2."""
    n = P.shape[0]
    uv = np.empty((n, 4))
    JP = np.zeros((n if mode >= 1 else 0, 4, 3))
    Jc = np.zeros((n if mode == 2 else 0, 4, 2 * N_CAMERA))
    jp, jc = np.zeros((4, 3)), np.zeros((4, 2 * N_CAMERA))     # rows not asked for
    for i in range(n):
        for c in range(2):
            _project_one(k, R, t, d, c, P[i], c, uv[i], Jc[i] if mode == 2 else jc,
                         JP[i] if mode >= 1 else jp, mode)
    return uv, Jc, JP


def stereo(cams, P, jacobian=False):
    """Return the stereo points (n, 4) of hand-frame points P (n, 3) under both cameras.

    :func:`project` through both cameras, compiled in one pass. With
    ``jacobian`` also the derivatives (n, 4, 30) with respect to both cameras'
    parameters (block diagonal, each camera's as :func:`project`'s) and
    (n, 4, 3) with respect to P; with ``jacobian='point'`` only the latter.
    """
    k, R, t, d = (np.ascontiguousarray(a, dtype=np.float64) for a in cams)
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    mode = 1 if jacobian == 'point' else 2 if jacobian else 0
    uv, Jc, JP = _stereo(k, R, t, d, P, mode)
    if not jacobian:
        return uv
    if jacobian == 'point':
        return uv, JP
    return uv, Jc, JP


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


class LastAnswer:
    """A function of the cameras (and arrays) remembering its last answer, by value.

    ``function(cams, *arrays)`` is called again only when the cameras or the
    arrays differ (by value) from the last call's; its answer (an array or a
    tuple of arrays) is handed out as copies.
    """

    def __init__(self, function):
        self._function = function
        self._key, self._value = None, None

    def __call__(self, cams, *arrays):
        """Return ``function(cams, *arrays)``, computed afresh only for new values."""
        key = (tuple(a.shape for a in arrays), b''.join(a.tobytes() for a in arrays),
               b''.join(a.tobytes() for a in cams))
        if key != self._key:
            self._key, self._value = key, self._function(cams, *arrays)
        if isinstance(self._value, tuple):
            return tuple(v.copy() for v in self._value)
        return self._value.copy()


class LastTriangulation(LastAnswer):
    """:func:`triangulate` remembering its last answer (one frame's states, asked twice).

    A caller asking for the parameters and then the predicted pixel std of the
    same states (the learner rating every target of a frame) triangulates once.
    The answer is reused only for the same states under the same cameras (by
    value), and handed out as copies.
    """

    def __init__(self):
        super().__init__(triangulate)


@njit('float64[:, :, :, ::1](float64[:, ::1], float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1], float64[:, ::1])', cache=True, error_model='numpy')
def _local_affines(k, R, t, d, P):
    """Compiled :func:`local_affines` of contiguous cameras at points P (n, 3): (2, n, 3, 3)."""
    n = P.shape[0]
    A = np.zeros((2, n, 3, 3))
    for c in range(2):
        fx, fy, s, cx, cy = k[c, 0], k[c, 1], k[c, 2], k[c, 3], k[c, 4]
        i00, i01, i11 = 1.0 / fx, -s / (fx * fy), 1.0 / fy             # K2^-1
        for i in range(n):
            z = R[c, 2, 0] * P[i, 0] + R[c, 2, 1] * P[i, 1] + R[c, 2, 2] * P[i, 2] + t[c, 2]
            u = (R[c, 0, 0] * P[i, 0] + R[c, 0, 1] * P[i, 1] + R[c, 0, 2] * P[i, 2]
                 + t[c, 0]) / z
            v = (R[c, 1, 0] * P[i, 0] + R[c, 1, 1] * P[i, 1] + R[c, 1, 2] * P[i, 2]
                 + t[c, 1]) / z
            xd, yd, jxx, jxy, jyy = _distort_one(u, v, d[c])
            m00, m01 = fx * jxx + s * jxy, fx * jxy + s * jyy                # K2 J_x
            m10, m11 = fy * jxy, fy * jyy
            h00, h01 = m00 * i00, m00 * i01 + m01 * i11                      # K2 J_x K2^-1
            h10, h11 = m10 * i00, m10 * i01 + m11 * i11
            pu, pv = fx * u + s * v + cx, fy * v + cy                        # undistorted px
            qu, qv = fx * xd + s * yd + cx, fy * yd + cy                     # distorted px
            A[c, i, 0, 0], A[c, i, 0, 1], A[c, i, 0, 2] = h00, h01, qu - (h00 * pu + h01 * pv)
            A[c, i, 1, 0], A[c, i, 1, 1], A[c, i, 1, 2] = h10, h11, qv - (h10 * pu + h11 * pv)
            A[c, i, 2, 2] = 1.0
    return A


def local_affines(cams, P):
    """Return both cameras' affine maps (2, n, 3, 3), undistorted to distorted pixels, at P.

    Per camera (compiled): the lens linearised at P's image, ``J = K2 J_x
    K2^-1`` (``K2`` the upper-left 2x2 block of K, ``J_x`` the Jacobian of
    :func:`distort` at the normalised point), and the offset that maps P's
    undistorted pixel onto its distorted one.
    """
    k, R, t, d = (np.ascontiguousarray(a, dtype=np.float64) for a in cams)
    return _local_affines(k, R, t, d, np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3))


def local_affine(cams, c, P):
    """Return camera c's affine maps (n, 3, 3) of :func:`local_affines`."""
    return local_affines(cams, P)[c]


@njit('Tuple((float64[:, :, ::1], boolean[::1]))(float64[:, :, :, ::1], float64[:, ::1])',
      cache=True, error_model='numpy')
def _parameters(AM, P):
    """Compiled Eq. 11 of :func:`parameters`: theta (n, 2, 36) of ``A_c M_c`` (2, n, 3, 4) at P.

    ``parameters_from_camera``'s arithmetic per point and camera; a point
    whose ``A_c M_c`` is not finite or has ``c4`` numerically zero (``|c4| <=
    1e-9 max |A_c M_c|``, which ``parameters_from_camera`` refuses) in either
    camera gets NaN and False.
    """
    n = P.shape[0]
    theta = np.full((n, 2, 36), np.nan)
    good = np.ones(n, dtype=np.bool_)
    for i in range(n):
        for c in range(2):
            top, finite = 0.0, True
            for r in range(3):
                for j in range(4):
                    finite = finite and np.isfinite(AM[c, i, r, j])
                    top = max(top, abs(AM[c, i, r, j]))
            c4 = AM[c, i, 2, 3]
            if not (finite and abs(c4) > 1e-9 * top):
                good[i] = False
                break
            for r in range(3):                       # Eq. 11: [X a, Y a, Z a, a, ...] / c4
                for j in range(3):
                    row = AM[c, i, r, j] / c4
                    for b in range(3):
                        theta[i, c, 12 * r + 3 * b + j] = P[i, b] * row
                    theta[i, c, 12 * r + 9 + j] = row
        if not good[i]:
            theta[i] = np.nan
    return theta, good


def parameters(cams, P, missing=False, M=None):
    """Return Eq. 11's pixel-unit theta (n, 2, 36) of hand-frame points P (n, 3).

    ``theta_c = parameters_from_camera(A_c M_c, P)``: ``M_c`` the pinhole part,
    ``A_c`` (3x3, affine) the linearisation of the distortion and K at P's
    undistorted image (:func:`local_affine`), so that ``A_c M_c`` images P
    exactly and moves with the distorted image to first order (``A_c = I``
    without distortion). All points at once (Eq. 11 compiled); a point with ``c4 = 0``
    (or a non-finite ``A_c M_c``) raises ``ValueError``, or with ``missing``
    gets NaN (a state without parameters). ``M``: :func:`pinhole` of the
    cameras, if the caller holds it.
    """
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    M = pinhole(cams) if M is None else M
    # A_c M_c by numpy's matmul, one 3x3 by 3x4 product per point (as state by state)
    theta, good = _parameters(local_affines(cams, P) @ M[:, None], P)
    if not missing and not good.all():
        raise ValueError('points %s: c4 = M[2, 3] is numerically zero (the hand frame origin '
                         "lies in the camera's principal plane, so Eq. 11 cannot be "
                         'normalised) or A M is not finite' % np.flatnonzero(~good))
    return theta
