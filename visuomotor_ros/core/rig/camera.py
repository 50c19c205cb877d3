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


def _linear_points(cams, states):
    """Return the linear two-view DLT points (n, 3) of stereo states (n, 4) and a mask (n,)."""
    n = len(states)
    _, R, t, d = cams
    x = undistort(normalised(cams, states), d)  # (2, n, 2)
    E = np.concatenate([R, t[:, :, None]], axis=2)  # (2, 3, 4)
    A = np.empty((n, 4, 4))
    A[:, 0::2] = x[..., 0:1].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 0]
    A[:, 1::2] = x[..., 1:2].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 1]
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    h = np.linalg.svd(A)[2][:, -1]
    with np.errstate(divide='ignore', invalid='ignore'):
        P = h[:, :3] / h[:, 3:4]
    ok = np.all(np.isfinite(P), axis=1)
    P[~ok] = 0.0
    return P, ok


def triangulate(cams, states, iterations=5):
    """Return hand-frame points (n, 3) of stereo states (n, 4) and a validity mask (n,).

    Undistort, linear two-view DLT in normalised coordinates, then Gauss-Newton
    on the reprojection error in the distorted images (the ML point); invalid
    where a point does not converge to finite values in front of both cameras.
    """
    P, ok = _linear_points(cams, states)
    for _ in range(iterations):
        with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
            uv, J = stereo(cams, P, jacobian='point')
        e = uv - states
        ok &= np.all(np.isfinite(J), axis=(1, 2)) & np.all(np.isfinite(e), axis=1)
        J[~ok], e[~ok] = np.eye(4, 3), 0.0
        Jt = J.transpose(0, 2, 1)
        JtJ = Jt @ J
        JtJ += (1e-12 * np.trace(JtJ, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(3)
        try:
            step = np.linalg.solve(JtJ, -(Jt @ e[..., None]))[..., 0]
        except np.linalg.LinAlgError:
            break
        step[~ok] = 0.0
        P = P + step
        if np.abs(step).max(initial=0.0) < 1e-13:
            break
    finite = np.all(np.isfinite(P), axis=1)
    P[~finite] = 0.0
    depth = (P @ np.swapaxes(cams[1], 1, 2) + cams[2][:, None, :])[..., 2]  # (2, n)
    ok &= finite & np.all(depth > 0.0, axis=0)
    return P, ok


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
