"""When the rig model can be trusted: excitation, predicted pixel std, the verdict.

Observability is judged strictly: frames, rotation about two axes, the
conditioning of the camera block of the normal matrix, the predicted pixel
standard deviation at reference motions, and the consistency of the model's
predictions of newly arriving frames (:mod:`.change`).
"""

import math

import numpy as np
from numba import njit

from visuomotor_ros.core import visuomotor
from visuomotor_ros.core.geometry import rotation_angle
from visuomotor_ros.core.rig.camera import _project_one, _solve3, N_CAMERA


def reference_transforms():
    """Return the reference motions of ``learner`` as 4x4 transforms (12, 4, 4)."""
    phi = visuomotor.reference_motions()
    H = np.zeros((len(phi), 4, 4))
    H[:, :3, :3] = phi[:, :9].reshape(-1, 3, 3).transpose(0, 2, 1)
    H[:, :3, 3] = phi[:, 9:]
    H[:, 3, 3] = 1.0
    return H


class Excitation:
    """The spread of the hand's orientations: the window's and the evicted frames'.

    Attributes
    ----------
    reference : array, shape (3, 3), or None
        The orientation the rotation vectors are taken from (the first one seen).
    sums : array, shape (13,)
        Of the evicted frames: count, sum of rotation vectors, sum of their outer products.
    """

    def __init__(self):
        self.clear()

    def clear(self):
        """Forget the evicted frames and the reference orientation."""
        self.sums = np.zeros(13)  # count, sum of rotation vectors, sum of outer products
        self.reference = None

    def vectors(self, frames):
        """Return the frames' rotation vectors, (n, 3), of hand orientations (reference frame)."""
        if self.reference is None:
            self.reference = frames[0].pose[:3, :3].copy()
        R = np.einsum('ji,njk->nik', self.reference,
                      np.array([f.pose[:3, :3] for f in frames]))
        angle = rotation_angle(R)[:, None]
        axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                         R[:, 1, 0] - R[:, 0, 1]], axis=1)
        sine = np.linalg.norm(axis, axis=1, keepdims=True)
        # Rotation vectors (log map) for angles below pi; near pi the axis is noisy
        # but the spread it measures only needs to be coarse.
        return axis * np.where(sine > 1e-12, angle / np.maximum(sine, 1e-300), 0.5)

    def add(self, frame):
        """Count an evicted frame's orientation."""
        v = self.vectors([frame])[0]
        self.sums += np.concatenate([[1.0], v, np.outer(v, v).ravel()])

    def spread(self, frames):
        """Return the second principal spread, rad RMS, of the hand's rotation vectors.

        Over the window's ``frames`` and the evicted frames counted by :meth:`add`.
        """
        if len(frames) < 2:
            return 0.0
        vectors = self.vectors(frames)
        count = len(vectors) + self.sums[0]
        mean = (vectors.sum(axis=0) + self.sums[1:4]) / count
        scatter = vectors.T @ vectors + self.sums[4:].reshape(3, 3)
        scatter = scatter / count - np.outer(mean, mean)
        return float(math.sqrt(max(np.linalg.eigvalsh(scatter)[1], 0.0)))

    def excited(self, frames, config):
        """Return whether the window has enough frames and rotation about two axes."""
        return (len(frames) >= config.min_frames
                and self.spread(frames) >= config.min_rotation)

    def reason(self, frames, config):
        """Return why the window is not excited (see :meth:`excited`)."""
        if len(frames) < config.min_frames:
            return '%d frames in the window, need %d' % (len(frames), config.min_frames)
        return ('rotation about fewer than two axes (second rotation spread %.3g rad < %.3g)'
                % (self.spread(frames), config.min_rotation))


@njit('float64[:, ::1](float64[:, ::1], float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1], float64[:, ::1], float64[:, :, ::1], float64[:, ::1], boolean[::1])',
      cache=True, error_model='numpy')
