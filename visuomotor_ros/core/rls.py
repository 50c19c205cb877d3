"""Recursive least squares (Eqs. 13-16), as a bank of estimators updated together.

Each slot of the bank is one estimator (one tile of one camera): parameters
``theta`` (p,) and ``Sigma`` (p, p), the inverse of the cross-product matrix
of Eq. 15. A slot starts empty; :meth:`RLSBank.start` bootstraps it from a
batch solution (Eq. 15 with ``Sigma_0^-1 = 0``: ``Sigma_1 = (A^T A)^-1``),
after which :meth:`RLSBank.update` applies Eqs. 14 and 16.

An update call takes, for each of b distinct slots, a block of k rows ``A``
(k, p) with innovations ``e`` (k,)::

    G     = A Sigma A^T + lambda^k I                      (k, k)
    K     = Sigma A^T G^-1                                 the gain of Eq. 14
    theta = theta + K e                                    Eq. 14
    Sigma = (Sigma - K A Sigma) / lambda^k                 Eq. 16

With k = 1 this is the paper's rank-1 update (the inversion collapses to a
scalar); a block of k rows is, in exact arithmetic, the same as k rank-1
updates in a row (matrix inversion lemma), and is counted as k rank-1 updates.
One linear solve with G gives both the gain and the downdate.
Rows of zeros with zero innovation are no-ops, so blocks can be padded.

``lambda`` is an exponential forgetting factor per row (1: none). Forgetting
is suspended for a slot whose ``trace(Sigma)`` exceeds ``max_trace``, which
stops covariance wind-up in directions that receive no excitation.
``Sigma`` is kept symmetric after every update, and a slot whose diagonal
turns non-positive is repaired by clipping its eigenvalues, so Sigma stays
positive definite over long runs.

Change detection (optional, ``change_threshold > 0``): every slot keeps a
fast average of its squared innovations (weight ``FAST`` per update call)
beside the slow one (``noise``, weight 0.02). When the fast one exceeds
``change_threshold`` times the slow one, the slot's data no longer fit its
estimate (e.g. the camera moved on the hand): Sigma is multiplied by
``change_gain`` (a covariance reset that keeps the parameters as the prior;
with 100 a tile's past rows weigh as 1/100 of as many new rows),
the slow average restarts at the fast one, and the slot cannot alarm again
for ``change_cooldown`` rank-1 updates. A constant forgetting factor adapts
too, but at the price of a noisier estimate all the time; the alarm only
costs when something changed.

``change_reset`` chooses what an alarm does to Sigma: ``'scale'`` (the
default, above) or ``'excited'``: Sigma's eigenvalues are raised to at least
``change_gain`` times its smallest one and the others are left alone, i.e. a
covariance reset only in the well-excited subspace. ``'scale'`` inflates the
poorly excited directions too, by the same factor, where they were already
uncertain, and the next rows wind them up; ``'excited'`` bounds the weight of
the old estimate in every direction instead (at most ``1 / (gain * w_min)``
of information). The slots that alarmed in the last :meth:`update` call are
in ``last_alarms`` (the learner may re-bootstrap them).
"""

import numpy as np

#: Slots per vectorised step: a block of this many 36 x 36 covariances stays in cache.
CHUNK = 96
#: Weight of one update call in the fast innovation average of the change detection.
FAST = 0.3
#: What a change alarm does to Sigma (see the module's docstring).
CHANGE_RESETS = ('scale', 'excited')


