"""Recursive least squares (Eqs. 13-16), as a bank of estimators updated together.

Each slot of the bank is one estimator (one tile of one camera): parameters
``theta`` (p,) and ``Sigma`` (p, p), the inverse of the cross-product matrix
of Eq. 15. A slot starts empty; :meth:`RLSBank.start` bootstraps it from a
batch solution (Eq. 15 with ``Sigma_0^-1 = 0``: ``Sigma_1 = (A^T A)^-1``),
after which :meth:`RLSBank.update` applies Eqs. 14 and 16.

An update call takes, for each of b distinct slots, a block of k rows ``A``
(k, p) with innovations ``e`` (k,) computed at the slot's parameters before
the block. The block is applied as k rank-1 updates in a row, row i with the
innovation ``e_i - a_i . (theta_{i-1} - theta_0)`` (its innovation at the
parameters the earlier rows left), i.e. exactly the paper's rank-1 update
(Eqs. 14 and 16) repeated k times, forgetting included::

    g     = Sigma a,   s = lambda + a^T g
    theta = theta + g e / s                                 Eq. 14
    Sigma = (Sigma - g g^T / s) / lambda                    Eq. 16

The compiled kernel (``kernels.bank_update``) blocks the k updates (one
pass over Sigma for the k products, one rank-k downdate of its upper
triangle). Rows of zeros are no-ops (no update, no forgetting), so blocks can
be padded.

``lambda`` is a forgetting factor per row (1: none), of one of two kinds
(``forgetting_mode``): ``'directional'`` (the default) forgets only the
information along each incoming row (``Sigma^-1 <- Sigma^-1 + beta a a^T``,
``beta = 1 - (1 - lambda) / (a^T Sigma a)``, see ``kernels``), so directions
the data do not excite keep their information and never wind up, while the
well-excited ones forget at the rate lambda; ``'exponential'`` is Eq. 16
above, which forgets in every direction; for it, forgetting is suspended for
a slot whose ``trace(Sigma)`` exceeds ``max_trace``, a guard against the
wind-up of the unexcited directions (it ignores ``max_trace`` otherwise).
``Sigma`` is exactly symmetric after every update, and a slot whose diagonal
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

from numba import njit
import numpy as np

from visuomotor_ros.core import kernels
from visuomotor_ros.core.geometry import check_shape, finite_compiled

#: Weight of one update call in the fast innovation average of the change detection.
FAST = 0.3
#: What a change alarm does to Sigma (see the module's docstring).
CHANGE_RESETS = ('scale', 'excited')
#: Kinds of forgetting (see the module's docstring).
FORGETTING_MODES = ('directional', 'exponential')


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
        Exponential forgetting is suspended for slots with ``trace(Sigma) > max_trace``.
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
    forgetting_mode : str
        ``'directional'`` (forget along the incoming rows only) or
        ``'exponential'`` (forget in every direction, guarded by ``max_trace``).
    """

    def __init__(self, capacity, dim=36, forgetting=1.0, max_trace=1e4, change_threshold=0.0,
                 change_gain=100.0, change_cooldown=64, change_reset='scale',
                 forgetting_mode='directional'):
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
        if forgetting_mode not in FORGETTING_MODES:
            raise ValueError('forgetting_mode must be one of %s, got %r'
                             % (FORGETTING_MODES, forgetting_mode))
        if not max_trace > 0.0:
            raise ValueError('max_trace must be positive, got %r' % (max_trace,))
        self.forgetting_mode = forgetting_mode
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
        """Empty ``slots``: no estimate, not bootstrapped.

        Their Sigma is left as it was: only :meth:`start` gives an empty slot
        a Sigma, and nothing reads it before.
        """
        self.theta[slots] = 0.0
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
            ``b - A theta`` (paper) or ``measured - predicted`` (extended), 0 for padding,
            at the slots' parameters before this call.

        Returns
        -------
        int
            The number of non-padding rows applied (rank-1 updates).

        Raises
        ------
        ValueError
            On wrong shapes, NaN/Inf, or slots that are out of range, repeated
            or not bootstrapped; the bank is then unchanged.
        """
        slots = self._slot_array(slots)
        try:
            rows = check_shape('rows', rows, (len(slots), None, self.dim))
            innovations = check_shape('innovations', innovations, rows.shape[:2])
        except ValueError:
            self.check_slots(slots)   # a fault of the slots is told first, as it is checked first
            raise
        if not len(slots):
            self.last_alarms = np.zeros(0, dtype=np.int64)
            return 0
        # The slots' and the values' checks, the update and the book-keeping: one compiled call.
        fault, applied, repairs, bad, alarms, alarm = _checked_update(
            self.theta, self.sigma, self.active, slots, np.ascontiguousarray(rows),
            np.ascontiguousarray(innovations), *self.forgetting_arguments(), self.noise,
            self.updates, self.fast, self.quiet, FAST, self.change_threshold,
            self.change_cooldown)
        if fault:
            raise ValueError(self._fault_text(fault))
        self._after_record(slots, repairs, bad, alarms, alarm)
        return applied

    def check_slots(self, slots):
        """Return ``slots`` as int64 (b,) after checking they are distinct and bootstrapped."""
        slots = self._slot_array(slots)
        fault = kernels.slot_fault(slots, self.active)
        if fault:
            raise ValueError(self._fault_text(fault))
        return slots

    @staticmethod
    def _slot_array(slots):
        """Return ``slots`` as a contiguous int64 (b,) array, refusing other shapes and types."""
        slots = np.asarray(slots)
        if slots.ndim != 1 or (len(slots) and slots.dtype.kind not in 'iu'):
            raise ValueError('slots must be a 1-D array of integers, got %s %s'
                             % (slots.dtype, slots.shape))
        return np.ascontiguousarray(slots, dtype=np.int64)

    def _fault_text(self, fault):
        """Return the refusal of an update's fault (:func:`kernels.slot_fault`'s, then 4, 5)."""
        return ('slots out of range [0, %d)' % self.capacity,
                'slots of one update must be distinct',
                'slots must be bootstrapped before their rank-1 updates',
                'rows contains NaN or Inf', 'innovations contains NaN or Inf')[fault - 1]

    def forgetting_arguments(self):
        """Return the kernels' forgetting arguments ``(lambda, directional, max_trace)``."""
        return self.forgetting, self.forgetting_mode == 'directional', self.max_trace

    def record(self, slots, live, square, bad):
        """Book-keeping after a kernel call: repairs, noise averages, counts, change detection.

        Parameters
        ----------
        slots : array of int64, shape (b,)
        live : array of int64, shape (b,)
            Rows applied per slot.
        square : array, shape (b,)
            Sum of their squared innovations.
        bad : array of bool, shape (b,)
            Slots whose Sigma lost a positive diagonal.

        Returns
        -------
        int
            The rows applied.
        """
        alarm = kernels.record_rows(self.noise, self.updates, self.fast, self.quiet, slots,
                                    np.ascontiguousarray(live, dtype=np.int64),
                                    np.ascontiguousarray(square, dtype=np.float64), FAST,
                                    self.change_threshold, self.change_cooldown)
        self._after_record(slots, int(np.count_nonzero(bad)), bad,
                           int(np.count_nonzero(alarm)), alarm)
        return int(live.sum())

    def _after_record(self, slots, repairs, bad, alarms, alarm):
        """Repair the ``bad`` slots' Sigma; raise change detection's ``alarm`` (masks (b,))."""
        self.last_alarms = np.zeros(0, dtype=np.int64)
        if repairs:
            self.sigma[slots[bad]] = _repair(self.sigma[slots[bad]])
            self.repairs += repairs
        if alarms:
            self._alarm(slots[alarm])

    def _alarm(self, hit):
        """Change detection's alarm on the slots ``hit``: reset Sigma, restart the slow average."""
        if self.change_reset == 'excited':
            w, V = np.linalg.eigh(self.sigma[hit])
            w = np.maximum(w, self.change_gain * w[:, :1])
            self.sigma[hit] = np.matmul(V * w[:, None, :], np.swapaxes(V, 1, 2))
        else:
            self.sigma[hit] *= self.change_gain
        self.last_alarms = hit
        self.noise[hit] = self.fast[hit]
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


