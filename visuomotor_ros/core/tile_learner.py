"""How the tiles learn: the stages of Sec. VII, from a frame to rank-1 updates.

:class:`TileLearner` is the :class:`tile_model.TileModel` (the tiles and
their estimators, Sec. V) with the queue of visited states
(``core.pairing``). One frame runs through the stages of Sec. VII, each a
method named after it:

1. pairing (``VisitedQueue.pair``) and sample building
   (``pairing.build_samples``): the frame's pairs with the queue (Fig. 3), as
   rows ``(phi, p1, p2)`` of Eq. 12;
2. routing (:meth:`TileLearner._route_samples`): each sample to its N tiles
   (Eq. 17);
3. bootstrap (:meth:`TileLearner._collect_bootstrap_samples`,
   :meth:`TileLearner._bootstrap_tiles`): a tile without an estimate buffers
   its samples until Eq. 15 with ``Sigma_0^-1 = 0`` is well conditioned
   (Sec. IV);
4. deferral (:meth:`TileLearner._defer_updates`,
   :meth:`TileLearner._apply_due_updates`): a bootstrapped tile's samples
   wait until a block is full or ``max_delay`` frames passed;
5. rank-1 update (:meth:`TileLearner._rank1_update`): Eqs. 14 and 16 (or the
   extended mode's prediction-error rows), in the compiled kernel.
"""

from dataclasses import astuple, dataclass, replace

import numpy as np

from visuomotor_ros.core import kernels
from visuomotor_ros.core.bootstrap import bootstrap_parameters, SAMPLE_WIDTH
from visuomotor_ros.core.pairing import (build_samples, QueuedFrame, QueueUndo, Samples,
                                         VisitedQueue)
from visuomotor_ros.core.tile_model import TILE_MODES, TileModel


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


@dataclass
class PendingSamples:
    """The samples waiting for one camera's bootstrapped tiles (the deferral stage).

    Attributes
    ----------
    slots : array of int64, shape (k,)
        The tile of each sample.
    samples : array, shape (k, 16)
        ``phi, p1, p2`` (normalised).
    ticks : array of int64, shape (k,)
        The frame (tick) each arrived in.
    """

    slots: np.ndarray
    samples: np.ndarray
    ticks: np.ndarray

    @classmethod
    def empty(cls):
        """Return no samples."""
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, SAMPLE_WIDTH)),
                   np.zeros(0, dtype=np.int64))

    def __len__(self):
        """Return the number of samples waiting."""
        return len(self.slots)

    def added(self, slots, samples, tick, dropped):
        """Return these samples without those of slots ``dropped``, plus new ones at ``tick``."""
        kept = self if not len(dropped) else self.select(~np.isin(self.slots, dropped))
        return PendingSamples(np.concatenate([kept.slots, slots]),
                              np.concatenate([kept.samples, samples]),
                              np.concatenate([kept.ticks,
                                              np.full(len(slots), tick, dtype=np.int64)]))

    def due(self, tick, max_block, max_delay, limit=None):
        """Return the mask (k,) of samples whose tile has ``max_block`` or waited ``max_delay``.

        ``tick=None`` makes every sample due. At most ``limit`` rows (2 per
        sample) are due, the oldest samples first.
        """
        everything = tick is None
        return kernels.pending_due(
            np.ascontiguousarray(self.slots, dtype=np.int64),
            np.ascontiguousarray(self.ticks, dtype=np.int64), 0 if everything else tick,
            0 if everything else max_block, max_delay, -1 if limit is None else max(limit, 0))

    def select(self, mask):
        """Return the samples of ``mask`` (k,) (``take``: a boolean index of rows is slower)."""
        rows = np.flatnonzero(mask)
        return PendingSamples(self.slots.take(rows), self.samples.take(rows, axis=0),
                              self.ticks.take(rows))


@dataclass
class FrameUndo:
    """What a frame refused midway (:meth:`TileLearner.observe`) must leave as it was."""

    stats: LearnerStats
    tick: int
    queue: QueueUndo


