"""One frame's states rated by the rig model in one compiled pass (the learner's way out).

The learner node answers every features message with the parameters of each
target's state (Eq. 11 through the rig model's cameras, in ``hybrid``
carried through the image residual field), the rig model's predicted pixel
deviation of each, and each target's residual to where the model images its
point at the frame's hand pose (the mis-tracking check of
``core.consistency``). :func:`rate` does all three for n states in one call
of :func:`_rate`, which runs the package's compiled kernels in turn (the
field's correction, offset and Jacobian, triangulation, the lens maps, the
pixel deviation and the projection) on arrays it holds, then :func:`_theta`
(the product ``A_c M_c``, Eq. 11 and the carry through the field): a frame
pays a handful of Python calls instead of some fifty small ones. Both are
compiled when this module is imported (``cache=True``), never inside a
frame, and compute nothing of their own beyond the reprojection's ``R^T (X
- t)``, the residuals' largest coordinate and ``A_c M_c``
(:func:`_lens_cameras`; :func:`.camera.parameters` forms it with numpy's
matmul, so theta is the same to rounding, not bit for bit).
"""

import numpy as np
from numba import njit

from visuomotor_ros.core.residual import (_field_correct, _field_jacobian, _field_offsets,
                                          _through_field)
from visuomotor_ros.core.rig.camera import _local_affines, _parameters, _stereo, _triangulate
from visuomotor_ros.core.rig.observability import _sigma_of

#: What :func:`_rate` computes (bits of its ``what``): the parameters, the pixel deviation,
#: the tracking residuals.
THETA, SIGMA, RESIDUALS = 1, 2, 4
#: The field as :func:`_rate` takes it: none (mode ``rig``), given as arrays, or its fit.
NO_FIELD, FIELD_GIVEN, FIELD_FIT = 0, 1, 2
#: Triangulation's Gauss-Newton iterations and the field's correction iterations, as the
#: rig model (``camera.triangulate``) and the field (``ImageResidual.correct``) use them.
TRIANGULATION_ITERATIONS, CORRECTION_ITERATIONS = 10, 3

_NO_FIT = (np.zeros((2, 1, 2)), np.zeros((2, 1, 1)), np.zeros(2), 1, 1.0, 1.0, 1.0)
_NO_COVARIANCE = np.zeros((30, 30))
_NO_POINTS, _NO_KNOWN, _NO_POSE = np.zeros((0, 3)), np.zeros(0, dtype=bool), np.eye(4)
_NO_OFFSET, _NO_JACOBIAN = np.zeros((0, 4)), np.zeros((0, 2, 2, 2))


@njit(cache=True, error_model='numpy')
def _residuals(k, R, t, d, model, X, known, pose):
    """Return each known target's largest residual (n,) of ``model`` to its point's image.

    The points ``X`` (n, 3) are in the base frame, ``pose`` the hand pose;
    NaN where ``known`` is False or the image is not finite.
    """
    n = model.shape[0]
    residuals = np.full(n, np.nan)
    count = 0
    for i in range(n):
        count += known[i]
    Q = np.empty((count, 3))
    slot = 0
    for i in range(n):
        if known[i]:
            for j in range(3):                         # R^T (X - t)
                Q[slot, j] = ((X[i, 0] - pose[0, 3]) * pose[0, j]
                              + (X[i, 1] - pose[1, 3]) * pose[1, j]
                              + (X[i, 2] - pose[2, 3]) * pose[2, j])
            slot += 1
    uv = _stereo(k, R, t, d, Q, 0)[0]
    slot = 0
    for i in range(n):
        if known[i]:
            finite = True
            largest = 0.0
            for j in range(4):
                finite = finite and np.isfinite(uv[slot, j])
                largest = max(largest, abs(model[i, j] - uv[slot, j]))
            if finite:
                residuals[i] = largest
            slot += 1
    return residuals


@njit('Tuple((float64[:, :, :, ::1], float64[:, ::1], boolean[::1], float64[:, ::1], '
      'float64[:, ::1], float64[:, :, :, ::1], float64[:, ::1], float64[::1]))('
      'float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1], '
      'float64[:, ::1], float64[:, :, ::1], '
      'float64[:, :, ::1], float64[:, :, ::1], float64[::1], int64, float64, float64, float64, '
      'int64, float64[:, ::1], float64[:, ::1], float64[:, :, :, ::1], '
      'float64[:, ::1], float64[:, ::1], boolean[::1], float64[:, ::1], int64)',
      cache=True, error_model='numpy')
