"""The rig model's robust window solver: Levenberg-Marquardt with a Schur complement.

A bundle adjustment over the window's observations: observation j of frame
f is ``u = pi_c(^B E_S(f)^-1 X_j)`` (:mod:`.camera`) with an unknown base point
``X_j``. A robust (Cauchy, Huber or linear) Levenberg-Marquardt over both
cameras (K 5, pose 6, distortion 4 each) and the base-frame points, the points
eliminated by the Schur complement (every residual involves one point, so the
point blocks are 3x3), warm-started with a few iterations per frame; the
information prior of evicted frames (:mod:`.prior`) joins the normal
equations. Also the mounting fit (a change of ``^S E_C`` shared by both cameras).
"""

import math

import numpy as np

from visuomotor_ros.core.geometry import rotation_from_rotvec
from visuomotor_ros.core.rig.camera import (D_SLICE, K_SLICE, N_CAMERA, normalised, stereo,
                                            T_SLICE, W_SLICE)

HUBER, CAUCHY = 1.345, 2.3849
MEDIAN_NORM = math.sqrt(2.0 * math.log(2.0))  # median of |e| (2-D, unit sigma per axis)


def robust(z, loss):
    """Return (rho (n,), IRLS weight (n,)) of normalised residual norms ``z``."""
    if loss == 'linear':
        return 0.5 * z * z, np.ones_like(z)
    if loss == 'huber':
        small = z <= HUBER
        rho = np.where(small, 0.5 * z * z, HUBER * z - 0.5 * HUBER ** 2)
        return rho, np.where(small, 1.0, HUBER / np.maximum(z, 1e-300))
    q = (z / CAUCHY) ** 2
    return 0.5 * CAUCHY ** 2 * np.log1p(q), 1.0 / (1.0 + q)


def robust_level(norms, floor):
    """Return the robust residual level (px per coordinate) of residual norms, at least floor."""
    return max(float(np.median(norms)) / MEDIAN_NORM, floor)


class Problem:
    """The window's observations, flattened for one solve."""

    def __init__(self, frames, ids, points):
        """Flatten the observations of ``frames`` of the targets ``ids`` (sorted, (T,))."""
        if frames:
            sizes = [len(f.ids) for f in frames]
            all_ids = np.concatenate([f.ids for f in frames])
            all_xy = np.concatenate([f.xy for f in frames])
            all_frames = np.repeat(np.arange(len(frames)), sizes)
        else:
            all_ids, all_xy = np.zeros(0, dtype=np.int64), np.zeros((0, 4))
            all_frames = np.zeros(0, dtype=np.int64)
        slot = np.searchsorted(ids, all_ids)
        held = slot < len(ids)
        held[held] = ids[slot[held]] == all_ids[held]
        self.ids = ids
        self.frame = all_frames[held]
        self.target = slot[held]
        self.xy = all_xy[held]
        poses = np.array([frame.pose for frame in frames]).reshape(-1, 4, 4)
        self.R = poses[self.frame, :3, :3]
        self.t = poses[self.frame, :3, 3]
        self.points = points
        self.onehot = (self.target[None, :] == np.arange(len(ids))[:, None]).astype(np.float64)

    def hand_points(self, points):
        """Hand-frame points (N, 3) of the observations: ``R_f^T (X_j - t_f)``."""
        return np.einsum('nji,nj->ni', self.R, points[self.target] - self.t)


