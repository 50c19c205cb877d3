"""Baselines for the servo benchmark: calibrated stereo IBVS and uncalibrated Broyden servoing.

Pure numpy, no rclpy. Conventions are the servo's (``visuomotor_ros.servoing``):
a hand motion ``D`` (4, 4) is expressed in the hand frame S (``E_goal = E @ D``);
a twist ``xi = (v, w)`` (6,) of the hand is a velocity in S, and
:func:`exp_twist` turns it into the motion ``D = exp([xi])`` it produces in
unit time. Image features are stereo points ``(Lx, Ly, Rx, Ry)`` (pixels)
stacked target by target, so a feature vector of n targets has 4 n entries.

- **IBVS** (what a visual-servoing library such as ViSP's ``vpServo`` does
  with the *current* interaction matrix and known depth): each camera's
  classical point interaction matrix (Chaumette and Hutchinson 2006) in its
  optical frame, scaled to pixels by the intrinsics K and carried to the hand
  frame by the hand-eye transform ``^S E_C``; both cameras' rows stacked;
  the control law ``xi = -lambda L^+ (s - s*)`` (exponential decrease of the
  error with gain lambda). It needs K, ``^S E_C`` and each point's depth:
  the calibration the learned method does without.
- **Broyden** (uncalibrated, model-free): an image Jacobian ``J`` (4 n, 6)
  estimated online by rank-1 Broyden updates from the executed motions and
  the measured feature changes, the same control law with ``J`` in place of L.
"""

import numpy as np

from visuomotor_ros.core.geometry import (check_finite, check_transform, invert_transform,
                                          rotation_from_rotvec, rotvec_from_rotation, skew,
                                          transform_from)


# -- SE(3) -----------------------------------------------------------------------------------

def _left_jacobian(w):
    """Return the left Jacobian V of SO(3) at rotation vector ``w``: ``t = V v``."""
    angle = np.linalg.norm(w)
    K = skew(w)
    if angle < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 6.0
    return (np.eye(3) + (1.0 - np.cos(angle)) / angle ** 2 * K
            + (angle - np.sin(angle)) / angle ** 3 * K @ K)


def exp_twist(xi):
    """Return the motion (4, 4) of the constant hand twist ``xi = (v, w)`` (6,) held for 1 s."""
    xi = check_finite('twist', xi, (6,))
    return transform_from(rotation_from_rotvec(xi[3:]), _left_jacobian(xi[3:]) @ xi[:3])


def log_motion(D):
    """Return the twist ``(v, w)`` (6,) whose exponential (:func:`exp_twist`) is ``D``."""
    D = check_transform(D, 'motion')
    w = rotvec_from_rotation(D[:3, :3])
    return np.concatenate([np.linalg.solve(_left_jacobian(w), D[:3, 3]), w])


def adjoint(E):
    """Return the (6, 6) matrix that carries twists ``(v, w)`` through a rigid transform.

    For ``E = ^A E_B``, a twist ``xi_B`` of frame B (in B) is the twist
    ``adjoint(E) @ xi_B`` in A: ``E exp(xi_B) E^-1 = exp(adjoint(E) xi_B)``.
    """
    E = check_transform(E, 'transform')
    R, p = E[:3, :3], E[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = skew(p) @ R
    A[3:, 3:] = R
    return A


# -- IBVS ------------------------------------------------------------------------------------

def point_interaction_matrix(x, y, Z):
    """Return the interaction matrices (n, 2, 6) of normalised image points (Chaumette 2006).

    ``d(x, y)/dt = L @ (v, w)`` for the velocity ``(v, w)`` of the camera in its
    own (optical) frame; ``x, y`` (n,) are normalised coordinates ``X/Z, Y/Z``
    and ``Z`` (n,) > 0 the depths.
    """
    x, y, Z = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (x, y, Z))
    if np.any(~np.isfinite(Z)) or np.any(Z <= 0.0):
        raise ValueError('depths must be finite and positive (points in front of the camera)')
    L = np.zeros((len(x), 2, 6))
    L[:, 0, 0] = -1.0 / Z
    L[:, 0, 2] = x / Z
    L[:, 0, 3] = x * y
    L[:, 0, 4] = -(1.0 + x * x)
    L[:, 0, 5] = y
    L[:, 1, 1] = -1.0 / Z
    L[:, 1, 2] = y / Z
    L[:, 1, 3] = 1.0 + y * y
    L[:, 1, 4] = -x * y
    L[:, 1, 5] = -x
    return L


