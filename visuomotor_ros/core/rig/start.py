"""The rig model's start from nothing: linear estimates of both cameras and the points.

Every observation is a stereo correspondence of the one rigid camera pair, so
the normalised 8-point algorithm gives F. First (:func:`hand_eye_start`), a
guessed camera ``K0`` (a few focal lengths) makes it an essential matrix, the
left camera's points ``c`` follow by triangulation, and the targets being fixed
in B, ``X_j = R_f (A c + a) + t_f`` is linear in a general 3x3 ``A`` (hand-eye
rotation, scale, and the first-order error of ``K0``), ``a`` and the points,
the FK translations its right-hand side; then RQ of ``K0 [A^-1 | -A^-1 a]``
(and of the right camera through E) into K [R | t]. This sees the motions'
first-order effects, so small slow motions suffice. Failing that, the lifted
projective start (:func:`linear_start`): ``P = T Y``,
``[R_f | t_f] T Y = X_j (t4 . Y)`` linear in T and ``X_j t4^T``, which only
sees their second-order effects (large rotations). The linear steps are
iteratively reweighted. :func:`candidates` lists the starts the model tries,
in order; it keeps the one that refines to the lowest robust residual.
"""

import math

import numpy as np

from visuomotor_ros.core.rig.camera import camera_from_matrix, valid
from visuomotor_ros.core.rig.observability import update_status
from visuomotor_ros.core.rig.solver import CAUCHY, residuals, solve_full

# Focal lengths the hand-eye start guesses, relative to the image's larger side.
FOCAL_GUESSES = (0.5, 1.0, 2.0)
#: The kept start is refined by up to this many more full solves while its robust
#: residual level falls by more than this share each time (:func:`_settle`).
SETTLE_ROUNDS, SETTLE_GAIN = 5, 0.05


