"""A global model of the stereo rig in the hand frame, learned online (under Eqs. 3-12).

Eq. 11 makes every state's 36 parameters a function of two things only: the
camera matrix ``M = K ^C E_S`` (3x4, hand frame S to pixels) and the state's
point P in S. :class:`RigModel` learns both cameras of a rigidly held stereo
rig, with lens distortion, from nothing but the tracked stereo features
``{id: (Lx, Ly, Rx, Ry)}`` and the forward-kinematics hand poses ``^B E_S``.

Model, per camera c (as ``cv2.projectPoints``)::

    P_C = ^C E_S P,  x_n = (P_C[0], P_C[1]) / P_C[2],  x_d = distort(x_n),
    u = K [x_d; 1],  K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]],
    distort: OpenCV plumb_bob with (k1, k2, p1, p2).

The targets are fixed in the base frame B between frames, so observation j of
frame f is ``u = pi_c(^B E_S(f)^-1 X_j)`` with an unknown base point ``X_j``.
The estimator is a sliding-window bundle adjustment:

- a bounded window of frames (the most recent ones plus keyframes kept for
  their diversity of hand poses) and a bounded set of targets (least recently
  seen evicted first);
- a robust (Cauchy, Huber or linear) Levenberg-Marquardt over both cameras
  (K 5, pose 6, distortion 4 each) and the base-frame points, the points
  eliminated by the Schur complement; warm-started, a few iterations per frame;
- a linear start: per camera, the lifted DLT of ``u ~ M (^B E_S)^-1 X_j``, which
  is linear in M and in the products ``X_j m_r^T`` (m_r the rows of M's first
  three columns), then RQ of M into K [R | t];
- change detection on the innovations of all targets (normalised by the
  window's own robust residual level): an alarm drops the frames before the
  change, estimates the mounting change G shared by both cameras
  (``^S E_C <- G ^S E_C``, points fixed in B), then everything.

With K [R | t] and metric FK translations the model has no gauge freedom left
(M's scale and sign are fixed by ``K[2, 2] = 1`` and ``det R = +1``); the
distortion is frozen while the image coverage cannot fix it. Observability is
judged strictly: frames, rotation about two axes, the conditioning of the
camera block of the normal matrix, the predicted pixel standard deviation at
reference motions, and the consistency of the model's predictions of newly
arriving frames.
"""

from dataclasses import dataclass, fields
import math

import numpy as np

from visuomotor_ros.core import learner, visuomotor
from visuomotor_ros.core.geometry import (check_finite, check_transform, check_transforms,
                                          invert_transform, rotation_angle,
                                          rotation_from_rotvec, rotvec_from_rotation)

LOSSES = ('linear', 'huber', 'cauchy')
PHASES = ('collecting', 'mount', 'full')
N_CAMERA = 15  # fx, fy, skew, cx, cy, rotation (3), translation (3), k1, k2, p1, p2
_K, _W, _T, _D = slice(0, 5), slice(5, 8), slice(8, 11), slice(11, 15)
_HUBER, _CAUCHY = 1.345, 2.3849
_MEDIAN_NORM = math.sqrt(2.0 * math.log(2.0))  # median of |e| (2-D, unit sigma per axis)
FORMAT_VERSION = 1


@dataclass(frozen=True)
class RigConfig:
    """Configuration of :class:`RigModel`; every field is validated.

    Attributes
    ----------
    image_size : tuple of 2 int
        Image width and height (px): the pixel normalisation of the linear start.
    window : int
        Frames kept in the bundle adjustment's window.
    recent : int
        Of those, the most recent frames always kept; the others are keyframes,
        the most redundant one (nearest hand pose) evicted first.
    max_targets : int
        Targets held; the least recently seen one is evicted beyond it.
    loss : str
        Robust loss of the residuals: ``'linear'``, ``'huber'`` or ``'cauchy'``.
    distortion : bool
        Model k1, k2, p1, p2 per camera (else pinhole).
    max_sigma_px : float
        Observability: the predicted pixel std at the reference motions must
        stay below this (px).
    change_threshold : float
        A target's innovation RMS above this many times the window's robust
        residual level "jumps"; more than half of the known targets (at least
        two) jumping in one frame is a change alarm, one jumping alone is gated.
    seed : int
        Kept for reproducibility of any randomised choice (none yet).
    iterations : int
        Levenberg-Marquardt iterations per frame.
    init_iterations : int
        Iterations of a full solve at (re)initialisation.
    min_frames : int
        Frames the window needs before the model may be observable.
    min_init_observations : int
        Observations a target needs to enter the linear start (its 27 lifted
        unknowns per camera need at least 14 frames).
    min_rotation : float
        Observability: the second singular value of the window's rotation
        vectors (rad, RMS over frames) must reach this: rotation about at
        least two axes.
    max_condition : float
        Observability: condition number of the camera block of the normal
        matrix, scaled to unit diagonal.
    consistency_frames : int
        The last this many frames' innovations must be consistent.
    consistency_gate : float
        Consistent: innovation RMS below this many times the residual level.
    persist_frames : int
        A target jumping alone for this many consecutive frames has moved: it is
        re-initialised.
    min_scale_px : float
        Floor of the robust residual level (px).
    min_distortion_radius : float
        The distortion is estimated only once the 90th percentile of the
        observations' normalised image radius reaches this (else frozen).
    max_init_residual_px : float
        A linear start whose refined robust residual level exceeds this (px) is refused.
    excitation_length : float
        Length (m) weighing translation against rotation (rad) in the pose
        distance that chooses keyframes.
    hysteresis : float
        Once observable, ``max_sigma_px`` and ``consistency_gate`` are relaxed
        by this factor (>= 1) for staying observable.
    prior_decay : float
        A frame evicted from the window is not lost: its observations,
        linearised, join an information prior on the cameras and points (the
        recursive information form of the window), which is multiplied by this
        factor at every eviction (memory ``1 / (1 - prior_decay)`` frames; 0:
        a plain sliding window).
    """

    image_size: tuple = (640, 480)
    window: int = 40
    recent: int = 10
    max_targets: int = 16
    loss: str = 'cauchy'
    distortion: bool = True
    max_sigma_px: float = 0.25
    change_threshold: float = 12.0
    seed: int = 0
    iterations: int = 2
    init_iterations: int = 60
    min_frames: int = 8
    min_init_observations: int = 5
    min_rotation: float = 0.03
    max_condition: float = 1e12
    consistency_frames: int = 3
    consistency_gate: float = 5.0
    persist_frames: int = 3
    min_scale_px: float = 0.02
    min_distortion_radius: float = 0.15
    max_init_residual_px: float = 1.0
    excitation_length: float = 0.1
    hysteresis: float = 2.0
    prior_decay: float = 0.995

    def __post_init__(self):
        """Validate every field; raise ``ValueError`` naming the bad one."""
        try:
            size = tuple(int(v) for v in self.image_size)
        except (TypeError, ValueError):
            raise ValueError('image_size must be (width, height) > 0') from None
        object.__setattr__(self, 'image_size', size)
        if len(size) != 2 or min(size) <= 0:
            raise ValueError('image_size must be (width, height) > 0')
        numbers = [f.name for f in fields(self)
                   if f.name not in ('image_size', 'loss', 'distortion')]
        for name in numbers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                 np.floating)):
                raise ValueError('invalid rig setting %s = %r (not a number)' % (name, value))
            if not math.isfinite(value):
                raise ValueError('invalid rig setting %s = %r (not finite)' % (name, value))
        checks = [
            ('window', self.window >= 3),
            ('recent', 1 <= self.recent <= self.window),
            ('max_targets', self.max_targets >= 1),
            ('loss', self.loss in LOSSES),
            ('distortion', isinstance(self.distortion, (bool, np.bool_))),
            ('max_sigma_px', self.max_sigma_px > 0.0),
            ('change_threshold', self.change_threshold > 1.0),
            ('iterations', self.iterations >= 1),
            ('init_iterations', self.init_iterations >= 1),
            ('min_frames', 2 <= self.min_frames <= self.window),
            ('min_init_observations', 2 <= self.min_init_observations <= self.window),
            ('min_rotation', self.min_rotation >= 0.0),
            ('max_condition', self.max_condition > 1.0),
            ('consistency_frames', self.consistency_frames >= 1),
            ('consistency_gate', self.consistency_gate > 1.0),
            ('persist_frames', self.persist_frames >= 1),
            ('min_scale_px', self.min_scale_px > 0.0),
            ('min_distortion_radius', self.min_distortion_radius >= 0.0),
            ('max_init_residual_px', self.max_init_residual_px > 0.0),
            ('excitation_length', self.excitation_length > 0.0),
            ('hysteresis', self.hysteresis >= 1.0),
            ('prior_decay', 0.0 <= self.prior_decay <= 1.0),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError('invalid rig setting %s = %r' % (name, getattr(self, name)))


@dataclass(frozen=True)
class RigStep:
    """What :meth:`RigModel.observe` did with one frame.

    Attributes
    ----------
    accepted : bool
        The frame entered the window (at least one target used).
    rows : int
        Residual rows it added (4 per target used).
    rejected_ids : tuple of int
        Targets gated out of this frame (their innovation jumped alone).
    innovation_px : float
        RMS (px) of the known targets' innovations under the model before the
        frame (0.0 when nothing could be predicted).
    alarm : bool
        The frame raised a change alarm.
    """

    accepted: bool
    rows: int
    rejected_ids: tuple
    innovation_px: float
    alarm: bool


@dataclass(frozen=True)
class RigStatus:
    """The rig model's state, for ``/diagnostics``.

    Attributes
    ----------
    observable : bool
        The data fix the model: its parameters and predictions may be used.
    reason : str
        Why not (empty when observable).
    frames : int
        Frames in the window.
    rows : int
        Residual rows in the window.
    reprojection_rms_px : float
        RMS of the window's residuals (px; inf before the start).
    sigma_px : float
        Predicted pixel std at the reference motions, worst target and camera
        (px; inf when not initialised or ill-conditioned).
    alarms : int
        Change alarms raised.
    refits : int
        Full solves from a fresh start (initialisations and re-estimations after an alarm).
    phase : str
        ``'collecting'`` (no model yet), ``'mount'`` (re-estimating the mounting
        after an alarm) or ``'full'``.
    targets : int
        Targets held.
    scale_px : float
        Robust residual level (px per coordinate).
    condition : float
        Condition number of the scaled camera block of the normal matrix.
    distortion_free : bool
        The distortion is being estimated (else frozen).
    frames_seen : int
        Frames given to :meth:`RigModel.observe` (refused ones excluded).
    rejected : int
        Target observations gated so far.
    reinitialised : int
        Targets re-initialised after jumping persistently.
    restarts : int
        Starts abandoned because the model kept mispredicting new frames.
    """

    observable: bool
    reason: str
    frames: int
    rows: int
    reprojection_rms_px: float
    sigma_px: float
    alarms: int
    refits: int
    phase: str = 'collecting'
    targets: int = 0
    scale_px: float = math.inf
    condition: float = math.inf
    distortion_free: bool = False
    frames_seen: int = 0
    rejected: int = 0
    reinitialised: int = 0
    restarts: int = 0


# ---------------------------------------------------------------- projection
def distort(x, d, jacobian=True):
    """Return plumb_bob-distorted normalised points and the Jacobians.

    Parameters
    ----------
    x : array, shape (..., n, 2)
        Undistorted normalised coordinates.
    d : array, shape (..., 4)
        ``(k1, k2, p1, p2)`` (a leading camera axis broadcasts against x's).
    jacobian : bool
        Also return the derivatives.

    Returns
    -------
    xd : array, shape (..., n, 2)
    J_x : array, shape (..., n, 2, 2)
        ``d xd / d x`` (only with ``jacobian``).
    J_d : array, shape (..., n, 2, 4)
        ``d xd / d (k1, k2, p1, p2)`` (only with ``jacobian``).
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
        y, J_x, _ = distort(x, d)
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
    jacobian : bool
        Also return the derivatives.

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
        With respect to P (only with ``jacobian``).
    """
    RP = P @ np.swapaxes(R, -1, -2)
    Pc = RP + t[..., None, :]
    z = Pc[..., 2]
    xn = Pc[..., :2] / z[..., None]
    fx, fy, s, cx, cy = (k[..., i, None] for i in range(5))
    if not jacobian:
        xd = distort(xn, d, jacobian=False)
        uv = np.empty_like(xd)
        uv[..., 0] = fx * xd[..., 0] + s * xd[..., 1] + cx
        uv[..., 1] = fy * xd[..., 1] + cy
        return uv, z
    xd, J_x, J_d = distort(xn, d)
    uv = np.empty_like(xd)
    uv[..., 0] = fx * xd[..., 0] + s * xd[..., 1] + cx
    uv[..., 1] = fy * xd[..., 1] + cy
    K2 = np.zeros(k.shape[:-1] + (2, 2))
    K2[..., 0, 0], K2[..., 0, 1], K2[..., 1, 1] = k[..., 0], k[..., 2], k[..., 1]
    K2 = K2[..., None, :, :]
    inverse_z = 1.0 / z
    J_proj = np.zeros(z.shape + (2, 3))  # d xn / d Pc
    J_proj[..., 0, 0] = inverse_z
    J_proj[..., 1, 1] = inverse_z
    J_proj[..., :, 2] = -xn * inverse_z[..., None]
    J_Pc = (K2 @ J_x) @ J_proj  # d uv / d Pc
    J = np.zeros(z.shape + (2, N_CAMERA))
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
    J[..., :, _T] = J_Pc
    J[..., :, _D] = K2 @ J_d
    return uv, z, J, J_Pc @ R[..., None, :, :]


def _rq(A):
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
    K, R = _rq(M[:, :3])
    t = np.linalg.solve(K, M[:, 3])
    K = K / K[2, 2]
    return np.array([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]]), R, t


