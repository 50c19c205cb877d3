"""The bootstrap of a tile's estimator (Sec. IV): its buffered samples and its first solution.

Eq. 16 needs a first ``Sigma``: the paper accumulates "a sufficient number of
equations" and solves Eq. 15 with ``Sigma_0^-1 = 0`` once. A tile that is
not bootstrapped yet keeps its samples in a :class:`BootstrapBuffers` row (a
uniform reservoir of all its samples once full, ``kernels.collect_samples``);
every ``CHECK_EVERY`` samples the conditioning of its rows is checked, and
:func:`bootstrap_parameters` gives the first estimates of the tiles that are
ready.

A sample is one row of ``SAMPLE_WIDTH`` numbers: the motion features ``phi``
(12, ``visuomotor.motion_features``), then the normalised image points before
(2) and after (2).
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core import kernels, rls, visuomotor

#: Numbers per sample: phi (12), p1 (2), p2 (2).
SAMPLE_WIDTH = 16
#: Samples between two conditioning checks of a tile.
CHECK_EVERY = 16


@dataclass
class BootstrapEntry:
    """One tile's bootstrap buffer.

    Attributes
    ----------
    samples : array, shape (size, 16)
        Its reservoir; rows at or beyond ``count`` are unused.
    count : int
        Samples the tile has received (also those the reservoir dropped).
    checked : int
        ``count`` at the tile's last conditioning check.
    """

    samples: np.ndarray
    count: int
    checked: int


class BootstrapBuffers:
    """The bootstrap buffers of one camera's tiles, pooled in arrays for the kernels.

    A mapping ``slot -> BootstrapEntry`` for the tiles that are collecting
    (entries are copies; ``__setitem__`` loads one), as checkpoints use it,
    over the arrays ``data`` (buffers, size, 16), ``count`` and ``checked``
    that ``kernels.collect_samples`` fills. Never more than one buffer per
    slot of the store (``capacity``).

    Parameters
    ----------
    capacity : int
        Slots of the tile store.
    size : int
        Samples one buffer holds (``bootstrap_max_samples``).
    """

    def __init__(self, capacity, size):
        self.capacity = int(capacity)
        self.index = np.full(capacity, -1, dtype=np.int64)
        self.data = np.empty((0, size, SAMPLE_WIDTH))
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

    def collect(self, slots, sample_index, samples, uniform, min_samples):
        """Append samples to the buffers of their tiles; return the tiles due for a check.

        Reservoir sampling (``kernels.collect_samples``): a tile's buffer stays
        a uniform sample of all its samples, so its excitation does not
        collapse onto the latest motion.

        Parameters
        ----------
        slots : array of int64, shape (k,)
            The tile of each sample received, sorted.
        sample_index : array of int64, shape (k,)
            The row of ``samples`` each one receives.
        samples : array, shape (m, 16)
        uniform : array, shape (k,)
            Uniform numbers in [0, 1), one per received sample.
        min_samples : int
            Samples a tile holds before its first check.

        Returns
        -------
        array of int64
            The distinct slots that hold ``min_samples`` and received
            ``CHECK_EVERY`` samples since their last check.
        """
        unique, starts = np.unique(slots, return_index=True)
        rows = self.rows(unique)
        ready = kernels.collect_samples(
            rows, self.data, self.count, self.checked, np.append(starts, len(slots)),
            sample_index.astype(np.int64), np.ascontiguousarray(samples), uniform,
            min_samples, CHECK_EVERY)
        return unique[ready]

    def received(self, slots):
        """Return the samples each of ``slots`` (collecting) has received, shape (k,)."""
        return self.count[self.index[slots]]

    def checked_samples(self, slots):
        """Return ``[(group, inverse, samples (u, n, 16))]``: ``slots`` by the samples they hold.

        A tile is checked on the samples it holds, rounded down to a multiple
        of ``CHECK_EVERY``; ``n`` is that number for every tile of ``group``.
        Tiles of one state collect the same samples: ``samples`` are the
        distinct sets (``kernels.identical_buffers``), ``group[t]`` holds
        ``samples[inverse[t]]``.
        """
        held = np.minimum(self.received(slots), self.data.shape[1])
        sizes = held - held % CHECK_EVERY
        groups = []
        for n in np.unique(sizes).tolist():
            group = slots[sizes == n]
            rows = self.index[group]
            first, inverse = kernels.identical_buffers(self.data.view(np.int64), rows, n)
            groups.append((group, inverse, self.data[rows[first], :n]))
        return groups

    def remove(self, slots):
        """Drop the buffers of ``slots`` (those that have none are ignored)."""
        slots = np.asarray(slots, dtype=np.int64)
        rows = self.index[slots]
        held = rows >= 0
        self._free = np.concatenate([self._free, rows[held]])
        self.index[slots[held]] = -1

    def bound_bytes(self):
        """Return the bytes the buffers hold when every slot of the store collects."""
        return self.capacity * (self.data.shape[1] * SAMPLE_WIDTH * self.data.itemsize
                                + self.count.itemsize + self.checked.itemsize + 8) \
            + self.index.nbytes

    def __contains__(self, slot):
        """Return True if ``slot`` is collecting samples."""
        return bool(self.index[slot] >= 0)

    def __len__(self):
        """Return the number of tiles collecting samples."""
        return int(np.count_nonzero(self.index >= 0))

    def __getitem__(self, slot):
        """Return a copy of the :class:`BootstrapEntry` of ``slot``."""
        row = self.index[slot]
        if row < 0:
            raise KeyError(slot)
        return BootstrapEntry(self.data[row].copy(), int(self.count[row]),
                              int(self.checked[row]))

    def __setitem__(self, slot, entry):
        """Load a :class:`BootstrapEntry` (samples of at most ``size`` rows) into ``slot``."""
        row = self.rows(np.array([slot], dtype=np.int64))[0]
        samples = np.asarray(entry.samples)
        self.data[row, :len(samples)] = samples
        self.count[row], self.checked[row] = entry.count, entry.checked

    def items(self):
        """Return ``(slot, entry)`` of every collecting tile, by slot."""
        return [(int(slot), self[slot]) for slot in np.flatnonzero(self.index >= 0)]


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
    # visuomotor.ratio_regressor's rows, summed without being formed.
    psi, _, ok = rls.ratio_batch_solution(phi - visuomotor.PHI_IDENTITY, p2, y, rcond)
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
        psi, sg, ns, solved, depth = refine_prediction_error(psi[ok], phi[ok], p1[ok], p2[ok],
                                                             iterations)
        params[ok], sigma[ok], noise[ok] = psi, sg, ns
        ok = ok.copy()
        ok[ok] = solved & (depth > 0.1)
    return params, sigma, noise, ok


def refine_prediction_error(psi, phi, p1, p2, iterations):
    """Refine depth-ratio parameters by Gauss-Newton on the prediction error (compiled).

    ``kernels.refine_ratio`` makes the steps tile by tile; ``Sigma`` is the
    batch solution's of the prediction rows at the result.

    Parameters
    ----------
    psi : array, shape (b, 36)
        Starting depth-ratio parameters (e.g. the batch solutions).
    phi : array, shape (b, m, 12)
        Motion features of the samples.
    p1, p2 : array, shape (b, m, 2)
        Image points before and after.
    iterations : int
        Gauss-Newton steps; a tile stops at its first step that does not
        lower its error (the step is refused).

    Returns
    -------
    psi : array, shape (b, 36)
    sigma : array, shape (b, 36, 36)
        ``(J^T J)^-1`` at ``psi``.
    noise : array, shape (b,)
        Mean squared prediction error at ``psi``.
    ok : array of bool, shape (b,)
        False where J is rank deficient.
    depth : array, shape (b,)
        The smallest depth ratio (after/before the motion) of the tile's
        samples at ``psi``.
    """
    m = phi.shape[1]
    samples = np.concatenate([phi, p1, p2], axis=-1)
    psi, J, residual, cost, depth, points = kernels.refine_ratio(
        np.ascontiguousarray(psi, dtype=np.float64), samples, int(iterations))
    _, sigma, ok = rls.ratio_batch_solution(J[:, 0::2, :12], points, residual, 1e-10)
    return psi, sigma, cost / (2 * m), ok, depth
