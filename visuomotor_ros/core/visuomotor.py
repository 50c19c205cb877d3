"""The visuomotor function of one camera: Eqs. 3-12 of the paper.

A camera ``M = K ^C E_S`` (3x4) images a point ``P = (X, Y, Z)`` fixed in the
hand frame S. Divided by ``c4 = M[2, 3]``, with ``a, b, c`` the first three
entries of its rows, the point has the 36 parameters (Eq. 11-12)::

    theta = [X a, Y a, Z a, a,  X b, Y b, Z b, b,  X c, Y c, Z c, c] / c4

(12 blocks of 3). For a motion ``H = [r1 r2 r3 | t] = ^{S2}E_{S1}`` of the hand
(new hand-frame coordinates of the point: ``H @ P``), write
``phi(H) = (r1, r2, r3, t)`` (12,) and ``phi(I) = (e1, e2, e3, 0)``. Eq. 12 is

    x2 - x1 = theta_x . (phi(H) - phi(I)) - theta_c . (x2 phi(H) - x1 phi(I))

and likewise for y with ``theta_y``; ``theta_x, theta_y, theta_c`` are the
three 12-blocks of theta. Eq. 12 is linear in theta (the regressor) and also
in x2, which gives the prediction::

    x2 = (x1 (1 + w1) + u_x) / (1 + w2),   w1 = theta_c . phi(I),
    u_x = theta_x . (phi(H) - phi(I)),     w2 = theta_c . phi(H).

``1 + w1`` and ``1 + w2`` are the point's depths before and after the motion
divided by ``c4`` (the depth of the hand's origin, negative when the camera is
ahead of it): they keep the same sign while the point stays in front.
"""

import numpy as np

from visuomotor_ros.core.geometry import (check_finite, check_transforms, rotation_from_rotvec,
                                          transform_from)

N_PARAMETERS = 36
#: phi(I): the motion features of the identity, (e1, e2, e3, 0).
PHI_IDENTITY = np.concatenate([np.eye(3).ravel(), np.zeros(3)])
_X, _Y, _C = slice(0, 12), slice(12, 24), slice(24, 36)


def motion_features(H):
    """Return ``phi(H) = (r1, r2, r3, t)`` of motion(s) ``H`` (..., 4, 4), shape (..., 12)."""
    H = np.asarray(H, dtype=np.float64)
    return np.swapaxes(H[..., :3, :4], -1, -2).reshape(H.shape[:-2] + (12,))


def parameters_from_camera(M, P):
    """Return the 36 parameters (Eqs. 11-12) of hand-frame point ``P`` seen by camera ``M``.

    Parameters
    ----------
    M : array, shape (3, 4) or (n, 3, 4)
        Camera matrix mapping homogeneous hand-frame points to pixels (one per point).
    P : array, shape (3,) or (n, 3)
        The point in the hand frame S.

    Returns
    -------
    theta : array, shape (36,) or (n, 36)
        ``[X a, Y a, Z a, a, X b, Y b, Z b, b, X c, Y c, Z c, c] / c4``.

    Raises
    ------
    ValueError
        If ``c4`` is numerically zero (the hand frame's origin lies in the
        camera's principal plane) for any of them, or on NaN/Inf or wrong shapes.
    """
    single = np.ndim(M) == 2
    M = check_finite('M', M, (3, 4) if single else (None, 3, 4))
    P = check_finite('P', P, (3,) if single else (len(M), 3))
    M, P = (M[None], P[None]) if single else (M, P)
    c4 = M[:, 2, 3]
    if np.any(np.abs(c4) <= 1e-9 * np.abs(M).max(axis=(1, 2), initial=0.0)):
        raise ValueError('c4 = M[2, 3] is numerically zero: the hand frame origin lies in the '
                         "camera's principal plane, so Eq. 11 cannot be normalised")
    rows = (M[:, :, :3] / c4[:, None, None])[:, :, None, :]  # (n, 3, 1, 3)
    blocks = np.concatenate([P[:, None, :, None] * rows, rows], axis=2)  # (n, 3, 4, 3)
    theta = blocks.reshape(len(M), N_PARAMETERS)
    return theta[0] if single else theta


def check_theta(theta, name='theta'):
    """Return ``theta`` as float64 after checking its last dimension is 36 and it is finite."""
    theta = check_finite(name, theta)
    if theta.ndim == 0 or theta.shape[-1] != N_PARAMETERS:
        raise ValueError('%s must have shape (..., 36), got %s' % (name, theta.shape))
    return theta


def check_points(p, name, last=2):
    """Return image point(s) ``p`` as float64 after checking shape (..., last) and finiteness."""
    p = check_finite(name, p)
    if p.ndim == 0 or p.shape[-1] != last:
        raise ValueError('%s must have shape (..., %d), got %s' % (name, last, p.shape))
    return p