class RLSBank:
    """A bank of ``capacity`` recursive least-squares estimators of ``dim`` parameters.

    Parameters
    ----------
    capacity : int
        Number of slots.
    dim : int
        Parameters per estimator (36 for the visuomotor function).
    forgetting : float
        Forgetting factor lambda in (0, 1] per rank-1 row.
    max_trace : float
        Forgetting is suspended for slots with ``trace(Sigma) > max_trace``.
    change_threshold : float
        Ratio of the fast to the slow mean squared innovation that signals a
        change (0: no change detection).
    change_gain : float
        Factor applied to Sigma on a change alarm.
    change_cooldown : int
        Rank-1 updates after the bootstrap or an alarm before a slot may alarm.
    change_reset : str
        ``'scale'`` (Sigma x gain) or ``'excited'`` (eigenvalues raised to at
        least gain x the smallest one) on an alarm.
    """

    def __init__(self, capacity, dim=36, forgetting=1.0, max_trace=1e4, change_threshold=0.0,
                 change_gain=100.0, change_cooldown=64, change_reset='scale'):
        if not 0.0 < forgetting <= 1.0:
            raise ValueError('forgetting factor must be in (0, 1], got %r' % (forgetting,))
        if not (change_threshold == 0.0 or change_threshold > 1.0) or change_gain < 1.0 \
                or change_cooldown < 0:
            raise ValueError('change detection needs threshold 0 (off) or > 1, gain >= 1 and '
                             'cooldown >= 0, got %r, %r, %r'
                             % (change_threshold, change_gain, change_cooldown))
        if change_reset not in CHANGE_RESETS:
            raise ValueError('change_reset must be one of %s, got %r'
                             % (CHANGE_RESETS, change_reset))
        self.change_reset = change_reset
        self.last_alarms = np.zeros(0, dtype=np.int64)
        self.change_threshold = float(change_threshold)
        self.change_gain = float(change_gain)
        self.change_cooldown = int(change_cooldown)
        self.capacity = int(capacity)
        self.dim = int(dim)
        self.forgetting = float(forgetting)
        self.max_trace = float(max_trace)
        self.theta = np.zeros((self.capacity, self.dim))
        self.sigma = np.zeros((self.capacity, self.dim, self.dim))
        self.active = np.zeros(self.capacity, dtype=bool)
        self.updates = np.zeros(self.capacity, dtype=np.int64)
        self.noise = np.zeros(self.capacity)
        self.fast = np.zeros(self.capacity)
        self.quiet = np.zeros(self.capacity, dtype=np.int64)
        self.bootstrap_rows = np.zeros(self.capacity, dtype=np.int64)
        self.repairs = 0
        self.alarms = 0

    def clear(self, slots):
        """Empty ``slots``: no estimate, not bootstrapped."""
        self.theta[slots] = 0.0
        self.sigma[slots] = 0.0
        self.active[slots] = False
        self.updates[slots] = 0
        self.noise[slots] = 0.0
        self.fast[slots] = 0.0
        self.quiet[slots] = 0
        self.bootstrap_rows[slots] = 0

    def start(self, slots, theta, sigma, noise=None, rows=0):
        """Bootstrap ``slots`` (b,) with parameters (b, p) and covariance ``Sigma_1`` (b, p, p).

        ``rows`` (scalar or (b,)): how many rows the bootstrap consumed, for the record.
        """
        self.theta[slots] = theta
        self.sigma[slots] = 0.5 * (sigma + np.swapaxes(sigma, -1, -2))
        self.active[slots] = True
        self.updates[slots] = 0
        self.noise[slots] = 0.0 if noise is None else noise
        self.fast[slots] = self.noise[slots]
        self.quiet[slots] = 0
        self.bootstrap_rows[slots] = rows

    def update(self, slots, rows, innovations):
        """Apply one block of rank-1 updates (Eqs. 14 and 16) to each of ``slots``.

        Parameters
        ----------
        slots : array of int, shape (b,)
            Distinct, bootstrapped slots.
        rows : array, shape (b, k, p)
            Regressor rows ``A`` (zero rows are padding).
        innovations : array, shape (b, k)
            ``b - A theta`` (paper) or ``measured - predicted`` (extended), 0 for padding.

        Returns
        -------
        int
            The number of non-padding rows applied (rank-1 updates).
        """
        if len(slots) > CHUNK:
            count, hits = 0, []
            for i in range(0, len(slots), CHUNK):
                count += self.update(slots[i:i + CHUNK], rows[i:i + CHUNK],
                                     innovations[i:i + CHUNK])
                hits.append(self.last_alarms)
            self.last_alarms = np.concatenate(hits)
            return count
        slots = np.asarray(slots, dtype=np.int64)
        self.last_alarms = np.zeros(0, dtype=np.int64)
        rows = np.ascontiguousarray(rows, dtype=np.float64)
        k = rows.shape[1]
        live = np.any(rows != 0.0, axis=2)
        count = int(live.sum())
        sigma = self.sigma[slots]
        SA = np.matmul(sigma, np.ascontiguousarray(np.swapaxes(rows, 1, 2)))
        lam = np.ones(len(slots))
        if self.forgetting < 1.0:
            under = np.trace(sigma, axis1=1, axis2=2) < self.max_trace
            lam = np.where(under, self.forgetting ** live.sum(axis=1), 1.0)
        G = np.matmul(rows, SA)
        G += lam[:, None, None] * np.eye(k)
        # [X | x] = G^-1 [A Sigma | e]: the gain times e is Sigma A^T x (Eq. 14) and the
        # downdate of Eq. 16 is Sigma A^T X.
        rhs = np.concatenate([np.swapaxes(SA, 1, 2), innovations[:, :, None]], axis=2)
        solved = np.linalg.solve(G, rhs)
        self.theta[slots] += np.matmul(SA, solved[:, :, self.dim:])[:, :, 0]
        sigma -= np.matmul(SA, np.ascontiguousarray(solved[:, :, :self.dim]))
        sigma = (sigma + np.swapaxes(sigma, 1, 2)) * (0.5 / lam[:, None, None])
        bad = np.diagonal(sigma, axis1=1, axis2=2).min(axis=1) <= 0.0
        if np.any(bad):
            sigma[bad] = _repair(sigma[bad])
            self.repairs += int(bad.sum())
        self.sigma[slots] = sigma
        n_live = np.maximum(live.sum(axis=1), 1)
        mean_square = (innovations ** 2).sum(axis=1) / n_live
        started = self.updates[slots] == 0
        self.noise[slots] = np.where(started & (self.noise[slots] == 0.0), mean_square,
                                     0.98 * self.noise[slots] + 0.02 * mean_square)
        self.updates[slots] += live.sum(axis=1)
        if self.change_threshold > 0.0:
            self._detect(slots, np.where(live.any(axis=1), mean_square, self.fast[slots]),
                         live.sum(axis=1))
        return count

    def _detect(self, slots, mean_square, rows):
        """Change detection: alarm on slots whose fast innovation average left the slow one."""
        fast = np.where(self.fast[slots] > 0.0,
                        (1.0 - FAST) * self.fast[slots] + FAST * mean_square, mean_square)
        self.fast[slots] = fast
        self.quiet[slots] += rows
        alarm = ((self.quiet[slots] >= self.change_cooldown)
                 & (fast > self.change_threshold * self.noise[slots]))
        hit = slots[alarm]
        if len(hit):
            if self.change_reset == 'excited':
                w, V = np.linalg.eigh(self.sigma[hit])
                w = np.maximum(w, self.change_gain * w[:, :1])
                self.sigma[hit] = np.matmul(V * w[:, None, :], np.swapaxes(V, 1, 2))
            else:
                self.sigma[hit] *= self.change_gain
            self.last_alarms = hit
            self.noise[hit] = fast[alarm]
            self.quiet[hit] = 0
            self.alarms += len(hit)

    def reset_covariance(self, slots, variance):
        """Covariance reset: ``Sigma = variance I`` for ``slots``, keeping their parameters."""
        slots = np.asarray(slots, dtype=np.int64)
        slots = slots[self.active[slots]]
        self.sigma[slots] = variance * np.eye(self.dim)

    def min_eigenvalue(self, slots):
        """Return the smallest eigenvalue of Sigma for each of ``slots`` (for checks)."""
        return np.linalg.eigvalsh(self.sigma[np.asarray(slots, dtype=np.int64)])[:, 0]

    def state(self, slots):
        """Return the estimators of ``slots`` as arrays (for checkpoints)."""
        return {'theta': self.theta[slots], 'sigma': self.sigma[slots],
                'active': self.active[slots], 'updates': self.updates[slots],
                'noise': self.noise[slots]}

    def restore(self, slots, theta, sigma, active, updates, noise):
        """Load :meth:`state` arrays back into ``slots``."""
        self.theta[slots] = theta
        self.sigma[slots] = sigma
        self.active[slots] = active
        self.updates[slots] = updates
        self.noise[slots] = noise
        self.fast[slots] = noise
        self.quiet[slots] = 0
        self.bootstrap_rows[slots] = 0


