"""What the rig model does not hold, in image space: a tile-coded residual field per camera.

The rig model (``core.rig``) images a target's point through two projective
cameras with plumb_bob lens distortion. Whatever else bends the images (a
lens effect outside that family, a tracker's position-dependent bias) shows
as a residual ``r = x_observed - x_model`` that depends on where in the
image the point is. :class:`ImageResidual` learns ``delta(x)`` per camera
by tile coding the image plane (Eq. 17 in 2-D: N offset tilings of square
tiles): every tile estimates the mean residual of the observations that
fall in it by recursive least squares with the identity as regressor (Eqs.
14-16 with ``A = I``: ``Sigma_k^-1 = lambda Sigma_{k-1}^-1 + 1``), starting
from the rig model's own prediction (residual 0) with a prior weight of
``prior_weight`` observations, and ``delta(x)`` is Eq. 18 over the tiles of
``x``, weighted by their precision.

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

from visuomotor_ros.core import tiles
from visuomotor_ros.core.geometry import check_finite


class ImageResidual:
    """The residual field ``delta(x)`` (px) of two cameras, tile coded (Eqs. 14-18 in 2-D).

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
        points = check_finite('points', points, (None, 4))
        h = self.width
        J = np.zeros((len(points), 2, 2, 2))
        for c in range(2):
            for k in range(2):
                step = np.zeros(4)
                step[2 * c + k] = h
                difference = self.offset(points + step) - self.offset(points - step)
                J[:, c, :, k] = difference[:, 2 * c:2 * c + 2] / (2.0 * h)
        return J

    def correct(self, observed, iterations=3):
        """Return the model points ``x_m`` (n, 4) with ``x_m + delta(x_m) = observed``."""
        observed = check_finite('observed', observed, (None, 4))
        model = observed.copy()
        for _ in range(iterations):
            model = observed - self.offset(model)
        return model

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


def parameters_through_field(theta, model, offset, jacobian):
    """Carry a state's parameters (2, 36) through the residual field's local affine map.

    Near the model point ``x0`` the observed image is ``x = x0 + d + G (x_m - x0)``
    (``d`` the field's offset, ``G`` its Jacobian): an affine map of the
    camera's image, which changes the camera's first two rows by
    ``[a'; b'] = (I + G) [a; b] + (d - G x0) c`` and leaves the third (and
    ``c4``) as they are. Eq. 11's blocks are linear in those rows, so the
    blocks ``theta_x, theta_y`` change the same way and ``theta_c`` stays.

    Parameters
    ----------
    theta : array, shape (2, 36)
        Pixel-unit parameters of the model state (NaN passes through).
    model, offset : array, shape (4,)
        The model state ``x0`` and ``delta(x0)``.
    jacobian : array, shape (2, 2, 2)
        ``G`` per camera.
    """
    out = np.array(theta, dtype=np.float64)
    for c in range(2):
        G = np.eye(2) + jacobian[c]
        b = offset[2 * c:2 * c + 2] - jacobian[c] @ model[2 * c:2 * c + 2]
        x, y, z = theta[c, :12], theta[c, 12:24], theta[c, 24:]
        out[c, :12] = G[0, 0] * x + G[0, 1] * y + b[0] * z
        out[c, 12:24] = G[1, 0] * x + G[1, 1] * y + b[1] * z
    return out