def _sigma_of(k, R, t, d, covariance, references, P, ok):
    """Compiled :func:`sigma_of` of contiguous cameras, points (n, 3) and motions (m, 4, 4)."""
    n, m, p = P.shape[0], references.shape[0], 2 * N_CAMERA
    sigma = np.full((n, 2), np.inf)
    uv, Jt, JP = np.empty(4), np.zeros((4, p)), np.zeros((4, 3))
    Jq, JQ = np.zeros((4, p)), np.zeros((4, 3))
    N, g, x = np.empty((3, 3)), np.empty(3), np.empty(3)
    dP = np.empty((3, p))           # d P / d cameras: the point moving with the cameras
    B, total, row = np.empty((4, 3)), np.empty(p), np.empty(p)
    Q = np.empty(3)
    for i in range(n):
        if not ok[i]:
            continue
        for c in range(2):
            _project_one(k, R, t, d, c, P[i], c, uv, Jt, JP, 2)
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for r in range(4):
                    acc += JP[r, a] * JP[r, b]
                N[a, b] = acc + (1e-12 if a == b else 0.0)
        good = True
        for j in range(p):                          # dP = -(JP^T JP + 1e-12 I)^-1 JP^T Jt
            for a in range(3):
                acc = 0.0
                for r in range(4):
                    acc += JP[r, a] * Jt[r, j]
                g[a] = -acc
            good = good and _solve3(N, g, x)
            dP[0, j], dP[1, j], dP[2, j] = x[0], x[1], x[2]
        if not good:
            continue
        variance = np.zeros(2)
        for h in range(m):
            H = references[h]
            for a in range(3):
                Q[a] = H[a, 0] * P[i, 0] + H[a, 1] * P[i, 1] + H[a, 2] * P[i, 2] + H[a, 3]
            for c in range(2):
                _project_one(k, R, t, d, c, Q, c, uv, Jq, JQ, 2)
            for r in range(4):
                for a in range(3):
                    B[r, a] = JQ[r, 0] * H[0, a] + JQ[r, 1] * H[1, a] + JQ[r, 2] * H[2, a]
            for r in range(4):
                for j in range(p):
                    total[j] = Jq[r, j] + B[r, 0] * dP[0, j] + B[r, 1] * dP[1, j] \
                        + B[r, 2] * dP[2, j]
                for j in range(p):
                    acc = 0.0
                    for a in range(p):
                        acc += total[a] * covariance[a, j]
                    row[j] = acc
                acc = 0.0
                for j in range(p):
                    acc += row[j] * total[j]
                variance[r // 2] += max(acc, 0.0)
        sigma[i, 0] = np.sqrt(variance[0] / (2 * m))
        sigma[i, 1] = np.sqrt(variance[1] / (2 * m))
    return sigma


def sigma_of(cams, covariance, references, P, ok=None):
    """Return the predicted pixel std (n, 2) of hand points P (n, 3) at the reference motions.

    The camera covariance (30, 30) propagated to the predictions of the
    reference motions ``references`` (m, 4, 4) of each point (RMS over them),
    the point moving with the cameras as triangulation would move it; inf
    where ``ok`` (n,) is false. Compiled, per point: ``dP = -(J_P^T J_P +
    1e-12 I)^-1 J_P^T J_cam`` at P, then at each motion's point ``Q = H P``
    the prediction's Jacobian ``J_cam(Q) + J_P(Q) R_H dP`` and its variance
    under the covariance.
    """
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    ok = np.ones(len(P), dtype=bool) if ok is None else np.ascontiguousarray(ok, dtype=bool)
    k, R, t, d = (np.ascontiguousarray(a, dtype=np.float64) for a in cams)
    return _sigma_of(k, R, t, d, np.ascontiguousarray(covariance, dtype=np.float64),
                     np.ascontiguousarray(references, dtype=np.float64), P, ok)


def verdict(config, relax, monitor, fit, unexcited, sigma):
    """Return (observable, reason, sigma_px) of an initialised model.

    In order: no frame of most targets jumping (``monitor``, a
    :class:`.change.Monitor`), excitation (``unexcited()``: why not, or ''),
    a well-conditioned camera covariance (``fit``, a :class:`.solver.Fit`),
    the predicted pixel std (``sigma()``, worst over the latest states) and
    the consistency of new frames; the sigma and consistency thresholds
    relaxed by ``relax``. Callables are called only when reached.
    """
    if monitor.unexplained:
        return False, ('most targets jumped, not as a mounting change would move them '
                       '(%d frame(s); a camera change restarts after %d)'
                       % (monitor.unexplained, config.persist_frames)), math.inf
    if monitor.explained:
        return False, ('most targets jumped as a mounting change would move them (%d '
                       'frame(s); an alarm after %d)'
                       % (monitor.explained, config.confirm_frames)), math.inf
    reason = unexcited()
    if reason:
        return False, reason, math.inf
    if fit.covariance is None:
        return False, ('normal matrix ill-conditioned (condition %.3g >= %.3g)'
                       % (fit.condition, config.max_condition)), math.inf
    worst = sigma()
    if not worst <= relax * config.max_sigma_px:
        return False, ('predicted pixel std %.3g px > %.3g px'
                       % (worst, relax * config.max_sigma_px)), worst
    history = monitor.consistency
    if len(history) < config.consistency_frames:
        return False, ('consistency: %d of %d new frames predicted so far'
                       % (len(history), config.consistency_frames)), worst
    if max(history) > relax * config.consistency_gate:
        return False, ('inconsistent: new frames predicted at %.3g x the residual level '
                       '(gate %.3g)' % (max(history), relax * config.consistency_gate)), worst
    return True, '', worst


def update_status(model):
    """Decide whether ``model`` (a RigModel) is observable, and why not (:func:`verdict`).

    Once observable, the sigma and consistency thresholds are relaxed by
    ``hysteresis`` so that one unusual state or frame does not make the
    verdict flicker; the structural conditions are not relaxed.
    """
    m = model._monitor
    relax = model.config.hysteresis if m.observable else 1.0
    m.observable, m.sigma = False, math.inf
    if model._phase == 'collecting':
        return
    frames = model._window.frames

    def unexcited():
        if model._phase == 'full' and not model._excited():
            return model._excitation.reason(frames, model.config)
        return ''

    def sigma():
        P = model._window.latest_points(model._prior.ids)
        s = sigma_of(model._cams, model._fit.covariance, model._references, P)
        return float(s.max()) if s.size else math.inf
    m.observable, m.reason, m.sigma = verdict(model.config, relax, m, model._fit, unexcited,
                                              sigma)
    m.trusted = m.trusted or m.observable
