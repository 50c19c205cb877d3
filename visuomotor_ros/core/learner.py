"""The online learner of the visuomotor function: Sec. V (tile coding) and Sec. VII (queue).

By default (``mode='hybrid'``) the learner is the global rig model of
``core.rig`` (both cameras and their lens distortion in the hand frame, from
which Eq. 11 gives any state's parameters) with the image residual field of
``core.residual``; ``mode='rig'`` is the rig model alone. The modes below are
the paper's tiles (docs/rig_model.md compares them).

In the tile modes :class:`VisuomotorLearner` holds, for each camera, one estimator of the 36
parameters per visited tile of the 4-D stereo state. Every frame it receives
the tracked stereo points ``{target_id: (Lx, Ly, Rx, Ry)}`` and the hand pose
``^B E_S`` from forward kinematics. It pairs the new frame with the frames in
its queue of visited states (Sec. VII, Fig. 3) in both directions: the pair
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

A tile is bootstrapped (Sec. IV) from the samples it collects: when their
Eq. 15 matrix is well conditioned (reciprocal condition number of the
column-scaled rows above ``bootstrap_rcond``), the batch solution is
computed once; the extended mode then refines it by Gauss-Newton steps on the
prediction error before switching to rank-1 updates. :meth:`parameters`
always returns the paper's theta, in pixel units.

Inside the estimators image coordinates are normalised,
``u = (x - centre) / scale`` with the image centre and half the larger image
side, which improves the conditioning of Eq. 15 by orders of magnitude;
:meth:`VisuomotorLearner.parameters` returns pixel-unit parameters.
"""

from dataclasses import asdict, dataclass, field, replace
import json
import os
import tempfile

import numpy as np

from visuomotor_ros.core import kernels, rls, tiles, visuomotor
from visuomotor_ros.core.geometry import (check_finite, check_transform, invert_transform,
                                          rotation_angle)
from visuomotor_ros.core.residual import ImageResidual, parameters_through_field
from visuomotor_ros.core.rig import RigConfig, RigModel

#: ``hybrid``: the rig model with an image residual field (default); ``rig``: the rig model
#: alone; ``extended``: tiles only (prediction-error RLS); ``paper``: tiles with Eq. 12's RLS.
MODES = ('hybrid', 'rig', 'extended', 'paper')
#: Modes whose tiles learn the whole visuomotor function (bootstrapped from their samples).
TILE_MODES = ('extended', 'paper')
#: Modes that hold a rig model (``core.rig``).
RIG_MODES = ('hybrid', 'rig')
AVERAGES = ('precision', 'mean')
PAIRINGS = ('all', 'novel')
FORMAT_VERSION = 2  # 2: the rig model (modes hybrid and rig)
_SAMPLE = 16  # phi (12), p1 (2), p2 (2)
_CHECK_EVERY = 16  # samples between two conditioning checks of a tile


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
        Tile width (px) and tilings of the hybrid's image residual field
        (``core.residual``: what the rig model does not hold, per camera over
        the image, tile coded in 2-D).
    residual_weight : float
        Prior weight (in observations) of an image tile's residual 0 (the rig
        model's own image).
    residual_gate_px : float
        Observations whose residual exceeds this (px, any coordinate) are not
        learned by the image field (a mis-tracked target, a change).
    residual_forgetting : float
        Exponential forgetting per observation of an image tile, in (0, 1]:
        the rig model keeps improving, and residuals to its early estimates go stale.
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


@dataclass
class _Frame:
    pose: np.ndarray
    ids: np.ndarray
    states: np.ndarray
    serial: int = -1
    paired: set = field(default_factory=set)


@dataclass
class _Estimate:
    """Eq. 18 for one state, with what it is made of (for confidence and prediction)."""

    state: np.ndarray     # (4,)
    slots: np.ndarray     # (N,) the state's tile slots, -1 where not held
    theta: np.ndarray     # (2, 36) pixel units, NaN where none
    native: np.ndarray    # (2, 36) tile modes: the estimators' own coordinates
    active: np.ndarray    # (2, N) tiles averaged
    weights: np.ndarray   # (2, N) their normalised weights


@dataclass
class LearnerStats:
    """Counters of the learner's work."""

    frames: int = 0
    frames_queued: int = 0
    rank1_updates: int = 0
    bootstrap_samples: int = 0
    bootstrapped_tiles: int = 0
    skipped_pairs: int = 0
    last_updates: int = 0
    change_alarms: int = 0
    queue_clears: int = 0