class Fit:
    """How well the estimate fits: residual level and RMS, outliers, camera covariance.

    Attributes
    ----------
    scale : float
        Robust residual level (px per coordinate; inf before the first solve).
    rms : float
        RMS of the window's inlier residuals (px per coordinate).
    outliers : int
        Residuals outside the inlier band of ``rms``.
    covariance : array, shape (30, 30), or None
        Camera covariance (None when ill-conditioned or not estimated).
    condition : float
        Condition number of the scaled camera block of the normal matrix.
    free_distortion : bool
        The distortion is estimated (else frozen).
    """

    def __init__(self):
        self.scale = self.rms = self.condition = math.inf
        self.outliers = 0
        self.covariance = None
        self.free_distortion = False

    def free_mask(self):
        """Free camera parameters (30,) bool."""
        mask = np.ones(N_CAMERA, dtype=bool)
        if not self.free_distortion:
            mask[D_SLICE] = False
        return np.concatenate([mask, mask])

    def set_scale(self, norms, floor):
        """Set the robust residual level of residual norms (N, 2) (unchanged if none)."""
        if norms.size:
            self.scale = robust_level(norms, floor)

    def set_rms(self, norms, floor):
        """Set the reprojection RMS (px per coordinate) of the inliers and the outlier count.

        Inliers: residual norms within ``3 sqrt(2)`` times the robust level (a
        gated-out mis-track in the window would otherwise dominate the RMS).
        """
        if not norms.size:
            self.rms, self.outliers = math.inf, 0
            return
        level = robust_level(norms, floor)
        inliers = norms <= 3.0 * math.sqrt(2.0) * level
        self.outliers = int((~inliers).sum())
        self.rms = float(np.sqrt(np.mean(norms[inliers] ** 2) / 2.0))

    def set_covariance(self, U, V, W, mask, max_condition):
        """Set the camera covariance (30, 30) of normal-equation blocks (None: ill-conditioned).

        The Schur complement's camera block, scaled to unit diagonal for the
        condition number (at most ``max_condition``), inverted and scaled by
        the residual variance ``scale ** 2``.
        """
        try:
            self._set_covariance(schur(U, V, W, 0.0)[0], mask, max_condition)
        except np.linalg.LinAlgError:
            self.covariance, self.condition = None, math.inf

    def _set_covariance(self, S, mask, max_condition):
        diag = np.diag(S)
        full = np.zeros((2 * N_CAMERA, 2 * N_CAMERA))
        if not np.all(diag > 0.0):
            self.condition, self.covariance = math.inf, None
            return
        scale = 1.0 / np.sqrt(diag)
        Ss = S * scale[:, None] * scale[None, :]
        eig = np.linalg.eigvalsh(Ss)
        self.condition = float(eig[-1] / eig[0]) if eig[0] > 0.0 else math.inf
        if not self.condition < max_condition:
            self.covariance = None
            return
        cov = np.linalg.inv(Ss) * scale[:, None] * scale[None, :] * self.scale ** 2
        full[np.ix_(mask, mask)] = cov
        self.covariance = full

    def set_mount_covariance(self, A, R):
        """Camera covariance (30, 30) of the 6-DOF mounting estimate (K, distortion fixed).

        ``A`` (6, 6) is the mounting fit's normal matrix, ``R`` (2, 3, 3) the cameras' rotations.
        """
        try:
            cov6 = np.linalg.inv(A) * self.scale ** 2
        except np.linalg.LinAlgError:
            self.covariance, self.condition = None, math.inf
            return
        d = np.sqrt(np.diag(A))
        self.condition = float(np.linalg.cond(A / d[:, None] / d[None, :]))
        # d(camera) / d(mount): R exp(dw) = exp(R dw) R and t + R dt, so the cameras'
        # left perturbations are R dw and R dt.
        T = np.zeros((2 * N_CAMERA, 6))
        for c in range(2):
            o = c * N_CAMERA
            T[o + 5:o + 8, :3] = R[c]
            T[o + 8:o + 11, 3:] = R[c]
        self.covariance = T @ cov6 @ T.T


def residuals(problem, cams, points):
    """Residual norms (N, 2) per observation and camera."""
    P = problem.hand_points(points)
    error = stereo(cams, P) - problem.xy
    return np.linalg.norm(error.reshape(-1, 2, 2), axis=2)


def robust_cost(norms, scale, loss):
    """Return the robust cost of residual norms at a residual level (px^2)."""
    return scale ** 2 * float(robust(norms / scale, loss)[0].sum())


def normal_equations(problem, cams, points, scale, mask, loss, prior=None):
    """Return (cost, U (p, p), V (T, 3, 3), W (T, p, 3), b_c (p,), b_X (T, 3), norms).

    The robust Gauss-Newton normal equations of the window's observations
    (and of ``prior``, an :class:`~.prior.InformationPrior`, if given), for
    the free camera parameters ``mask``.
    """
    P = problem.hand_points(points)
    n = len(P)
    uv, Jc, Jx = stereo(cams, P, jacobian=True)
    error = uv - problem.xy
    Jx = Jx @ np.swapaxes(problem.R, 1, 2)  # d/dX = d/dP R_f^T
    norms = np.linalg.norm(error.reshape(n, 2, 2), axis=2)
    rho, w = robust(norms / scale, loss)
    cost = scale ** 2 * float(rho.sum())
    w4 = np.repeat(w, 2, axis=1)  # (n, 4)
    wJc = Jc * w4[:, :, None]
    wJx = Jx * w4[:, :, None]
    p = Jc.shape[2]
    U = wJc.reshape(-1, p).T @ Jc.reshape(-1, p)
    b_c = -(wJc.reshape(-1, p).T @ error.ravel())
    G = problem.onehot
    wJct = wJc.transpose(0, 2, 1)
    V = (G @ (wJx.transpose(0, 2, 1) @ Jx).reshape(n, 9)).reshape(-1, 3, 3)
    W = (G @ (wJct @ Jx).reshape(n, -1)).reshape(len(G), -1, 3)
    b_X = -(G @ (wJx.transpose(0, 2, 1) @ error[..., None])[..., 0])
    if prior is not None:
        cost += prior.add_to(problem, cams, points, U, V, W, b_c, b_X)
    return cost, U[np.ix_(mask, mask)], V, W[:, mask], b_c[mask], b_X, norms


