"""The tiles of Sec. V: per camera, one estimator of the 36 parameters per visited tile.

A state ``s = (Lx, Ly, Rx, Ry)`` is encoded by N tiles (Eq. 17,
``tiles.TileCoder``); the store (``tiles.TileStore``) holds the visited ones,
and per camera an ``rls.RLSBank`` holds one estimator per store slot, or,
for a tile not bootstrapped yet, a buffer of its samples
(``bootstrap.BootstrapBuffers``). :class:`TileModel` is what the tiles hold
and what they answer: a state's parameters are the average of its tiles'
(:meth:`TileModel.average`, Eq. 18), rated by :meth:`TileModel.rate`. How the
tiles learn is ``core.tile_learner``.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core import rls, tiles, visuomotor
from visuomotor_ros.core.bootstrap import BootstrapBuffers
from visuomotor_ros.core.geometry import check_finite
from visuomotor_ros.core.pairing import ImageNormalisation

#: Modes whose tiles learn the whole visuomotor function (bootstrapped from their samples).
TILE_MODES = ('extended', 'paper')


@dataclass
class TileEstimate:
    """Eq. 18 for one state, with what it is made of (for confidence and prediction).

    Attributes
    ----------
    state : array, shape (4,)
    slots : array of int64, shape (N,)
        The state's tile slots, -1 where not held.
    theta : array, shape (2, 36)
        Pixel-unit parameters per camera, NaN where none.
    native : array, shape (2, 36)
        The estimators' own coordinates (tile modes), NaN where none.
    active : array of bool, shape (2, N)
        The tiles averaged.
    weights : array, shape (2, N)
        Their normalised weights.
    """

    state: np.ndarray
    slots: np.ndarray
    theta: np.ndarray
    native: np.ndarray
    active: np.ndarray
    weights: np.ndarray

    @classmethod
    def empty(cls, state, slots):
        """Return the estimate of no tile: NaN parameters."""
        dim = visuomotor.N_PARAMETERS
        return cls(state, slots, np.full((2, dim), np.nan), np.full((2, dim), np.nan),
                   np.zeros((2, len(slots)), dtype=bool), np.zeros((2, len(slots))))


class TileModel:
    """The tiles of both cameras and what they answer (Sec. V, Eqs. 17-18).

    Parameters
    ----------
    config : LearnerConfig
        In the rig modes (not in ``TILE_MODES``) the store holds one state's
        tiles only, and nothing learns them.

    Attributes
    ----------
    config : LearnerConfig
        Read at every use: assigning another (e.g. another budget) applies it.
    coder : tiles.TileCoder
    store : tiles.TileStore
    banks : list of 2 rls.RLSBank
        The estimators of the left and right camera, one per store slot.
    buffers : list of 2 BootstrapBuffers
        The samples of the tiles not bootstrapped yet, per camera.
    normalisation : pairing.ImageNormalisation
    references : array, shape (m, 4, 4)
        Reference motions the confidence predicts (``visuomotor.reference_motions``).
    """

    def __init__(self, config):
        self.config = config
        self.coder = tiles.TileCoder(config.tile_widths, config.tilings)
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
        self.normalisation = ImageNormalisation.of_image(config.image_size, config.normalise)
        self.buffers = [BootstrapBuffers(capacity, config.bootstrap_max_samples)
                        for _ in range(2)]
        self.references = visuomotor.reference_motions()

    # ------------------------------------------------------------------- query
    def tile_slots(self, state):
        """Return the checked state (4,) and the slots (N,) of its tiles, -1 where not held."""
        state = check_finite('state', state, (4,))
        return state, self.store.find(self.coder.keys(state[None])[0])

    def average(self, state, slots):
        """Return the :class:`TileEstimate` of ``state`` over its tiles ``slots`` (Eq. 18).

        The mean of the bootstrapped tiles' parameters, weighted by their
        precision (inverse innovation variance) unless ``average='mean'``.
        """
        estimate = TileEstimate.empty(state, slots)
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
                estimate.theta[c] = self.normalisation.to_pixels @ self.theta_from_native(mean)
        return estimate

    def rate(self, estimate):
        """Return ``(tiles, coverage, sigma_px, updates)``, each (2,), of a :class:`TileEstimate`.

        ``tiles``: the bootstrapped tiles averaged (of N), ``coverage`` their
        share; ``sigma_px``: the predicted pixel deviation of Eq. 12's
        prediction with the Eq. 18 mean over the reference motions (Jacobian
        at that mean, covariance the same weighted mean of the tiles'
        covariances), inf without tiles; ``updates``: their mean rank-1 updates.
        """
        tiles_used = estimate.active.sum(axis=1)
        sigma_px = np.full(2, np.inf)
        updates = np.zeros(2)
        for c, bank in enumerate(self.banks):
            if tiles_used[c]:
                updates[c] = bank.updates[estimate.slots[estimate.active[c]]].mean()
                sigma_px[c] = self._sigma_px(c, estimate)
        return tiles_used, tiles_used / self.config.tilings, sigma_px, updates

    def _sigma_px(self, c, estimate):
        """Return camera ``c``'s predicted pixel deviation of ``estimate`` (see :meth:`rate`)."""
        bank, norm = self.banks[c], self.normalisation
        used = estimate.slots[estimate.active[c]]
        w = estimate.weights[c][estimate.active[c]]
        # The tiles of a state learn from the same samples (their errors are
        # correlated, not independent): the weighted mean of their covariances.
        cov = np.einsum('t,tpq->pq', w * bank.noise[used], bank.sigma[used])
        p1 = norm.points(estimate.state[2 * c:2 * c + 2])
        if self.config.mode == 'extended':
            _, J, _ = visuomotor.ratio_prediction_jacobian(estimate.native[c], self.references,
                                                           p1)
        else:
            _, J, _ = visuomotor.prediction_jacobian(estimate.native[c], self.references, p1)
        variance = np.einsum('mrp,pq,mrq->mr', J, cov, J).mean()
        return norm.scale * np.sqrt(max(variance, 0.0))

    def theta_from_native(self, params):
        """Return theta (normalised units) of the estimators' own parameters."""
        if self.config.mode == 'extended':
            return visuomotor.theta_from_ratio_parameters(params)
        return params

    def tile_parameters(self, state, tiling=0):
        """Return one tile's pixel-unit parameters (2, 36) and rank-1 updates (2,).

        See ``VisuomotorLearner.tile_parameters``.
        """
        state, slots = self.tile_slots(state)
        slot = int(slots[tiling])
        theta = np.full((2, visuomotor.N_PARAMETERS), np.nan)
        updates = np.zeros(2, dtype=np.int64)
        for c, bank in enumerate(self.banks):
            if slot >= 0 and bank.active[slot]:
                theta[c] = self.normalisation.to_pixels @ self.theta_from_native(bank.theta[slot])
                updates[c] = bank.updates[slot]
        return theta, updates

    def tile_rows(self, state, tiling=0):
        """Return the rows one tile has consumed, per camera (2,); see ``VisuomotorLearner``."""
        state, slots = self.tile_slots(state)
        slot = int(slots[tiling])
        rows = np.zeros(2, dtype=np.int64)
        for c, bank in enumerate(self.banks):
            if slot < 0:
                continue
            if bank.active[slot]:
                rows[c] = bank.bootstrap_rows[slot] + bank.updates[slot]
            elif slot in self.buffers[c]:
                rows[c] = 2 * self.buffers[c][slot].count
        return rows

    # -------------------------------------------------------------- lifecycle
    def reset_covariance(self, variance=1.0):
        """Covariance reset of every bootstrapped tile (to adapt after a change)."""
        held = np.flatnonzero(self.store.keys >= 0)
        for bank in self.banks:
            bank.reset_covariance(held, variance)

    def memory_bound_bytes(self):
        """Return the bytes the tiles may hold at most: banks and bootstrap buffers."""
        banks = sum(value.nbytes for bank in self.banks for value in vars(bank).values()
                    if isinstance(value, np.ndarray))
        return banks + sum(buffers.bound_bytes() for buffers in self.buffers)

    def tile_counts(self):
        """Return (tiles held, bootstrapped tiles per camera (2,))."""
        held = np.flatnonzero(self.store.keys >= 0)
        return len(held), np.array([int(b.active[held].sum()) for b in self.banks])
