"""The rig model's settings (:class:`RigConfig`) and reports (RigStep, RigStatus)."""

from dataclasses import dataclass, fields
import math

import numpy as np

LOSSES = ('linear', 'huber', 'cauchy')
PHASES = ('collecting', 'mount', 'full')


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
        re-initialised; most targets jumping, unexplained by a mounting change,
        for this many frames is a change of the cameras: a fresh start.
    confirm_frames : int
        Consecutive frames in which most targets jump as a mounting change
        would move them before a change alarm (one frame could be a bad hand
        pose, which moves every target the same way); those frames are gated.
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
    iterations: int = 4
    init_iterations: int = 60
    min_frames: int = 8
    min_init_observations: int = 5
    min_rotation: float = 0.02
    max_condition: float = 1e12
    consistency_frames: int = 3
    consistency_gate: float = 5.0
    persist_frames: int = 3
    confirm_frames: int = 2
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
            ('confirm_frames', self.confirm_frames >= 1),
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
        RMS of the window's inlier residuals (px per coordinate; inf before the start).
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
    outliers : int
        Window residuals (per target and camera) outside the inlier band of
        ``reprojection_rms_px`` (down-weighted by the robust loss).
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
    outliers: int = 0