def schur(U, V, W, lam):
    """Return the camera block ``U - sum W V^-1 W^T`` (damped by ``lam``) and V^-1."""
    Vd = V + lam * np.einsum('tii->ti', V)[:, :, None] * np.eye(3)
    Vinv = np.linalg.inv(Vd)
    WV = np.einsum('tpi,tij->tpj', W, Vinv)
    S = U - np.einsum('tpj,tqj->pq', WV, W)
    return S, Vinv, WV


def schur_step(U, V, W, b_c, b_X, lam):
    """Solve the damped normal equations by the Schur complement; None if singular."""
    Ud = U + lam * np.diag(np.diag(U))
    try:
        S, Vinv, WV = schur(Ud, V, W, lam)
        rhs = b_c - np.einsum('tpj,tj->p', WV, b_X)
        delta_c = np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        return None
    delta_X = np.einsum('tij,tj->ti', Vinv, b_X - np.einsum('tpi,p->ti', W, delta_c))
    if not (np.all(np.isfinite(delta_c)) and np.all(np.isfinite(delta_X))):
        return None
    return delta_c, delta_X


def apply_step(cams, points, mask, delta_c, delta_X):
    """Return cameras and points moved by a step (the pose by left rotation)."""
    k, R, t, d = (a.copy() for a in cams)
    full = np.zeros(2 * N_CAMERA)
    full[mask] = delta_c
    for c in range(2):
        step = full[c * N_CAMERA:(c + 1) * N_CAMERA]
        k[c] += step[K_SLICE]
        R[c] = rotation_from_rotvec(step[W_SLICE]) @ R[c]
        t[c] += step[T_SLICE]
        d[c] += step[D_SLICE]
    return (k, R, t, d), points + delta_X


class _Iterate:
    """The state of one Levenberg-Marquardt solve (see :func:`solve_window`)."""

    def __init__(self, cams, points):
        self.cams, self.points = cams, points
        self.lam = 1e-4
        self.converged = self.stale = False
        self.norms = self.system = None