def camera_interaction_matrix(pixels, depths, K, hand_from_camera):
    """Return the pixel interaction matrices (n, 2, 6) of one camera w.r.t. the hand twist.

    Parameters
    ----------
    pixels : array, shape (n, 2)
        Current (measured) pixel coordinates.
    depths : array, shape (n,)
        Depths of the points in the camera's optical frame (m), known.
    K : array, shape (3, 3)
        Intrinsics (pixel = K @ normalised point).
    hand_from_camera : array, shape (4, 4)
        ``^S E_C``, the hand-eye transform.

    Returns
    -------
    array, shape (n, 2, 6)
        ``d pixel / d xi`` for the hand twist ``xi = (v, w)`` in S.
    """
    pixels = check_finite('pixels', pixels, (None, 2))
    K = check_finite('K', K, (3, 3))
    normalised = np.linalg.solve(K, np.c_[pixels, np.ones(len(pixels))].T).T
    L = point_interaction_matrix(normalised[:, 0] / normalised[:, 2],
                                 normalised[:, 1] / normalised[:, 2], depths)
    # The camera's twist in its own frame is the hand's, carried by ^C E_S.
    to_camera = adjoint(invert_transform(check_transform(hand_from_camera, 'hand-eye')))
    return K[:2, :2] @ L @ to_camera


def stereo_interaction_matrix(states, depths, intrinsics, hand_from_cameras):
    """Return the stacked IBVS interaction matrix (4 n, 6) of stereo points.

    Parameters
    ----------
    states : array, shape (n, 4)
        Current stereo points ``(Lx, Ly, Rx, Ry)`` (pixels).
    depths : array, shape (n, 2)
        Each point's depth in the left and the right camera (m).
    intrinsics : pair of arrays (3, 3)
        K of the left and the right camera.
    hand_from_cameras : pair of arrays (4, 4)
        ``^S E_L`` and ``^S E_R``.

    Returns
    -------
    array, shape (4 n, 6)
        Rows ordered like ``states.ravel()``.
    """
    states = check_finite('states', states, (None, 4))
    depths = check_finite('depths', depths, (len(states), 2))
    blocks = [camera_interaction_matrix(states[:, 2 * c:2 * c + 2], depths[:, c],
                                        intrinsics[c], hand_from_cameras[c]) for c in range(2)]
    return np.concatenate(blocks, axis=1).reshape(4 * len(states), 6)


def control_law(L, error, gain):
    """Return the hand twist ``-gain L^+ error`` (6,) of the IBVS / Broyden control law.

    Parameters
    ----------
    L : array, shape (m, 6)
        Interaction matrix or estimated image Jacobian, m >= 6.
    error : array, shape (m,)
        ``s - s*`` (pixels).
    gain : float
        lambda > 0; 1 is a full Gauss-Newton step.
    """
    L = check_finite('interaction matrix', L, (None, 6))
    error = check_finite('error', error, (len(L),))
    if not gain > 0.0:
        raise ValueError('gain must be > 0, got %r' % (gain,))
    if len(L) < 6 or np.linalg.matrix_rank(L) < 6:
        raise ValueError('the %d x 6 matrix does not constrain all 6 degrees of freedom'
                         % len(L))
    return -gain * np.linalg.lstsq(L, error, rcond=None)[0]