def candidates(previous, n, image_side):
    """Return the starts to try, in order: ``[(kind, argument)]``.

    ``'previous'`` (the cameras before a fresh start, if any: right if the
    restart was a misdiagnosis, close after a moderate camera change), then
    ``'hand-eye'`` once per guessed focal length (``FOCAL_GUESSES`` of the
    image's larger side, px), then ``'lifted'`` on every frame, without every
    third frame (three ways) and without either half (subsets of frame
    indices, the first one all ``n`` frames).
    """
    everything = np.arange(n)
    subsets = [everything] + [np.flatnonzero(np.arange(n) % 3 != r) for r in range(3)] + [
        np.arange(n // 2, n), np.arange(n - n // 2)]
    return ([('previous', None)] if previous is not None else []) + [
        ('hand-eye', factor * image_side) for factor in FOCAL_GUESSES] + [
        ('lifted', subset) for subset in subsets]


def null_vector(A, message, group=1, rounds=6, rcond=1e-9):
    """Return the robust unit null vector of rows ``A`` (column-scaled), or raise.

    Iteratively reweighted: each group of ``group`` consecutive rows (one
    observation) is weighted by the Cauchy weight of its algebraic residual
    norm, its scale from the median, so that a few gross outliers (mis-tracked
    targets) do not steer the linear start. ``ValueError(message)`` when the
    null space is numerically more than one-dimensional.
    """
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0.0] = 1.0
    As = A / scale
    weights = np.ones(len(A) // group)
    for _ in range(rounds):
        _, sv, Vt = np.linalg.svd(As * np.repeat(np.sqrt(weights), group)[:, None],
                                  full_matrices=False)
        if len(sv) < A.shape[1] or sv[-2] < rcond * sv[0]:
            raise ValueError(message)
        residual = np.linalg.norm((As @ Vt[-1]).reshape(-1, group), axis=1)
        level = np.median(residual) / 0.6745 + 1e-12 * np.abs(As).max()
        weights = 1.0 / (1.0 + (residual / (CAUCHY * level)) ** 2)
    v = Vt[-1] / scale
    return v / np.linalg.norm(v)


def observations(frames, used, subset):
    """Return the poses (N, 4, 4), target slots (N,) and stereo points (N, 2, 2) of a start.

    The observations of the targets ``used`` in the window's ``frames`` (indices ``subset``).
    """
    slot = {i: n for n, i in enumerate(used)}
    poses, target, xy = [], [], []
    for frame in (frames[f] for f in subset):
        for i, value in zip(frame.ids, frame.xy):
            if int(i) in slot:
                poses.append(frame.pose)
                target.append(slot[int(i)])
                xy.append(value)
    return np.array(poses).reshape(-1, 4, 4), np.array(target, dtype=np.int64), np.array(
        xy).reshape(-1, 2, 2)


def fundamental(xy):
    """Return the normalised 8-point algorithm's ``F, normalisers, x`` of stereo points.

    ``xy`` (N, 2, 2) are the stereo points, ``normalisers`` (2, 3, 3) Hartley's
    similarities of the two images and ``x`` (2, N, 3) the normalised homogeneous
    points, F (3, 3) rank 2 with ``x_R^T F x_L = 0``, unit norm, and ``U`` its left
    singular vectors (the epipole of the right image is ``U[:, 2]``).
    ``ValueError`` when the points do not fix F.
    """
    N = len(xy)
    normalisers, x = [], []
    for c in range(2):
        centre = xy[:, c].mean(axis=0)
        spread = np.sqrt(np.mean(np.sum((xy[:, c] - centre) ** 2, axis=1)))
        if spread < 1e-9:
            raise ValueError('the image points do not move')
        s = math.sqrt(2.0) / spread
        normalisers.append(np.array([[s, 0.0, -s * centre[0]], [0.0, s, -s * centre[1]],
                                     [0.0, 0.0, 1.0]]))
        x.append(np.c_[(xy[:, c] - centre) * s, np.ones(N)])
    xL, xR = x
    rows = (xR[:, :, None] * xL[:, None, :]).reshape(N, 9)
    F = null_vector(rows, 'the stereo correspondences do not fix F (coplanar points)')
    U, sv, Vt = np.linalg.svd(F.reshape(3, 3))
    F = U @ np.diag([sv[0], sv[1], 0.0]) @ Vt
    return F / np.linalg.norm(F), U, np.array(normalisers), np.array(x)


def linear_start(frames, used, subset):
    """Closed-form start: return ([(k, R, t)] * 2, base points (n, 3)) of targets ``used``.

    1. Every observation of the window is a stereo correspondence of one rigid
       pair of cameras (the hand-frame points ``^B E_S(f)^-1 X_j`` fill 3-D space
       as the hand moves): the normalised 8-point algorithm gives F, and with it
       the projective cameras ``[I | 0]``, ``[[e']x F | e']`` and projective points
       ``Y`` (the true points are ``P = T Y`` for an unknown 4x4 T).
    2. The targets are fixed in B: ``[R_f | t_f] T Y = X_j (t4 . Y)`` (t4 the last
       row of T), linear and homogeneous in T and the lifted ``Z_j = X_j t4^T``:
       16 + 12 n unknowns, 3 equations per observation.
    3. ``M_c = P_c T^-1`` and RQ into K [R | t].

    ``subset`` (indices into ``frames``, the window) selects the frames used. The lifting
    only sees the motions' second-order effects (a linear map ``Z_j`` absorbs
    their first-order ones), so it needs large rotations: for small ones see
    :func:`hand_eye_start`.
    """
    poses, target, xy = observations(frames, used, subset)
    N, m = len(poses), len(used)
    if N < 8 or 3 * N < 16 + 12 * m - 1:
        raise ValueError('too few observations (%d) for %d targets' % (N, m))
    F, U, normalisers, x = fundamental(xy)
    e = U[:, 2]  # F^T e = 0
    ex = np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])
    projective = [np.c_[np.eye(3), np.zeros(3)], np.c_[ex @ F, e]]
    A = np.empty((N, 4, 4))
    for c, (P, xc) in enumerate(zip(projective, x)):
        A[:, 2 * c] = xc[:, 0:1] * P[2] - P[0]
        A[:, 2 * c + 1] = xc[:, 1:2] * P[2] - P[1]
    Y = np.linalg.svd(A)[2][:, -1]  # (N, 4), unit norm
    Rf, tf = poses[:, :3, :3], poses[:, :3, 3]
    design = np.zeros((N, 3, 16 + 12 * m))
    design[:, :, :12] = (Rf[:, :, :, None] * Y[:, None, None, :]).reshape(N, 3, 12)
    design[:, :, 12:16] = tf[:, :, None] * Y[:, None, :]
    for i in range(3):
        columns = 16 + 12 * target[:, None] + 4 * i + np.arange(4)
        design[np.arange(N)[:, None], i, columns] = -Y
    v = null_vector(design.reshape(3 * N, -1), 'the hand poses do not fix the rig '
                    '(rotation about fewer than two axes, or pure translation)', group=3)
    T = v[:16].reshape(4, 4)
    Z = v[16:].reshape(m, 3, 4)
    t4 = T[3]
    X = Z @ t4 / (t4 @ t4)
    try:
        T_inverse = np.linalg.inv(T)
    except np.linalg.LinAlgError:
        raise ValueError('the projective-to-metric transform is singular') from None
    cameras = []
    P_S = np.einsum('nji,nj->ni', Rf, X[target] - tf)
    for c in range(2):
        M = np.linalg.solve(normalisers[c], projective[c] @ T_inverse)
        k, R, t = camera_from_matrix(M)
        if not np.all(np.isfinite(k)) or np.mean((P_S @ R.T + t)[:, 2] > 0.0) < 0.5:
            raise ValueError('the linear start puts the targets behind camera %d' % c)
        cameras.append((k, R, t))
    return cameras, X