class TileLearner(TileModel):
    """The tiles, learning: the queue of visited states feeds their estimators (Sec. VII).

    Parameters
    ----------
    config : LearnerConfig
        In the rig modes (not in ``TILE_MODES``) nothing is learned: the
        queue and the counters are kept.

    Attributes
    ----------
    pending : list of 2 PendingSamples
        The deferred samples of bootstrapped tiles, per camera.
    visited : pairing.VisitedQueue
    stats : LearnerStats
    tick : int
        Frames observed (the serial of the last one).
    rng : numpy.random.Generator
        Draws the bootstrap buffers' reservoir sampling (``seed``).

    The tiles themselves: :class:`TileModel`'s attributes.
    """

    def __init__(self, config):
        super().__init__(config)
        self.rng = np.random.default_rng(config.seed)
        self.pending = [PendingSamples.empty(), PendingSamples.empty()]
        self.visited = VisitedQueue()
        self.stats = LearnerStats()
        #: Samples left out because their frame needed more tiles than the store holds (a
        #: count of this process, like the store's evictions; not saved).
        self.samples_over_capacity = 0
        self.tick = 0
        self._updated_tiles = 0

    # ----------------------------------------------------------------- learning
    def observe(self, ids, states, pose):
        """Learn one checked frame (Sec. VII); return the rank-1 updates made.

        Parameters
        ----------
        ids : array of int, shape (n,)
        states : array, shape (n, 4)
            ``visuomotor.check_features``' ids and stereo states (px).
        pose : array, shape (4, 4)
            Hand pose ``^B E_S`` (checked).

        Raises
        ------
        ValueError
            On a state outside the tile coder's range, or a frame whose tiles
            do not fit the store; every counter, the tick and the queue's
            partner sets are then as they were.
        """
        if len(ids):
            self.coder.coordinates(states)
        undo = FrameUndo(replace(self.stats), self.tick, self.visited.snapshot())
        try:
            return self._learn_frame(ids, states, pose)
        except ValueError:
            self.stats, self.tick = undo.stats, undo.tick
            self.visited.restore(undo.queue)
            raise

    def _learn_frame(self, ids, states, pose):
        """Queue the frame and learn its pairs (Sec. VII, Fig. 3: queue, pairs, updates)."""
        self.stats.frames += 1
        self.tick += 1
        self.stats.last_updates = 0
        frame = QueuedFrame(pose, ids, states, serial=self.tick)
        if not len(ids) or not self.visited.moved(frame, self.config):
            return 0
        kept, admitted = self.visited.plan(frame, self.config)
        count = 0
        if self.config.mode in TILE_MODES and (admitted or self.config.pairing == 'all'):
            count, cleared = self._learn_pairs(frame)
            if cleared:
                kept = []
        if admitted:
            self.stats.frames_queued += 1
        self.visited.settle(kept, frame, admitted, self.config)
        self.stats.rank1_updates += count
        self.stats.last_updates = count
        return count

    def _learn_pairs(self, frame):
        """Pair the frame with the queue, build and route its samples; return (updates, clear).

        Sec. VII: the new state and every queued one teach each other, in
        both directions (Fig. 3). ``clear``: at least half of the tiles
        updated alarmed (change detection), so the queue's states, seen before
        the change, must go.
        """
        alarms = sum(bank.alarms for bank in self.banks)
        self._updated_tiles = 0
        pairs, skipped = self.visited.pair(frame, self.config)
        self.stats.skipped_pairs += skipped
        count = self._route_samples(build_samples(pairs, self.normalisation))
        alarms = sum(bank.alarms for bank in self.banks) - alarms
        self.stats.change_alarms += alarms
        clear = bool(alarms and 2 * alarms >= self._updated_tiles)
        if clear:
            self.stats.queue_clears += 1
        return count, clear

    def _route_samples(self, samples):
        """Send each sample to its N tiles (Eq. 17): bootstrap buffers or deferred updates.

        New tiles are acquired in the store (a tile evicted and re-used starts
        empty); samples past what the store can hold at once are left out and
        counted (``samples_over_capacity``). Then per camera the due deferred
        samples are applied; returns the rank-1 updates applied, at most
        ``budget`` (:meth:`_apply_due_updates`).
        """
        N = self.config.tilings
        created = np.zeros(0, dtype=np.int64)
        if len(samples.cams):
            fit, slots, created = self.store.acquire_leading(self.coder.keys(samples.states),
                                                             self.tick)
            if fit < len(samples.cams):
                # More tiles than the store holds: the first samples (the most excited
                # pairs, pairing's order) are learned, the others counted and left out.
                self.samples_over_capacity += len(samples.cams) - fit
                samples = Samples(*(a[:fit] for a in astuple(samples)))
            for c in range(2):
                self.banks[c].clear(created)
                self.buffers[c].remove(created)
            job_slot = slots.ravel()
            job_sample = np.repeat(np.arange(len(samples.cams)), N)
            job_cam = samples.cams[job_sample]
        count = 0
        for c in range(2):
            if len(samples.cams):
                mine = job_cam == c
                active = self.banks[c].active[job_slot]
                self._collect_bootstrap_samples(c, job_slot[mine & ~active],
                                                job_sample[mine & ~active], samples.data)
                self._defer_updates(c, job_slot[mine & active],
                                    samples.data.take(job_sample[mine & active], axis=0),
                                    created)
            count += self._apply_due_updates(c, limit=self.config.budget - count)
        return count

    def _collect_bootstrap_samples(self, c, slots, sample_index, data):
        """Buffer samples of camera ``c``'s tiles without an estimate; bootstrap ready tiles.

        Sec. IV's bootstrap gathers rows until Eq. 15 can be solved once:
        ``slots`` (k,) receive ``data[sample_index]`` (``data`` (m, 16)) into
        uniform reservoirs (``BootstrapBuffers.collect``); the tiles due for
        a conditioning check go to :meth:`_bootstrap_tiles`.
        """
        if not len(slots):
            return
        order = kernels.group_slots(np.ascontiguousarray(slots, dtype=np.int64))[0]
        slots, sample_index = slots[order], sample_index[order]
        self.stats.bootstrap_samples += len(slots)
        ready = self.buffers[c].collect(slots, sample_index, data, self.rng.random(len(slots)),
                                        self.config.bootstrap_min_samples)
        if len(ready):
            self._bootstrap_tiles(c, ready)

    def _bootstrap_tiles(self, c, ready):
        """Bootstrap the tiles ``ready`` (slots) whose samples are well conditioned (Eq. 15).

        Eq. 15 with ``Sigma_0^-1 = 0`` on the buffered samples
        (:func:`bootstrap.bootstrap_parameters`); a tile that passes starts
        its estimator (``Sigma_1``, Sec. IV) and drops its buffer.
        """
        cfg = self.config
        buffers = self.buffers[c]
        for group, inverse, samples in buffers.checked_samples(ready):
            # Tiles of one state first collect the same samples: each set is solved once.
            theta, sigma, noise, ok = bootstrap_parameters(
                samples[:, :, :12], samples[:, :, 12:14], samples[:, :, 14:16], cfg.mode,
                cfg.bootstrap_rcond, cfg.refine_iterations)
            passed = ok[inverse]
            if not np.any(passed):
                continue
            slots, sets = group[passed], inverse[passed]
            self.banks[c].start(slots, theta[sets], sigma[sets], noise=noise[sets],
                                rows=2 * buffers.received(slots))
            buffers.remove(slots)
            self.stats.bootstrapped_tiles += len(slots)

    def _defer_updates(self, c, slots, samples, created):
        """Add samples (k, 16) of camera ``c``'s tiles ``slots`` to its pending updates.

        The deferral stage: their rows (Eq. 12) wait for the rank-1 updates of
        Eqs. 14 and 16 (:meth:`_apply_due_updates`). Those pending for the
        slots just ``created`` (evicted and re-used) are dropped.
        """
        self.pending[c] = self.pending[c].added(slots, samples, self.tick, created)

    def _apply_due_updates(self, c, everything=False, limit=None):
        """Apply the pending samples of tiles that have a full block or waited long enough.

        The deferral stage's end: the due samples go to the rank-1 updates of
        Eqs. 14 and 16 (:meth:`_rank1_update`). A tile touched by one sample
        per frame would otherwise be read and written whole (36 x 36 doubles)
        for two rows: deferring its samples until ``max_block`` of them are
        pending, or for at most ``max_delay`` frames, moves the update from
        memory-bound to compute-bound. At most
        ``limit`` rows (2 per sample) are applied, the oldest samples first;
        the others stay pending. Returns the rank-1 updates applied.
        """
        pending = self.pending[c]
        if not len(pending):
            return 0
        due = pending.due(None if everything else self.tick, self.config.max_block,
                          self.config.max_delay, limit)
        if not due.any():
            return 0
        self.pending[c] = pending.select(~due)
        block = pending.select(due)
        return self._rank1_update(c, block.slots, block.samples)

    def _rank1_update(self, c, slots, data):
        """Rank-1 updates of camera ``c``'s bootstrapped tiles from their samples (m, 16).

        Each tile's samples are applied in their order, in blocks of
        ``max_block`` samples whose rows are built at the tile's parameters
        after the previous block (``kernels.learn_samples``, Eqs. 14 and 16).
        Returns the rows applied.
        """
        if not len(slots):
            return 0
        bank = self.banks[c]
        order, unique, starts = kernels.group_slots(np.ascontiguousarray(slots, dtype=np.int64))
        self._updated_tiles += len(unique)
        live, square, bad = kernels.learn_samples(
            bank.theta, bank.sigma, unique, starts, data.take(order, axis=0),
            self.config.mode == 'extended',
            self.config.max_block, *bank.forgetting_arguments())
        return bank.record(unique, live, square, bad)

    def flush(self):
        """Apply every pending rank-1 update now; return how many were applied."""
        count = sum(self._apply_due_updates(c, everything=True) for c in range(2))
        self.stats.rank1_updates += count
        return count
