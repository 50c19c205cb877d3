"""What the rig model does not hold, in image space: a smooth residual field per camera.

The rig model (``core.rig``) images a target's point through two projective
cameras with plumb_bob lens distortion. Whatever else bends the images (a
lens effect outside that family, a tracker's position-dependent bias) shows
as a residual ``r = x_observed - x_model`` that depends on where in the
image the point is. :class:`ImageResidual` learns ``delta(x)`` per camera as
a cubic B-spline over the image (knots every ``width`` px), fitted by
regularised least squares (Eq. 14's normal equations with the spline basis
as regressor, a bending penalty and a ridge towards the rig model's own
image, residual 0), and shrunk by its significance. A smooth field
interpolates between the image points targets have swept and has a smooth
gradient: the prediction of a motion depends on the field's difference
between two image points. (The earlier tile-coded mean per tile,
:class:`TileResidual`, answers for checkpoints saved by earlier code.)

The hybrid learner then models an observed point as ``x = x_m + delta(x_m)``
with ``x_m`` the rig model's point, so a state is first corrected
(:meth:`ImageResidual.correct`), predicted by the rig model, and the
prediction moved back by the field at its new place. Why image space, and
not the 36 parameters of Eq. 11 per 4-D tile: an image-bending effect is a
function of 2 coordinates per camera, which every target sweeps while the
arm explores, whereas a 4-D tile only learns where a state has been and
spends 36 parameters on a 2-D displacement (measured in the hybrid's
experiments, ``docs/experiments.md``).
"""

import numpy as np
from numba import njit

from visuomotor_ros.core import tiles
from visuomotor_ros.core.geometry import check_finite