class _Reservoirs:
    """The bootstrap buffers of one camera's tiles, pooled in arrays for the kernels.

    A mapping ``slot -> [samples (size, 16), count, checked]`` for the tiles
    that are collecting (read-only entries; ``__setitem__`` loads one), as
    checkpoints use it, over the arrays ``data`` (buffers, size, 16),
    ``count`` and ``checked`` that ``kernels.collect_samples`` fills.
    """

    def __init__(self, capacity, size):
        self.capacity = int(capacity)
        self.index = np.full(capacity, -1, dtype=np.int64)
        self.data = np.empty((0, size, _SAMPLE))
        self.count = np.zeros(0, dtype=np.int64)
        self.checked = np.zeros(0, dtype=np.int64)
        self._free = np.zeros(0, dtype=np.int64)

    def rows(self, slots):
        """Return the buffer rows of ``slots`` (distinct), giving empty buffers to new ones."""
        rows = self.index[slots]
        new = slots[rows < 0]
        if len(new) > len(self._free):
            # Grow by at least half, in place: a large array is remapped, not copied
            # (no view of the buffers outlives a call, so no reference check); never
            # beyond one buffer per slot of the store.
            size = len(self.count)
            grow = min(max(len(new) - len(self._free), size // 2, 64), self.capacity - size)
            self.data.resize((size + grow,) + self.data.shape[1:], refcheck=False)
            self.count.resize(size + grow, refcheck=False)
            self.checked.resize(size + grow, refcheck=False)
            self._free = np.concatenate([np.arange(size + grow - 1, size - 1, -1), self._free])
        given, self._free = self._free[len(self._free) - len(new):], \
            self._free[:len(self._free) - len(new)]
        self.index[new] = given
        self.count[given] = 0
        self.checked[given] = 0
        return self.index[slots]

    def remove(self, slots):
        """Drop the buffers of ``slots`` (those that have none are ignored)."""
        slots = np.asarray(slots, dtype=np.int64)
        rows = self.index[slots]
        held = rows >= 0
        self._free = np.concatenate([self._free, rows[held]])
        self.index[slots[held]] = -1

    def bound_bytes(self):
        """Return the bytes the buffers hold when every slot of the store collects."""
        return self.capacity * (self.data.shape[1] * _SAMPLE * self.data.itemsize
                                + self.count.itemsize + self.checked.itemsize + 8) \
            + self.index.nbytes

    def __contains__(self, slot):
        """Return True if ``slot`` is collecting samples."""
        return bool(self.index[slot] >= 0)

    def __len__(self):
        """Return the number of tiles collecting samples."""
        return int(np.count_nonzero(self.index >= 0))

    def __getitem__(self, slot):
        """Return ``[samples (size, 16), count, checked]`` of ``slot``."""
        row = self.index[slot]
        if row < 0:
            raise KeyError(slot)
        return [self.data[row].copy(), int(self.count[row]), int(self.checked[row])]

    def __setitem__(self, slot, entry):
        """Load ``[samples (<= size, 16), count, checked]`` into the buffer of ``slot``."""
        row = self.rows(np.array([slot], dtype=np.int64))[0]
        samples = np.asarray(entry[0])
        self.data[row, :len(samples)] = samples
        self.count[row], self.checked[row] = entry[1], entry[2]

    def items(self):
        """Return ``(slot, entry)`` of every collecting tile, by slot."""
        return [(int(slot), self[slot]) for slot in np.flatnonzero(self.index >= 0)]


class VisuomotorLearner:
    """Learns the visuomotor function of a stereo rig online (Secs. IV, V, VII).

    Parameters
    ----------
    config : LearnerConfig, optional
    **settings
        Fields of :class:`LearnerConfig`, as a shortcut.
    """

    def __init__(self, config=None, **settings):
        if config is None:
            config = LearnerConfig(**settings)
        elif settings:
            raise ValueError('pass either a LearnerConfig or settings, not both')
        self.config = config
        self.coder = tiles.TileCoder(config.tile_widths, config.tilings)
        # The rig modes learn no tiles: a store of one state's tiles keeps the API.
        capacity = config.capacity if config.mode in TILE_MODES else config.tilings
        self.store = tiles.TileStore(capacity)
        self.banks = [rls.RLSBank(capacity, forgetting=config.forgetting,
                                  max_trace=config.max_trace,
                                  change_threshold=config.change_threshold,
                                  change_gain=config.change_gain,
                                  change_cooldown=config.change_cooldown,
                                  change_reset=config.change_reset,
                                  forgetting_mode=config.forgetting_mode)
                      for _ in range(2)]
        width, height = config.image_size
        if config.normalise:
            self._centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
            self._scale = max(width, height) / 2.0
        else:
            self._centre, self._scale = np.zeros(2), 1.0
        self._to_pixels = np.linalg.inv(
            visuomotor.normalisation_matrix(self._centre, self._scale))
        self._boot = [_Reservoirs(capacity, config.bootstrap_max_samples)
                      for _ in range(2)]
        self._rng = np.random.default_rng(config.seed)
        self.rig = RigModel(config.rig) if config.mode in RIG_MODES else None
        self.field = None
        if config.mode == 'hybrid':
            self.field = ImageResidual(config.image_size, config.residual_width,
                                       config.residual_tilings, config.residual_weight,
                                       config.residual_forgetting)
        empty = (np.zeros(0, dtype=np.int64), np.zeros((0, _SAMPLE)),
                 np.zeros(0, dtype=np.int64))
        self._pending = [empty, empty]
        self.queue = []
        self.stats = LearnerStats()
        self._tick = 0
        self._updated_tiles = 0
        self._anonymous = -1
        self._references = visuomotor.reference_motions()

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
        if len(ids):
            self.coder.coordinates(states)
        undo = (replace(self.stats), self._tick, self._anonymous,
                [(f, set(f.paired)) for f in self.queue])
        try:
            count = self._observe_tiles(ids, states, pose)
        except ValueError:
            self.stats, self._tick, self._anonymous, paired = undo
            for queued, partners in paired:
                queued.paired = partners
            raise
        if self.rig is not None:
            seen = states
            if self.field is not None and self.field.observations and len(ids):
                # The rig model learns the images as the field explains them.
                seen = self.field.correct(states)
            step = self.rig.observe(dict(zip(ids.tolist(), seen)), pose)
            if step.alarm:
                # The residual field describes the cameras' images, which a grasp
                # change leaves as they were: down-weighted (to 10 %), it re-learns
                # quickly should the cameras themselves have changed.
                self.stats.change_alarms += 1
                if self.field is not None:
                    self.field.downweight(0.1)
            elif self.field is not None and self.rig.observable and len(ids):
                self._learn_field(ids, states, pose)
        return count

    def _learn_field(self, ids, states, pose):
        """Feed the image residual field this frame's residuals to the rig model's points."""
        model = self.rig.reproject(ids, pose)
        residual = states - model
        keep = np.all(np.isfinite(model), axis=1) & (
            np.abs(residual).max(axis=1) <= self.config.residual_gate_px)
        if keep.any():
            self.field.update(model[keep], residual[keep])

    def _observe_tiles(self, ids, states, pose):
        """Learn the frame's pairs in the tiles (Sec. VII: queue, pairs, updates)."""
        self.stats.frames += 1
        self._tick += 1
        self.stats.last_updates = 0
        frame = _Frame(pose, ids, states, serial=self._tick)
        if not len(ids) or not self._moved(frame):
            return 0
        kept, admitted = self._queue_plan(frame)
        count = 0
        learning = self.config.mode in TILE_MODES
        if learning and (admitted or self.config.pairing == 'all'):
            alarms = sum(bank.alarms for bank in self.banks)
            self._updated_tiles = 0
            samples, cost_skipped = self._pair_samples(frame)
            self.stats.skipped_pairs += cost_skipped
            count = self._learn(samples) if samples is not None else 0
            alarms = sum(bank.alarms for bank in self.banks) - alarms
            self.stats.change_alarms += alarms
            if alarms and 2 * alarms >= self._updated_tiles:
                kept = []
                self.stats.queue_clears += 1
        if admitted:
            kept.append(frame)
            self.stats.frames_queued += 1
        self.queue = kept[-self.config.queue_length:]
        self.stats.rank1_updates += count
        self.stats.last_updates = count
        return count

    def _moved(self, frame):
        """Return True unless the last queued frame shows the same state (< min change)."""
        if not self.queue:
            return True
        last = self.queue[-1]
        if not np.array_equal(last.ids, frame.ids):
            return True
        change = np.abs(last.states - frame.states).max()
        return bool(change >= self.config.min_pixel_change)

    def _queue_plan(self, frame):
        """Decide whether the frame enters the queue (Sec. VII's list, kept diverse).

        A queued frame of the same state (within ``min_pixel_change``) is
        replaced by the new one (which inherits the partners it was paired
        with); otherwise the frame is queued only if every queued state
        differs from it by at least ``queue_spacing`` px, so that the
        consecutive frames of one motion do not fill the queue. The oldest
        frame leaves a full queue.

        Returns the queued frames that stay and whether ``frame`` is admitted.
        """
        cfg = self.config
        kept = []
        nearest = np.inf
        for old in self.queue:
            if old.serial < 0:   # a frame restored from a checkpoint: give it its own serial
                self._anonymous -= 1
                old.serial = self._anonymous
        live = {old.serial for old in self.queue}
        for old in self.queue:
            old.paired &= live
            distance = (np.abs(old.states - frame.states).max()
                        if np.array_equal(old.ids, frame.ids) else np.inf)
            if distance >= cfg.min_pixel_change:
                kept.append(old)
                nearest = min(nearest, distance)
            else:
                frame.paired |= old.paired
        return kept, bool(len(kept) < len(self.queue) or nearest >= cfg.queue_spacing)

    def _pair_samples(self, frame):
        """Build the samples of this frame's pairs, most excited first, within the budget.

        New samples are limited to ``budget`` rows: a target seen in both
        frames of a pair gives, per camera where it moved, two samples (one per
        direction) of 2 rows in each of its N tiles. (The rank-1 updates a frame
        applies are capped by :meth:`_flush`.)

        Returns
        -------
        samples : tuple
            ``cams`` (m,), ``state`` (m, 4) (the stereo state a sample starts
            from: its tiles), ``data`` (m, 16) (phi, p1, p2; normalised).
        skipped : int
            Target pairs skipped (too little motion or image change).
        """
        cfg = self.config
        novel = cfg.pairing == 'novel'
        partners = [old for old in self.queue if not (novel and old.serial in frame.paired)]
        budget = cfg.budget
        cost = 4 * cfg.tilings           # two samples of 2 rows in each of N tiles
        skipped = 0
        pieces = []
        if partners:
            H_forward = np.matmul(invert_transform(np.stack([old.pose for old in partners])),
                                  frame.pose)                  # ^{S_old} E_{S_new}
            score = (rotation_angle(H_forward[:, :3, :3])
                     + np.linalg.norm(H_forward[:, :3, 3], axis=1) / cfg.excitation_length)
            phi_f = visuomotor.motion_features(H_forward)
            phi_b = visuomotor.motion_features(invert_transform(H_forward))
            for p in np.argsort(-score, kind='stable').tolist():
                old = partners[p]
                if score[p] < cfg.min_excitation:
                    skipped += len(old.ids)
                    continue
                if budget < cost:
                    break
                common, i_new, i_old = np.intersect1d(frame.ids, old.ids, return_indices=True)
                if not len(common):
                    continue
                if novel:
                    frame.paired.add(old.serial)
                    old.paired.add(frame.serial)
                s_new, s_old = frame.states[i_new], old.states[i_old]
                change = np.hypot(s_new[:, 0::2] - s_old[:, 0::2], s_new[:, 1::2] - s_old[:, 1::2])
                for c in range(2):
                    moved = np.flatnonzero(change[:, c] >= cfg.min_pixel_change)
                    skipped += len(common) - len(moved)
                    moved = moved[:max(budget // cost, 0)]
                    budget -= cost * len(moved)
                    if len(moved):
                        cam = slice(2 * c, 2 * c + 2)
                        a, b = s_new[moved], s_old[moved]
                        pieces.append((c, np.stack([a, b], axis=1), np.stack([phi_f[p], phi_b[p]]),
                                       np.stack([a[:, cam], b[:, cam]], axis=1),
                                       np.stack([b[:, cam], a[:, cam]], axis=1)))
        m = 2 * sum(len(piece[1]) for piece in pieces)
        cams = np.empty(m, dtype=np.int64)
        state = np.empty((m, 4))
        data = np.empty((m, _SAMPLE))
        row = 0
        for c, states, phi, p1, p2 in pieces:
            n = 2 * len(states)
            cams[row:row + n] = c
            state[row:row + n] = states.reshape(n, 4)
            data[row:row + n, :12] = np.tile(phi, (n // 2, 1))
            data[row:row + n, 12:14] = p1.reshape(n, 2)
            data[row:row + n, 14:16] = p2.reshape(n, 2)
            row += n
        data[:, 12:16] = (data[:, 12:16] - np.tile(self._centre, 2)) / self._scale
        return (cams, state, data), skipped

    @staticmethod
    def _rig_rows(method, shape, states, *args):
        """Call a rig-model method on states (n, 4); NaN rows for the states it cannot take.

        The rig model refuses a whole call (ValueError) before its first
        estimate, or when one state triangulates behind a camera; then each
        state is tried alone. ``shape`` is the method's output shape per state.
        """
        try:
            return np.asarray(method(states, *args), dtype=np.float64).reshape(
                (len(states),) + shape)
        except ValueError:
            out = np.full((len(states),) + shape, np.nan)
        for n in range(len(states)):
            try:
                out[n] = np.asarray(method(states[n:n + 1], *args), dtype=np.float64)[0]
            except ValueError:
                continue
        return out

    def _learn(self, samples):
        """Distribute samples to their tiles (bootstrap buffers or deferred updates); flush.

        Returns the rank-1 updates applied, at most ``budget`` (:meth:`_flush`).
        """
        cams, state, data = samples
        N = self.config.tilings
        created = np.zeros(0, dtype=np.int64)
        if len(cams):
            slots, created = self.store.acquire(self.coder.keys(state), self._tick)
            for c in range(2):
                self.banks[c].clear(created)
                self._boot[c].remove(created)
            job_slot = slots.ravel()
            job_sample = np.repeat(np.arange(len(cams)), N)
            job_cam = cams[job_sample]
        count = 0
        for c in range(2):
            if len(cams):
                mine = job_cam == c
                active = self.banks[c].active[job_slot]
                self._collect(c, job_slot[mine & ~active], job_sample[mine & ~active], data)
                self._defer(c, job_slot[mine & active], data[job_sample[mine & active]],
                            created)
            count += self._flush(c, limit=self.config.budget - count)
        return count

    def _defer(self, c, slots, rows, created):
        """Add samples to camera ``c``'s pending updates; drop those of re-used slots."""
        old_slots, old_rows, old_ticks = self._pending[c]
        keep = ~np.isin(old_slots, created)
        self._pending[c] = (np.concatenate([old_slots[keep], slots]),
                            np.concatenate([old_rows[keep], rows]),
                            np.concatenate([old_ticks[keep],
                                            np.full(len(slots), self._tick, dtype=np.int64)]))

    def _flush(self, c, everything=False, limit=None):
        """Apply the pending samples of tiles that have a full block or waited long enough.

        A tile touched by one sample per frame would otherwise be read and
        written whole (36 x 36 doubles) for two rows: deferring its samples
        until ``max_block`` of them are pending, or for at most ``max_delay``
        frames, moves the update from memory-bound to compute-bound. At most
        ``limit`` rows (2 per sample) are applied, the oldest samples first;
        the others stay pending.
        """
        slots, rows, ticks = self._pending[c]
        if not len(slots):
            return 0
        cfg = self.config
        if everything:
            due = np.ones(len(slots), dtype=bool)
        else:
            unique, inverse, counts = np.unique(slots, return_inverse=True, return_counts=True)
            oldest = np.full(len(unique), np.iinfo(np.int64).max)
            np.minimum.at(oldest, inverse, ticks)
            ready = (counts >= cfg.max_block) | (oldest <= self._tick - cfg.max_delay)
            due = ready[inverse]
        if limit is not None:
            due = np.flatnonzero(due)
            due = np.isin(np.arange(len(slots)),
                          due[np.argsort(ticks[due], kind='stable')[:max(limit // 2, 0)]])
        if not due.any():
            return 0
        self._pending[c] = (slots[~due], rows[~due], ticks[~due])
        return self._update(c, slots[due], rows[due])

    def flush(self):
        """Apply every pending rank-1 update now; return how many were applied."""
        count = sum(self._flush(c, everything=True) for c in range(2))
        self.stats.rank1_updates += count
        return count

    def _collect(self, c, slots, sample_index, data):
        """Append samples to the bootstrap buffers of camera ``c``; bootstrap ready tiles.

        Reservoir sampling (``kernels.collect_samples``): a tile's buffer stays
        a uniform sample of all its samples, so its excitation does not
        collapse onto the latest motion.
        """
        if not len(slots):
            return
        cfg = self.config
        order = np.argsort(slots, kind='stable')
        slots, sample_index = slots[order], sample_index[order]
        unique, starts = np.unique(slots, return_index=True)
        self.stats.bootstrap_samples += len(slots)
        pool = self._boot[c]
        rows = pool.rows(unique)
        ready = kernels.collect_samples(
            rows, pool.data, pool.count, pool.checked, np.append(starts, len(slots)),
            sample_index.astype(np.int64), np.ascontiguousarray(data),
            self._rng.random(len(slots)), cfg.bootstrap_min_samples, _CHECK_EVERY)
        if ready.any():
            self._bootstrap(c, unique[ready])

    def _bootstrap(self, c, ready):
        """Bootstrap the tiles ``ready`` (array of slots) whose samples are well conditioned."""
        cfg = self.config
        pool = self._boot[c]
        held = np.minimum(pool.count[pool.index[ready]], cfg.bootstrap_max_samples)
        sizes = held - held % _CHECK_EVERY
        for n in np.unique(sizes).tolist():
            group = ready[sizes == n]
            buf = pool.data[pool.index[group], :n]
            # Tiles of one state first collect the same samples: solve each set once.
            digest = [hash(b.tobytes()) for b in buf]
            _, first, inverse = np.unique(digest, return_index=True, return_inverse=True)
            theta, sigma, noise, ok = (value[inverse] for value in bootstrap_parameters(
                buf[first, :, :12], buf[first, :, 12:14], buf[first, :, 14:16], cfg.mode,
                cfg.bootstrap_rcond, cfg.refine_iterations))
            if not np.any(ok):
                continue
            slots = group[ok]
            seen = 2 * pool.count[pool.index[slots]]
            self.banks[c].start(slots, theta[ok], sigma[ok], noise=noise[ok], rows=seen)
            pool.remove(slots)
            self.stats.bootstrapped_tiles += int(ok.sum())

    def _update(self, c, slots, data):
        """Rank-1 updates of camera ``c``'s bootstrapped tiles from their samples (m, 16).

        Each tile's samples are applied in their order, in blocks of
        ``max_block`` samples whose rows are built at the tile's parameters
        after the previous block (``kernels.learn_samples``, Eqs. 14 and 16).
        """
        if not len(slots):
            return 0
        bank = self.banks[c]
        order = np.argsort(slots, kind='stable')
        unique, starts = np.unique(slots[order], return_index=True)
        self._updated_tiles += len(unique)
        live, square, bad = kernels.learn_samples(
            bank.theta, bank.sigma, unique, np.append(starts, len(slots)).astype(np.int64),
            np.ascontiguousarray(data[order]), self.config.mode == 'extended',
            self.config.max_block, *bank.forgetting_arguments())
        return bank.record(unique, live, square, bad)

    # ------------------------------------------------------------------- query
    def _tile_slots(self, state):
        state = check_finite('state', state, (4,))
        slots = self.store.find(self.coder.keys(state[None])[0])
        return state, slots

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
        """Eq. 18 for one state: an :class:`_Estimate` (theta and what it is made of)."""
        state, slots = self._tile_slots(state)
        dim = visuomotor.N_PARAMETERS
        estimate = _Estimate(state, slots, np.full((2, dim), np.nan), np.full((2, dim), np.nan),
                             np.zeros((2, len(slots)), dtype=bool), np.zeros((2, len(slots))))
        if self.rig is not None:
            estimate.theta = self._rig_theta(state[None])[0]
            return estimate
        for c, bank in enumerate(self.banks):
            index = np.maximum(slots, 0)
            active = (slots >= 0) & bank.active[index]
            weights = active.astype(np.float64)
            if self.config.average == 'precision':
                weights = weights / np.maximum(bank.noise[index], 1e-12)
            mean, count = tiles.tile_average(bank.theta[index], active, weights)
            estimate.active[c] = active
            if count:
                estimate.weights[c] = weights / weights.sum()
                estimate.native[c] = mean
                estimate.theta[c] = self._to_pixels @ self._theta_from_native(mean)
        return estimate

    def _rig_theta(self, states):
        """Return the rig model's pixel-unit parameters (n, 2, 36) of states (n, 4); NaN if none.

        With the image residual field, each state is first corrected to the
        rig model's image (``x_m + delta(x_m) = state``) and the parameters are
        carried through the field's local affine map.
        """
        if self.field is None:
            return self._rig_rows(self.rig.parameters, (2, 36), states)
        model = self.field.correct(states)
        theta = self._rig_rows(self.rig.parameters, (2, 36), model)
        offset, jacobian = self.field.offset(model), self.field.jacobian(model)
        return np.stack([parameters_through_field(theta[n], model[n], offset[n], jacobian[n])
                         for n in range(len(states))])

    def rig_confidences(self, states):
        """Return the :class:`Confidence` of each of states (n, 4) at once (rig modes).

        The same values as :meth:`confidence` state by state, with one call of
        the rig model for all states (the learner node rates every target of a
        frame).
        """
        if self.rig is None:
            raise ValueError('rig_confidences needs a rig mode (hybrid or rig)')
        states = check_finite('states', states, (None, 4))
        theta = self._rig_theta(states)
        sigma = self._rig_rows(self.rig.sigma_px, (2,), states)
        coverage = np.full(2, 1.0 if self.rig.observable else 0.0)
        out = []
        for n in range(len(states)):
            sigma_px = sigma[n] if np.all(np.isfinite(theta[n])) else np.full(2, np.inf)
            value = float(np.min(coverage / (1.0 + sigma_px ** 2)))
            out.append(Confidence(np.zeros(2, dtype=np.int64), coverage.copy(), sigma_px,
                                  np.zeros(2), value, theta[n]))
        return out

    def _theta_from_native(self, params):
        """Return theta (normalised units) of the estimators' own parameters."""
        if self.config.mode == 'extended':
            return visuomotor.theta_from_ratio_parameters(params)
        return params

    def tile_parameters(self, state, tiling=0):
        """Return one tile's pixel-unit parameters (2, 36) and rank-1 updates (2,).

        The tile of tiling ``tiling`` that holds ``state`` (4,); NaN and 0 for a
        camera whose tile is not held or not bootstrapped (for experiments that
        follow a single tile, like the paper's Fig. 4).
        """
        state, slots = self._tile_slots(state)
        slot = int(slots[tiling])
        theta = np.full((2, visuomotor.N_PARAMETERS), np.nan)
        updates = np.zeros(2, dtype=np.int64)
        for c, bank in enumerate(self.banks):
            if slot >= 0 and bank.active[slot]:
                theta[c] = self._to_pixels @ self._theta_from_native(bank.theta[slot])
                updates[c] = bank.updates[slot]
        return theta, updates

    def tile_rows(self, state, tiling=0):
        """Return the rows (rank-1 updates) one tile has consumed, per camera (2,).

        Counts the rows of every sample the tile received while bootstrapping
        (its batch solution stands for them, including those the reservoir
        dropped) plus its rank-1 updates since; the tile of tiling ``tiling``
        that holds ``state`` (4,), 0 where not held. This is the x axis of the
        paper's Fig. 4. Samples still deferred (see :meth:`flush`) are not counted.
        """
        state, slots = self._tile_slots(state)
        slot = int(slots[tiling])
        rows = np.zeros(2, dtype=np.int64)
        for c, bank in enumerate(self.banks):
            if slot < 0:
                continue
            if bank.active[slot]:
                rows[c] = bank.bootstrap_rows[slot] + bank.updates[slot]
            elif slot in self._boot[c]:
                rows[c] = 2 * self._boot[c][slot][1]
        return rows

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
        n_tiles = e.active.sum(axis=1)
        sigma_px = np.full(2, np.inf)
        updates = np.zeros(2)
        for c, bank in enumerate(self.banks):
            if n_tiles[c]:
                updates[c] = bank.updates[e.slots[e.active[c]]].mean()
        if self.rig is not None:
            coverage = np.full(2, 1.0 if self.rig.observable else 0.0)
            if np.all(np.isfinite(e.theta)):
                sigma_px = self._rig_rows(self.rig.sigma_px, (2,), e.state[None])[0]
        else:
            coverage = n_tiles / self.config.tilings
            for c, bank in enumerate(self.banks):
                if not n_tiles[c]:
                    continue
                used = e.slots[e.active[c]]
                w = e.weights[c][e.active[c]]
                # The tiles of a state learn from the same samples (their errors are
                # correlated, not independent): the weighted mean of their covariances.
                cov = np.einsum('t,tpq->pq', w * bank.noise[used], bank.sigma[used])
                p1 = (e.state[2 * c:2 * c + 2] - self._centre) / self._scale
                if self.config.mode == 'extended':
                    _, J, _ = visuomotor.ratio_prediction_jacobian(e.native[c], self._references,
                                                                   p1)
                else:
                    _, J, _ = visuomotor.prediction_jacobian(e.native[c], self._references, p1)
                variance = np.einsum('mrp,pq,mrq->mr', J, cov, J).mean()
                sigma_px[c] = self._scale * np.sqrt(max(variance, 0.0))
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
        if self.rig is not None:
            if self.field is None:
                return self.rig.predict(state[None], H)[0]
            model = self.rig.predict(self.field.correct(state[None]), H)
            return (model + self.field.offset(model))[0]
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
        self.queue = []

    def reset_covariance(self, variance=1.0):
        """Covariance reset of every bootstrapped tile (to adapt after a change)."""
        held = np.flatnonzero(self.store.keys >= 0)
        for bank in self.banks:
            bank.reset_covariance(held, variance)

    def memory_bound_bytes(self):
        """Return the bytes the tiles may hold at most: banks and bootstrap buffers.

        The banks are allocated at their capacity (their pages are touched as
        tiles fill); the bootstrap buffers grow up to one per slot. The rig
        model's and the residual field's arrays are of fixed size and not
        counted.
        """
        banks = sum(value.nbytes for bank in self.banks for value in vars(bank).values()
                    if isinstance(value, np.ndarray))
        return banks + sum(pool.bound_bytes() for pool in self._boot)

    def tile_counts(self):
        """Return (tiles held, bootstrapped tiles per camera (2,))."""
        held = np.flatnonzero(self.store.keys >= 0)
        return len(held), np.array([int(b.active[held].sum()) for b in self.banks])

    def save(self, path):
        """Write the learner to ``path`` (.npz) atomically: temporary file, then rename.

        Pending updates are applied first (:meth:`flush`), so nothing learned is left out.
        The temporary file ``.<name>.<random>.tmp`` sits next to ``path``; the data and
        the folder are synced, so a write killed at any moment leaves the previous file
        intact (and at most that temporary file behind).
        """
        self.flush()
        held = np.flatnonzero(self.store.keys >= 0)
        arrays = {
            'format_version': np.array(FORMAT_VERSION),
            'config': np.array(json.dumps(asdict(self.config), sort_keys=True)),
            'tick': np.array(self._tick),
            'stats': np.array(json.dumps(asdict(self.stats), sort_keys=True)),
            'held': held,
            'keys': self.store.keys[held],
            'last_used': self.store.last_used[held],
        }
        for c, bank in enumerate(self.banks):
            for name, value in bank.state(held).items():
                arrays['cam%d_%s' % (c, name)] = value
            boot = sorted(self._boot[c].items())
            arrays['cam%d_boot_slots' % c] = np.array([s for s, _ in boot], dtype=np.int64)
            arrays['cam%d_boot_counts' % c] = np.array([e[1] for _, e in boot], dtype=np.int64)
            arrays['cam%d_boot_data' % c] = (
                np.stack([e[0] for _, e in boot]) if boot
                else np.zeros((0, self.config.bootstrap_max_samples, _SAMPLE)))
        if self.rig is not None:
            for name, value in self.rig.get_state().items():
                arrays['rig_' + name] = np.asarray(value)
        if self.field is not None:
            for name, value in self.field.state().items():
                arrays['field_' + name] = value
        arrays['queue_poses'] = np.array([f.pose for f in self.queue]).reshape(-1, 4, 4)
        arrays['queue_sizes'] = np.array([len(f.ids) for f in self.queue], dtype=np.int64)
        arrays['queue_ids'] = (np.concatenate([f.ids for f in self.queue])
                               if self.queue else np.zeros(0, dtype=np.int64))
        arrays['queue_states'] = (np.concatenate([f.states for f in self.queue])
                                  if self.queue else np.zeros((0, 4)))
        folder = os.path.dirname(os.path.abspath(path))
        handle, tmp = tempfile.mkstemp(prefix='.%s.' % os.path.basename(path), suffix='.tmp',
                                       dir=folder)
        try:
            with os.fdopen(handle, 'wb') as stream:
                np.savez(stream, **arrays)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        try:
            directory = os.open(folder, os.O_RDONLY)
        except OSError:
            return  # e.g. a platform without directory handles: the rename is done
        try:
            os.fsync(directory)
        except OSError:
            pass
        finally:
            os.close(directory)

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
        import zipfile  # here: the module's imports belong to the rest of the file
        try:
            with zipfile.ZipFile(path) as archive:
                # np.load reads no further than an array's data, so a member's
                # checksum might never be checked: check every member first.
                broken = archive.testzip()
            if broken is not None:
                raise ValueError('checksum of %s does not match (corrupted)' % broken)
            with np.load(path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in archive.files}
        except FileNotFoundError:
            raise
        except Exception as error:  # zipfile, format, checksum and pickle errors: a bad file
            raise ValueError('cannot read learner file %s: %s' % (path, error)) from None
        try:
            version = int(arrays['format_version'])
            saved = json.loads(str(arrays['config']))
        except (KeyError, ValueError, TypeError) as error:
            raise ValueError('%s is not a visuomotor learner file (%s)' % (path, error)) from None
        if version != FORMAT_VERSION:
            raise ValueError('learner file %s has format version %d, expected %d'
                             % (path, version, FORMAT_VERSION))
        mine = json.loads(json.dumps(asdict(self.config), sort_keys=True))
        if not isinstance(saved, dict):
            raise ValueError('learner file %s holds no configuration' % path)
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            raise ValueError('learner file %s was saved with another configuration (differs in: '
                             '%s)' % (path, ', '.join(diff)))

        def array(name, kinds, shape, finite=True):
            """Return array ``name``, checking dtype kind, ``shape`` (None: free), finiteness."""
            if name not in arrays:
                raise ValueError('missing array %s' % name)
            value = arrays[name]
            if value.dtype.kind not in kinds or value.ndim != len(shape) or any(
                    want is not None and have != want for have, want in zip(value.shape, shape)):
                raise ValueError('array %s is %s %s, expected kind %s, shape %s'
                                 % (name, value.dtype, value.shape, kinds, shape))
            if finite and value.dtype.kind == 'f' and not np.all(np.isfinite(value)):
                raise ValueError('array %s contains NaN or Inf' % name)
            return value

        c = self.config
        try:
            array('tick', 'iu', ())
            held = array('held', 'iu', (None,))
            n = len(held)
            if np.any(held < 0) or np.any(held >= c.capacity) or len(np.unique(held)) != n:
                raise ValueError('tile slots out of range or repeated')
            if np.any(array('keys', 'iu', (n,)) < 0):
                raise ValueError('negative tile keys')
            array('last_used', 'iu', (n,))
            for cam in range(2):
                active = array('cam%d_active' % cam, 'b', (n,))
                array('cam%d_updates' % cam, 'iu', (n,))
                for name, shape in (('theta', (n, 36)), ('sigma', (n, 36, 36)), ('noise', (n,))):
                    # Estimators not bootstrapped yet may hold NaN; the others must be finite.
                    value = array('cam%d_%s' % (cam, name), 'f', shape, finite=False)
                    if not np.all(np.isfinite(value[active])):
                        raise ValueError('array cam%d_%s contains NaN or Inf' % (cam, name))
                slots = array('cam%d_boot_slots' % cam, 'iu', (None,))
                if np.any(slots < 0) or np.any(slots >= c.capacity) \
                        or len(np.unique(slots)) != len(slots):
                    raise ValueError('bootstrap slots out of range or repeated')
                counts = array('cam%d_boot_counts' % cam, 'iu', (len(slots),))
                data = array('cam%d_boot_data' % cam, 'f', (len(slots), c.bootstrap_max_samples,
                                                            _SAMPLE), finite=False)
                # Rows beyond a tile's sample count are unused (uninitialised) memory.
                if np.any(counts < 0) or not all(np.all(np.isfinite(d[:k])) for d, k in zip(
                        data, np.minimum(counts, c.bootstrap_max_samples))):
                    raise ValueError('bootstrap samples negative in number or not finite')
            poses = array('queue_poses', 'f', (None, 4, 4))
            sizes = array('queue_sizes', 'iu', (len(poses),))
            if len(poses) > c.queue_length:
                raise ValueError('queue of %d states, queue_length is %d'
                                 % (len(poses), c.queue_length))
            for pose in poses:
                check_transform(pose, 'queued pose')
            array('queue_ids', 'iu', (int(sizes.sum()),))
            array('queue_states', 'f', (int(sizes.sum()), 4))
        except ValueError as error:
            raise ValueError('learner file %s is corrupted: %s' % (path, error)) from None
        fresh = VisuomotorLearner(self.config)
        if fresh.rig is not None:
            try:
                fresh.rig.set_state({name[4:]: value for name, value in arrays.items()
                                     if name.startswith('rig_')})
            except (KeyError, ValueError, TypeError) as error:
                raise ValueError('learner file %s holds a bad rig model: %s'
                                 % (path, error)) from None
        if fresh.field is not None:
            try:
                fresh.field.restore({name[6:]: value for name, value in arrays.items()
                                     if name.startswith('field_')})
            except (KeyError, ValueError, TypeError) as error:
                raise ValueError('learner file %s holds a bad residual field: %s'
                                 % (path, error)) from None
        try:
            fresh._restore(arrays)
            if 'stats' in arrays:  # the counters (files of older versions lack them)
                stats = json.loads(str(arrays['stats']))
                fresh.stats = LearnerStats(**{k: int(stats.get(k, 0))
                                              for k in asdict(fresh.stats)})
        except (KeyError, ValueError, IndexError, TypeError, AttributeError) as error:
            raise ValueError('learner file %s is inconsistent: %s' % (path, error)) from None
        self.__dict__.update(fresh.__dict__)

    def _restore(self, arrays):
        held = arrays['held'].astype(np.int64)
        keys = np.full(self.store.capacity, -1, dtype=np.int64)
        last_used = np.zeros(self.store.capacity, dtype=np.int64)
        keys[held] = arrays['keys']
        last_used[held] = arrays['last_used']
        self.store.restore(keys, last_used)
        for c, bank in enumerate(self.banks):
            bank.restore(held, *(arrays['cam%d_%s' % (c, name)]
                                 for name in ('theta', 'sigma', 'active', 'updates', 'noise')))
            for slot, count, buf in zip(arrays['cam%d_boot_slots' % c].tolist(),
                                        arrays['cam%d_boot_counts' % c].tolist(),
                                        arrays['cam%d_boot_data' % c]):
                self._boot[c][slot] = [buf.copy(), count, count]
        self._tick = int(arrays['tick'])
        offset = 0
        for pose, size in zip(arrays['queue_poses'], arrays['queue_sizes'].tolist()):
            self.queue.append(_Frame(pose, arrays['queue_ids'][offset:offset + size],
                                     arrays['queue_states'][offset:offset + size]))
            offset += size


def bootstrap_parameters(phi, p1, p2, mode, rcond, iterations):
    """Return tiles' first estimates from their samples (vectorised over tiles).

    ``mode='paper'``: the batch least squares of Eq. 12 (Eq. 15 with
    ``Sigma_0^-1 = 0``). ``mode='extended'``: the batch least squares of the
    depth-ratio form of Eq. 12 (``visuomotor.ratio_regressor``, free of the
    bias towards a vanishing denominator), refined by Gauss-Newton on the
    prediction error. A tile is not ready while the column-scaled rows of
    the depth-ratio form (in both modes: they measure the excitation) have a
    reciprocal condition number below ``rcond``, or (extended) while the fit
    lets a sample's point cross behind the camera.

    Parameters
    ----------
    phi : array, shape (b, m, 12)
    p1, p2 : array, shape (b, m, 2)
        Normalised image points before and after, m samples for each of b tiles.
    mode : str
    rcond : float
    iterations : int

    Returns
    -------
    params : array, shape (b, 36)
        ``theta`` (paper) or ``psi`` (extended), the estimator's coordinates.
    sigma : array, shape (b, 36, 36)
        Inverse cross-product matrix of the rows at ``params``.
    noise : array, shape (b,)
        Mean squared residual.
    ok : array of bool, shape (b,)
        Tiles that are ready; the other rows of the results are meaningless.
    """
    b, m = phi.shape[:2]
    y = (p2 - p1).reshape(b, 2 * m)
    A = visuomotor.ratio_regressor(phi, p1, p2).reshape(b, 2 * m, visuomotor.N_PARAMETERS)
    psi, _, ok = rls.batch_solution(A, y, rcond)
    if mode == 'paper':
        A = visuomotor._regressor(phi, p1, p2).reshape(b, 2 * m, visuomotor.N_PARAMETERS)
        theta, sigma, solved = rls.batch_solution(A, y, 1e-12)
        residual = y - np.einsum('bmp,bp->bm', A, np.nan_to_num(theta))
        return theta, sigma, np.mean(residual ** 2, axis=1), ok & solved
    params = np.zeros((b, visuomotor.N_PARAMETERS))
    sigma = np.full((b, visuomotor.N_PARAMETERS, visuomotor.N_PARAMETERS), np.nan)
    noise = np.full(b, np.nan)
    if np.any(ok):
        # Only the well-conditioned tiles are refined: most checks fail, and the
        # Gauss-Newton steps are the expensive part.
        psi, sg, ns, solved = refine_prediction_error(psi[ok], phi[ok], p1[ok], p2[ok],
                                                      iterations)
        _, _, ratio = visuomotor.ratio_prediction_jacobian(psi[:, None, :], phi[ok], p1[ok])
        params[ok], sigma[ok], noise[ok] = psi, sg, ns
        ok = ok.copy()
        ok[ok] = solved & (ratio.min(axis=1) > 0.1)
    return params, sigma, noise, ok


def refine_prediction_error(psi, phi, p1, p2, iterations):
    """Refine depth-ratio parameters by Gauss-Newton on the prediction error (vectorised).

    Parameters
    ----------
    psi : array, shape (b, 36)
        Starting depth-ratio parameters (e.g. the batch solutions).
    phi : array, shape (b, m, 12)
        Motion features of the samples.
    p1, p2 : array, shape (b, m, 2)
        Image points before and after.
    iterations : int
        Gauss-Newton steps; a step that does not lower a tile's error is refused.

    Returns
    -------
    psi : array, shape (b, 36)
    sigma : array, shape (b, 36, 36)
        ``(J^T J)^-1`` at ``psi``.
    noise : array, shape (b,)
        Mean squared prediction error at ``psi``.
    ok : array of bool, shape (b,)
        False where J is rank deficient.
    """
    b, m = phi.shape[:2]

    def evaluate(t):
        predicted, J, _ = visuomotor.ratio_prediction_jacobian(t[:, None, :], phi, p1)
        r = (p2 - predicted).reshape(b, 2 * m)
        return r, J.reshape(b, 2 * m, visuomotor.N_PARAMETERS)

    residual, J = evaluate(psi)
    cost = np.einsum('bm,bm->b', residual, residual)
    for _ in range(iterations):
        JT = np.swapaxes(J, 1, 2)
        normal = np.matmul(JT, J)
        normal += 1e-12 * np.trace(normal, axis1=1, axis2=2)[:, None, None] * np.eye(
            visuomotor.N_PARAMETERS)
        step = np.linalg.solve(normal, np.matmul(JT, residual[..., None]))[..., 0]
        solvable = np.all(np.isfinite(step), axis=1)
        candidate = psi + np.nan_to_num(step)
        r, Jc = evaluate(candidate)
        new_cost = np.einsum('bm,bm->b', r, r)
        better = solvable & np.isfinite(new_cost) & (new_cost < cost)
        if not np.any(better):
            break
        psi = np.where(better[:, None], candidate, psi)
        residual = np.where(better[:, None], r, residual)
        J = np.where(better[:, None, None], Jc, J)
        cost = np.where(better, new_cost, cost)
    _, sigma, ok = rls.batch_solution(J, residual, 1e-10)
    return psi, sigma, cost / (2 * m), ok