@njit('Tuple((int64, int64, int64, boolean[::1], int64, boolean[::1]))(float64[:, ::1], '
      'float64[:, :, ::1], boolean[::1], int64[::1], float64[:, :, ::1], float64[:, ::1], '
      'float64, boolean, float64, float64[::1], int64[::1], float64[::1], int64[::1], float64, '
      'float64, int64)', cache=True)
def _checked_update(theta, sigma, active, slots, rows, innovations, lam, directional,
                    max_trace, noise, updates, fast, quiet, fast_weight, threshold, cooldown):
    """:meth:`RLSBank.update` past its shapes: checks, update and book-keeping in one call.

    Returns ``(fault, rows applied, repairs, bad, alarms, alarm)``: ``fault``
    is :func:`kernels.slot_fault`'s (1-3), 4 for rows or 5 for innovations
    with NaN/Inf (then nothing is written, the rest is empty); ``bad``
    (b,) the slots whose Sigma lost its positive diagonal (``repairs`` of
    them) and ``alarm`` (b,) those :func:`kernels.record_rows` alarmed on
    (``alarms``).
    """
    none = np.zeros(0, dtype=np.bool_)
    fault = kernels.slot_fault(slots, active)
    if fault == 0 and not finite_compiled(rows):
        fault = 4
    if fault == 0 and not finite_compiled(innovations):
        fault = 5
    if fault:
        return fault, 0, 0, none, 0, none
    live, square, bad = kernels.bank_update(theta, sigma, slots, rows, innovations, lam,
                                            directional, max_trace)
    alarm = kernels.record_rows(noise, updates, fast, quiet, slots, live, square, fast_weight,
                                threshold, cooldown)
    return 0, live.sum(), bad.sum(), bad, alarm.sum(), alarm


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
    lead, (m, p) = A.shape[:-2], A.shape[-2:]
    return _solve_scaled(kernels.scaled_normal_equations(
        np.ascontiguousarray(A.reshape((-1, m, p))), np.ascontiguousarray(b.reshape((-1, m)))),
        m, rcond, lead)