def ibvs_step(states, goal, depths, intrinsics, hand_from_cameras, gain=1.0):
    """Return the IBVS hand motion (4, 4) for stereo points ``states`` towards ``goal`` (n, 4)."""
    L = stereo_interaction_matrix(states, depths, intrinsics, hand_from_cameras)
    error = (np.asarray(states, float) - check_finite('goal', goal, (len(L) // 4, 4))).ravel()
    return exp_twist(control_law(L, error, gain))


# -- Broyden ---------------------------------------------------------------------------------

def jacobian_from_probes(twists, changes):
    """Return the least-squares image Jacobian (m, 6) of probe motions: ``changes ~ J twists``.

    Parameters
    ----------
    twists : array, shape (k, 6)
        Executed hand twists (``log_motion`` of each probe), k >= 6, spanning R^6.
    changes : array, shape (k, m)
        Measured feature changes of each probe (pixels).
    """
    twists = check_finite('twists', twists, (None, 6))
    changes = check_finite('changes', changes, (len(twists), None))
    if np.linalg.matrix_rank(twists) < 6:
        raise ValueError('the probe twists must span all 6 degrees of freedom')
    return np.linalg.lstsq(twists, changes, rcond=None)[0].T


class BroydenEstimator:
    """An image Jacobian ``J`` (m, 6) updated by Broyden's rank-1 (secant) rule.

    After a motion with twist ``dx`` that changed the features by ``ds``::

        J <- J + (ds - J dx) (W dx)^T / (dx^T W dx)

    so that ``J dx = ds`` afterwards (the secant equation) while ``J`` changes
    as little as possible in the metric ``W = diag(1/l^2, 1/l^2, 1/l^2, 1, 1, 1)``,
    which weighs a translation of ``length`` l metres like a rotation of one
    radian (plain Broyden, ``W = I``, would let radians and metres compete by
    their numbers).

    Parameters
    ----------
    jacobian : array, shape (m, 6)
        The initial estimate (e.g. :func:`jacobian_from_probes`).
    length : float
        l in metres (> 0).
    min_motion : float
        Motions with ``dx^T W dx`` below ``min_motion^2`` leave J unchanged.
    """

    def __init__(self, jacobian, length=0.1, min_motion=1e-6):
        self.J = check_finite('jacobian', jacobian, (None, 6)).copy()
        if not length > 0.0:
            raise ValueError('length must be > 0, got %r' % (length,))
        self.metric = np.r_[np.full(3, 1.0 / length ** 2), np.ones(3)]
        self.min_motion = float(min_motion)
        self.updates = 0

    def update(self, dx, ds):
        """Apply the rank-1 update for twist ``dx`` (6,) and feature change ``ds`` (m,).

        Rows whose change is NaN (a target not tracked before or after the
        motion) are left as they are. Returns True if J changed (False for a
        motion below ``min_motion``).
        """
        dx = check_finite('twist', dx, (6,))
        ds = np.asarray(ds, dtype=np.float64)
        if ds.shape != (len(self.J),) or np.isinf(ds).any():
            raise ValueError('feature change must be %d finite values or NaN' % len(self.J))
        weighted = self.metric * dx
        norm = float(dx @ weighted)
        if norm < self.min_motion ** 2:
            return False
        rows = np.isfinite(ds)
        self.J[rows] += np.outer(ds[rows] - self.J[rows] @ dx, weighted) / norm
        self.updates += 1
        return True

    def step(self, states, goal, gain=1.0):
        """Return the hand motion (4, 4) of the control law with the estimated J.

        ``states`` and ``goal`` are (n, 4) or (4 n,); NaN marks a coordinate
        not tracked, whose row is left out of the solve.
        """
        error = (np.asarray(states, dtype=np.float64).ravel()
                 - check_finite('goal', goal).ravel())
        if error.shape != (len(self.J),) or np.isinf(error).any():
            raise ValueError('states must be %d finite values or NaN' % len(self.J))
        rows = np.isfinite(error)
        return exp_twist(control_law(self.J[rows], error[rows], gain))