def _robust(z, loss):
    """Return (rho (n,), IRLS weight (n,)) of normalised residual norms ``z``."""
    if loss == 'linear':
        return 0.5 * z * z, np.ones_like(z)
    if loss == 'huber':
        small = z <= _HUBER
        rho = np.where(small, 0.5 * z * z, _HUBER * z - 0.5 * _HUBER ** 2)
        return rho, np.where(small, 1.0, _HUBER / np.maximum(z, 1e-300))
    q = (z / _CAUCHY) ** 2
    return 0.5 * _CAUCHY ** 2 * np.log1p(q), 1.0 / (1.0 + q)


def _null_vector(A, message, group=1, rounds=6, rcond=1e-9):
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
        weights = 1.0 / (1.0 + (residual / (_CAUCHY * level)) ** 2)
    v = Vt[-1] / scale
    return v / np.linalg.norm(v)


def _reference_transforms():
    """Return the reference motions of ``learner`` as 4x4 transforms (12, 4, 4)."""
    phi = learner._reference_motions()
    H = np.zeros((len(phi), 4, 4))
    H[:, :3, :3] = phi[:, :9].reshape(-1, 3, 3).transpose(0, 2, 1)
    H[:, :3, 3] = phi[:, 9:]
    H[:, 3, 3] = 1.0
    return H


class _Frame:
    """One frame of the window: its serial number, hand pose, target ids and points."""

    __slots__ = ('serial', 'pose', 'ids', 'xy')

    def __init__(self, serial, pose, ids, xy):
        self.serial, self.pose, self.ids, self.xy = serial, pose, ids, xy


class _Problem:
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