def ratio_batch_solution(U, points, b, rcond):
    """:func:`batch_solution` of rows in the depth-ratio form, without forming the rows.

    Sample j of a problem gives the rows ``(u, 0, -x2 u)`` and ``(0, u, -y2 u)``
    (``visuomotor.ratio_regressor``'s with ``u = phi - phi(I)`` and the
    after-point; the prediction rows with ``u = (phi - phi(I)) / D`` and the
    predicted point), whose normal equations are summed on 12 x 48 blocks
    (``kernels.scaled_ratio_normal_equations``).

    Parameters
    ----------
    U : array, shape (..., m, 12)
    points : array, shape (..., m, 2)
        ``(x2, y2)`` of each sample.
    b : array, shape (..., 2 m)
        Right-hand sides, the sample's x row then its y row.
    rcond : float

    Returns
    -------
    theta, sigma, ok
        As :func:`batch_solution` (p = 36).
    """
    U = np.asarray(U, dtype=np.float64)
    lead, m = U.shape[:-2], U.shape[-2]
    return _solve_scaled(kernels.scaled_ratio_normal_equations(
        np.ascontiguousarray(U.reshape((-1, m, 12))),
        np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape((-1, m, 2))),
        np.ascontiguousarray(np.asarray(b, dtype=np.float64).reshape((-1, 2 * m)))),
        2 * m, rcond, lead)


def _solve_scaled(equations, m, rcond, lead):
    """Solve scaled normal equations ``(norms, normal, rhs)`` of m rows each (batch_solution)."""
    norms, normal, rhs = equations
    p = rhs.shape[1]
    # A zero column keeps norm 1 and leaves a zero on the diagonal.
    enough = (m >= p) & np.all(np.diagonal(normal, axis1=1, axis2=2) > 0.0, axis=1)
    theta, sigma, state = kernels.solve_scaled(norms, normal, rhs, float(rcond))
    ok = enough & (state == 1)
    undecided = enough & (state == -1)
    if np.any(undecided):
        w = np.linalg.eigvalsh(normal[undecided])
        ok[undecided] = w[:, 0] > (rcond ** 2) * w[:, -1]
    # Only the well-conditioned problems are solved (most bootstrap checks fail).
    theta[~ok] = np.nan
    sigma[~ok] = np.nan
    return theta.reshape(lead + (p,)), sigma.reshape(lead + (p, p)), ok.reshape(lead)
