"""The online learner of the visuomotor function: its modes, over Secs. IV, V and VII.

By default (``mode='hybrid'``) the learner is the global rig model of
``core.rig`` (both cameras and their lens distortion in the hand frame, from
which Eq. 11 gives any state's parameters) with the image residual field of
``core.residual``; ``mode='rig'`` is the rig model alone. The modes below are
the paper's tiles (docs/rig_model.md compares them).

In the tile modes :class:`VisuomotorLearner` holds, for each camera, one estimator of the 36
parameters per visited tile of the 4-D stereo state (``core.tile_learner``). Every frame it
receives the tracked stereo points ``{target_id: (Lx, Ly, Rx, Ry)}`` and the hand pose
``^B E_S`` from forward kinematics. It pairs the new frame with the frames in
its queue of visited states (Sec. VII, Fig. 3; ``core.pairing``) in both directions: the pair
(i, j) updates the tiles of state ``s_i`` with the motion
``H = ^{Sj}E_{Si} = (^B E_Sj)^-1 ^B E_Si`` and the image change ``s_j - s_i``.

Estimators (see ``rls``):

- ``mode='paper'``: the paper's algebraic RLS on the rows of Eq. 12, built
  from the measured new point (Eqs. 14-16).
- ``mode='extended'``: RLS on the prediction error, in the
  depth-ratio coordinates ``psi = theta / (1 + w1)`` of
  ``visuomotor.ratio_regressor``. Its rows are the derivative of the
  predicted new point with respect to psi (the depth-ratio form of Eq. 12's
  rows built from the *predicted* point, divided by its denominator), its
  innovations ``measured - predicted``. This removes the bias of the paper's
  fit, whose regressor contains the noisy measurement, and the drift of
  theta's weakly identified scale through a vanishing denominator.

A tile is bootstrapped (Sec. IV, ``core.bootstrap``) from the samples it collects: when their
Eq. 15 matrix is well conditioned (reciprocal condition number of the
column-scaled rows above ``bootstrap_rcond``), the batch solution is
computed once; the extended mode then refines it by Gauss-Newton steps on the
prediction error before switching to rank-1 updates. :meth:`parameters`
always returns the paper's theta, in pixel units.

Inside the estimators image coordinates are normalised,
``u = (x - centre) / scale`` with the image centre and half the larger image
side, which improves the conditioning of Eq. 15 by orders of magnitude;
:meth:`VisuomotorLearner.parameters` returns pixel-unit parameters.
Checkpoints (:meth:`VisuomotorLearner.save`, :meth:`VisuomotorLearner.load`) are
``core.persistence``'s files.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core import persistence, rls, tiles, visuomotor
from visuomotor_ros.core.geometry import check_finite, check_transform
from visuomotor_ros.core.persistence import FORMAT_VERSION  # noqa: F401 (the learner's API)
from visuomotor_ros.core.rig import RigConfig
from visuomotor_ros.core.rig_learner import RigLearner
from visuomotor_ros.core.tile_learner import LearnerStats, TileLearner  # noqa: F401
from visuomotor_ros.core.tile_model import TILE_MODES, TileEstimate  # noqa: F401

#: ``hybrid``: the rig model with an image residual field (default); ``rig``: the rig model
#: alone; ``extended``: tiles only (prediction-error RLS); ``paper``: tiles with Eq. 12's RLS.
MODES = ('hybrid', 'rig', 'extended', 'paper')
#: Modes that hold a rig model (``core.rig``).
RIG_MODES = ('hybrid', 'rig')
AVERAGES = ('precision', 'mean')
PAIRINGS = ('all', 'novel')


@dataclass(frozen=True)
class LearnerConfig:
    """Configuration of :class:`VisuomotorLearner`; every field is validated.

    Attributes
    ----------
    tile_widths : tuple of 4 float
        Tile width per stereo coordinate (pixels), Eq. 17.
    tilings : int
        Number of tilings N per camera.
    capacity : int
        Most tiles held; the least recently used tile is evicted beyond it.
    queue_length : int
        Visited states kept for pairing (Sec. VII).
    budget : int
        Rank-1 updates per frame, at most: a true cap on what one
        :meth:`VisuomotorLearner.observe` applies, deferred samples included
        (the oldest waiting samples go first, the others wait for the next
        frame). A frame's new samples are limited to the budget too (each
        costs 2 rows in each of its N tiles, counted whether the tile updates
        or bootstraps), so the samples waiting stay bounded (by about
        ``max_delay + 1`` budgets).
    min_pixel_change : float
        Pairs whose image change in a camera is below this (px) are skipped,
        and a frame that moved no target by this much is not queued.
    forgetting : float
        Exponential forgetting factor per rank-1 update, in (0, 1].
    mode : str
        ``'hybrid'`` (default): the global rig model (``core.rig``) gives every
        state's parameters (Eq. 11 of its two cameras and the triangulated
        point) and the tiles learn only its residual; ``'rig'``: the rig model
        alone; ``'extended'``: tiles only, prediction-error RLS; ``'paper'``:
        tiles only, Eq. 12's RLS.
    rig : RigConfig or dict, optional
        Settings of the rig model (modes ``hybrid`` and ``rig``); its image
        size is the learner's.
    residual_width, residual_tilings : float, int
        Tile width (px) and tilings of the earlier, tile-coded image residual
        field (:class:`core.residual.TileResidual`), which answers only for
        learner files saved with it. The hybrid's B-spline field takes its
        settings from ``core.rig_learner``'s ``FIELD_*`` constants.
    residual_weight : float
        Prior weight (in observations) of such a tile's residual 0.
    residual_gate_px : float
        Observations whose residual exceeds this (px, any coordinate) are not
        learned by the image field (a mis-tracked target, a change).
    residual_forgetting : float
        Exponential forgetting per observation of the residual field's
        statistics, in (0, 1]. The hybrid refits its field afresh to a sample
        of recent frames (``core.rig_learner``), so there it has no effect.
    image_size : tuple of 2 int
        Image width and height (px), for the normalisation only.
    normalise : bool
        Normalise image coordinates inside the estimators.
    bootstrap_min_samples : int
        Samples a tile needs before its conditioning is checked.
    bootstrap_max_samples : int
        Samples a tile keeps while bootstrapping (a uniform reservoir of all
        its samples once full).
    bootstrap_rcond : float
        Reciprocal condition number the bootstrap's column-scaled rows need.
    refine_iterations : int
        Gauss-Newton steps on the prediction error after the bootstrap
        (extended mode).
    excitation_length : float
        Length (m) that weighs translation against rotation (rad) in the
        pose distance used to prefer far-apart pairs.
    max_block : int
        Samples (2 rows each) one slot takes per vectorised update.
    max_delay : int
        Frames a bootstrapped tile's samples may wait to fill a block.
    min_excitation : float
        Pairs whose motion scores below this (rotation angle in rad plus
        translation / ``excitation_length``) are skipped: small motions hardly
        excite the 36 parameters and swamp a tile's bootstrap.
    queue_spacing : float
        A frame enters the queue only if every queued state differs from it by
        at least this much (px, largest coordinate change).
    seed : int
        Seeds the reservoir sampling of the bootstrap buffers.
    average : str
        Eq. 18 over a state's tiles: ``'mean'`` (the paper's) or
        ``'precision'`` (weighted by the inverse innovation variance of each
        tile, so that tiles fed by other nearby states count less).
    pairing : str
        ``'all'``: every frame that moved is paired with the whole queue.
        ``'novel'`` (excitation-aware): only a frame that enters the queue is
        paired, and never twice with the same partner: a frame that replaces a
        queued copy of its state inherits that copy's partners. Along the
        arm's trajectories (a home pose revisited, consecutive frames a few
        pixels apart) ``'all'`` feeds a tile the same motions over and over;
        those rows add updates but hardly any excitation.
    change_threshold : float
        Change detection (0: off). A tile whose fast mean squared innovation
        exceeds this many times its slow one has its Sigma multiplied by
        ``change_gain`` (``rls.RLSBank``); when at least half of the tiles
        updated in a frame alarm, the queue is cleared too, since its states
        were seen before the change and pairs with them would mix two
        visuomotor functions.
    change_gain : float
        Covariance factor on a change alarm (>= 1).
    change_cooldown : int
        Rank-1 updates of a tile after its bootstrap or an alarm before it may alarm.
    change_reset : str
        What an alarm does to the tile's Sigma (``rls.RLSBank``): ``'scale'``
        (Sigma x ``change_gain``) or ``'excited'`` (a covariance reset in the
        well-excited subspace only: Sigma's eigenvalues are raised to at least
        ``change_gain`` times its smallest one, so the old estimate stays a
        prior of bounded weight in every direction and the poorly excited
        directions are not inflated further).
    forgetting_mode : str
        ``'directional'`` (default): a fraction ``1 - forgetting`` of the
        information along each incoming row is forgotten, none in the
        directions the rows do not excite, so there is no covariance wind-up
        and no guard is needed; along a direction that gets a fraction f of a
        tile's rows the memory is about ``1 / (f (1 - forgetting))`` rows.
        ``'exponential'``: Eq. 16 with ``forgetting``, every direction
        forgets, guarded by ``max_trace`` (``rls.RLSBank``).
    max_trace : float
        With ``forgetting_mode='exponential'`` only: forgetting is suspended
        for a tile whose ``trace(Sigma)`` (normalised units) exceeds this, a
        guard against covariance wind-up. Poorly excited tiles can start
        above 1e4, which turns forgetting off for them; ``inf`` removes the
        guard.
    """

    tile_widths: tuple = (32.0, 32.0, 32.0, 32.0)
    tilings: int = 32
    capacity: int = 4096
    queue_length: int = 48
    budget: int = 20000
    min_pixel_change: float = 2.0
    forgetting: float = 1.0
    mode: str = 'hybrid'
    image_size: tuple = (640, 480)
    normalise: bool = True
    bootstrap_min_samples: int = 48
    bootstrap_max_samples: int = 128
    bootstrap_rcond: float = 2e-3
    refine_iterations: int = 5
    excitation_length: float = 0.1
    max_block: int = 8
    max_delay: int = 4
    average: str = 'precision'
    queue_spacing: float = 12.0
    min_excitation: float = 0.15
    seed: int = 0
    pairing: str = 'all'
    change_threshold: float = 0.0
    change_gain: float = 100.0
    change_cooldown: int = 64
    max_trace: float = 1e4
    change_reset: str = 'scale'
    rig: RigConfig = None
    residual_width: float = 32.0
    residual_tilings: int = 16
    residual_weight: float = 2.0
    residual_gate_px: float = 10.0
    residual_forgetting: float = 1.0
    forgetting_mode: str = 'directional'

    def __post_init__(self):
        """Validate every field; raise ``ValueError`` naming the bad one."""
        object.__setattr__(self, 'tile_widths', tuple(float(w) for w in self.tile_widths))
        object.__setattr__(self, 'image_size', tuple(int(v) for v in self.image_size))
        rig = self.rig
        if rig is None:
            rig = RigConfig(image_size=self.image_size)
        elif isinstance(rig, dict):
            rig = RigConfig(**dict(rig, image_size=rig.get('image_size', self.image_size)))
        if not isinstance(rig, RigConfig):
            raise ValueError('rig must be a RigConfig or a dict of its fields, got %r' % (rig,))
        if tuple(rig.image_size) != self.image_size:
            raise ValueError('rig.image_size %s differs from image_size %s'
                             % (tuple(rig.image_size), self.image_size))
        object.__setattr__(self, 'rig', rig)
        if len(self.tile_widths) != 4 or min(self.tile_widths) <= 0.0:
            raise ValueError('tile_widths must be 4 positive widths (px)')
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError('image_size must be (width, height) > 0')
        checks = [
            ('tilings', 1 <= self.tilings <= tiles.MAX_TILINGS),
            ('capacity', self.capacity >= 1),
            ('queue_length', self.queue_length >= 2),
            ('budget', self.budget >= 0),
            ('min_pixel_change', self.min_pixel_change >= 0.0),
            ('forgetting', 0.0 < self.forgetting <= 1.0),
            ('mode', self.mode in MODES),
            ('bootstrap_min_samples', self.bootstrap_min_samples >= 18),
            ('bootstrap_max_samples', self.bootstrap_max_samples >= self.bootstrap_min_samples),
            ('bootstrap_rcond', 0.0 < self.bootstrap_rcond < 1.0),
            ('refine_iterations', self.refine_iterations >= 0),
            ('excitation_length', self.excitation_length > 0.0),
            ('max_block', self.max_block >= 1),
            ('max_delay', self.max_delay >= 0),
            ('average', self.average in AVERAGES),
            ('queue_spacing', self.queue_spacing >= self.min_pixel_change),
            ('min_excitation', self.min_excitation >= 0.0),
            ('pairing', self.pairing in PAIRINGS),
            ('change_threshold', self.change_threshold == 0.0 or self.change_threshold > 1.0),
            ('change_gain', self.change_gain >= 1.0),
            ('change_cooldown', self.change_cooldown >= 0),
            ('change_reset', self.change_reset in rls.CHANGE_RESETS),
            ('max_trace', self.max_trace > 0.0),
            ('residual_width', self.residual_width > 0.0),
            ('residual_tilings', 1 <= self.residual_tilings <= tiles.MAX_TILINGS),
            ('residual_weight', self.residual_weight > 0.0),
            ('residual_gate_px', self.residual_gate_px > 0.0),
            ('residual_forgetting', 0.0 < self.residual_forgetting <= 1.0),
            ('forgetting_mode', self.forgetting_mode in rls.FORGETTING_MODES),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError('invalid learner setting %s = %r' % (name, getattr(self, name)))
        if self.capacity < self.tilings:
            raise ValueError('capacity (%d) must hold at least one state (%d tilings)'
                             % (self.capacity, self.tilings))


@dataclass
class Confidence:
    """How much the learned parameters of one state can be trusted.

    Attributes
    ----------
    tiles : array of int, shape (2,)
        Bootstrapped tiles of the state, per camera (out of N).
    coverage : array, shape (2,)
        ``tiles / N``.
    sigma_px : array, shape (2,)
        Predicted standard deviation (px) of the image prediction for a set of
        reference motions (0.1 rad and 3 cm along each axis), from the tiles'
        mean Sigma and their innovation variance; inf without tiles.
    updates : array, shape (2,)
        Mean rank-1 updates per bootstrapped tile.
    value : float
        ``min over cameras of coverage / (1 + sigma_px^2)``, in [0, 1].
    parameters : array, shape (2, 36)
        The parameters whose confidence this is (as :meth:`VisuomotorLearner.parameters`).
    """

    tiles: np.ndarray
    coverage: np.ndarray
    sigma_px: np.ndarray
    updates: np.ndarray
    value: float
    parameters: np.ndarray


class VisuomotorLearner:
    """Learns the visuomotor function of a stereo rig online (Secs. IV, V, VII).

    The modes' parts, composed: the tiles (``tile_learner.TileLearner``:
    the queue of visited states and one estimator per tile; in the rig modes
    it keeps only the queue and the counters) and, in the modes ``hybrid``
    and ``rig``, the rig model with the image residual field
    (``rig_learner.RigLearner``). Checkpoints: ``core.persistence``.

    Parameters
    ----------
    config : LearnerConfig, optional
    **settings
        Fields of :class:`LearnerConfig`, as a shortcut.

    Attributes
    ----------
    tile_learner : tile_learner.TileLearner
    rig_learner : rig_learner.RigLearner or None
        None in the tile modes.
    """

    def __init__(self, config=None, **settings):
        if config is None:
            config = LearnerConfig(**settings)
        elif settings:
            raise ValueError('pass either a LearnerConfig or settings, not both')
        self.tile_learner = TileLearner(config)
        self.rig_learner = RigLearner(config) if config.mode in RIG_MODES else None

    @property
    def config(self):
        """The :class:`LearnerConfig`; assigning one (e.g. another budget) applies it."""
        return self.tile_learner.config

    @config.setter
    def config(self, config):
        self.tile_learner.config = config

    @property
    def stats(self):
        """The :class:`LearnerStats` counters."""
        return self.tile_learner.stats

    @property
    def rig(self):
        """The rig model (``rig.RigModel``) of the modes ``hybrid`` and ``rig``, else None."""
        return None if self.rig_learner is None else self.rig_learner.rig

    @property
    def field(self):
        """The image residual field of ``hybrid``, a ``residual.ImageResidual``; else None."""
        return None if self.rig_learner is None else self.rig_learner.field

    @property
    def coder(self):
        """The tile coder of the stereo state (Eq. 17)."""
        return self.tile_learner.coder

    @property
    def store(self):
        """The store of visited tiles."""
        return self.tile_learner.store

    @property
    def banks(self):
        """The estimators of the tiles, per camera: 2 ``rls.RLSBank``."""
        return self.tile_learner.banks

    @property
    def queue(self):
        """The queue of visited states: a list of :class:`pairing.QueuedFrame`, oldest first."""
        return self.tile_learner.visited.frames

    # ----------------------------------------------------------------- learning
    def observe(self, features, pose):
        """Learn from one frame; return the number of rank-1 updates made.

        Tile modes: the tiles learn from the frame's pairs with the queue
        (Sec. VII). Rig modes: the rig model takes the frame (in ``hybrid``
        corrected by the image residual field, which then learns the frame's
        residuals to the rig model's points); a change alarm (grasp or camera
        change) down-weights the residual field. The return value counts the
        tiles' rank-1 updates (0 in the rig modes).

        Parameters
        ----------
        features : mapping
            ``{target_id: (Lx, Ly, Rx, Ry)}``, pixels.
        pose : array, shape (4, 4)
            Hand pose ``^B E_S`` from forward kinematics.

        Raises
        ------
        ValueError
            On bad features or a non-rigid pose, or a frame whose tiles do not
            fit the store; the learner is then unchanged (every counter too).
        """
        ids, states = visuomotor.check_features(features)
        pose = check_transform(pose, 'pose')
        count = self.tile_learner.observe(ids, states, pose)
        if self.rig_learner is not None and self.rig_learner.observe(
                ids, states, pose, self.config.residual_gate_px):
            self.stats.change_alarms += 1
        return count

    def flush(self):
        """Apply every pending rank-1 update now; return how many were applied."""
        return self.tile_learner.flush()

    # ------------------------------------------------------------------- query
    def parameters(self, state):
        """Return the pixel-unit parameters of stereo state ``state`` (4,): Eq. 18, shape (2, 36).

        Tile modes: the mean over the state's bootstrapped tiles (weighted by
        their precision unless ``average='mean'``); a camera without any is
        NaN. Rig modes: the rig model's parameters of the state (Eq. 11 of its
        cameras, through its lens model, at the triangulated point; in
        ``hybrid`` through the image residual field too); NaN before the rig
        model has a first estimate.
        """
        return self._estimate(state).theta

    def _estimate(self, state):
        """Return the :class:`TileEstimate` of ``state`` (4,); rig modes: the rig's theta."""
        state, slots = self.tile_learner.tile_slots(state)
        if self.rig_learner is None:
            return self.tile_learner.average(state, slots)
        estimate = TileEstimate.empty(state, slots)
        estimate.theta = self.rig_learner.parameters(state[None])[0]
        return estimate

    def rig_confidences(self, states):
        """Return the :class:`Confidence` of each of states (n, 4) at once (rig modes).

        The same values as :meth:`confidence` state by state, with one call of
        the rig model for all states (:meth:`rig_rating`).
        """
        theta, sigma_px, value, coverage, _ = self.rig_rating(states)
        return [Confidence(np.zeros(2, dtype=np.int64), coverage.copy(), sigma_px[n],
                           np.zeros(2), float(value[n]), theta[n])
                for n in range(len(theta))]

    def rig_rating(self, states, ids=None, pose=None):
        """Return the parameters and confidence of states (n, 4) as arrays (rig modes).

        What :meth:`rig_confidences` holds, for all states at once (the learner
        node rates every target of a frame): ``theta`` (n, 2, 36), ``sigma_px``
        (n, 2) (inf for a state without parameters), ``value`` (n,) (``min over
        cameras of coverage / (1 + sigma_px^2)``) and the rig model's
        ``coverage`` (2,); the tiles and updates of a rig mode are 0. Last,
        with the targets' ``ids`` (n,) and the hand ``pose`` (4, 4) of the
        states, each target's residual to the rig model's image
        (:func:`core.consistency.tracking_residuals`, NaN where it has none;
        all NaN without a pose): one compiled pass for all of it
        (:meth:`RigLearner.rate`).
        """
        if self.rig_learner is None:
            raise ValueError('rig_confidences needs a rig mode (hybrid or rig)')
        states = check_finite('states', states, (None if pose is None else len(ids), 4))
        if pose is not None:
            pose = check_transform(pose, 'pose')
        theta, sigma_px, value, residuals = self.rig_learner.rate(states, ids, pose)
        return theta, sigma_px, value, self.rig_learner.coverage, residuals

    def tile_parameters(self, state, tiling=0):
        """Return one tile's pixel-unit parameters (2, 36) and rank-1 updates (2,).

        The tile of tiling ``tiling`` that holds ``state`` (4,); NaN and 0 for a
        camera whose tile is not held or not bootstrapped (for experiments that
        follow a single tile, like the paper's Fig. 4).
        """
        return self.tile_learner.tile_parameters(state, tiling)

    def tile_rows(self, state, tiling=0):
        """Return the rows (rank-1 updates) one tile has consumed, per camera (2,).

        Counts the rows of every sample the tile received while bootstrapping
        (its batch solution stands for them, including those the reservoir
        dropped) plus its rank-1 updates since; the tile of tiling ``tiling``
        that holds ``state`` (4,), 0 where not held. This is the x axis of the
        paper's Fig. 4. Samples still deferred (see :meth:`flush`) are not counted.
        """
        return self.tile_learner.tile_rows(state, tiling)

    def confidence(self, state):
        """Return the :class:`Confidence` of the parameters of ``state`` (4,).

        It rates exactly the parameters :meth:`parameters` returns. Tile modes:
        coverage is the share of the state's tiles that are bootstrapped and
        ``sigma_px`` the predicted pixel deviation of the precision-weighted
        mean (Jacobian at that mean, covariance the same weighted mean of the
        tiles' covariances, since a state's tiles learn from the same samples). Rig modes:
        coverage is 1 once the rig model is observable (0 before) and
        ``sigma_px`` the rig model's own predicted pixel deviation, so the servo
        may move as soon as the rig is observable.
        """
        e = self._estimate(state)
        n_tiles, coverage, sigma_px, updates = self.tile_learner.rate(e)
        if self.rig_learner is not None:
            coverage = self.rig_learner.coverage
            if np.all(np.isfinite(e.theta)):
                sigma_px = self.rig_learner.sigma_px(e.state[None])[0]
        value = float(np.min(coverage / (1.0 + sigma_px ** 2)))
        return Confidence(n_tiles, coverage, sigma_px, updates, value, e.theta)

    def predict(self, state, H):
        """Return the stereo point (4,) of state ``state`` (4,) after hand motion ``H`` (4, 4).

        Tile modes: Eq. 12 with :meth:`parameters`. Rig modes: the rig model's
        exact prediction through its lens model (in ``hybrid`` from the state
        corrected by the image residual field, the prediction moved back by
        the field where it lands). Raises ``ValueError`` when a camera has no
        parameters for the state.
        """
        state = check_finite('state', state, (4,))
        H = check_transform(H, 'H')
        if self.rig_learner is not None:
            return self.rig_learner.predict(state, H)
        theta = self.parameters(state)
        if np.isnan(theta).any():
            raise ValueError('no bootstrapped tile for this state in at least one camera')
        return np.concatenate([visuomotor.predict(theta[c], H, state[2 * c:2 * c + 2])
                               for c in range(2)])

    # -------------------------------------------------------------- lifecycle
    def reset(self):
        """Forget everything learned (tiles, estimators, queue)."""
        self.__init__(self.config)

    def clear_queue(self):
        """Forget the queue of visited states (e.g. after a time jump), keeping the model."""
        self.tile_learner.visited.frames = []

    def reset_covariance(self, variance=1.0):
        """Covariance reset of every bootstrapped tile (to adapt after a change)."""
        self.tile_learner.reset_covariance(variance)

    def memory_bound_bytes(self):
        """Return the bytes the tiles may hold at most: banks and bootstrap buffers.

        The banks are allocated at their capacity (their pages are touched as
        tiles fill); the bootstrap buffers grow up to one per slot. The rig
        model's and the residual field's arrays are of fixed size and not
        counted.
        """
        return self.tile_learner.memory_bound_bytes()

    def tile_counts(self):
        """Return (tiles held, bootstrapped tiles per camera (2,))."""
        return self.tile_learner.tile_counts()

    def save(self, path):
        """Write the learner to ``path`` (.npz) atomically: temporary file, then rename.

        Pending updates are applied first (:meth:`flush`), so nothing learned is left out.
        The temporary file ``.<name>.<random>.tmp`` sits next to ``path``; the data and
        the folder are synced, so a write killed at any moment leaves the previous file
        intact (and at most that temporary file behind). The format:
        ``core.persistence``.
        """
        self.flush()
        persistence.save(self, path)

    def load(self, path):
        """Replace this learner's state with the one saved at ``path``.

        Raises
        ------
        ValueError
            If the file is not a learner file (e.g. a pickle: pickles are never
            loaded, nor any Python object), is truncated or corrupted (the
            archive's checksums, or arrays of the wrong type, shape, range or
            with NaN/Inf), of another format version, or was saved with another
            configuration. The learner is unchanged then.
        """
        persistence.load(self, path)