def solve_window(problem, cams, fit, prior, loss, floor, max_condition, iterations):
    """Robust Levenberg-Marquardt over both cameras and the window's points.

    ``iterations`` are spread over rounds of up to 10, the residual level
    ``fit.scale`` re-estimated between rounds (stopping once converged and
    the level moved by less than 5 %). Returns the cameras and points (T, 3);
    ``fit`` takes the new level, RMS and camera covariance.
    """
    mask = fit.free_mask()
    fit.set_scale(residuals(problem, cams, problem.points), floor)
    it = _Iterate(cams, problem.points)
    rounds = max(1, iterations // 10)
    per_round = max(1, iterations // rounds)
    for r in range(rounds):
        if r:
            previous = fit.scale
            fit.set_scale(residuals(problem, it.cams, it.points), floor)
            if it.converged and abs(fit.scale / previous - 1.0) < 0.05:
                break
            it.converged = False
        it.system = normal_equations(problem, it.cams, it.points, fit.scale, mask, loss, prior)
        _round(it, problem, fit.scale, mask, loss, prior, per_round, r == rounds - 1)
    _, U, V, W, _, _, system_norms = it.system
    norms = it.norms if it.stale else system_norms
    fit.set_rms(norms, floor)
    fit.set_scale(norms, floor)
    # The normal matrix of the last accepted estimate (its weights at the scale of the
    # round), rescaled to the new residual level.
    fit.set_covariance(U, V, W, mask, max_condition)
    return it.cams, it.points


def _round(it, problem, scale, mask, loss, prior, iterations, last):
    """Run one round of damped iterations at a fixed residual level (updates ``it``)."""
    for iteration in range(iterations):
        cost, U, V, W, b_c, b_X, _ = it.system
        step = schur_step(U, V, W, b_c, b_X, it.lam)
        if step is None:
            it.lam *= 10.0
            continue
        new_cams, new_points = apply_step(it.cams, it.points, mask, *step)
        new_norms = residuals(problem, new_cams, new_points)
        new_cost = (robust_cost(new_norms, scale, loss)
                    + (prior.cost(problem, new_cams, new_points) if prior is not None else 0.0))
        if np.isfinite(new_cost) and new_cost <= cost:
            it.cams, it.points, it.norms = new_cams, new_points, new_norms
            it.lam = max(it.lam / 10.0, 1e-9)
            # Converged, or the last iteration: the normal matrix of the previous
            # estimate serves the covariance (it differs by one small step).
            it.stale = True
            if cost - new_cost <= 1e-4 * cost:
                it.converged = True
                return
            if last and iteration == iterations - 1:
                return
            it.system = normal_equations(problem, it.cams, it.points, scale, mask, loss, prior)
            it.stale = False
        else:
            it.lam *= 10.0
            if it.lam > 1e8:
                return


def fit_mount(problem, cams, loss, floor, iterations):
    """Return (R (2, 3, 3), t (2, 3), normal matrix (6, 6)) of the mounting fit.

    Robust Gauss-Newton on the mounting change shared by both cameras (K,
    distortion and the base-frame points fixed): ``^C E_S <- ^C E_S D`` for
    both cameras with ``D = (exp(dw), dt)``, i.e. ``^S E_C <- G ^S E_C`` with
    ``G = D^-1``. ``cams`` are left unchanged.
    """
    R, t = cams[1].copy(), cams[2].copy()
    points = problem.points
    cams = (cams[0], R, t, cams[3])
    scale = robust_level(residuals(problem, cams, points), floor)
    A = np.zeros((6, 6))
    for _ in range(iterations):
        P = problem.hand_points(points)
        n = len(P)
        uv, JP = stereo(cams, P, jacobian='point')
        error = uv - problem.xy
        J = np.concatenate([np.cross(P[:, None, :], JP), JP], axis=2)
        norms = np.linalg.norm(error.reshape(n, 2, 2), axis=2)
        w = np.repeat(robust(norms / scale, loss)[1], 2, axis=1)
        A = np.einsum('nki,nk,nkj->ij', J, w, J)
        b = -np.einsum('nki,nk,nk->i', J, w, error)
        try:
            step = np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(6), b)
        except np.linalg.LinAlgError:
            break
        D = rotation_from_rotvec(step[:3])
        for c in range(2):
            t[c] = R[c] @ step[3:] + t[c]
            R[c] = R[c] @ D
        if np.abs(step).max() < 1e-13:
            break
    return R, t, A


# ------------------------------------------------------------ on the rig model
def solve_full(model, iterations):
    """Refine ``model``'s cameras and window points (:func:`solve_window`).

    The distortion is freed once the image coverage fixes it (``min_distortion_radius``).
    """
    problem = model._window.problem(model._prior.ids)
    if not len(problem.xy):
        return
    if not model._fit.free_distortion and _coverage_allows_distortion(model, problem):
        model._fit.free_distortion = True
    c = model.config
    model._cams, points = solve_window(problem, model._cams, model._fit, model._prior, c.loss,
                                       c.min_scale_px, c.max_condition, iterations)
    for i, X in zip(problem.ids, points):
        model._window.targets[int(i)][0] = X


def _coverage_allows_distortion(model, problem):
    """Return whether the image coverage fixes the distortion (90th percentile radius)."""
    if not model.config.distortion or not len(problem.xy):
        return False
    radius = np.linalg.norm(normalised(model._cams, problem.xy), axis=2)
    return bool(np.percentile(radius, 90) >= model.config.min_distortion_radius)


def solve_mount(model, iterations):
    """Fit the mounting change on ``model``'s window (:func:`fit_mount`) and apply it."""
    problem = model._window.problem(model._prior.ids)
    if not len(problem.xy):
        return
    floor = model.config.min_scale_px
    R, t, A = fit_mount(problem, model._cams, model.config.loss, floor, iterations)
    k, R0, t0, d = model._cams
    D_R = R0[0].T @ R[0]
    t_D = R0[0].T @ (t[0] - t0[0])
    model._cams = (k, R, t, d)
    model._prior.move(D_R, t_D)
    norms = residuals(problem, model._cams, problem.points)
    model._fit.set_scale(norms, floor)
    model._fit.set_rms(norms, floor)
    model._fit.set_mount_covariance(A, R)