def _rate(k, R, t, d, covariance, references, coef, inverse, s2, columns, width, u_max, v_max,
          field, model, offset, G, states, X, known, pose, what):
    """Compiled part of :func:`rate`: the points and field of theta, sigma, residuals.

    ``k, R, t, d``: the cameras; ``covariance`` (30, 30) and ``references``
    (m, 4, 4): the pixel deviation's (:func:`.observability.sigma_of`);
    ``coef .. v_max``: the field's fit (``field == FIELD_FIT``); ``model``,
    ``offset``, ``G``: the states in the model's image, the field's offset and
    Jacobian there (``field == FIELD_GIVEN``; ``model`` is the states with
    ``NO_FIELD``); ``X`` (n, 3), ``known`` (n,): the targets' base-frame
    points; ``pose``: the hand pose; ``what``: bits of :data:`THETA`,
    :data:`SIGMA`, :data:`RESIDUALS`.

    Returns the lens maps ``A_c`` (2, n, 3, 3) at the triangulated model
    states P (n, 3) and whether valid (n,) (for Eq. 11, :func:`_theta`), the
    model states, offset and Jacobian (for the carry through the field),
    sigma (n, 2) (inf where not asked for) and the residuals (n,) (NaN).
    """
    n = states.shape[0]
    P, ok = np.zeros((n, 3)), np.zeros(n, dtype=np.bool_)
    A = np.zeros((2, n, 3, 3))
    sigma = np.full((n, 2), np.inf)
    residuals = np.full(n, np.nan)
    if field == FIELD_FIT:
        model = _field_correct(states, coef, inverse, s2, columns, width, u_max, v_max,
                               CORRECTION_ITERATIONS)
    if what & THETA:
        P, ok = _triangulate(k, R, t, d, model, TRIANGULATION_ITERATIONS)
        A = _local_affines(k, R, t, d, P)
        if field == FIELD_FIT:
            offset = _field_offsets(model, coef, inverse, s2, columns, width, u_max, v_max)
            G = _field_jacobian(model, coef, inverse, s2, columns, width, u_max, v_max,
                                0.1 * width)
    if what & SIGMA:
        Ps, oks = _triangulate(k, R, t, d, states, TRIANGULATION_ITERATIONS)
        sigma = _sigma_of(k, R, t, d, covariance, references, Ps, oks)
    if what & RESIDUALS:
        residuals = _residuals(k, R, t, d, model, X, known, pose)
    return A, P, ok, model, offset, G, sigma, residuals


@njit(inline='always')
def _confidence(theta, sigma, coverage):
    """Return sigma_px (n, 2) (inf where theta (n, 2, 36) is not finite) and the value (n,)."""
    n = theta.shape[0]
    sigma_px = np.full((n, 2), np.inf)
    value = np.empty(n)
    for i in range(n):
        if np.all(np.isfinite(theta[i])):
            sigma_px[i, 0], sigma_px[i, 1] = sigma[i, 0], sigma[i, 1]
        v0 = coverage / (1.0 + sigma_px[i, 0] * sigma_px[i, 0])
        v1 = coverage / (1.0 + sigma_px[i, 1] * sigma_px[i, 1])
        value[i] = v0 if (v0 <= v1 or v0 != v0) else v1       # np.min: NaN propagates
    return sigma_px, value


@njit(inline='always')
def _lens_cameras(A, k, R, t):
    """Return ``A_c M_c`` (2, n, 3, 4): the lens maps A (2, n, 3, 3) times ``K_c [R_c | t_c]``.

    :func:`.camera.pinhole`'s ``M_c`` of the cameras ``k`` (2, 5), ``R`` (2,
    3, 3), ``t`` (2, 3), formed here: its numpy form (a cached ``einsum``,
    then ``matmul``) cost a cold learner more than all of :func:`_rate`.
    """
    n = A.shape[1]
    AM = np.empty((2, n, 3, 4))
    M = np.empty((3, 4))
    for c in range(2):
        K = ((k[c, 0], k[c, 2], k[c, 3]), (0.0, k[c, 1], k[c, 4]), (0.0, 0.0, 1.0))
        for r in range(3):
            for j in range(4):
                M[r, j] = 0.0
                for m in range(3):
                    M[r, j] += K[r][m] * (R[c, m, j] if j < 3 else t[c, m])
        for i in range(n):
            for r in range(3):
                for j in range(4):
                    total = 0.0
                    for m in range(3):
                        total += A[c, i, r, m] * M[m, j]
                    AM[c, i, r, j] = total
    return AM


@njit('Tuple((float64[:, :, ::1], float64[:, ::1], float64[::1]))(float64[:, :, :, ::1], '
      'float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1], boolean[::1], '
      'int64, float64[:, ::1], float64[:, ::1], float64[:, :, :, ::1], float64[:, ::1], '
      'float64)', cache=True, error_model='numpy')
def _theta(A, k, R, t, P, ok, field, model, offset, G, sigma, coverage):
    """Compiled end of :func:`rate`: theta (n, 2, 36), sigma_px (n, 2), value (n,).

    :func:`.camera.parameters`' Eq. 11 (``camera._parameters``) of ``A_c
    M_c`` (:func:`_lens_cameras` of the lens maps A and the cameras ``k, R,
    t``) at P, NaN where a state does not triangulate (``ok``),
    then (``field`` not ``NO_FIELD``) the carry through the field
    (:func:`.residual.parameters_through_field`); ``sigma_px`` is ``sigma``
    (n, 2), inf where theta is not finite, and ``value = min_c coverage / (1
    + sigma_px^2)``, the confidence's.
    """
    theta = _parameters(_lens_cameras(A, k, R, t), P)[0]
    n = P.shape[0]
    for i in range(n):
        if not ok[i]:
            theta[i] = np.nan
    if field != NO_FIELD:
        theta = _through_field(theta, model, offset, G)
    sigma_px, value = _confidence(theta, sigma, coverage)
    return theta, sigma_px, value


