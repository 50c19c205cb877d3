"""The Euclidean transform that takes stereo points to their goals: Sec. VI of the paper.

Given the parameters ``theta`` of n >= 3 targets in their current states and
their current and goal stereo points, find the hand motion
``H = ^{S2}E_{S1}`` (S1 = current, S2 = goal) whose predicted image points
(Eq. 12 solved for x2, :func:`visuomotor.predict`) match the goals.

Eq. 12 is linear in ``phi(H) = (r1, r2, r3, t)`` given x1, x2 and theta. For
each camera and coordinate, with ``theta_x`` the 12-block of that coordinate
(``[X a, Y a, Z a, a] / c4`` for x) and ``theta_c`` the third block::

    (theta_x - x2 theta_c) . phi(H) = x2 - x1 + theta_x . phi(I) - x1 theta_c . phi(I)

which is four rows per stereo point. With exact parameters the row is
``kron(P~, a - x2 c) / c4`` (``P~ = (X, Y, Z, 1)``), so the 12 unknowns are
determined only by >= 4 non-coplanar targets: 3 targets (or coplanar ones)
leave the linear system of rank 9, although the 6 degrees of freedom of the
rigid motion are still fixed by them. The raw linear solution is not a
rotation: it is projected on SO(3) and then refined on SE(3) by
Levenberg-Marquardt on the predicted image error, which is what a servo
needs to be small. When the linear system is rank deficient, or its start
does not reach a small residual, the refinement is also started from the
identity and the better result kept.
"""

import math

from numba import njit
import numpy as np

from visuomotor_ros.core import kernels
from visuomotor_ros.core.geometry import check_finite
from visuomotor_ros.core.visuomotor import PHI_IDENTITY

LOSSES = ('linear', 'huber', 'cauchy')
_C = slice(24, 36)   # theta_c, the third block of a camera's 36 parameters
#: Relative singular value under which a (column-scaled) system is rank deficient.
RANK_TOLERANCE = 1e-9


def check_solver_inputs(thetas, current, goal, weights=None):
    """Return validated ``thetas`` (n, 2, 36), ``current``, ``goal`` (n, 4) and ``weights`` (n,).

    Raises ``ValueError`` on wrong or mismatched shapes, fewer than 3 targets,
    NaN/Inf, or negative weights. ``weights=None`` gives ones.
    """
    thetas = check_finite('thetas', thetas, (None, 2, 36))
    current = check_finite('current', current, (None, 4))
    goal = check_finite('goal', goal, (None, 4))
    n = len(thetas)
    if len(current) != n or len(goal) != n:
        raise ValueError('thetas, current and goal must describe the same targets: got %d, %d '
                         'and %d rows' % (n, len(current), len(goal)))
    if n < 3:
        raise ValueError('solve_transform needs at least 3 targets (4 equations each for 6 '
                         'unknowns), got %d' % n)
    if weights is None:
        return thetas, current, goal, np.ones(n)    # finite and non-negative
    weights = check_finite('weights', weights, (n,))
    if np.any(weights < 0.0):
        raise ValueError('weights must be non-negative')
    return thetas, current, goal, weights


def linear_system(thetas, current, goal):
    """Return Eq. 12 rearranged as ``A @ phi(H) = b``: 4 rows per stereo point.

    Parameters
    ----------
    thetas : array, shape (n, 2, 36)
        Parameters of each target's current state (camera 0 = left, 1 = right).
    current, goal : array, shape (n, 4)
        Stereo points ``(Lx, Ly, Rx, Ry)`` before and after the motion.

    Returns
    -------
    A : array, shape (4 n, 12)
        Rows ``theta_k - x2 theta_c`` (k = x or y block), ordered target, camera,
        coordinate, so that row ``4 i + 2 c + k`` belongs to ``current[i, 2 c + k]``.
    b : array, shape (4 n,)
        ``x2 - x1 + theta_k . phi(I) - x1 theta_c . phi(I)``.

    Compiled (``kernels.solver_system``, which the linear start builds on).
    """
    return kernels.solver_system(*(np.ascontiguousarray(a, dtype=np.float64)
                                   for a in (thetas, current, goal)))


def linear_solution(thetas, current, goal, weights):
    """Return the rigid motion nearest to the linear least-squares solution, or None.

    Solves the column-scaled, weighted system of :func:`linear_system` for
    ``phi(H)``, then projects the rotation block on SO(3)
    (``kernels.solver_start``: one compiled pass, Jacobi SVDs of the system
    and of the block), the start :func:`solve_transform` refines. Returns
    ``None`` when the system is rank deficient (fewer than 4 non-coplanar
    targets). ``thetas`` (n, 2, 36), ``current``, ``goal`` (n, 4), ``weights`` (n,).
    """
    row_weights = np.sqrt(np.repeat(np.asarray(weights, dtype=np.float64), 4))
    H, ok = kernels.solver_start(*(np.ascontiguousarray(a, dtype=np.float64)
                                   for a in (thetas, current, goal)), row_weights,
                                 RANK_TOLERANCE)
    return H if ok else None


def _features_jacobian(H):
    """Return d phi(exp(xi) H) / d xi at xi = 0, shape (12, 6), for ``xi = (v, w)``.

    The left perturbation rotates every column: ``d r_i = w x r_i`` and
    ``d t = v + w x t`` (``kernels.features_jacobian``).
    """
    return kernels.features_jacobian(np.ascontiguousarray(H, dtype=np.float64))


def _residual(thetas, current, goal, H):
    """Return predicted minus goal (4 n,), the predictions (n, 2, 2) and denominators (n, 2)."""
    return kernels.solver_residual(thetas, current, goal, np.ascontiguousarray(H))