def _repair(sigma):
    """Return the nearest symmetric positive definite matrices (clip eigenvalues)."""
    w, V = np.linalg.eigh(0.5 * (sigma + np.swapaxes(sigma, -1, -2)))
    floor = np.maximum(np.abs(w).max(axis=-1, keepdims=True) * 1e-12, 1e-300)
    w = np.maximum(w, floor)
    return np.matmul(V * w[..., None, :], np.swapaxes(V, -1, -2))


def batch_solution(A, b, rcond):
    """Solve the bootstrap's batch least squares (Eq. 13 with Eq. 15, ``Sigma_0^-1 = 0``).

    Vectorised over leading dimensions: one problem per leading index.

    Parameters
    ----------
    A : array, shape (..., m, p)
    b : array, shape (..., m)
    rcond : float
        Smallest acceptable reciprocal condition number of ``A`` after its
        columns are scaled to unit norm.

    Returns
    -------
    theta : array, shape (..., p)
        NaN where the equations are not well conditioned.
    sigma : array, shape (..., p, p)
        ``(A^T A)^-1``, NaN where not well conditioned.
    ok : array of bool, shape (...,)
    """
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    norms = np.linalg.norm(A, axis=-2)
    enough = (A.shape[-2] >= A.shape[-1]) & np.all(norms > 0.0, axis=-1)
    norms = np.where(norms > 0.0, norms, 1.0)
    As = A / norms[..., None, :]
    AsT = np.swapaxes(As, -1, -2)
    normal = np.matmul(AsT, As)
    w = np.linalg.eigvalsh(normal)
    ok = enough & (w[..., 0] > (rcond ** 2) * w[..., -1])
    eye = np.eye(A.shape[-1])
    inverse = np.linalg.inv(np.where(ok[..., None, None], normal, eye))
    theta = np.matmul(inverse, np.matmul(AsT, b[..., None]))[..., 0] / norms
    sigma = inverse / (norms[..., :, None] * norms[..., None, :])
    theta = np.where(ok[..., None], theta, np.nan)
    sigma = np.where(ok[..., None, None], sigma, np.nan)
    return theta, sigma, ok