def hand_eye_start(frames, used, subset, focal, centre):
    """First-order start: return ([(k, R, t)] * 2, base points (n, 3)) of targets ``used``.

    1. A guessed camera ``K0`` (focal length ``focal`` px, the principal point
       at the image centre ``centre`` (2,)) makes F an essential matrix
       ``E = K0^T F K0``: the relative pose ``[R_rl | t_rl]`` of the cameras
       (unit baseline, the decomposition with most points in front of both)
       and, triangulated, the left camera's points ``c`` of every observation
       (:func:`_essential_points`).
    2. The targets are fixed in B: ``X_j = R_f (A c + a) + t_f``, linear in the
       general 3x3 ``A`` (the hand-eye rotation, the baseline's metric scale and
       the first-order error of ``K0``), ``a`` and the points: 12 + 3 n unknowns,
       3 equations per observation, with the metric FK translations as right-hand
       side (iteratively reweighted, Cauchy; :func:`_hand_eye`). Unlike the
       lifting of :func:`linear_start` this sees the motions' first-order
       effects: the hand's translations alone fix ``A``, the rotations ``a``.
    3. ``M_L = K0 [A^-1 | -A^-1 a]``, ``M_R = K0 [R_rl | t_rl] M_L'`` and RQ into
       K [R | t] (K takes up what ``A`` holds of ``K0``'s error).

    ``subset`` (indices into ``frames``, the window) selects the frames used.
    """
    poses, target, xy = observations(frames, used, subset)
    N, m = len(poses), len(used)
    if N < 8 or 3 * N < 12 + 3 * m + 3:
        raise ValueError('too few observations (%d) for %d targets' % (N, m))
    F, _, normalisers, _ = fundamental(xy)
    K0 = np.array([[focal, 0.0, centre[0]], [0.0, focal, centre[1]], [0.0, 0.0, 1.0]])
    R_rl, t_rl, c_points = _essential_points(K0.T @ normalisers[1].T @ F @ normalisers[0] @ K0,
                                             xy, K0)
    A, a, X = _hand_eye(poses, target, c_points, m)
    try:
        A_inverse = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        raise ValueError('the hand-eye transform is singular') from None
    left = np.r_[np.c_[A_inverse, -A_inverse @ a], [[0.0, 0.0, 0.0, 1.0]]]
    cameras = []
    Rf, tf = poses[:, :3, :3], poses[:, :3, 3]
    P_S = np.einsum('nji,nj->ni', Rf, X[target] - tf)
    for c, relative in enumerate((np.c_[np.eye(3), np.zeros(3)], np.c_[R_rl, t_rl])):
        k, R, t = camera_from_matrix(K0 @ relative @ left)
        if not np.all(np.isfinite(k)) or np.mean((P_S @ R.T + t)[:, 2] > 0.0) < 0.5:
            raise ValueError('the hand-eye start puts the targets behind camera %d' % c)
        cameras.append((k, R, t))
    return cameras, X