def _jacobian(thetas, predicted, denominator, H):
    """Return d(predicted) / d xi, shape (4 n, 6), for the left perturbation ``exp(xi) H``.

    ``d x2 / d phi = (theta_x - x2 theta_c) / (1 + w2)`` (Eq. 12 solved for x2),
    chained with :func:`_features_jacobian` (``kernels.solver_jacobian``).
    """
    return kernels.solver_jacobian(thetas, predicted, denominator, np.ascontiguousarray(H))


def check_rank(J, what):
    """Raise ``ValueError`` if the column-scaled ``J`` (m, 6) does not fix all 6 DOF."""
    _raise_rank(kernels.solver_rank(np.ascontiguousarray(J, dtype=np.float64), RANK_TOLERANCE),
                what)


def _raise_rank(rank, what):
    """Raise the degenerate configuration's ``ValueError`` if ``rank`` (of 6) is below 6."""
    if rank < 6:
        raise ValueError('degenerate configuration: %s constrain only %d of the 6 degrees of '
                         'freedom of the motion (targets identical or collinear, zero or '
                         'zero-weighted parameters)' % (what, rank))


def solve_transform(thetas, current, goal, weights=None, loss='linear', scale=1.0,
                    max_iterations=50, tolerance=1e-12, restart_px=0.5):
    """Return the hand motion that moves the targets' stereo points to their goals (Sec. VI).

    Parameters
    ----------
    thetas : array, shape (n, 2, 36)
        Pixel-unit parameters (Eqs. 11-12) of each target's current state;
        ``thetas[i, 0]`` for the left camera, ``thetas[i, 1]`` for the right.
    current, goal : array, shape (n, 4)
        Current and goal stereo points ``(Lx, Ly, Rx, Ry)`` (pixels), n >= 3.
    weights : array, shape (n,), optional
        Non-negative weight of each target's four squared errors (default ones).
    loss : {'linear', 'huber', 'cauchy'}
        'linear' is plain least squares. The robust losses act on each
        target's error norm ``m_i`` (its four coordinates together, since a
        mis-tracked target corrupts its whole stereo point), by iteratively
        reweighted least squares: 'huber' (convex, bounded influence:
        ``rho = m^2`` up to ``scale``, linear beyond) and 'cauchy'
        (redescending, ``rho = scale^2 log(1 + m^2 / scale^2)``, run from the
        start and from the Huber solution), which all but ignores a gross
        outlier.
    scale : float
        Robust threshold (pixels) on a target's error norm: a few times the
        tracking noise (the norm of 4 coordinates with noise sigma is ~2 sigma).
    max_iterations : int
        Iterations of each Levenberg-Marquardt run.
    tolerance : float
        The refinement stops when both the translation (m) and rotation (rad)
        parts of the step are below it.
    restart_px : float
        If the run from the linear solution ends with an RMS error above this
        (pixels), a second run starts from the identity; the lower cost wins.

    Returns
    -------
    H : array, shape (4, 4)
        The motion ``^{S2}E_{S1}`` (rotation orthonormal with det +1) such that
        ``predict(thetas[i, c], H, current[i, 2c:2c+2]) ~ goal[i, 2c:2c+2]``.
    residual_px : float
        RMS of predicted minus goal over all 4 n coordinates (unweighted).

    Raises
    ------
    ValueError
        On wrong shapes, NaN/Inf, fewer than 3 targets, negative weights, an
        unknown loss, a non-positive scale, parameters whose current state is
        degenerate (Eq. 12 denominator zero), or a degenerate configuration
        (the image errors do not fix all 6 degrees of freedom: targets
        identical or collinear, zero parameters).
    """
    thetas, current, goal, weights = (np.ascontiguousarray(a) for a in check_solver_inputs(
        thetas, current, goal, weights))
    check_solver_options(thetas, loss, scale)
    # The rank of the image errors, the linear start and the refinement: one compiled pass.
    H, residual, rank = kernels.solver_transform(
        thetas, current, goal, weights, LOSSES.index(loss), float(scale), int(max_iterations),
        float(tolerance), float(restart_px), RANK_TOLERANCE)
    _raise_rank(rank, 'the image errors')
    return H, residual


def check_solver_options(thetas, loss, scale):
    """Raise ``ValueError`` for an unknown loss, a non-positive scale or degenerate ``thetas``.

    Degenerate: Eq. 12's denominator ``1 + c . P / c4`` of a target's current
    state (``thetas`` (n, 2, 36)) is zero (a point in the camera plane).
    """
    if loss not in LOSSES:
        raise ValueError('loss must be one of %s, got %r' % (', '.join(LOSSES), loss))
    try:
        positive = math.isfinite(scale) and scale > 0.0
    except TypeError:
        positive = False
    if not positive:
        raise ValueError('scale must be a positive number of pixels, got %r' % (scale,))
    if _in_camera_plane(np.ascontiguousarray(thetas, dtype=np.float64), PHI_IDENTITY):
        raise ValueError('degenerate parameters: Eq. 12 denominator 1 + c.P / c4 is zero '
                         'in the current state (point in the camera plane)')


@njit('boolean(float64[:, :, ::1], float64[::1])', cache=True)
def _in_camera_plane(thetas, phi):
    """Compiled: whether a target's Eq. 12 denominator ``1 + theta_c . phi`` is (near) zero.

    ``thetas`` (n, 2, 36), ``phi`` (12,) (``phi(I)`` for the current state).
    """
    for i in range(thetas.shape[0]):
        for camera in range(2):
            dot = 0.0
            for k in range(12):
                dot += thetas[i, camera, _C.start + k] * phi[k]
            if abs(1.0 + dot) < 1e-12:
                return True
    return False