def rate(model, states, field=None, ids=None, pose=None, rating=True, coverage=1.0):
    """Return the rig model's rating of stereo states (n, 4): theta, sigma_px, value, residuals.

    Parameters
    ----------
    model : RigModel
    states : array, shape (n, 4)
        Finite stereo states (px), checked by the caller.
    field : residual.ImageResidual, optional
        The image residual field (mode ``hybrid``): the states are corrected
        to the model's image (``x_m + delta(x_m) = state``) and the parameters
        carried through the field's local affine map
        (:func:`.residual.parameters_through_field`).
    ids : array of int, shape (n,), optional
        With ``pose``: the targets' ids, for their residuals.
    pose : array, shape (4, 4), optional
        The checked hand pose ``^B E_S`` of the states.
    rating : bool
        False: the residuals alone (theta NaN, sigma_px inf, value 0).
    coverage : float
        The confidence's coverage of both cameras (``RigLearner.coverage``).

    Returns
    -------
    theta : array, shape (n, 2, 36)
        :func:`.model.parameters_or_nan` of the corrected states
        (through the field): NaN where a state has none.
    sigma_px : array, shape (n, 2)
        :meth:`RigModel.sigma_px` of the states; inf where theta is not finite.
    value : array, shape (n,)
        The confidence, ``min_c coverage / (1 + sigma_px^2)``.
    residuals : array, shape (n,)
        Each target's largest absolute residual (px) of its corrected state to
        the model's image of its point at ``pose``
        (:func:`core.consistency.tracking_residuals`); NaN for a target without
        a point, and for all without ``pose`` or before the model is observable.
    """
    states = np.ascontiguousarray(states, dtype=np.float64)
    n = len(states)
    what = 0
    if rating and model.initialised:
        what |= THETA
        if model._fit.covariance is not None:
            what |= SIGMA
    X, known, pose = _points_of(model, ids, pose, n)
    if len(known):
        what |= RESIDUALS
    fit, mode, seen, offset, G = _field_inputs(field, states, what & THETA)
    cams = model._cams
    k, R, t, d = (np.ascontiguousarray(a, dtype=np.float64) for a in cams)
    covariance = model._fit.covariance if what & SIGMA else _NO_COVARIANCE
    A, P, ok, seen, offset, G, sigma, residuals = _rate(
        k, R, t, d, np.ascontiguousarray(covariance, dtype=np.float64), model._references,
        *fit, mode, seen, offset, G, states, X, known, pose, what)
    if not what & THETA:
        return np.full((n, 2, 36), np.nan), sigma, np.zeros(n), residuals   # sigma: inf
    theta, sigma_px, value = _theta(A, k, R, t, P, ok, mode, seen, offset, G, sigma,
                                    float(coverage))
    return theta, sigma_px, value, residuals


def _points_of(model, ids, pose, n):
    """Return the targets' points (n, 3), which are known (n,) and the pose, for the residuals.

    Without ``pose``, or before the model is observable: no points (shapes (0,
    3), (0,)) and no pose.
    """
    if pose is None or not (model.initialised and model.observable):
        return _NO_POINTS, _NO_KNOWN, _NO_POSE
    X, known = np.zeros((n, 3)), np.zeros(n, dtype=bool)
    targets = model._window.targets
    for slot, i in enumerate(ids):
        point = targets.get(int(i), (None,))[0]
        if point is not None:
            X[slot], known[slot] = point, True
    return X, known, np.ascontiguousarray(pose, dtype=np.float64)


def _field_inputs(field, states, theta):
    """Return the field's part of :func:`_rate`: fit, its mode, states, offset and Jacobian.

    A fitted field (``kernel_fit``) is evaluated inside the kernel; any other
    corrects the states here, and (``theta``) gives its offset and Jacobian
    there; no field: the states as they are.
    """
    if field is None:
        return _NO_FIT, NO_FIELD, states, _NO_OFFSET, _NO_JACOBIAN
    fit = field.kernel_fit()
    if fit is not None:
        return fit, FIELD_FIT, states, _NO_OFFSET, _NO_JACOBIAN
    seen = np.ascontiguousarray(field.correct(states))
    if not theta:
        return _NO_FIT, FIELD_GIVEN, seen, _NO_OFFSET, _NO_JACOBIAN
    return (_NO_FIT, FIELD_GIVEN, seen, np.ascontiguousarray(field.offset(seen)),
            np.ascontiguousarray(field.jacobian(seen)))