def _essential_points(E, xy, K0):
    """Return ``R_rl`` (3, 3), ``t_rl`` (3,) of essential matrix E and the left points (N, 3).

    Of E's four decompositions the one with most of the stereo points ``xy``
    (N, 2, 2), triangulated through ``K0``, in front of both cameras;
    ``ValueError`` if fewer than half are.
    """
    N = len(xy)
    U, _, Vt = np.linalg.svd(E)
    U, Vt = U * np.sign(np.linalg.det(U)), Vt * np.sign(np.linalg.det(Vt))
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    n = np.concatenate([xy, np.ones((N, 2, 1))], axis=2) @ np.linalg.inv(K0).T  # rays
    best = None
    for R_rl, t_rl in ((U @ W @ Vt, U[:, 2]), (U @ W @ Vt, -U[:, 2]),
                       (U @ W.T @ Vt, U[:, 2]), (U @ W.T @ Vt, -U[:, 2])):
        projective = [np.c_[np.eye(3), np.zeros(3)], np.c_[R_rl, t_rl]]
        A = np.empty((N, 4, 4))
        for c, P in enumerate(projective):
            A[:, 2 * c] = n[:, c, 0:1] * P[2] - P[0]
            A[:, 2 * c + 1] = n[:, c, 1:2] * P[2] - P[1]
        Y = np.linalg.svd(A)[2][:, -1]
        with np.errstate(divide='ignore', invalid='ignore'):
            c_points = Y[:, :3] / Y[:, 3:]
        front = np.mean((c_points[:, 2] > 0.0) & ((c_points @ R_rl.T + t_rl)[:, 2] > 0.0))
        if best is None or front > best[0]:
            best = (front, R_rl, t_rl, c_points)
    front, R_rl, t_rl, c_points = best
    if not front >= 0.5 or not np.all(np.isfinite(c_points)):
        raise ValueError('the essential matrix puts the targets behind the cameras')
    return R_rl, t_rl, c_points


def _hand_eye(poses, target, c_points, m):
    """Return ``A`` (3, 3), ``a`` (3,) and the base points (m, 3) of ``X_j = R_f (A c + a) + t_f``.

    Iteratively reweighted (Cauchy) least squares over the observations'
    poses (N, 4, 4), target slots (N,) and left-camera points (N, 3);
    ``ValueError`` when the translations do not fix it.
    """
    N = len(poses)
    Rf, tf = poses[:, :3, :3], poses[:, :3, 3]
    design = np.zeros((N, 3, 12 + 3 * m))
    design[:, :, :9] = -(Rf[:, :, :, None] * c_points[:, None, None, :]).reshape(N, 3, 9)
    design[:, :, 9:12] = -Rf
    design[np.arange(N)[:, None], np.arange(3), 12 + 3 * target[:, None] + np.arange(3)] = 1.0
    design = design.reshape(3 * N, -1)
    scale = np.linalg.norm(design, axis=0)
    weights = np.ones(N)
    for _ in range(4):
        root = np.repeat(np.sqrt(weights), 3)[:, None]
        solution, _, rank, _ = np.linalg.lstsq(design / scale * root, tf.ravel() * root[:, 0],
                                               rcond=None)
        if rank < design.shape[1]:
            raise ValueError('the hand poses do not fix the hand-eye transform '
                             '(translation along fewer than three axes)')
        residual = np.linalg.norm((design @ (solution / scale) - tf.ravel()).reshape(N, 3),
                                  axis=1)
        level = np.median(residual) / 0.6745 + 1e-12
        weights = 1.0 / (1.0 + (residual / (CAUCHY * level)) ** 2)
    solution = solution / scale
    return solution[:9].reshape(3, 3), solution[9:12], solution[12:].reshape(m, 3)