@njit(inline='always')
def _cubic_weights(t, w):
    """Write the cubic uniform B-spline weights at ``t`` in [0, 1) into w (4,)."""
    s = 1.0 - t
    w[0] = s * s * s / 6.0
    w[1] = (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0
    w[2] = (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0
    w[3] = t * t * t / 6.0


@njit(inline='always')
def _basis_one(u, v, columns, width, u_max, v_max, wu, wv, cols, w):
    """Write the 16 control columns and B-spline weights of image point (u, v) (px).

    The point is clamped to ``[0, u_max] x [0, v_max]``; ``columns`` is the
    control grid's row length, ``width`` the knot spacing; ``wu``, ``wv`` (4,)
    are work space.
    """
    u = min(max(u, 0.0), u_max) / width
    v = min(max(v, 0.0), v_max) / width
    iu, iv = int(np.floor(u)), int(np.floor(v))
    _cubic_weights(u - iu, wu)
    _cubic_weights(v - iv, wv)
    for a in range(4):
        for b in range(4):
            cols[4 * a + b] = (iv + a) * columns + iu + b
            w[4 * a + b] = wv[a] * wu[b]


@njit('Tuple((int64[:, ::1], float64[:, ::1]))(float64[:, ::1], int64, float64, float64, '
      'float64)', cache=True)
def _field_basis(points, columns, width, u_max, v_max):
    """Return the control columns (n, 16) and B-spline weights (n, 16) of points (n, 2)."""
    n = points.shape[0]
    cols = np.empty((n, 16), dtype=np.int64)
    w = np.empty((n, 16))
    wu, wv = np.empty(4), np.empty(4)
    for i in range(n):
        _basis_one(points[i, 0], points[i, 1], columns, width, u_max, v_max, wu, wv,
                   cols[i], w[i])
    return cols, w


@njit(inline='always')
def _offset_one(u, v, coef, inverse, s2, columns, width, u_max, v_max, wu, wv, cols, w):
    """Return one camera's shrunk field value ``delta`` (2 floats) at image point (u, v).

    ``coef`` (size, 2) and ``inverse`` (size, size) are the camera's fit, ``s2``
    its residual variance; the rest as :func:`_basis_one` (``cols``, ``w`` (16,)
    are work space too).
    """
    _basis_one(u, v, columns, width, u_max, v_max, wu, wv, cols, w)
    d0 = d1 = variance = 0.0
    for j in range(16):
        d0 += w[j] * coef[cols[j], 0]
        d1 += w[j] * coef[cols[j], 1]
        row = 0.0
        for k in range(16):
            row += inverse[cols[j], cols[k]] * w[k]
        variance += w[j] * row
    variance *= s2
    size = d0 * d0 + d1 * d1
    keep = max(0.0, 1.0 - 2.0 * variance / size) if size > 0.0 else 0.0
    return d0 * keep, d1 * keep


@njit(inline='always')
def _work():
    """Return the work space of :func:`_offset_one`: ``wu``, ``wv`` (4,), ``cols``, ``w`` (16,)."""
    return np.empty(4), np.empty(4), np.empty(16, dtype=np.int64), np.empty(16)


_FIELD = ('float64[:, ::1](float64[:, ::1], float64[:, :, ::1], float64[:, :, ::1], '
          'float64[::1], int64, float64, float64, float64')


@njit(_FIELD + ')', cache=True)
def _field_offsets(points, coef, inverse, s2, columns, width, u_max, v_max):
    """Compiled :meth:`ImageResidual.offset` of both cameras: points (n, 4) -> delta (n, 4).

    ``coef`` (2, size, 2), ``inverse`` (2, size, size) and ``s2`` (2,) are the
    cameras' fits (a camera whose ``s2`` is not finite gives 0); the rest as
    :func:`_field_basis`. Each point's value depends on it alone (no sums
    across points).
    """
    n = points.shape[0]
    out = np.zeros((n, 4))
    wu, wv, cols, w = _work()
    for c in range(2):
        if not np.isfinite(s2[c]):
            continue
        for i in range(n):
            out[i, 2 * c], out[i, 2 * c + 1] = _offset_one(
                points[i, 2 * c], points[i, 2 * c + 1], coef[c], inverse[c], s2[c], columns,
                width, u_max, v_max, wu, wv, cols, w)
    return out


@njit('float64[:, :, :, ::1]' + _FIELD[len('float64[:, ::1]'):] + ', float64)', cache=True)
def _field_jacobian(points, coef, inverse, s2, columns, width, u_max, v_max, h):
    """Compiled :meth:`ImageResidual.jacobian`: ``d delta / d x`` (n, 2, 2, 2) at points (n, 4).

    Central differences over ``h`` px, the arithmetic of :func:`central_differences`
    over :func:`_field_offsets` (a camera's value depends on its own point only).
    """
    n = points.shape[0]
    J = np.zeros((n, 2, 2, 2))
    wu, wv, cols, w = _work()
    for c in range(2):
        if not np.isfinite(s2[c]):
            continue
        for i in range(n):
            u, v = points[i, 2 * c], points[i, 2 * c + 1]
            for k in range(2):
                a0, a1 = _offset_one(u + (h if k == 0 else 0.0), v + (h if k == 1 else 0.0),
                                     coef[c], inverse[c], s2[c], columns, width, u_max, v_max,
                                     wu, wv, cols, w)
                b0, b1 = _offset_one(u + (-h if k == 0 else 0.0), v + (-h if k == 1 else 0.0),
                                     coef[c], inverse[c], s2[c], columns, width, u_max, v_max,
                                     wu, wv, cols, w)
                J[i, c, 0, k] = (a0 - b0) / (2.0 * h)
                J[i, c, 1, k] = (a1 - b1) / (2.0 * h)
    return J


@njit(_FIELD + ', int64)', cache=True)
def _field_correct(observed, coef, inverse, s2, columns, width, u_max, v_max, iterations):
    """Compiled :meth:`ImageResidual.correct`: ``x_m = observed - delta(x_m)``, iterated.

    Per camera and point, ``iterations`` times from ``x_m = observed`` (the
    same arithmetic as :func:`fixed_point` over :func:`_field_offsets`).
    """
    n = observed.shape[0]
    out = observed.copy()
    wu, wv, cols, w = _work()
    for c in range(2):
        for i in range(n):
            x, y = observed[i, 2 * c], observed[i, 2 * c + 1]
            for _ in range(iterations):
                d0, d1 = 0.0, 0.0
                if np.isfinite(s2[c]):
                    d0, d1 = _offset_one(x, y, coef[c], inverse[c], s2[c], columns, width,
                                         u_max, v_max, wu, wv, cols, w)
                x, y = observed[i, 2 * c] - d0, observed[i, 2 * c + 1] - d1
            out[i, 2 * c], out[i, 2 * c + 1] = x, y
    return out


class ImageResidual:
    """The residual field ``delta(x)`` (px) of two cameras, cubic B-splines (Eqs. 14-16 in 2-D).

    Per camera, ``delta(x) = B(x) c``: a cubic B-spline over the image with
    knots every ``width`` px, whose control values ``c`` (per coordinate)
    are the regularised least-squares fit of the residuals (Eq. 14's
    normal equations with the spline basis as regressor): the data term
    ``sum |r - B c|^2``, a bending penalty ``smoothing * |D c|^2`` (second
    differences: where no target was, the field continues the shape of its
    neighbours instead of dropping to 0) and a ridge ``prior_weight * |c|^2``
    (the rig model's own image, residual 0, weighs ``prior_weight``
    observations per control value). The field is smooth with a smooth
    gradient, which a motion's prediction needs: it depends on the field's
    difference between two image points.

    Then shrunk by its significance (see :meth:`offset`).

    Parameters
    ----------
    image_size : tuple of 2 int
        Image width and height (px); points outside are clamped to the border.
    width : float
        Knot spacing (px).
    smoothing : float
        Weight of the bending penalty (in squared px of second difference).
    prior_weight : float
        Ridge weight of each control value's prior 0.
    forgetting : float
        Exponential forgetting per observation of the statistics, in (0, 1].
    """

    def __init__(self, image_size, width=64.0, smoothing=0.01, prior_weight=1e-3,
                 forgetting=1.0, legacy=(32.0, 16, 2.0)):
        if len(image_size) != 2 or min(image_size) <= 0:
            raise ValueError('image_size must be (width, height) > 0, got %r' % (image_size,))
        if not width > 0.0 or not smoothing >= 0.0 or not prior_weight > 0.0 \
                or not 0.0 < forgetting <= 1.0:
            raise ValueError('residual field needs width > 0, smoothing >= 0, prior_weight > 0 '
                             'and forgetting in (0, 1], got %r, %r, %r, %r'
                             % (width, smoothing, prior_weight, forgetting))
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.width, self.smoothing = float(width), float(smoothing)
        self.prior_weight, self.forgetting = float(prior_weight), float(forgetting)
        self.grid = (int(np.ceil(self.image_size[1] / self.width)) + 3,
                     int(np.ceil(self.image_size[0] / self.width)) + 3)
        self.size = self.grid[0] * self.grid[1]
        self.penalty = self.smoothing * _bending(self.grid) \
            + self.prior_weight * np.eye(self.size)
        self.legacy = legacy
        self.reset()

    def reset(self):
        """Forget every residual."""
        self.normal = np.zeros((2, self.size, self.size))
        self.moment = np.zeros((2, self.size, 2))
        self.square = np.zeros(2)      # sum |r|^2
        self.count = np.zeros(2)       # observations (forgotten ones decayed)
        self.observations = 0
        self._solved = None
        self._corrected = None  # the last correct(): (states, the fit it used, answer)
        self._tiles = None     # a format-2 checkpoint's tile field (TileResidual)

    @property
    def weight(self):
        """Return the data weight of every control value, shape (2, size)."""
        return np.einsum('cii->ci', self.normal)

    def _clamp(self):
        """Return the arguments of the compiled basis after the points: grid, width, bounds."""
        return self.grid[1], self.width, self.image_size[0] - 1.0, self.image_size[1] - 1.0

    def _basis(self, points):
        """Return the control columns (n, 16) and B-spline weights (n, 16) of points (n, 2)."""
        return _field_basis(np.ascontiguousarray(points, dtype=np.float64), *self._clamp())

    def _design(self, points):
        cols, w = self._basis(points)
        B = np.zeros((len(points), self.size))
        np.put_along_axis(B, cols, w, axis=1)
        return B

    def update(self, points, residuals):
        """Learn residuals (n, 4) observed at the model's stereo points ``points`` (n, 4)."""
        if self._tiles is not None:
            return self._tiles.update(points, residuals)
        points = check_finite('points', points, (None, 4))
        residuals = check_finite('residuals', residuals, (len(points), 4))
        if not len(points):
            return
        decay = self.forgetting ** len(points)
        for c in range(2):
            B = self._design(points[:, 2 * c:2 * c + 2])
            r = residuals[:, 2 * c:2 * c + 2]
            self.normal[c] = decay * self.normal[c] + B.T @ B
            self.moment[c] = decay * self.moment[c] + B.T @ r
            self.square[c] = decay * self.square[c] + float((r ** 2).sum())
            self.count[c] = decay * self.count[c] + len(points)
        self.observations += len(points)
        self._solved = None

    def _solve(self):
        """Return per camera the control values (size, 2), the inverse normal matrix, ``s^2``.

        Both cameras' are also kept stacked for the compiled kernels (``_stacked``).
        """
        if self._solved is None:
            out = []
            for c in range(2):
                A = self.normal[c] + self.penalty
                inverse = np.linalg.inv(A)
                coef = inverse @ self.moment[c]
                # The fit's residual variance per coordinate: sum |r - B c|^2 over
                # the effective degrees of freedom (the hat matrix's trace).
                rss = self.square[c] - 2.0 * np.sum(coef * self.moment[c]) \
                    + np.einsum('ik,ij,jk->', coef, self.normal[c], coef)
                dof = self.count[c] - float(np.sum(inverse * self.normal[c]))
                s2 = max(rss, 0.0) / (2.0 * dof) if dof > 1.0 else np.inf
                out.append((coef, inverse, s2))
            self._solved = out
            self._stacked = tuple(np.ascontiguousarray(np.stack(parts)) for parts in zip(*out))
        return self._solved

    def prepare(self):
        """Solve the fit now, after learning, so that the next query does not pay for it.

        The learner refits the field after publishing a frame's parameters; the
        next frame's parameters (on the way to the servo) then find it solved.
        """
        if self._tiles is None and self.observations:
            self._solve()

    def kernel_fit(self):
        """Return the fit as the compiled kernels take it, or None if it has learned nothing.

        ``(coef (2, size, 2), inverse (2, size, size), s2 (2,), columns, width,
        u_max, v_max)``, solved now if need be; None too for a format-2
        checkpoint's tile field (:meth:`restore`).
        """
        if self._tiles is not None or not self.observations:
            return None
        self._solve()
        return self._stacked + self._clamp()

    def _kernel(self, kernel, points, *extra):
        """Return a compiled field kernel's answer (n, 4) at checked points (n, 4)."""
        return kernel(np.ascontiguousarray(points), *self.kernel_fit(), *extra)

    def offset(self, points):
        """Return ``delta`` (n, 4) at stereo points (n, 4), shrunk by its significance.

        With ``v`` the variance of the estimate at the point (the fit's
        residual variance times ``b(x)^T N^-1 b(x)``), ``delta`` is scaled by
        ``max(0, 1 - 2 v / |delta|^2)``, so a field of pure noise (a rig model
        that holds everything) stays near 0 while a residual well above its
        noise passes almost unchanged.
        """
        if self._tiles is not None:
            return self._tiles.offset(points)
        points = check_finite('points', points, (None, 4))
        if not self.observations:
            return np.zeros_like(points)
        return self._kernel(_field_offsets, points)

    def jacobian(self, points):
        """Return ``d delta / d x`` (n, 2, 2, 2) per camera at stereo points (n, 4).

        Central differences of :meth:`offset` over a tenth of a knot interval
        (the spline is smooth; the shrinkage factor changes slowly), compiled.
        """
        if self._tiles is not None:
            return self._tiles.jacobian(points)
        points = check_finite('points', points, (None, 4))
        if not self.observations:
            return np.zeros((len(points), 2, 2, 2))
        return self._kernel(_field_jacobian, points, 0.1 * self.width)

    def correct(self, observed, iterations=3):
        """Return the model points ``x_m`` (n, 4) with ``x_m + delta(x_m) = observed``.

        The last answer is remembered: the same states (by value) under the same
        fit (a frame's states rated, checked for mis-tracking, then learned) are
        corrected once; a copy is handed out.
        """
        if self._tiles is not None:
            return self._tiles.correct(observed, iterations)
        observed = check_finite('observed', observed, (None, 4))
        if not self.observations:
            return observed.copy()
        key = (observed.shape, observed.tobytes(), iterations)
        last = self._corrected
        if last is not None and last[0] == key and last[1] is self._solved is not None:
            return last[2].copy()
        model = self._kernel(_field_correct, observed, int(iterations))
        self._corrected = (key, self._solved, model.copy())
        return model

    def downweight(self, factor):
        """Multiply the field's statistics by ``factor`` in [0, 1] (after a change)."""
        if self._tiles is not None:
            return self._tiles.downweight(factor)
        factor = float(factor)
        self.normal *= factor
        self.moment *= factor
        self.square *= factor
        self.count *= factor
        self._solved = None

    def state(self):
        """Return the field as arrays (for checkpoints)."""
        if self._tiles is not None:
            return self._tiles.state()
        return {'normal': self.normal.copy(), 'moment': self.moment.copy(),
                'square': self.square.copy(), 'count': self.count.copy(),
                'observations': np.array(self.observations)}

    def restore(self, arrays):
        """Load :meth:`state` arrays back; ``ValueError`` on wrong shapes or values.

        The arrays of a format-2 checkpoint (the earlier tile field's
        ``weight``, ``mean``, ``square``) load into a :class:`TileResidual`
        built with ``legacy`` (its width, tilings, prior weight), which then
        answers for this field until :meth:`reset`.
        """
        if 'weight' in arrays and 'normal' not in arrays:
            width, tilings, weight = self.legacy
            field = TileResidual(self.image_size, width, tilings, weight, self.forgetting)
            field.restore(arrays)
            self.reset()
            self._tiles = field
            self.observations = field.observations
            return
        loaded = {k: np.asarray(arrays[k], dtype=np.float64)
                  for k in ('normal', 'moment', 'square', 'count')}
        for name, value in loaded.items():
            if value.shape != getattr(self, name).shape:
                raise ValueError('residual field array %s of shape %s, expected %s'
                                 % (name, value.shape, getattr(self, name).shape))
            if not np.all(np.isfinite(value)):
                raise ValueError('residual field arrays hold NaN/Inf')
        if np.any(loaded['square'] < 0.0) or np.any(loaded['count'] < 0.0) \
                or np.any(np.einsum('cii->ci', loaded['normal']) < 0.0):
            raise ValueError('residual field arrays hold negative weights')
        for name, value in loaded.items():
            setattr(self, name, value.copy())
        self.observations = int(arrays['observations'])
        self._solved = None


class TileResidual:
    """The earlier residual field, tile coded (Eqs. 14-18 in 2-D): format-2 checkpoints.

    Kept so that a learner file saved by earlier code loads and answers as
    then (:meth:`ImageResidual.restore` hands such a file's arrays to it).

    Parameters
    ----------
    image_size : tuple of 2 int
        Image width and height (px); points outside are clamped to the border tiles.
    width : float
        Tile width (px).
    tilings : int
        Number of offset tilings N.
    prior_weight : float
        Weight, in observations, of each tile's prior residual 0 (the rig model).
    forgetting : float
        Exponential forgetting per observation of a tile, in (0, 1].
    """

    def __init__(self, image_size, width=32.0, tilings=16, prior_weight=2.0, forgetting=1.0):
        if len(image_size) != 2 or min(image_size) <= 0:
            raise ValueError('image_size must be (width, height) > 0, got %r' % (image_size,))
        if not width > 0.0 or int(tilings) != tilings or tilings < 1 or not prior_weight > 0.0 \
                or not 0.0 < forgetting <= 1.0:
            raise ValueError('residual field needs width > 0, tilings >= 1, prior_weight > 0 '
                             'and forgetting in (0, 1], got %r, %r, %r, %r'
                             % (width, tilings, prior_weight, forgetting))
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.width, self.tilings = float(width), int(tilings)
        self.prior_weight, self.forgetting = float(prior_weight), float(forgetting)
        n = np.arange(self.tilings)[:, None]
        self.offsets = ((n * tiles.displacements(self.tilings)[None, :2]) % self.tilings) \
            / self.tilings * self.width
        self.grid = (int(np.ceil(self.image_size[1] / self.width)) + 1,
                     int(np.ceil(self.image_size[0] / self.width)) + 1)
        self.reset()

    def reset(self):
        """Forget every residual."""
        shape = (2, self.tilings) + self.grid
        self.weight = np.zeros(shape)
        self.mean = np.zeros(shape + (2,))
        self.square = np.zeros(shape)   # mean |r|^2 of the tile's residuals
        self.observations = 0

    def _cells(self, points):
        """Return the tile rows and columns (n, N) of image points (n, 2)."""
        x = np.clip(points[:, 0], 0.0, self.image_size[0] - 1.0)
        y = np.clip(points[:, 1], 0.0, self.image_size[1] - 1.0)
        col = np.floor((x[:, None] + self.offsets[None, :, 0]) / self.width).astype(np.int64)
        row = np.floor((y[:, None] + self.offsets[None, :, 1]) / self.width).astype(np.int64)
        return row, col

    def update(self, points, residuals):
        """Learn residuals (n, 4) observed at the model's stereo points ``points`` (n, 4)."""
        points = check_finite('points', points, (None, 4))
        residuals = check_finite('residuals', residuals, (len(points), 4))
        if not len(points):
            return
        tiling = np.broadcast_to(np.arange(self.tilings), (len(points), self.tilings))
        for c in range(2):
            row, col = self._cells(points[:, 2 * c:2 * c + 2])
            count = np.zeros(self.weight.shape[1:])
            total = np.zeros(self.mean.shape[1:])
            np.add.at(count, (tiling, row, col), 1.0)
            spread = np.broadcast_to(residuals[:, None, 2 * c:2 * c + 2], row.shape + (2,))
            np.add.at(total, (tiling, row, col), spread)
            squares = np.zeros(count.shape)
            np.add.at(squares, (tiling, row, col), np.broadcast_to(
                (residuals[:, None, 2 * c:2 * c + 2] ** 2).sum(axis=2), row.shape))
            seen = count > 0
            kept = self.weight[c] * self.forgetting ** count
            weight = kept + count
            self.mean[c][seen] = ((kept[seen, None] * self.mean[c][seen] + total[seen])
                                  / weight[seen, None])
            self.square[c][seen] = (kept[seen] * self.square[c][seen] + squares[seen]) \
                / weight[seen]
            self.weight[c] = weight
        self.observations += len(points)

    def offset(self, points):
        """Return ``delta`` (n, 4) at stereo points (n, 4): Eq. 18 by precision, prior included.

        Then shrunk by its significance: with ``v`` the variance of the
        estimate (the tiles' residual variance over their weight, prior
        included), ``delta`` is scaled by ``max(0, 1 - 2 v / |delta|^2)``, so a
        field of pure noise (a rig model that holds everything) stays at 0
        while a residual well above its noise passes almost unchanged.
        """
        points = check_finite('points', points, (None, 4))
        out = np.empty_like(points)
        tiling = np.arange(self.tilings)[None, :]
        for c in range(2):
            row, col = self._cells(points[:, 2 * c:2 * c + 2])
            w = self.weight[c, tiling, row, col]
            m = self.mean[c, tiling, row, col]
            delta = np.einsum('nt,ntk->nk', w, m) / (
                w.sum(axis=1) + self.tilings * self.prior_weight)[:, None]
            spread = np.maximum(self.square[c, tiling, row, col] - (m ** 2).sum(axis=2), 0.0)
            # The tilings of a point share most observations: the variance of one
            # tile's mean, not of an average of independent ones.
            variance = np.mean(0.5 * spread / (w + self.prior_weight), axis=1)
            size = (delta ** 2).sum(axis=1)
            with np.errstate(invalid='ignore', divide='ignore'):
                keep = np.where(size > 0.0, np.maximum(0.0, 1.0 - 2.0 * variance / size), 0.0)
            out[:, 2 * c:2 * c + 2] = delta * keep[:, None]
        return out

    def jacobian(self, points):
        """Return ``d delta / d x`` (n, 2, 2, 2) per camera at stereo points (n, 4).

        Central differences over one tile width (the field is piecewise
        constant within a tiling's tile).
        """
        return central_differences(self.offset, check_finite('points', points, (None, 4)),
                                   self.width)

    def correct(self, observed, iterations=3):
        """Return the model points ``x_m`` (n, 4) with ``x_m + delta(x_m) = observed``."""
        return fixed_point(self.offset, observed, iterations)

    def downweight(self, factor):
        """Multiply every tile's weight by ``factor`` in [0, 1] (after a change)."""
        self.weight *= float(factor)

    def state(self):
        """Return the field as arrays (for checkpoints)."""
        return {'weight': self.weight.copy(), 'mean': self.mean.copy(),
                'square': self.square.copy(), 'observations': np.array(self.observations)}

    def restore(self, arrays):
        """Load :meth:`state` arrays back; ``ValueError`` on wrong shapes or values."""
        weight = np.asarray(arrays['weight'], dtype=np.float64)
        mean = np.asarray(arrays['mean'], dtype=np.float64)
        square = np.asarray(arrays['square'], dtype=np.float64)
        if weight.shape != self.weight.shape or mean.shape != self.mean.shape \
                or square.shape != self.square.shape:
            raise ValueError('residual field arrays of shapes %s, %s, %s, expected %s, %s, %s'
                             % (weight.shape, mean.shape, square.shape, self.weight.shape,
                                self.mean.shape, self.square.shape))
        if not (np.all(np.isfinite(weight)) and np.all(np.isfinite(mean))
                and np.all(np.isfinite(square)) and np.all(weight >= 0.0)
                and np.all(square >= 0.0)):
            raise ValueError('residual field arrays hold NaN/Inf or negative weights')
        self.weight, self.mean, self.square = weight.copy(), mean.copy(), square.copy()
        self.observations = int(arrays['observations'])


def central_differences(offset, points, h):
    """Return ``d delta / d x`` (n, 2, 2, 2) per camera of a field ``offset`` at points (n, 4).

    Central differences over ``h`` px along each coordinate. One call of
    ``offset`` for the 8 shifted copies: a field's value at a point must not
    depend on the call's other points (both fields here hold to that).
    """
    n = len(points)
    steps = h * np.vstack([np.eye(4), -np.eye(4)])   # +h, then -h, along each coordinate
    shifted = offset((points[None] + steps[:, None]).reshape(8 * n, 4)).reshape(8, n, 4)
    J = np.zeros((n, 2, 2, 2))
    for c in range(2):
        for k in range(2):
            difference = shifted[2 * c + k] - shifted[4 + 2 * c + k]
            J[:, c, :, k] = difference[:, 2 * c:2 * c + 2] / (2.0 * h)
    return J


def fixed_point(offset, observed, iterations):
    """Return the model points ``x_m`` (n, 4) with ``x_m + offset(x_m) = observed`` (iterated)."""
    observed = check_finite('observed', observed, (None, 4))
    model = observed.copy()
    for _ in range(iterations):
        model = observed - offset(model)
    return model


def _bending(grid):
    """Return the bending penalty ``D^T D`` (size, size) of a control grid (rows, columns).

    Second differences along each axis and the mixed difference (the thin
    plate's discrete energy): 0 for an affine field.
    """
    rows, cols = grid
    index = np.arange(rows * cols).reshape(rows, cols)
    stencils = []
    for a, b, c in ((index[:, :-2], index[:, 1:-1], index[:, 2:]),
                    (index[:-2], index[1:-1], index[2:])):
        stencils.append(((a.ravel(), 1.0), (b.ravel(), -2.0), (c.ravel(), 1.0)))
    s = np.sqrt(2.0)
    stencils.append(((index[:-1, :-1].ravel(), s), (index[:-1, 1:].ravel(), -s),
                     (index[1:, :-1].ravel(), -s), (index[1:, 1:].ravel(), s)))
    blocks = []
    for stencil in stencils:
        D = np.zeros((len(stencil[0][0]), rows * cols))
        for columns, value in stencil:
            D[np.arange(len(columns)), columns] = value
        blocks.append(D)
    D = np.vstack(blocks)
    return D.T @ D


def parameters_through_field(theta, model, offset, jacobian):
    """Carry states' parameters (..., 2, 36) through the residual field's local affine map.

    Near the model point ``x0`` the observed image is ``x = x0 + d + G (x_m - x0)``
    (``d`` the field's offset, ``G`` its Jacobian): an affine map of the
    camera's image, which changes the camera's first two rows by
    ``[a'; b'] = (I + G) [a; b] + (d - G x0) c`` and leaves the third (and
    ``c4``) as they are. Eq. 11's blocks are linear in those rows, so the
    blocks ``theta_x, theta_y`` change the same way and ``theta_c`` stays.

    Parameters
    ----------
    theta : array, shape (..., 2, 36)
        Pixel-unit parameters of the model states (NaN passes through).
    model, offset : array, shape (..., 4)
        The model states ``x0`` and ``delta(x0)``.
    jacobian : array, shape (..., 2, 2, 2)
        ``G`` per camera.

    The leading axes (one state, or n at once) are the same for every argument. Compiled.
    """
    theta = np.asarray(theta, dtype=np.float64)
    flat = [np.ascontiguousarray(a, dtype=np.float64).reshape((-1,) + shape) for a, shape in
            ((theta, (2, 36)), (model, (4,)), (offset, (4,)), (jacobian, (2, 2, 2)))]
    return _through_field(*flat).reshape(theta.shape)


@njit('float64[:, :, ::1](float64[:, :, ::1], float64[:, ::1], float64[:, ::1], '
      'float64[:, :, :, ::1])', cache=True, error_model='numpy')
def _through_field(theta, model, offset, jacobian):
    """Compiled :func:`parameters_through_field` of n states: (n, 2, 36) -> (n, 2, 36)."""
    out = theta.copy()
    for i in range(theta.shape[0]):
        for c in range(2):
            J = jacobian[i, c]
            x0, y0 = model[i, 2 * c], model[i, 2 * c + 1]
            b0 = offset[i, 2 * c] - (J[0, 0] * x0 + J[0, 1] * y0)
            b1 = offset[i, 2 * c + 1] - (J[1, 0] * x0 + J[1, 1] * y0)
            for j in range(12):
                x, y, z = theta[i, c, j], theta[i, c, 12 + j], theta[i, c, 24 + j]
                out[i, c, j] = (1.0 + J[0, 0]) * x + J[0, 1] * y + b0 * z
                out[i, c, 12 + j] = J[1, 0] * x + (1.0 + J[1, 1]) * y + b1 * z
    return out