def regressor(H, p1, p2):
    """Return the x and y rows of Eq. 12, so that ``A @ theta == p2 - p1``.

    Parameters
    ----------
    H : array, shape (..., 4, 4)
        Motion ``^{S2}E_{S1}`` of the hand (rigid).
    p1, p2 : array, shape (..., 2)
        Image point before and after the motion (pixels).

    Returns
    -------
    A : array, shape (..., 2, 36)
    """
    H = check_transforms(H)
    p1 = check_points(p1, 'p1')
    p2 = check_points(p2, 'p2')
    return _regressor(motion_features(H), p1, p2)


def _regressor(phi, p1, p2):
    """Eq. 12 rows from motion features ``phi`` (..., 12); no validation."""
    shape = np.broadcast_shapes(phi.shape[:-1], p1.shape[:-1], p2.shape[:-1])
    A = np.zeros(shape + (2, N_PARAMETERS))
    dphi = phi - PHI_IDENTITY
    A[..., 0, _X] = dphi
    A[..., 1, _Y] = dphi
    for k in range(2):
        A[..., k, _C] = -(p2[..., k, None] * phi - p1[..., k, None] * PHI_IDENTITY)
    return A


def _predict(theta, phi, p1):
    """Return the predicted point (..., 2) and Eq. 12's denominator ``1 + w2`` (...,)."""
    dphi = phi - PHI_IDENTITY
    w1 = theta[..., _C] @ PHI_IDENTITY
    w2 = np.einsum('...i,...i->...', theta[..., _C], phi)
    u = np.stack([np.einsum('...i,...i->...', theta[..., _X], dphi),
                  np.einsum('...i,...i->...', theta[..., _Y], dphi)], axis=-1)
    denominator = 1.0 + w2
    return (p1 * (1.0 + w1)[..., None] + u) / denominator[..., None], denominator


def predict(theta, H, p1):
    """Return the image point after motion ``H``: Eq. 12 solved for the new coordinates.

    Parameters
    ----------
    theta : array, shape (..., 36)
        Parameters of the point (pixel units).
    H : array, shape (..., 4, 4)
        Motion ``^{S2}E_{S1}`` of the hand.
    p1 : array, shape (..., 2)
        Image point before the motion.

    Returns
    -------
    p2 : array, shape (..., 2)

    Raises
    ------
    ValueError
        On wrong shapes, NaN/Inf, a non-rigid H, or a motion that takes the
        point behind the camera under ``theta`` (the depth ratios ``1 + w1``
        and ``1 + w2`` of opposite signs).
    """
    theta = check_theta(theta)
    H = check_transforms(H)
    p1 = check_points(p1, 'p1')
    p2, denominator = _predict(theta, motion_features(H), p1)
    if np.any(denominator * (1.0 + theta[..., _C] @ PHI_IDENTITY) <= 0.0):
        raise ValueError('the motion takes the point behind the camera under these '
                         'parameters (Eq. 12 denominators of opposite signs)')
    return p2


def prediction_jacobian(theta, phi, p1):
    """Return the predicted point and its derivative with respect to theta.

    The derivative is Eq. 12's regressor built from the *predicted* point and
    divided by Eq. 12's denominator: the rank-1 rows of the extended RLS.

    Parameters
    ----------
    theta : array, shape (..., 36)
    phi : array, shape (..., 12)
        Motion features ``motion_features(H)``.
    p1 : array, shape (..., 2)

    Returns
    -------
    p2 : array, shape (..., 2)
    J : array, shape (..., 2, 36)
    denominator : array, shape (...,)
    """
    p2, denominator = _predict(theta, phi, p1)
    J = _regressor(phi, p1, p2) / denominator[..., None, None]
    return p2, J, denominator


def normalisation_matrix(centre, scale):
    """Return the 36x36 map taking pixel-unit parameters to normalised-coordinate parameters.

    Normalised coordinates are ``u = (x - centre) / scale`` per axis; this is
    the camera ``N @ M`` with ``N = [[1/s, 0, -cx/s], [0, 1/s, -cy/s], [0, 0, 1]]``,
    so ``theta_x' = (theta_x - cx theta_c) / s``, ``theta_y' = (theta_y - cy theta_c) / s``,
    ``theta_c' = theta_c``.

    Parameters
    ----------
    centre : array, shape (2,)
    scale : float
    """
    cx, cy = centre
    T = np.eye(N_PARAMETERS)
    T[_X, _X] /= scale
    T[_Y, _Y] /= scale
    T[_X, _C] = -cx / scale * np.eye(12)
    T[_Y, _C] = -cy / scale * np.eye(12)
    return T