def try_start(model):
    """Attempt a start of ``model`` (a collecting :class:`.model.RigModel`); else say why not.

    The candidates (:func:`candidates`), each refined by a full solve: the
    cameras from before a forced fresh start, the first-order hand-eye start on
    every frame once per guessed focal length; if none of them refines to a low
    robust residual level (``max_init_residual_px``, its 90th percentile within
    4x that), the lifted linear start on every frame, and, if that fails or its
    refined level is too high (a mis-tracked target in the window), on the
    subsets. The candidate with the lowest robust residual level on all the
    data is kept and refined while its level still falls (:func:`_settle`); it
    still has to predict new frames before it is observable.
    """
    window, config = model._window, model.config
    used = sorted(i for i, c in window.counts().items() if c >= config.min_init_observations)
    if not used:
        model._monitor.reason = ('collecting: %d frames, no target seen in %d yet'
                                 % (len(window.frames), config.min_init_observations))
        return
    if not model._excited():
        model._monitor.reason = 'collecting: %s' % model._excitation.reason(window.frames, config)
        return
    saved = model.get_state()
    n = len(window.frames)
    best, failure = None, 'no candidate'
    for kind, argument in candidates(model._previous, n, 2.0 * model._half):
        if best is not None and kind == 'lifted':
            break  # a hand-eye start (or the previous cameras) refined well
        try:
            cameras, points = _candidate(model, kind, argument, used)
        except (ValueError, np.linalg.LinAlgError) as error:
            failure = '%s start failed (%s)' % (kind, error)
            continue
        model.set_state(saved)
        level, tail = _refine(model, cameras, points, used)
        if not valid(model._cams):
            failure = '%s start refused (it refined to invalid cameras)' % kind
        elif math.isfinite(level) and level <= config.max_init_residual_px and tail <= 4.0:
            if best is None or level < best[0]:
                best = (level, model.get_state())
            if kind == 'lifted' and len(argument) == n:
                break
        else:
            failure = ('%s start refused (robust residual level %.3g px, 90th '
                       'percentile %.3g x that)' % (kind, level, tail))
    model.set_state(saved if best is None else best[1])
    if best is None:
        model._monitor.reason = 'collecting: %s' % failure
        return
    _settle(model, best)
    model._monitor.refits += 1
    model._monitor.consistency = []
    update_status(model)


def _settle(model, best):
    """Refine the kept start (``best``: level, state) while its robust residual level falls.

    A start far from the cameras (a guessed focal length, no distortion) can
    need several times ``init_iterations`` along a flat valley of the cost:
    stopped early, at a level a few times the noise, it is a wrong model that
    the data may never pull out again. Up to :data:`SETTLE_ROUNDS` more full
    solves, each kept only if its cameras are valid and its level is lower,
    while the level falls by more than :data:`SETTLE_GAIN` each time.
    """
    level = best[0]
    for _ in range(SETTLE_ROUNDS):
        solve_full(model, model.config.init_iterations)
        if not (valid(model._cams) and model._fit.scale < level):
            model.set_state(best[1])
            return
        improved = model._fit.scale < (1.0 - SETTLE_GAIN) * level
        best = (model._fit.scale, model.get_state())
        level = model._fit.scale
        if not improved:
            return


def _candidate(model, kind, argument, used):
    """Return the cameras ``(k, R, t, d)`` and base points (or None) of one start."""
    if kind == 'previous':
        return model._previous, None  # the model before a fresh start
    frames = model._window.frames
    if kind == 'hand-eye':
        start = hand_eye_start(frames, used, np.arange(len(frames)), argument, model._centre)
    else:
        start = linear_start(frames, used, argument)
    ((k0, R0, t0), (k1, R1, t1)), points = start
    return (np.stack([k0, k1]), np.stack([R0, R1]), np.stack([t0, t1]),
            np.zeros((2, 4))), points


def _refine(model, cameras, points, used):
    """Refine a start by a full solve; return its robust level (px) and 90th percentile ratio."""
    model._cams = tuple(np.array(a, dtype=np.float64) for a in cameras)
    window = model._window
    for entry in window.targets.values():
        entry[0] = None
    if points is not None:
        for i, X in zip(used, points):
            window.targets[i][0] = X
    window.triangulate_missing(model._cams)
    model._phase = 'full'
    model._fit.free_distortion = False
    solve_full(model, model.config.init_iterations)
    level = model._fit.scale
    problem = window.problem(model._prior.ids)
    norms = residuals(problem, model._cams, problem.points)
    tail = float(np.percentile(norms, 90)) / level if norms.size else math.inf
    return level, tail
