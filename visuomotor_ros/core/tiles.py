"""Tile coding of the 4-D stereo state (Eqs. 17-18) and the sparse store of visited tiles.

A state ``s = (Lx, Ly, Rx, Ry)`` (pixels) lies in one tile of each of N
tilings (Eq. 17). Tiling n is shifted by ``offset[n, d] = ((n * k_d) mod N) / N
* width_d`` with ``k`` the first four odd numbers coprime with N
(:func:`displacements`; ``(1, 3, 5, 7)`` unless 3, 5 or 7 divides N): odd
numbers spread the tilings' corners over the tile instead of along its
diagonal, and a ``k_d`` coprime with N makes the N offsets along every axis
distinct (with ``k_d = 3`` and N = 6 there would be only two). A tile is
named by one int64 key: the tiling number and the four integer tile
coordinates, 12 bits each (computed by ``kernels.tile_keys``).

:class:`TileStore` keeps only visited tiles, each in a slot of fixed-size
arrays owned by the estimators. It holds at most ``capacity`` tiles; when a
new tile is needed and the store is full, the least recently used tile (the
one whose last read or update is oldest) is evicted, never one that the
current request uses. Eq. 18 (the parameters of a state are the mean of its
tiles' parameters) is :func:`tile_average`.
"""

import numpy as np

from visuomotor_ros.core import kernels
from visuomotor_ros.core.geometry import check_finite

_BITS = 12
_BIAS = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
MAX_TILINGS = 1 << 14


def displacements(tilings):
    """Return the displacements ``k`` (4,) of N tilings: the first odd numbers coprime to N."""
    k = [v for v in range(1, 8 * tilings + 8, 2) if np.gcd(v, tilings) == 1][:4]
    return np.array(k, dtype=np.int64)


class TileCoder:
    """N offset tilings of the 4-D stereo state (Eq. 17).

    Parameters
    ----------
    widths : sequence of 4 float
        Tile width per dimension (pixels), ``(Lx, Ly, Rx, Ry)``.
    tilings : int
        Number of tilings N.
    """

    def __init__(self, widths=(32.0, 32.0, 32.0, 32.0), tilings=32):
        widths = check_finite('tile widths', widths, (4,))
        if np.any(widths <= 0.0):
            raise ValueError('tile widths must be positive, got %s' % widths.tolist())
        if not 1 <= int(tilings) <= MAX_TILINGS or int(tilings) != tilings:
            raise ValueError('tilings must be an integer in [1, %d], got %r'
                             % (MAX_TILINGS, tilings))
        self.widths = widths
        self.tilings = int(tilings)
        n = np.arange(self.tilings)[:, None]
        self.offsets = ((n * displacements(self.tilings)[None, :]) % self.tilings) \
            / self.tilings * widths
        self._limit = (_BIAS - 1) * widths

    def check_states(self, states):
        """Return states (m, 4) as float64; ``ValueError`` on NaN/Inf, shape or range."""
        states = check_finite('states', states, (None, 4))
        if np.any(np.abs(states) >= self._limit):
            raise ValueError('stereo state outside the tile coder range (|s| < %s px)'
                             % self._limit.tolist())
        return states

    def coordinates(self, states):
        """Return the integer tile coordinates of states (m, 4), shape (m, N, 4)."""
        states = self.check_states(states)
        return np.floor((states[:, None, :] + self.offsets[None]) / self.widths).astype(np.int64)

    def keys(self, states):
        """Return the key of every tile of every state, shape (m, N), int64 (Eq. 17)."""
        states = self.check_states(states)
        return kernels.tile_keys(np.ascontiguousarray(states), self.offsets, self.widths,
                                 _BITS, _BIAS)

    @staticmethod
    def decode(keys):
        """Return ``(tiling, coordinates)`` of keys: shapes (...,) and (..., 4)."""
        keys = np.asarray(keys, dtype=np.int64)
        coordinates = np.stack([((keys >> ((3 - d) * _BITS)) & _MASK) - _BIAS
                                for d in range(4)], axis=-1)
        return keys >> (4 * _BITS), coordinates

    def config(self):
        """Return the coder's configuration as plain values."""
        return {'widths': self.widths.tolist(), 'tilings': self.tilings}