def ratio_regressor(phi, p1, p2):
    """Rows of Eq. 12 divided by ``1 + w1``: the depth-ratio form, for the bootstrap.

    With ``kappa = 1 + w1`` and ``psi = theta / kappa``, Eq. 12 becomes::

        x2 - x1 = psi_x . (phi(H) - phi(I)) - x2 psi_c . (phi(H) - phi(I))

    whose implicit denominator ``1 + psi_c . (phi(H) - phi(I))`` is the ratio
    of the point's depths after and before the motion: 1 at ``H = I`` and
    near 1 for moderate motions. Eq. 12 in its own form weighs every
    residual by ``(1 + w2)^2``, which lets least squares shrink the
    denominator towards zero on noisy data; this form does not.

    Parameters
    ----------
    phi : array, shape (..., 12)
    p1, p2 : array, shape (..., 2)

    Returns
    -------
    A : array, shape (..., 2, 36)
        Rows in ``psi``, so that ``A @ psi == p2 - p1``.
    """
    shape = np.broadcast_shapes(phi.shape[:-1], p1.shape[:-1], p2.shape[:-1])
    A = np.zeros(shape + (2, N_PARAMETERS))
    dphi = phi - PHI_IDENTITY
    A[..., 0, _X] = dphi
    A[..., 1, _Y] = dphi
    for k in range(2):
        A[..., k, _C] = -p2[..., k, None] * dphi
    return A


def theta_from_ratio_parameters(psi):
    """Return theta (..., 36) of depth-ratio parameters ``psi`` (..., 36): ``theta = kappa psi``.

    ``kappa = 1 + theta_c . phi(I)`` satisfies ``kappa = 1 / (1 - psi_c . phi(I))``.
    Raises ``ValueError`` when ``psi_c . phi(I) = 1`` (no finite theta).
    """
    psi = np.asarray(psi, dtype=np.float64)
    gap = 1.0 - psi[..., _C] @ PHI_IDENTITY
    if np.any(np.abs(gap) < 1e-12):
        raise ValueError('depth-ratio parameters with psi_c . phi(I) = 1 have no finite theta')
    return psi / gap[..., None]


def ratio_parameters_from_theta(theta):
    """Return the depth-ratio parameters ``psi = theta / (1 + theta_c . phi(I))`` (..., 36).

    Raises ``ValueError`` when ``1 + theta_c . phi(I) = 0`` (the point lies in
    the principal plane of the camera at the state).
    """
    theta = np.asarray(theta, dtype=np.float64)
    kappa = 1.0 + theta[..., _C] @ PHI_IDENTITY
    if np.any(np.abs(kappa) < 1e-12):
        raise ValueError('theta with 1 + theta_c . phi(I) = 0 has no depth-ratio form')
    return theta / kappa[..., None]


def ratio_prediction_jacobian(psi, phi, p1):
    """Predict in the depth-ratio form and differentiate with respect to ``psi``.

    ``x2 = (x1 + psi_x . dphi) / D`` with ``D = 1 + psi_c . dphi`` and
    ``dphi = phi(H) - phi(I)``: the same prediction as :func:`predict` for
    ``psi = ratio_parameters_from_theta(theta)``. The derivative is the row
    of :func:`ratio_regressor` built from the predicted point, divided by D.

    Parameters
    ----------
    psi : array, shape (..., 36)
    phi : array, shape (..., 12)
    p1 : array, shape (..., 2)

    Returns
    -------
    p2 : array, shape (..., 2)
    J : array, shape (..., 2, 36)
    D : array, shape (...,)
        The depth ratio after/before the motion; positive while the point
        stays in front of the camera.
    """
    dphi = phi - PHI_IDENTITY
    D = 1.0 + np.einsum('...i,...i->...', psi[..., _C], dphi)
    u = np.stack([np.einsum('...i,...i->...', psi[..., _X], dphi),
                  np.einsum('...i,...i->...', psi[..., _Y], dphi)], axis=-1)
    p2 = (p1 + u) / D[..., None]
    J = ratio_regressor(phi, p1, p2) / D[..., None, None]
    return p2, J, D


def check_features(features):
    """Return sorted ids (n,) and stereo points (n, 4) of ``{target_id: (Lx, Ly, Rx, Ry)}``.

    Raises ``ValueError`` for a non-mapping, non-integer ids, wrong shapes or NaN/Inf.
    """
    if not hasattr(features, 'items'):
        raise ValueError('features must be a mapping {target_id: (Lx, Ly, Rx, Ry)}')
    ids, states = [], []
    for key, value in features.items():
        if isinstance(key, (bool, str, bytes)) or not isinstance(key, (int, np.integer)) \
                and not (isinstance(key, float) and key.is_integer()):
            raise ValueError('target ids must be integers, got %r' % (key,))
        ids.append(int(key))
        states.append(check_finite('features[%r]' % (key,), value, (4,)))
    if not ids:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4))
    order = np.argsort(ids)
    return np.asarray(ids, dtype=np.int64)[order], np.asarray(states)[order]


def reference_motions():
    """Return the motion features (12, 12) of 0.1 rad rotations and 3 cm translations.

    About / along each axis of the hand frame: the motions at which learned
    parameters are rated (a predicted pixel deviation) by the learner and the rig model.
    """
    motions = []
    for axis in np.eye(3):
        for sign in (1.0, -1.0):
            motions.append(transform_from(rotation_from_rotvec(0.1 * sign * axis), np.zeros(3)))
            motions.append(transform_from(np.eye(3), 0.03 * sign * axis))
    return motion_features(np.stack(motions))