class RigModel:
    """Online estimator of a stereo rig in the hand frame (two cameras with distortion).

    Parameters
    ----------
    config : RigConfig, optional
    **settings
        Fields of :class:`RigConfig`, as a shortcut.
    """

    def __init__(self, config=None, **settings):
        if config is None:
            config = RigConfig(**settings)
        elif settings:
            raise ValueError('pass either a RigConfig or settings, not both')
        if not isinstance(config, RigConfig):
            raise ValueError('config must be a RigConfig')
        self.config = config
        width, height = config.image_size
        self._centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
        self._half = max(width, height) / 2.0
        self._references = _reference_transforms()
        self.reset()

    def reset(self):
        """Forget everything (cameras, window, targets, counters)."""
        self._k = np.zeros((2, 5))
        self._R = np.tile(np.eye(3), (2, 1, 1))
        self._t = np.zeros((2, 3))
        self._d = np.zeros((2, 4))
        self._phase = 'collecting'
        self._frames = []
        self._targets = {}  # id -> [point (3,) or None, last_seen, jumps]
        self._serial = 0
        self._scale = math.inf
        self._rms = math.inf
        self._free_distortion = False
        self._covariance = None
        self._condition = math.inf
        self._sigma = math.inf
        self._consistency = []
        self._alarms = 0
        self._refits = 0
        self._rejected = 0
        self._reinitialised = 0
        self._restarts = 0
        self._inconsistent = 0
        self._trusted = False
        self._reason = 'collecting: no frames yet'
        self._observable = False
        self._clear_prior()

    # ------------------------------------------------------------------ observe
    def observe(self, features, pose):
        """Learn from one frame.

        Parameters
        ----------
        features : mapping
            ``{target_id: (Lx, Ly, Rx, Ry)}``, pixels.
        pose : array, shape (4, 4)
            Hand pose ``^B E_S`` from forward kinematics.

        Returns
        -------
        RigStep

        Raises
        ------
        ValueError
            On bad features or a non-rigid pose; the model is then unchanged.
        """
        ids, xy = learner.check_features(features)
        pose = check_transform(pose, 'pose')
        if np.abs(pose[:3, 3]).max() > 1e3 or np.abs(xy).max(initial=0.0) > 1e6:
            raise ValueError('pose translation (m) or features (px) out of range')
        self._serial += 1
        if not len(ids):
            return RigStep(False, 0, (), 0.0, False)
        keep = np.ones(len(ids), dtype=bool)
        innovation, alarm = 0.0, False
        if self._phase != 'collecting':
            innovation, jumped, known = self._innovations(ids, xy, pose)
            n_known, n_jumped = int(known.sum()), int(jumped.sum())
            if not self._trusted:
                jumped[:] = False  # no model to judge by yet: the robust solve decides
            elif n_jumped >= 2 and 2 * n_jumped > n_known:
                alarm = True
                self._change()
            if not alarm:
                for i, j, k in zip(ids, jumped, known):
                    if k:
                        entry = self._targets[int(i)]
                        entry[2] = entry[2] + 1 if j else 0
                keep = ~jumped
                moved = [int(i) for i in ids[jumped]
                         if self._targets[int(i)][2] >= self.config.persist_frames]
                for i in moved:
                    self._forget_target(i)
                    self._reinitialised += 1
                keep |= np.isin(ids, moved)
                if n_known - int(jumped.sum()) > 0:
                    self._check_consistency(innovation / self._level())
        rejected = tuple(int(i) for i in ids[~keep])
        self._rejected += len(rejected)
        ids, xy = ids[keep], xy[keep]
        if not len(ids):
            return RigStep(False, 0, rejected, innovation, alarm)
        used = self._add_frame(ids, xy, pose)
        if self._phase == 'collecting':
            self._try_start()
        elif self._phase == 'mount':
            self._solve_mount(10 if alarm else self.config.iterations)
            if self._excited():
                self._phase = 'full'
                self._refits += 1
                self._solve_full(self.config.init_iterations)
        else:
            self._solve_full(self.config.iterations)
        self._update_status()
        return RigStep(True, 4 * used, rejected, float(innovation), alarm)

    def _check_consistency(self, ratio):
        """Record a frame's innovation ratio; start again if the model keeps mispredicting.

        A model that mispredicts new frames (beyond the consistency gate) for
        ``consistency_frames`` frames in a row before it was ever observable (4x
        as many once it was) without a change alarm is wrong: a bad start or a
        drift. It goes back to collecting and is started again from the window.
        """
        self._consistency.append(ratio)
        del self._consistency[:-self.config.consistency_frames]
        self._inconsistent = self._inconsistent + 1 if ratio > self.config.consistency_gate else 0
        limit = self.config.consistency_frames * (4 if self._trusted else 1)
        if self._inconsistent >= limit:
            self._phase = 'collecting'
            self._consistency = []
            self._inconsistent = 0
            self._trusted = False
            self._restarts += 1
            self._clear_prior()

    def _level(self):
        """Return the residual level that normalises innovations (px)."""
        return max(self._scale, self.config.min_scale_px)

    def _innovations(self, ids, xy, pose):
        """Return (RMS innovation (px), jumped (n,) bool, known (n,) bool) of a new frame."""
        known = np.array([self._targets.get(int(i), [None])[0] is not None for i in ids])
        jumped = np.zeros(len(ids), dtype=bool)
        if not known.any():
            return 0.0, jumped, known
        X = np.array([self._targets[int(i)][0] for i in ids[known]])
        P = (X - pose[:3, 3]) @ pose[:3, :3]
        predicted = self._project_both(P)
        error = predicted - xy[known]
        per_target = np.sqrt(np.mean(error ** 2, axis=1))
        jumped[known] = per_target > self.config.change_threshold * self._level()
        ok = ~jumped[known]
        innovation = float(np.sqrt(np.mean(per_target[ok] ** 2))) if ok.any() else float(
            np.sqrt(np.mean(per_target ** 2)))
        return innovation, jumped, known

    def _change(self):
        """Raise a change alarm: drop the frames before it, re-estimate the mounting first."""
        self._alarms += 1
        self._frames = []
        self._consistency = []
        self._inconsistent = 0
        self._prior_forget_poses()
        for entry in self._targets.values():
            entry[2] = 0
        self._phase = 'mount'

    def _forget_target(self, i):
        """Drop target ``i``'s point and its observations from the window and the prior."""
        self._prior_drop(i)
        self._targets[i][0] = None
        self._targets[i][2] = 0
        for frame in self._frames:
            mask = frame.ids != i
            if not mask.all():
                frame.ids, frame.xy = frame.ids[mask], frame.xy[mask]
        self._frames = [f for f in self._frames if len(f.ids)]

    def _add_frame(self, ids, xy, pose):
        """Enter the frame in the window, new targets in the table (LRU beyond the cap)."""
        present = set(int(i) for i in ids)
        for i in ids:
            i = int(i)
            if i not in self._targets:
                candidates = [(e[1], t) for t, e in self._targets.items() if t not in present]
                if len(self._targets) >= self.config.max_targets:
                    if not candidates:
                        continue
                    oldest = min(candidates)[1]
                    self._forget_target(oldest)
                    del self._targets[oldest]
                self._targets[i] = [None, self._serial, 0]
            self._targets[i][1] = self._serial
        held = np.array([int(i) in self._targets for i in ids], dtype=bool)
        ids, xy = ids[held], xy[held]
        self._frames.append(_Frame(self._serial, pose, ids, xy))
        if len(self._frames) > self.config.window:
            self._evict()
        if self._phase != 'collecting':
            new = [n for n, i in enumerate(ids) if self._targets[int(i)][0] is None]
            if new:
                P, ok = self._triangulate(xy[new])
                for n, p, good in zip(new, P, ok):
                    if good:
                        self._targets[int(ids[n])][0] = pose[:3, :3] @ p + pose[:3, 3]
        return len(ids)

    def _evict(self):
        """Drop the keyframe whose hand pose is nearest another frame's (most redundant)."""
        old = self._frames[:len(self._frames) - self.config.recent]
        poses = np.array([f.pose for f in self._frames])
        R = poses[:, :3, :3]
        relative = np.einsum('aji,bjk->abik', R[:len(old)], R)
        angle = rotation_angle(relative)
        shift = np.linalg.norm(poses[:len(old), None, :3, 3] - poses[None, :, :3, 3], axis=-1)
        distance = angle + shift / self.config.excitation_length
        distance[np.arange(len(old)), np.arange(len(old))] = np.inf
        index = int(np.argmin(distance.min(axis=1)))
        if self._phase != 'collecting':
            self._absorb(self._frames[index])
        del self._frames[index]

    # --------------------------------------------------------------- the start
    def _try_start(self):
        """Attempt the linear start and a full solve; stay collecting if it fails.

        The start uses every frame first; if that fails or its refined robust
        residual level is too high (a mis-tracked target in the window), it is
        retried without every third frame (three ways) and without either half,
        and the candidate with the lowest robust cost on all the data is kept.
        """
        counts = {}
        for frame in self._frames:
            for i in frame.ids:
                counts[int(i)] = counts.get(int(i), 0) + 1
        used = sorted(i for i, c in counts.items() if c >= self.config.min_init_observations)
        if not used:
            self._reason = ('collecting: %d frames, no target seen in %d yet'
                            % (len(self._frames), self.config.min_init_observations))
            return
        if not self._excited():
            self._reason = 'collecting: %s' % self._excitation_reason()
            return
        saved = self.get_state()
        n = len(self._frames)
        subsets = [np.arange(n)] + [np.flatnonzero(np.arange(n) % 3 != r) for r in range(3)] + [
            np.arange(n // 2, n), np.arange(n - n // 2)]
        best, failure = None, 'no candidate'
        for number, subset in enumerate(subsets):
            try:
                cameras, points = self._linear_start(used, subset)
            except (ValueError, np.linalg.LinAlgError) as error:
                failure = 'linear start failed (%s)' % error
                continue
            self.set_state(saved)
            for c in range(2):
                self._k[c], self._R[c], self._t[c] = cameras[c]
            self._d[:] = 0.0
            for i, X in zip(used, points):
                self._targets[i][0] = X
            self._triangulate_missing()
            self._phase = 'full'
            self._free_distortion = False
            self._solve_full(self.config.init_iterations)
            level = self._scale
            norms = self._residuals(self._problem(), (self._k, self._R, self._t, self._d),
                                    self._problem().points)
            tail = float(np.percentile(norms, 90)) / level if norms.size else math.inf
            if (math.isfinite(level) and level <= self.config.max_init_residual_px
                    and tail <= 4.0):
                if best is None or level < best[0]:
                    best = (level, self.get_state())
                if number == 0:
                    break
            else:
                failure = ('linear start refused (robust residual level %.3g px, 90th '
                           'percentile %.3g x that)' % (level, tail))
        self.set_state(saved if best is None else best[1])
        if best is None:
            self._reason = 'collecting: %s' % failure
            return
        self._refits += 1
        self._consistency = []
        self._update_status()

    def _linear_start(self, used, subset):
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

        ``subset`` (indices into the window) selects the frames used.
        """
        slot = {i: n for n, i in enumerate(used)}
        poses, target, xy = [], [], []
        for frame in (self._frames[f] for f in subset):
            for i, value in zip(frame.ids, frame.xy):
                if int(i) in slot:
                    poses.append(frame.pose)
                    target.append(slot[int(i)])
                    xy.append(value)
        poses, target = np.array(poses), np.array(target)
        xy = np.array(xy).reshape(-1, 2, 2)
        N, m = len(poses), len(used)
        if N < 8 or 3 * N < 16 + 12 * m - 1:
            raise ValueError('too few observations (%d) for %d targets' % (N, m))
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
        F = _null_vector(rows, 'the stereo correspondences do not fix F (coplanar points)')
        U, sv, Vt = np.linalg.svd(F.reshape(3, 3))
        F = U @ np.diag([sv[0], sv[1], 0.0]) @ Vt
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
        v = _null_vector(design.reshape(3 * N, -1), 'the hand poses do not fix the rig '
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

    def _triangulate_missing(self):
        """Give every window target without a point one, from its latest observation."""
        for frame in reversed(self._frames):
            for i, value in zip(frame.ids, frame.xy):
                entry = self._targets[int(i)]
                if entry[0] is None:
                    P, ok = self._triangulate(value[None])
                    if ok[0]:
                        entry[0] = frame.pose[:3, :3] @ P[0] + frame.pose[:3, 3]

    # ---------------------------------------------------------------- solving
    def _problem(self):
        """Return the window's observations of targets with points."""
        ids = np.array(sorted(i for i, e in self._targets.items() if e[0] is not None),
                       dtype=np.int64)
        points = np.array([self._targets[int(i)][0] for i in ids]).reshape(-1, 3)
        problem = _Problem(self._frames, ids, points)
        seen = (problem.onehot.sum(axis=1) > 0) | np.isin(ids, self._prior_ids)
        if not seen.all():
            problem = _Problem(self._frames, ids[seen], points[seen])
        return problem

    def _stereo(self, P, cams=None, jacobian=False):
        """Return the stereo points (n, 4) of hand-frame points P (n, 3) under both cameras.

        With ``jacobian`` also the derivatives (n, 4, 30) with respect to both
        cameras' parameters (block diagonal) and (n, 4, 3) with respect to P.
        """
        k, R, t, d = (self._k, self._R, self._t, self._d) if cams is None else cams
        out = project(k, R, t, d, P, jacobian)
        n = len(P)
        uv = out[0].transpose(1, 0, 2).reshape(n, 4)
        if not jacobian:
            return uv
        J, JP = out[2], out[3]
        Jc = np.zeros((n, 4, 2 * N_CAMERA))
        Jc[:, :2, :N_CAMERA] = J[0]
        Jc[:, 2:, N_CAMERA:] = J[1]
        return uv, Jc, JP.transpose(1, 0, 2, 3).reshape(n, 4, 3)

    def _project_both(self, P, k=None, R=None, t=None, d=None):
        """Return the stereo points (n, 4) of hand-frame points P (n, 3) under the cameras."""
        return self._stereo(P, None if k is None else (k, R, t, d))

    def _residuals(self, problem, cams, points):
        """Residual norms (N, 2) per observation and camera."""
        P = problem.hand_points(points)
        error = self._project_both(P, *cams) - problem.xy
        return np.linalg.norm(error.reshape(-1, 2, 2), axis=2)

    def _cost(self, norms, scale):
        return scale ** 2 * float(_robust(norms / scale, self.config.loss)[0].sum())

    def _free_mask(self):
        """Free camera parameters (30,) bool."""
        mask = np.ones(N_CAMERA, dtype=bool)
        if not self._free_distortion:
            mask[_D] = False
        return np.concatenate([mask, mask])

    def _coverage_allows_distortion(self, problem):
        """Return whether the image coverage fixes the distortion (90th percentile radius)."""
        if not self.config.distortion or not len(problem.xy):
            return False
        radius = np.linalg.norm(self._normalised(problem.xy), axis=2)
        return bool(np.percentile(radius, 90) >= self.config.min_distortion_radius)

    def _set_scale(self, norms):
        if norms.size:
            self._scale = max(float(np.median(norms)) / _MEDIAN_NORM, self.config.min_scale_px)

    def _normal_equations(self, problem, cams, points, scale, mask, prior=True):
        """Return (cost, U (p, p), V (T, 3, 3), W (T, p, 3), b_c (p,), b_X (T, 3), norms).

        The robust Gauss-Newton normal equations of the window's observations
        (and of the prior, with ``prior``), for the free camera parameters ``mask``.
        """
        k, R, t, d = cams
        P = problem.hand_points(points)
        n = len(P)
        uv, Jc, Jx = self._stereo(P, cams, jacobian=True)
        error = uv - problem.xy
        Jx = Jx @ np.swapaxes(problem.R, 1, 2)  # d/dX = d/dP R_f^T
        norms = np.linalg.norm(error.reshape(n, 2, 2), axis=2)
        rho, w = _robust(norms / scale, self.config.loss)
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
        if prior:
            cost += self._add_prior(problem, cams, points, U, V, W, b_c, b_X)
        return cost, U[np.ix_(mask, mask)], V, W[:, mask], b_c[mask], b_X, norms

    # ------------------------------------------------------ the information prior
    def _clear_prior(self):
        """Forget the information of evicted frames (and their rotation spread)."""
        self._prior_ids = np.zeros(0, dtype=np.int64)
        self._prior_H = np.zeros((2 * N_CAMERA, 2 * N_CAMERA))
        self._prior_g = np.zeros(2 * N_CAMERA)
        self._prior_cams = (self._k.copy(), self._R.copy(), self._t.copy(), self._d.copy())
        self._prior_points = np.zeros((0, 3))
        self._excitation = np.zeros(13)  # count, sum of rotation vectors, sum of outer products
        self._rotation_reference = None

    def _prior_delta(self, cams, points_by_id):
        """Return the tangent step (30 + 3 m,) from the prior's linearisation point."""
        k0, R0, t0, d0 = self._prior_cams
        k, R, t, d = cams
        delta = np.empty(2 * N_CAMERA + 3 * len(self._prior_ids))
        for c in range(2):
            o = c * N_CAMERA
            delta[o:o + 5] = k[c] - k0[c]
            delta[o + 5:o + 8] = rotvec_from_rotation(R[c] @ R0[c].T)
            delta[o + 8:o + 11] = t[c] - t0[c]
            delta[o + 11:o + 15] = d[c] - d0[c]
        delta[2 * N_CAMERA:] = (points_by_id - self._prior_points).ravel()
        return delta

    def _prior_slots(self, problem):
        """Return the problem's target slots (m,) of the prior's targets."""
        return np.searchsorted(problem.ids, self._prior_ids)

    def _prior_cost(self, problem, cams, points):
        """Return the prior's cost ``g . delta + delta^T H delta / 2`` at an estimate."""
        if not self._prior_H.any():
            return 0.0
        delta = self._prior_delta(cams, points[self._prior_slots(problem)])
        return float(self._prior_g @ delta + 0.5 * delta @ self._prior_H @ delta)

    def _add_prior(self, problem, cams, points, U, V, W, b_c, b_X):
        """Add the prior's terms to the full normal equations in place; return its cost."""
        if not self._prior_H.any():
            return 0.0
        slots = self._prior_slots(problem)
        delta = self._prior_delta(cams, points[slots])
        H = self._prior_H
        gradient = self._prior_g + H @ delta
        c = 2 * N_CAMERA
        U += H[:c, :c]
        b_c -= gradient[:c]
        for n, j in enumerate(slots):
            block = slice(c + 3 * n, c + 3 * n + 3)
            V[j] += H[block, block]
            W[j] += H[:c, block]
            b_X[j] -= gradient[block]
        return float(self._prior_g @ delta + 0.5 * delta @ H @ delta)

    def _absorb(self, frame):
        """Fold an evicted frame's linearised observations into the prior (then decay it).

        The frame's factors are linearised at the current estimate with the
        current robust weights; the old prior is moved to the same
        linearisation point first (its gradient re-evaluated there). Every
        residual involves one target, so the prior's point blocks stay block
        diagonal and it fits the Schur complement as the window's data do.
        """
        ids = np.array(sorted(int(i) for i in frame.ids if self._targets[int(i)][0] is not None),
                       dtype=np.int64)
        if not len(ids) or not math.isfinite(self._scale):
            return
        cams = (self._k, self._R, self._t, self._d)
        points = np.array([self._targets[int(i)][0] for i in ids])
        problem = _Problem([frame], ids, points)
        _, U, V, W, b_c, b_X, _ = self._normal_equations(
            problem, cams, points, self._scale, np.ones(2 * N_CAMERA, dtype=bool), prior=False)
        union = np.union1d(self._prior_ids, ids)
        c = 2 * N_CAMERA
        size = c + 3 * len(union)
        H, g = np.zeros((size, size)), np.zeros(size)
        old = np.searchsorted(union, self._prior_ids)
        index = np.concatenate([np.arange(c)]
                               + [c + 3 * j + np.arange(3) for j in old]).astype(int)
        if self._prior_H.any():
            current = np.array([self._targets[int(i)][0] for i in self._prior_ids]).reshape(-1, 3)
            delta = self._prior_delta(cams, current)
            H[np.ix_(index, index)] = self._prior_H
            g[index] = self._prior_g + self._prior_H @ delta
        H[:c, :c] += U
        g[:c] -= b_c
        for n, j in enumerate(np.searchsorted(union, ids)):
            block = slice(c + 3 * j, c + 3 * j + 3)
            H[block, block] += V[n]
            H[:c, block] += W[n]
            H[block, :c] += W[n].T
            g[block] -= b_X[n]
        decay = self.config.prior_decay
        self._prior_H, self._prior_g, self._prior_ids = decay * H, decay * g, union
        self._prior_cams = tuple(a.copy() for a in cams)
        self._prior_points = np.array([self._targets[int(i)][0] for i in union])
        v = self._rotation_vectors([frame])[0]
        self._excitation += np.concatenate([[1.0], v, np.outer(v, v).ravel()])

    def _prior_forget_poses(self):
        """Marginalise the camera poses out of the prior (a mounting change moved them).

        What the evicted frames said about K, the distortion and the targets'
        base-frame points stays valid after a change of the mounting.
        """
        self._excitation = np.zeros(13)
        self._rotation_reference = None
        if not self._prior_H.any():
            return
        pose = np.concatenate([o + np.arange(5, 11) for o in (0, N_CAMERA)])
        keep = np.setdiff1d(np.arange(len(self._prior_g)), pose)
        H, g = self._prior_H, self._prior_g
        inverse = np.linalg.pinv(H[np.ix_(pose, pose)])
        Hab = H[np.ix_(keep, pose)]
        reduced_H = H[np.ix_(keep, keep)] - Hab @ inverse @ Hab.T
        reduced_g = g[keep] - Hab @ inverse @ g[pose]
        self._prior_H = np.zeros_like(H)
        self._prior_g = np.zeros_like(g)
        self._prior_H[np.ix_(keep, keep)] = reduced_H
        self._prior_g[keep] = reduced_g

    def _prior_drop(self, i):
        """Marginalise target ``i``'s point out of the prior (Schur complement)."""
        where = np.flatnonzero(self._prior_ids == i)
        if not len(where):
            return
        c = 2 * N_CAMERA
        drop = c + 3 * int(where[0]) + np.arange(3)
        keep = np.setdiff1d(np.arange(len(self._prior_g)), drop)
        H, g = self._prior_H, self._prior_g
        Hbb = H[np.ix_(drop, drop)]
        inverse = np.linalg.pinv(Hbb)
        Hab = H[np.ix_(keep, drop)]
        self._prior_H = H[np.ix_(keep, keep)] - Hab @ inverse @ Hab.T
        self._prior_g = g[keep] - Hab @ inverse @ g[drop]
        self._prior_ids = np.delete(self._prior_ids, where[0])
        self._prior_points = np.delete(self._prior_points, where[0], axis=0)

    def _apply(self, cams, points, mask, delta_c, delta_X):
        """Return cameras and points moved by a step (the pose by left rotation)."""
        k, R, t, d = (a.copy() for a in cams)
        full = np.zeros(2 * N_CAMERA)
        full[mask] = delta_c
        for c in range(2):
            step = full[c * N_CAMERA:(c + 1) * N_CAMERA]
            k[c] += step[_K]
            R[c] = rotation_from_rotvec(step[_W]) @ R[c]
            t[c] += step[_T]
            d[c] += step[_D]
        return (k, R, t, d), points + delta_X

    def _solve_full(self, iterations):
        """Robust Levenberg-Marquardt over both cameras and the window's points."""
        problem = self._problem()
        if not len(problem.xy):
            return
        if not self._free_distortion and self._coverage_allows_distortion(problem):
            self._free_distortion = True
        cams = (self._k, self._R, self._t, self._d)
        points = problem.points
        self._set_scale(self._residuals(problem, cams, points))
        lam = 1e-4
        converged, stale = False, False
        rounds = max(1, iterations // 10)
        per_round = max(1, iterations // rounds)
        for r in range(rounds):
            if r:
                previous = self._scale
                self._set_scale(self._residuals(problem, cams, points))
                if converged and abs(self._scale / previous - 1.0) < 0.05:
                    break
                converged = False
            scale = self._scale
            mask = self._free_mask()
            system = self._normal_equations(problem, cams, points, scale, mask)
            for iteration in range(per_round):
                cost, U, V, W, b_c, b_X, _ = system
                step = self._schur_step(U, V, W, b_c, b_X, lam)
                if step is None:
                    lam *= 10.0
                    continue
                new_cams, new_points = self._apply(cams, points, mask, *step)
                new_norms = self._residuals(problem, new_cams, new_points)
                new_cost = (self._cost(new_norms, scale)
                            + self._prior_cost(problem, new_cams, new_points))
                if np.isfinite(new_cost) and new_cost <= cost:
                    cams, points, norms = new_cams, new_points, new_norms
                    lam = max(lam / 10.0, 1e-9)
                    # Converged, or the last iteration: the normal matrix of the previous
                    # estimate serves the covariance (it differs by one small step).
                    stale = True
                    if cost - new_cost <= 1e-6 * cost:
                        converged = True
                        break
                    if r == rounds - 1 and iteration == per_round - 1:
                        break
                    system = self._normal_equations(problem, cams, points, scale, mask)
                    stale = False
                else:
                    lam *= 10.0
                    if lam > 1e8:
                        break
        self._k, self._R, self._t, self._d = cams
        for i, X in zip(problem.ids, points):
            self._targets[int(i)][0] = X
        _, U, V, W, _, _, system_norms = system
        if not stale:
            norms = system_norms
        self._rms = float(np.sqrt(np.mean(norms ** 2) / 2.0))
        self._set_scale(norms)
        # The normal matrix of the last accepted estimate (its weights at the scale of the
        # round), rescaled to the new residual level.
        try:
            self._set_covariance(self._schur(U, V, W, 0.0), mask)
        except np.linalg.LinAlgError:
            self._covariance, self._condition = None, math.inf

    @staticmethod
    def _schur(U, V, W, lam):
        """Return the camera block ``U - sum W V^-1 W^T`` (damped by ``lam``) and V^-1."""
        Vd = V + lam * np.einsum('tii->ti', V)[:, :, None] * np.eye(3)
        Vinv = np.linalg.inv(Vd)
        WV = np.einsum('tpi,tij->tpj', W, Vinv)
        S = U - np.einsum('tpj,tqj->pq', WV, W)
        return S, Vinv, WV

    def _schur_step(self, U, V, W, b_c, b_X, lam):
        """Solve the damped normal equations by the Schur complement; None if singular."""
        Ud = U + lam * np.diag(np.diag(U))
        try:
            S, Vinv, WV = self._schur(Ud, V, W, lam)
            rhs = b_c - np.einsum('tpj,tj->p', WV, b_X)
            delta_c = np.linalg.solve(S, rhs)
        except np.linalg.LinAlgError:
            return None
        delta_X = np.einsum('tij,tj->ti', Vinv, b_X - np.einsum('tpi,p->ti', W, delta_c))
        if not (np.all(np.isfinite(delta_c)) and np.all(np.isfinite(delta_X))):
            return None
        return delta_c, delta_X

    def _set_covariance(self, schur, mask):
        """Camera covariance (30, 30) from the Schur complement, or None if ill-conditioned."""
        S = schur[0]
        diag = np.diag(S)
        full = np.zeros((2 * N_CAMERA, 2 * N_CAMERA))
        if not np.all(diag > 0.0):
            self._condition, self._covariance = math.inf, None
            return
        scale = 1.0 / np.sqrt(diag)
        Ss = S * scale[:, None] * scale[None, :]
        eig = np.linalg.eigvalsh(Ss)
        self._condition = float(eig[-1] / eig[0]) if eig[0] > 0.0 else math.inf
        if not self._condition < self.config.max_condition:
            self._covariance = None
            return
        cov = np.linalg.inv(Ss) * scale[:, None] * scale[None, :] * self._scale ** 2
        full[np.ix_(mask, mask)] = cov
        self._covariance = full

    def _solve_mount(self, iterations):
        """Gauss-Newton on the mounting change shared by both cameras (points fixed in B).

        ``^C E_S <- ^C E_S D`` for both cameras with ``D = (exp(dw), dt)``, i.e.
        ``^S E_C <- D^-1 ^S E_C``: G = D^-1.
        """
        problem = self._problem()
        if not len(problem.xy):
            return
        points = problem.points
        self._set_scale(self._residuals(problem, (self._k, self._R, self._t, self._d), points))
        A = np.zeros((6, 6))
        for _ in range(iterations):
            P = problem.hand_points(points)
            n = len(P)
            uv, _, JP = self._stereo(P, jacobian=True)
            error = uv - problem.xy
            J = np.concatenate([np.cross(P[:, None, :], JP), JP], axis=2)
            norms = np.linalg.norm(error.reshape(n, 2, 2), axis=2)
            w = np.repeat(_robust(norms / self._scale, self.config.loss)[1], 2, axis=1)
            A = np.einsum('nki,nk,nkj->ij', J, w, J)
            b = -np.einsum('nki,nk,nk->i', J, w, error)
            try:
                step = np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(6), b)
            except np.linalg.LinAlgError:
                break
            D = rotation_from_rotvec(step[:3])
            for c in range(2):
                self._t[c] = self._R[c] @ step[3:] + self._t[c]
                self._R[c] = self._R[c] @ D
            if np.abs(step).max() < 1e-13:
                break
        norms = self._residuals(problem, (self._k, self._R, self._t, self._d), points)
        self._set_scale(norms)
        self._rms = float(np.sqrt(np.mean(norms ** 2) / 2.0))
        self._set_mount_covariance(A)

    def _set_mount_covariance(self, A):
        """Camera covariance (30, 30) of the 6-DOF mounting estimate (K, distortion fixed)."""
        try:
            cov6 = np.linalg.inv(A) * self._scale ** 2
        except np.linalg.LinAlgError:
            self._covariance, self._condition = None, math.inf
            return
        d = np.sqrt(np.diag(A))
        self._condition = float(np.linalg.cond(A / d[:, None] / d[None, :]))
        # d(camera) / d(mount): R exp(dw) = exp(R dw) R and t + R dt, so the cameras'
        # left perturbations are R dw and R dt.
        T = np.zeros((2 * N_CAMERA, 6))
        for c in range(2):
            o = c * N_CAMERA
            T[o + 5:o + 8, :3] = self._R[c]
            T[o + 8:o + 11, 3:] = self._R[c]
        self._covariance = T @ cov6 @ T.T

    # ------------------------------------------------------------ observability
    def _rotation_vectors(self, frames):
        """Return the rotation vectors (n, 3) of frames' hand orientations (reference frame)."""
        if self._rotation_reference is None:
            self._rotation_reference = frames[0].pose[:3, :3].copy()
        R = np.einsum('ji,njk->nik', self._rotation_reference,
                      np.array([f.pose[:3, :3] for f in frames]))
        angle = rotation_angle(R)[:, None]
        axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0],
                         R[:, 1, 0] - R[:, 0, 1]], axis=1)
        sine = np.linalg.norm(axis, axis=1, keepdims=True)
        # Rotation vectors (log map) for angles below pi; near pi the axis is noisy
        # but the spread it measures only needs to be coarse.
        return axis * np.where(sine > 1e-12, angle / np.maximum(sine, 1e-300), 0.5)

    def _rotation_spread(self):
        """Return the second principal spread (rad RMS) of the hand's rotation vectors.

        Over the window's frames and the evicted frames folded into the prior.
        """
        if len(self._frames) < 2:
            return 0.0
        vectors = self._rotation_vectors(self._frames)
        count = len(vectors) + self._excitation[0]
        mean = (vectors.sum(axis=0) + self._excitation[1:4]) / count
        scatter = vectors.T @ vectors + self._excitation[4:].reshape(3, 3)
        scatter = scatter / count - np.outer(mean, mean)
        return float(math.sqrt(max(np.linalg.eigvalsh(scatter)[1], 0.0)))

    def _excited(self):
        return (len(self._frames) >= self.config.min_frames
                and self._rotation_spread() >= self.config.min_rotation)

    def _excitation_reason(self):
        if len(self._frames) < self.config.min_frames:
            return '%d frames in the window, need %d' % (len(self._frames),
                                                         self.config.min_frames)
        return ('rotation about fewer than two axes (second rotation spread %.3g rad < %.3g)'
                % (self._rotation_spread(), self.config.min_rotation))

    def _latest_points(self):
        """Return the hand-frame points (n, 3) of the window's targets at their latest frame.

        These are the model's estimates of the targets' latest states: the
        reference states of the status' ``sigma_px``.
        """
        seen, points = set(), []
        for frame in reversed(self._frames):
            for i in frame.ids:
                X = self._targets[int(i)][0]
                if int(i) not in seen and X is not None:
                    seen.add(int(i))
                    points.append((X - frame.pose[:3, 3]) @ frame.pose[:3, :3])
        return np.array(points).reshape(-1, 3)

    def _update_status(self):
        """Decide observability; set the reason.

        Once observable, the sigma and consistency thresholds are relaxed by
        ``hysteresis`` so that one unusual state or frame does not make the
        verdict flicker; the structural conditions are not relaxed.
        """
        relax = self.config.hysteresis if self._observable else 1.0
        self._observable = False
        self._sigma = math.inf
        if self._phase == 'collecting':
            return
        if self._phase == 'full' and not self._excited():
            self._reason = self._excitation_reason()
            return
        if self._covariance is None:
            self._reason = ('normal matrix ill-conditioned (condition %.3g >= %.3g)'
                            % (self._condition, self.config.max_condition))
            return
        sigma = self._sigma_of(P=self._latest_points())
        self._sigma = float(sigma.max()) if sigma.size else math.inf
        if not self._sigma <= relax * self.config.max_sigma_px:
            self._reason = ('predicted pixel std %.3g px > %.3g px'
                            % (self._sigma, relax * self.config.max_sigma_px))
            return
        history = self._consistency
        if len(history) < self.config.consistency_frames:
            self._reason = ('consistency: %d of %d new frames predicted so far'
                            % (len(history), self.config.consistency_frames))
            return
        if max(history) > relax * self.config.consistency_gate:
            self._reason = ('inconsistent: new frames predicted at %.3g x the residual level '
                            '(gate %.3g)' % (max(history), relax * self.config.consistency_gate))
            return
        self._observable = True
        self._trusted = True
        self._reason = ''

    @property
    def observable(self):
        """True once the data fix the model (see :class:`RigStatus`)."""
        return self._observable

    @property
    def initialised(self):
        """True once the model has cameras (observable or not)."""
        return self._phase != 'collecting'

    def status(self):
        """Return the :class:`RigStatus` of the model."""
        rows = 4 * sum(len(f.ids) for f in self._frames)
        return RigStatus(
            observable=self._observable, reason=self._reason, frames=len(self._frames),
            rows=rows, reprojection_rms_px=self._rms if self.initialised else math.inf,
            sigma_px=self._sigma, alarms=self._alarms, refits=self._refits, phase=self._phase,
            targets=len(self._targets), scale_px=self._scale, condition=self._condition,
            distortion_free=self._free_distortion, frames_seen=self._serial,
            rejected=self._rejected, reinitialised=self._reinitialised,
            restarts=self._restarts)

    # ------------------------------------------------------------------ outputs
    def _require(self):
        if not self.initialised:
            raise ValueError('the rig model is not initialised yet (%s)' % self._reason)

    def cameras(self):
        """Return the pinhole parts ``K [R | t]`` (2, 3, 4): hand frame to undistorted pixels."""
        self._require()
        return np.einsum('cij,cjk->cik', self.intrinsics(), self.camera_poses_inverse()[:, :3])

    def intrinsics(self):
        """Return ``K`` per camera (2, 3, 3)."""
        self._require()
        return intrinsic_matrix(self._k)

    def distortion(self):
        """Return ``(k1, k2, p1, p2)`` per camera (2, 4)."""
        self._require()
        return self._d.copy()

    def camera_poses_inverse(self):
        """Return ``^C E_S`` per camera (2, 4, 4)."""
        self._require()
        E = np.tile(np.eye(4), (2, 1, 1))
        E[:, :3, :3] = self._R
        E[:, :3, 3] = self._t
        return E

    def camera_poses(self):
        """Return ``^S E_C`` per camera (2, 4, 4): the cameras' poses in the hand frame."""
        return invert_transform(self.camera_poses_inverse())

    def _check_states(self, states):
        states = check_finite('states', states)
        if states.ndim not in (1, 2) or states.shape[-1] != 4:
            raise ValueError('states must have shape (n, 4) or (4,), got %s' % (states.shape,))
        return np.atleast_2d(states), states.ndim == 1

    def _normalised(self, states):
        """Return the distorted normalised coordinates (2, n, 2) of stereo states (n, 4)."""
        uv = states.reshape(-1, 2, 2).transpose(1, 0, 2)
        k = self._k[:, None, :]
        y = (uv[..., 1] - k[..., 4]) / k[..., 1]
        x = (uv[..., 0] - k[..., 3] - k[..., 2] * y) / k[..., 0]
        return np.stack([x, y], axis=-1)

    def _triangulate(self, states, iterations=5):
        """Return hand-frame points (n, 3) of stereo states (n, 4) and a validity mask (n,).

        Undistort, linear two-view DLT in normalised coordinates, then Gauss-Newton
        on the reprojection error in the distorted images (the ML point).
        """
        n = len(states)
        x = undistort(self._normalised(states), self._d)  # (2, n, 2)
        E = np.concatenate([self._R, self._t[:, :, None]], axis=2)  # (2, 3, 4)
        A = np.empty((n, 4, 4))
        A[:, 0::2] = x[..., 0:1].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 0]
        A[:, 1::2] = x[..., 1:2].transpose(1, 0, 2) * E[None, :, 2] - E[None, :, 1]
        A /= np.linalg.norm(A, axis=2, keepdims=True)
        h = np.linalg.svd(A)[2][:, -1]
        with np.errstate(divide='ignore', invalid='ignore'):
            P = h[:, :3] / h[:, 3:4]
        ok = np.all(np.isfinite(P), axis=1)
        P[~ok] = 0.0
        for _ in range(iterations):
            uv, _, J = self._stereo(P, jacobian=True)
            e = uv - states
            Jt = J.transpose(0, 2, 1)
            step = np.linalg.solve(Jt @ J + 1e-12 * np.eye(3), -(Jt @ e[..., None]))[..., 0]
            step[~ok] = 0.0
            P = P + step
            if np.abs(step).max(initial=0.0) < 1e-13:
                break
        finite = np.all(np.isfinite(P), axis=1)
        P[~finite] = 0.0
        depth = (P @ np.swapaxes(self._R, 1, 2) + self._t[:, None, :])[..., 2]  # (2, n)
        ok &= finite & np.all(depth > 0.0, axis=0)
        return P, ok

    def triangulate(self, states):
        """Return the hand-frame points (n, 3) of stereo states (n, 4) (or (3,) of (4,)).

        Raises ``ValueError`` before the start, on bad states, or when a state's
        point falls behind a camera.
        """
        self._require()
        states, single = self._check_states(states)
        P, ok = self._triangulate(states)
        if not ok.all():
            raise ValueError('states %s triangulate behind a camera' % np.flatnonzero(~ok))
        return P[0] if single else P

    def parameters(self, states):
        """Return Eq. 11's pixel-unit theta (n, 2, 36) of any stereo states (n, 4).

        ``theta_c = parameters_from_camera(A_c M_c, P)``: ``M_c`` the pinhole part,
        P the triangulated point, ``A_c`` (3x3, affine) the linearisation of the
        distortion and K at the state's undistorted point, so that ``A_c M_c``
        images P at the state exactly and moves with the distorted image to first
        order (``A_c = I`` without distortion).
        """
        self._require()
        states, single = self._check_states(states)
        P = self.triangulate(states).reshape(-1, 3)
        M = self.cameras()
        theta = np.empty((len(P), 2, visuomotor.N_PARAMETERS))
        for c in range(2):
            A = self._local_affine(c, P)
            for n in range(len(P)):
                theta[n, c] = visuomotor.parameters_from_camera(A[n] @ M[c], P[n])
        return theta[0] if single else theta

    def _local_affine(self, c, P):
        """Return the affine maps (n, 3, 3), undistorted to distorted pixels, linearised at P."""
        k, R, t, d = self._k[c], self._R[c], self._t[c], self._d[c]
        Pc = P @ R.T + t
        xn = Pc[:, :2] / Pc[:, 2:3]
        xd, J_x, _ = distort(xn, d)
        K2 = np.array([[k[0], k[2]], [0.0, k[1]]])
        Jh = K2 @ J_x @ np.linalg.inv(K2)
        undistorted = xn @ K2.T + k[3:5]
        distorted = xd @ K2.T + k[3:5]
        A = np.zeros((len(P), 3, 3))
        A[:, :2, :2] = Jh
        A[:, :2, 2] = distorted - np.einsum('nij,nj->ni', Jh, undistorted)
        A[:, 2, 2] = 1.0
        return A

    def predict(self, states, H):
        """Return the stereo points (n, 4) of states (n, 4) after hand motion H (4, 4).

        ``H = ^{S2}E_{S1}``: triangulate, move, project through the distortion.
        """
        self._require()
        states, single = self._check_states(states)
        H = check_transform(H, 'H')
        P = self.triangulate(states).reshape(-1, 3)
        out = self._project_both(P @ H[:3, :3].T + H[:3, 3])
        return out[0] if single else out

    def sigma_px(self, states):
        """Return the predicted pixel std (n, 2) of states (n, 4) at the reference motions.

        The camera covariance (the camera block of the inverse normal matrix,
        scaled by the robust residual variance) propagated to the predictions
        of 0.1 rad / 3 cm motions about / along each axis (RMS over them);
        ``inf`` before the start or when ill-conditioned.
        """
        states, single = self._check_states(states)
        if not self.initialised or self._covariance is None:
            sigma = np.full((len(states), 2), np.inf)
        else:
            sigma = self._sigma_of(states)
        return sigma[0] if single else sigma

    def _sigma_of(self, states=None, P=None):
        """Return the predicted pixel std (n, 2) of states (n, 4), or of hand points P (n, 3).

        inf where a state does not triangulate.
        """
        if P is None:
            P, ok = self._triangulate(states)
        else:
            ok = np.ones(len(P), dtype=bool)
        n = len(P)
        if not n:
            return np.zeros((0, 2))
        _, Jt, JP = self._stereo(P, jacobian=True)
        JPt = JP.transpose(0, 2, 1)
        dP = -np.linalg.solve(JPt @ JP + 1e-12 * np.eye(3), JPt @ Jt)  # (n, 3, 30)
        H = self._references
        m = len(H)
        Q = (P @ np.swapaxes(H[:, :3, :3], 1, 2) + H[:, None, :3, 3]).reshape(-1, 3)
        _, Jq, JQ = self._stereo(Q, jacobian=True)
        HR = np.repeat(H[:, None, :3, :3], n, axis=1).reshape(-1, 3, 3)
        total = Jq + (JQ @ HR) @ np.tile(dP, (m, 1, 1))
        variance = np.sum((total @ self._covariance) * total, axis=2)
        variance = np.maximum(variance, 0.0).reshape(m, n, 2, 2)
        sigma = np.sqrt(variance.mean(axis=(0, 3)))
        sigma[~ok] = np.inf
        return sigma

    # ------------------------------------------------------------- checkpoints
    def get_state(self):
        """Return everything as plain arrays ``{name: ndarray}`` (for checkpoints)."""
        ids = np.array(sorted(self._targets), dtype=np.int64)
        entries = [self._targets[int(i)] for i in ids]
        sizes = np.array([len(f.ids) for f in self._frames], dtype=np.int64)
        return {
            'format_version': np.array(FORMAT_VERSION),
            'phase': np.array(PHASES.index(self._phase)),
            'intrinsics': self._k.copy(), 'rotations': self._R.copy(),
            'translations': self._t.copy(), 'distortion': self._d.copy(),
            'target_ids': ids,
            'target_points': np.array([e[0] if e[0] is not None else np.zeros(3)
                                       for e in entries]).reshape(-1, 3),
            'target_has_point': np.array([e[0] is not None for e in entries], dtype=bool),
            'target_last_seen': np.array([e[1] for e in entries], dtype=np.int64),
            'target_jumps': np.array([e[2] for e in entries], dtype=np.int64),
            'frame_serials': np.array([f.serial for f in self._frames], dtype=np.int64),
            'frame_poses': np.array([f.pose for f in self._frames]).reshape(-1, 4, 4),
            'frame_sizes': sizes,
            'observation_ids': (np.concatenate([f.ids for f in self._frames]) if len(sizes)
                                else np.zeros(0, dtype=np.int64)),
            'observation_states': (np.concatenate([f.xy for f in self._frames]) if len(sizes)
                                   else np.zeros((0, 4))),
            'consistency': np.array(self._consistency, dtype=np.float64),
            'counters': np.array([self._serial, self._alarms, self._refits, self._rejected,
                                  self._reinitialised, self._restarts, self._inconsistent,
                                  self._trusted, self._observable], dtype=np.int64),
            'scalars': np.array([self._scale, self._rms, self._condition]),
            'distortion_free': np.array(self._free_distortion),
            'covariance': (self._covariance.copy() if self._covariance is not None
                           else np.zeros((0, 2 * N_CAMERA))),
            'prior_ids': self._prior_ids.copy(), 'prior_H': self._prior_H.copy(),
            'prior_g': self._prior_g.copy(), 'prior_intrinsics': self._prior_cams[0].copy(),
            'prior_rotations': self._prior_cams[1].copy(),
            'prior_translations': self._prior_cams[2].copy(),
            'prior_distortion': self._prior_cams[3].copy(),
            'prior_points': self._prior_points.copy(), 'excitation': self._excitation.copy(),
            'rotation_reference': (np.zeros((0, 3)) if self._rotation_reference is None
                                   else self._rotation_reference.copy()),
        }

    def set_state(self, arrays):
        """Restore :meth:`get_state`'s arrays; refuse inconsistent ones with ``ValueError``.

        The model is unchanged when they are refused.
        """
        try:
            a = {name: np.asarray(value) for name, value in dict(arrays).items()}
        except (TypeError, ValueError) as error:
            raise ValueError('rig state must be a mapping of arrays: %s' % error) from None
        expected = set(self.get_state())
        if set(a) != expected:
            raise ValueError('rig state arrays differ: missing %s, unexpected %s'
                             % (sorted(expected - set(a)), sorted(set(a) - expected)))
        if int(a['format_version']) != FORMAT_VERSION:
            raise ValueError('rig state format %s, expected %d'
                             % (a['format_version'], FORMAT_VERSION))
        phase = int(a['phase'])
        if not 0 <= phase < len(PHASES):
            raise ValueError('rig state phase %d unknown' % phase)
        k = check_finite('intrinsics', a['intrinsics'], (2, 5))
        R = check_finite('rotations', a['rotations'], (2, 3, 3))
        t = check_finite('translations', a['translations'], (2, 3))
        d = check_finite('distortion', a['distortion'], (2, 4))
        if phase and (np.any(k[:, :2] <= 0.0)
                      or np.abs(np.einsum('cji,cjk->cik', R, R) - np.eye(3)).max() > 1e-6
                      or np.linalg.det(R).min() < 0.0):
            raise ValueError('rig state cameras are invalid (focal lengths > 0, rotations)')
        ids = np.asarray(a['target_ids'])
        n = len(ids) if ids.ndim == 1 else -1
        if n < 0 or ids.dtype.kind not in 'iu' or len(np.unique(ids)) != n:
            raise ValueError('rig state target_ids must be unique integers')
        if n > self.config.max_targets:
            raise ValueError('rig state holds %d targets > max_targets %d'
                             % (n, self.config.max_targets))
        points = check_finite('target_points', a['target_points'], (n, 3))
        has = a['target_has_point']
        if has.dtype != bool:
            raise ValueError('rig state target_has_point must be boolean')
        last = a['target_last_seen']
        jumps = a['target_jumps']
        for name, value in (('target_has_point', has), ('target_last_seen', last),
                            ('target_jumps', jumps)):
            if value.shape != (n,):
                raise ValueError('rig state %s must have shape (%d,)' % (name, n))
        serials = a['frame_serials']
        f = len(serials) if serials.ndim == 1 else -1
        if f < 0 or f > self.config.window:
            raise ValueError('rig state frames must be a list of at most %d' % self.config.window)
        poses = check_transforms(a['frame_poses'], 'frame_poses') if f else np.zeros((0, 4, 4))
        sizes = a['frame_sizes']
        if poses.shape != (f, 4, 4) or sizes.shape != (f,) or np.any(sizes < 1):
            raise ValueError('rig state frame arrays are inconsistent')
        obs_ids = a['observation_ids']
        states = check_finite('observation_states', a['observation_states'])
        total = int(sizes.sum())
        if obs_ids.shape != (total,) or states.shape != (total, 4):
            raise ValueError('rig state observations do not match frame_sizes')
        if total and not np.isin(obs_ids, ids).all():
            raise ValueError('rig state observations name unknown targets')
        counters = a['counters']
        scalars = a['scalars']
        prior_ids = a['prior_ids']
        m = len(prior_ids) if prior_ids.ndim == 1 else -1
        if (m < 0 or (m and prior_ids.dtype.kind not in 'iu')
                or not np.isin(prior_ids, ids[has]).all()
                or np.any(np.diff(prior_ids) <= 0)):
            raise ValueError('rig state prior_ids must be sorted targets with points')
        size = 2 * N_CAMERA + 3 * m
        prior = [check_finite('prior_H', a['prior_H'], (size, size)),
                 check_finite('prior_g', a['prior_g'], (size,)),
                 check_finite('prior_intrinsics', a['prior_intrinsics'], (2, 5)),
                 check_finite('prior_rotations', a['prior_rotations'], (2, 3, 3)),
                 check_finite('prior_translations', a['prior_translations'], (2, 3)),
                 check_finite('prior_distortion', a['prior_distortion'], (2, 4)),
                 check_finite('prior_points', a['prior_points'], (m, 3)),
                 check_finite('excitation', a['excitation'], (13,)),
                 check_finite('rotation_reference', a['rotation_reference'], (None, 3))]
        asymmetry = np.abs(prior[0] - prior[0].T).max(initial=0.0)
        if len(prior[-1]) not in (0, 3) or asymmetry > 1e-6 * (
                1.0 + np.abs(prior[0]).max(initial=0.0)):
            raise ValueError('rig state prior is inconsistent (H symmetric, reference 3x3)')
        covariance = check_finite('covariance', a['covariance'], (None, 2 * N_CAMERA))
        if len(covariance) not in (0, 2 * N_CAMERA):
            raise ValueError('rig state covariance must be (0, 30) or (30, 30)')
        if counters.shape != (9,) or scalars.shape != (3,) or a['consistency'].ndim != 1:
            raise ValueError('rig state counters/scalars have the wrong shape')
        if np.any(np.isnan(scalars)) or np.any(np.isnan(a['consistency'])):
            raise ValueError('rig state scalars contain NaN')
        # Everything checked: apply.
        self.reset()
        self._phase = PHASES[phase]
        self._k, self._R, self._t, self._d = k.copy(), R.copy(), t.copy(), d.copy()
        for i, p, h, s, j in zip(ids, points, has, last, jumps):
            self._targets[int(i)] = [p.copy() if h else None, int(s), int(j)]
        start = 0
        for serial, pose, size in zip(serials, poses, sizes):
            self._frames.append(_Frame(int(serial), pose.copy(),
                                       obs_ids[start:start + size].astype(np.int64),
                                       states[start:start + size].copy()))
            start += size
        self._consistency = [float(v) for v in a['consistency']]
        (self._serial, self._alarms, self._refits, self._rejected, self._reinitialised,
         self._restarts, self._inconsistent, trusted, observable) = (int(v) for v in counters)
        self._trusted, self._observable = bool(trusted), bool(observable)
        self._scale, self._rms, self._condition = (float(v) for v in scalars)
        self._free_distortion = bool(a['distortion_free'])
        self._covariance = covariance.copy() if len(covariance) else None
        self._prior_ids = prior_ids.astype(np.int64)
        self._prior_H, self._prior_g = prior[0].copy(), prior[1].copy()
        self._prior_cams = tuple(v.copy() for v in prior[2:6])
        self._prior_points, self._excitation = prior[6].copy(), prior[7].copy()
        self._rotation_reference = prior[8].copy() if len(prior[8]) else None
        if self._phase == 'collecting':
            self._reason = 'collecting: restored'
        else:
            self._update_status()

    def _recompute_covariance(self, problem):
        """Set the camera covariance of the current estimate from the full normal matrix."""
        mask = self._free_mask()
        cams = (self._k, self._R, self._t, self._d)
        _, U, V, W, _, _, _ = self._normal_equations(problem, cams, problem.points,
                                                     self._scale, mask)
        try:
            self._set_covariance(self._schur(U, V, W, 0.0), mask)
        except np.linalg.LinAlgError:
            self._covariance, self._condition = None, math.inf