class TileStore:
    """The sparse set of visited tiles: key -> slot, with LRU eviction at ``capacity``.

    The held keys are kept sorted (with their slots beside them), so a
    lookup of a frame's keys is one ``np.searchsorted``; free slots are a
    stack, handed out lowest first and re-used last-freed first.

    Parameters
    ----------
    capacity : int
        Most tiles held at once.
    """

    def __init__(self, capacity):
        if int(capacity) != capacity or capacity < 1:
            raise ValueError('tile store capacity must be a positive integer, got %r'
                             % (capacity,))
        self.capacity = int(capacity)
        self._held = np.zeros(0, dtype=np.int64)       # held keys, sorted
        self._held_slots = np.zeros(0, dtype=np.int64)  # the slot of each
        self.keys = np.full(self.capacity, -1, dtype=np.int64)
        self.last_used = np.zeros(self.capacity, dtype=np.int64)
        self._free = np.arange(self.capacity - 1, -1, -1, dtype=np.int64)  # popped from the end
        self.evictions = 0

    def __len__(self):
        """Return the number of tiles held."""
        return len(self._held)

    def find(self, keys):
        """Return the slots of ``keys`` (any shape), -1 where the tile is not held."""
        keys = np.asarray(keys, dtype=np.int64)
        flat = keys.ravel()
        if not len(self._held):
            return np.full(keys.shape, -1, dtype=np.int64)
        at = np.minimum(np.searchsorted(self._held, flat), len(self._held) - 1)
        return np.where(self._held[at] == flat, self._held_slots[at], -1).reshape(keys.shape)

    def acquire(self, keys, tick):
        """Return the slots of ``keys``, creating missing tiles; mark them used at ``tick``.

        Returns
        -------
        slots : array of int64, the shape of ``keys``
        created : array of int64
            Slots that are new (their estimators must be cleared by the caller).
        """
        keys = np.asarray(keys, dtype=np.int64)
        unique, inverse = np.unique(keys, return_inverse=True)    # sorts (no hashing)
        if len(unique) > self.capacity:
            raise ValueError('one request needs %d tiles but the store holds at most %d'
                             % (len(unique), self.capacity))
        return self._take(unique, inverse, keys.shape, tick)

    def acquire_leading(self, keys, tick):
        """Acquire the longest leading run of rows of ``keys`` (m, N) the store can hold.

        :meth:`acquire` of ``keys[:rows]``: the row where the ``capacity + 1``-th
        distinct key first appears, and every row after it, are left out
        (``rows = m`` when all fit, the usual case). One ``np.unique``, as in
        :meth:`acquire`, also when some rows are left out.

        Returns
        -------
        rows : int
        slots : array of int64, shape (rows, N)
        created : array of int64
        """
        keys = np.asarray(keys, dtype=np.int64)
        unique, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        rows, inverse = len(keys), inverse.reshape(-1)
        if len(unique) > self.capacity:
            # Cut before the row of the (capacity + 1)-th key in order of first appearance;
            # the keys first seen before the cut are renumbered among themselves.
            rows = int(np.partition(first, self.capacity)[self.capacity] // keys.shape[1])
            kept = first < rows * keys.shape[1]
            unique, inverse = unique[kept], (np.cumsum(kept) - 1)[inverse[:rows * keys.shape[1]]]
        return (rows, *self._take(unique, inverse, (rows,) + keys.shape[1:], tick))

    def _take(self, unique, inverse, shape, tick):
        """Return the slots (``shape``) of keys ``unique[inverse]`` and the slots created."""
        slots = self.find(unique)
        missing = unique[slots < 0]
        created = np.empty(len(missing), dtype=np.int64)
        if len(missing):
            shortfall = len(missing) - len(self._free)
            if shortfall > 0:
                self._evict(shortfall, protected=slots[slots >= 0])
            created = self._free[::-1][:len(missing)].copy()
            self._free = self._free[:len(self._free) - len(missing)]
            self.keys[created] = missing
            at = np.searchsorted(self._held, missing)
            self._held = np.insert(self._held, at, missing)
            self._held_slots = np.insert(self._held_slots, at, created)
            slots[slots < 0] = created
        self.last_used[slots] = tick
        return slots[inverse.reshape(shape)], created

    def _evict(self, count, protected):
        """Free the ``count`` least recently used slots that are not ``protected``."""
        age = self.last_used.astype(np.float64)
        age[self.keys < 0] = np.inf
        age[protected] = np.inf
        victims = np.argpartition(age, count - 1)[:count]
        gone = np.zeros(len(self._held), dtype=bool)
        gone[np.searchsorted(self._held, self.keys[victims])] = True
        self._held, self._held_slots = self._held[~gone], self._held_slots[~gone]
        self.keys[victims] = -1
        self._free = np.concatenate([self._free, victims.astype(np.int64)])
        self.evictions += count

    def clear(self):
        """Forget every tile."""
        self.__init__(self.capacity)

    def state(self):
        """Return the store as arrays (for checkpoints)."""
        return {'keys': self.keys.copy(), 'last_used': self.last_used.copy()}

    def restore(self, keys, last_used):
        """Rebuild the store from :meth:`state` arrays of the same capacity."""
        keys = np.asarray(keys, dtype=np.int64)
        if keys.shape != (self.capacity,):
            raise ValueError('tile store of capacity %d cannot restore %s keys'
                             % (self.capacity, keys.shape))
        held = np.flatnonzero(keys >= 0)
        order = np.argsort(keys[held], kind='stable')
        sorted_keys = keys[held][order]
        if np.any(sorted_keys[1:] == sorted_keys[:-1]):
            raise ValueError('tile store state holds duplicate keys')
        self.keys = keys.copy()
        self.last_used = np.asarray(last_used, dtype=np.int64).copy()
        self._held, self._held_slots = sorted_keys, held[order].astype(np.int64)
        self._free = np.flatnonzero(keys < 0)[::-1].astype(np.int64)


def tile_average(values, active, weights=None):
    """Eq. 18: the mean of the tiles' parameters, over the tiles that are ``active``.

    Parameters
    ----------
    values : array, shape (..., N, p)
        Parameters of each of a state's N tiles.
    active : array of bool, shape (..., N)
        Tiles that hold an estimate (bootstrapped).
    weights : array, shape (..., N), optional
        Positive weights of the tiles (e.g. the inverse of their innovation
        variance); the paper's plain mean when omitted.

    Returns
    -------
    mean : array, shape (..., p)
        NaN where no tile is active.
    count : array of int, shape (...,)
        How many tiles the mean is over.
    """
    values = np.asarray(values, dtype=np.float64)
    active = np.asarray(active, dtype=bool)
    if values.ndim < 2 or active.shape != values.shape[:-1]:
        raise ValueError('values (..., N, p) and active (..., N) do not match: %s, %s'
                         % (values.shape, active.shape))
    weights = (np.ones(active.shape) if weights is None
               else np.array(np.broadcast_to(np.asarray(weights, dtype=np.float64), active.shape)))
    N, p = values.shape[-2:]
    mean, count = kernels.tile_average(np.ascontiguousarray(values.reshape(-1, N, p)),
                                       np.ascontiguousarray(active.reshape(-1, N)),
                                       np.ascontiguousarray(weights.reshape(-1, N)))
    return mean.reshape(active.shape[:-1] + (p,)), count.reshape(active.shape[:-1])
