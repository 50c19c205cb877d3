"""One camera's image formation: the pinhole K, plumb_bob distortion, an unmodelled warp.

The lens model of the simulated cameras (pure numpy): :class:`Lens` maps a
point of the optical frame to its observed pixel, inverts that map by
Newton's method and gives the maps that :mod:`.rendering` hands to
``cv2.remap``. The ground truth (:mod:`.ground_truth`) projects through it.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core.geometry import check_finite

#: The plumb_bob coefficients, in the order of ``sensor_msgs/CameraInfo.d`` and OpenCV's.
DISTORTION_NAMES = ('k1', 'k2', 'p1', 'p2', 'k3')
NO_DISTORTION = (0.0,) * 5
#: Largest |coefficient| accepted, per name: far beyond a webcam's lens.
DISTORTION_LIMITS = (1.0, 1.0, 0.05, 0.05, 1.0)
#: Largest amplitude (px) of the unmodelled warp.
MAX_WARP_PX = 5.0
#: Periods of the unmodelled warp across the image (along u, along v) and, per camera,
#: its four phases (rad): see :meth:`Lens.warp`.
WARP_CYCLES = (2.5, 2.0)
WARP_PHASES = {'left': (0.4, 1.3, 2.2, 0.9), 'right': (1.7, 0.2, 0.8, 2.9)}
#: A distorted image is rendered from a pinhole one at most this many times its width
#: and height (the undistorted field of view its pixels come from).
MAX_CANVAS_SCALE = 2.0
#: The lens of the three worlds of the ``prediction`` experiment (issue 10): per camera
#: plumb_bob (k1, k2, p1, p2, k3) and the unmodelled warp's amplitude (px). 'model_family'
#: holds only what the rig model holds (k1, k2, p1, p2); 'unmodeled' adds k3 = 0.01 (0.04 px
#: at r = 0.5, 5 px in the image corners at r = 1) and the 1 px warp.
DISTORTION_WORLDS = {
    'pinhole': {'left': NO_DISTORTION, 'right': NO_DISTORTION, 'warp_px': 0.0},
    'model_family': {'left': (-0.25, 0.05, 0.001, 0.001, 0.0),
                     'right': (-0.25, 0.05, 0.001, 0.001, 0.0), 'warp_px': 0.0},
    'unmodeled': {'left': (-0.25, 0.05, 0.001, 0.001, 0.01),
                  'right': (-0.25, 0.05, 0.001, 0.001, 0.01), 'warp_px': 1.0},
}
#: Newton's iterations when inverting a lens, and the error (px) beyond which it has failed.
_INVERSE_ITERATIONS = 30
_INVERSE_TOLERANCE = 1e-6


def intrinsics_matrix(focal_length, width, height, principal_point=None):
    """Return the pinhole matrix K (3, 3) with square pixels.

    Parameters
    ----------
    focal_length : float or (fx, fy)
        Focal length(s) in pixels.
    width, height : int
        Image size (pixels).
    principal_point : (cx, cy), optional
        Defaults to the image centre ``((width - 1) / 2, (height - 1) / 2)``
        (pixel centres at integer coordinates).
    """
    f = np.broadcast_to(np.asarray(focal_length, dtype=np.float64), (2,))
    if principal_point is None:
        principal_point = ((width - 1) / 2.0, (height - 1) / 2.0)
    return np.array([[f[0], 0.0, principal_point[0]],
                     [0.0, f[1], principal_point[1]],
                     [0.0, 0.0, 1.0]])


def check_distortion(coefficients, name='distortion'):
    """Return plumb_bob coefficients ``(k1, k2, p1, p2, k3)`` as float64, shape (5,).

    Raises ``ValueError`` for a wrong length, NaN/Inf or a coefficient beyond
    :data:`DISTORTION_LIMITS`.
    """
    coefficients = check_finite(name + ' (k1, k2, p1, p2, k3)', coefficients, (5,))
    for key, value, limit in zip(DISTORTION_NAMES, coefficients, DISTORTION_LIMITS):
        if abs(value) > limit:
            raise ValueError('%s %s = %g is beyond +-%g' % (name, key, value, limit))
    return coefficients


def check_warp(amplitude):
    """Return the unmodelled warp's amplitude (px) as a float in [0, MAX_WARP_PX]."""
    amplitude = float(check_finite('warp amplitude', amplitude, ()))
    if not 0.0 <= amplitude <= MAX_WARP_PX:
        raise ValueError('warp amplitude must be in [0, %g] px, got %g' % (MAX_WARP_PX,
                                                                           amplitude))
    return amplitude


def distort_normalised(xy, coefficients, jacobian=False):
    """Apply the plumb_bob distortion to normalised image points.

    OpenCV's model (``cv2.projectPoints`` with D = (k1, k2, p1, p2, k3), the
    ROS ``plumb_bob``): with ``r^2 = x^2 + y^2`` and ``c = 1 + k1 r^2 + k2 r^4 + k3 r^6``,
    ``x_d = x c + 2 p1 x y + p2 (r^2 + 2 x^2)``, ``y_d = y c + p1 (r^2 + 2 y^2) + 2 p2 x y``.

    Parameters
    ----------
    xy : array, shape (N, 2)
        Undistorted normalised points ``(X / Z, Y / Z)``.
    coefficients : array, shape (5,)
        ``(k1, k2, p1, p2, k3)``.
    jacobian : bool
        Also return ``d xy_d / d xy``.

    Returns
    -------
    xy_d : array, shape (N, 2)
    J : array, shape (N, 2, 2)
        Only with ``jacobian``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    x_d, y_d, J = _plumb_bob(xy[:, 0].copy(), xy[:, 1].copy(), coefficients, jacobian)
    out = np.column_stack([x_d, y_d])
    return (out, _stack_jacobian(J)) if jacobian else out


def _stack_jacobian(J):
    """Return the 2 x 2 Jacobian ``((a, b), (c, d))`` of 1-D component arrays as (N, 2, 2)."""
    return np.stack([np.stack(J[0], axis=-1), np.stack(J[1], axis=-1)], axis=1)


def _plumb_bob(x, y, coefficients, jacobian):
    """Return ``x_d, y_d`` (N,) of :func:`distort_normalised` and ``((a, b), (c, d))`` or None."""
    k1, k2, p1, p2, k3 = coefficients
    xx, yy, xy2 = x * x, y * y, 2.0 * x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x_d = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * xx)
    y_d = y * radial + p1 * (r2 + 2.0 * yy) + p2 * xy2
    if not jacobian:
        return x_d, y_d, None
    slope = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r^2
    cross = xy2 * slope + 2.0 * (p1 * x + p2 * y)
    return x_d, y_d, ((radial + 2.0 * xx * slope + 2.0 * p1 * y + 6.0 * p2 * x, cross),
                      (cross, radial + 2.0 * yy * slope + 6.0 * p1 * y + 2.0 * p2 * x))


@dataclass(frozen=True)
class Lens:
    """One camera's image formation: pinhole K, plumb_bob distortion, an unmodelled warp.

    A point (X, Y, Z) of the optical frame goes to the normalised point
    ``x = (X / Z, Y / Z)``, to ``x_d`` by :func:`distort_normalised` (plumb_bob,
    what ``CameraInfo`` holds), to the pixel ``p_d = K (x_d, 1)``, and to the
    observed pixel ``p = p_d + w(p_d)`` by the smooth warp :meth:`warp`, the
    "unmodelled" distortion (no CameraInfo model can express it). Frozen and
    hashable: a world keys its renders on it.

    Attributes
    ----------
    K : tuple of 3 tuples of 3 floats
        The pinhole matrix.
    size : (int, int)
        (width, height) of the image (pixels).
    distortion : tuple of 5 floats
        ``(k1, k2, p1, p2, k3)``; all zero and ``warp_px = 0``: a pinhole camera.
    warp_px : float
        Peak of each pixel component of the warp (px), in [0, :data:`MAX_WARP_PX`].
    warp_phases : tuple of 4 floats
        The warp's phases (rad), per camera in :data:`WARP_PHASES`.

    Raises
    ------
    ValueError
        From :func:`check_distortion` and :func:`check_warp`, or when the lens
        is not one-to-one over the image (the radial distortion folds back, or
        Newton's inverse fails) or its pixels would come from a field of view
        more than :data:`MAX_CANVAS_SCALE` times the pinhole image's.
    """

    K: tuple
    size: tuple
    distortion: tuple = NO_DISTORTION
    warp_px: float = 0.0
    warp_phases: tuple = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        """Canonicalise the fields, then check that the lens is invertible over the image."""
        K = check_finite('K', self.K, (3, 3))
        if K[0, 0] <= 0.0 or K[1, 1] <= 0.0 or np.any(K[2] != (0.0, 0.0, 1.0)):
            raise ValueError('K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0')
        object.__setattr__(self, 'K', tuple(tuple(float(v) for v in row) for row in K))
        object.__setattr__(self, 'size', tuple(int(v) for v in self.size))
        object.__setattr__(self, 'distortion',
                           tuple(float(v) for v in check_distortion(self.distortion)))
        object.__setattr__(self, 'warp_px', check_warp(self.warp_px))
        object.__setattr__(self, 'warp_phases', tuple(
            float(v) for v in check_finite('warp phases', self.warp_phases, (4,))))
        if not self.pinhole:
            reason = self._inverse_reason()
            if reason:
                raise ValueError('distortion %s with a %g px warp: %s'
                                 % (list(self.distortion), self.warp_px, reason))

    @property
    def pinhole(self):
        """True if the lens has neither distortion nor warp."""
        return self.warp_px == 0.0 and not any(self.distortion)

    @property
    def matrix(self):
        """K as an array (3, 3)."""
        return np.array(self.K)

    def warp(self, pixels, jacobian=False):
        """Return the unmodelled warp ``w(p)`` (N, 2) at pixels ``p`` (N, 2) (and ``dw/dp``).

        ``w_u = A sin(a u + f0) cos(b v + f1)``, ``w_v = A cos(a u + f2) sin(b v + f3)``
        with ``A = warp_px``, ``a = 2 pi c_u / width``, ``b = 2 pi c_v / height``
        (:data:`WARP_CYCLES` periods across the image): smooth, at most ``warp_px``
        per component, its gradient at most ``2 pi c A / size`` (0.025 px/px for 1 px
        at 640 x 480). ``dw/dp`` is (N, 2, 2).
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        w_u, w_v, J = self._warp(pixels[:, 0].copy(), pixels[:, 1].copy(), jacobian)
        out = np.column_stack([w_u, w_v])
        return (out, _stack_jacobian(J)) if jacobian else out

    def _warp(self, u, v, jacobian):
        """Return the warp's components (N,) at pixels (u, v) and ``((a, b), (c, d))`` or None."""
        a = 2.0 * np.pi * WARP_CYCLES[0] / self.size[0]
        b = 2.0 * np.pi * WARP_CYCLES[1] / self.size[1]
        f, A = self.warp_phases, self.warp_px
        au, bv = a * u, b * v
        s0, c1, c2, s3 = (np.sin(au + f[0]), np.cos(bv + f[1]), np.cos(au + f[2]),
                          np.sin(bv + f[3]))
        w_u, w_v = A * s0 * c1, A * c2 * s3
        if not jacobian:
            return w_u, w_v, None
        c0, s1, s2, c3 = (np.cos(au + f[0]), np.sin(bv + f[1]), np.sin(au + f[2]),
                          np.cos(bv + f[3]))
        return w_u, w_v, ((A * a * c0 * c1, -A * b * s0 * s1),
                          (-A * a * s2 * s3, A * b * c2 * c3))

    def pixels_from_normalised(self, xy, jacobian=False):
        """Return the observed pixels (N, 2) of undistorted normalised points ``xy`` (N, 2).

        With ``jacobian``, also ``d p / d xy`` (N, 2, 2).
        """
        xy = np.asarray(xy, dtype=np.float64)
        u, v, J = self._forward(xy[:, 0].copy(), xy[:, 1].copy(), jacobian)
        out = np.column_stack([u, v])
        return (out, _stack_jacobian(J)) if jacobian else out

    def _forward(self, x, y, jacobian):
        """Return the observed pixels (u, v) of normalised (x, y) (N,) and their Jacobian."""
        (fx, skew, cx), (_, fy, cy), _ = self.K
        x_d, y_d, Jd = _plumb_bob(x, y, self.distortion, jacobian)
        u, v = fx * x_d + skew * y_d + cx, fy * y_d + cy
        J = None
        if jacobian:
            (a, b), (c, d) = Jd
            J = ((fx * a + skew * c, fx * b + skew * d), (fy * c, fy * d))
        if self.warp_px:
            w_u, w_v, Jw = self._warp(u, v, jacobian)
            if jacobian:
                (a, b), (c, d) = J
                (wa, wb), (wc, wd) = Jw
                J = ((a + wa * a + wb * c, b + wa * b + wb * d),
                     (c + wc * a + wd * c, d + wc * b + wd * d))
            u, v = u + w_u, v + w_v
        return u, v, J

    def project(self, points):
        """Return the observed pixels (N, 2) of points (N, 3) in the optical frame (Z > 0).

        Without distortion and warp this is the pinhole ``K (X / Z, Y / Z, 1)``;
        with them, ``cv2.projectPoints`` with D, then the warp.
        """
        points = check_finite('points', points, (None, 3))
        xy = points[:, :2] / points[:, 2:3]
        if self.pinhole:
            K = self.matrix
            return xy @ K[:2, :2].T + K[:2, 2]
        return self.pixels_from_normalised(xy)

    def normalised_from_pixels(self, pixels, start=None, tolerance=1e-9):
        """Invert :meth:`pixels_from_normalised` by Newton's method.

        Parameters
        ----------
        pixels : array, shape (N, 2)
            Observed pixels.
        start : array, shape (N, 2), optional
            First guess of the normalised points; by default the pixels through
            ``K^-1`` (after removing the warp).
        tolerance : float
            Newton stops once every point reproduces its pixel to this (px).

        Returns
        -------
        xy : array, shape (N, 2)
            The undistorted normalised points.
        error : array, shape (N,)
            Each one's remaining error (px; below 1e-6 where the lens is invertible).
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        if start is None:
            K = self.matrix
            guess = pixels - self.warp(pixels) if self.warp_px else pixels
            start = np.linalg.solve(K[:2, :2], (guess - K[:2, 2]).T).T
        x, y = (np.array(c, dtype=np.float64) for c in np.asarray(start).T)
        pu, pv = pixels[:, 0].copy(), pixels[:, 1].copy()
        for _ in range(_INVERSE_ITERATIONS):
            u, v, ((a, b), (c, d)) = self._forward(x, y, True)
            ru, rv = pu - u, pv - v
            if max(np.abs(ru).max(), np.abs(rv).max()) < tolerance:
                break
            with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
                det = a * d - b * c
                dx, dy = (d * ru - b * rv) / det, (a * rv - c * ru) / det
            x += np.where(np.isfinite(dx), dx, 0.0)
            y += np.where(np.isfinite(dy), dy, 0.0)
        else:
            u, v, _ = self._forward(x, y, False)
            ru, rv = pu - u, pv - v
        return np.column_stack([x, y]), np.hypot(ru, rv)

    def source_maps(self, spacing=8):
        """Return the pinhole pixels (map_u, map_v), each (H, W), that every observed pixel sees.

        ``K (normalised_from_pixels(p), 1)`` for each pixel centre ``p`` of the
        image: what ``cv2.remap`` needs to turn the pinhole render into this
        lens's image. Solved on a grid every ``spacing`` px first; its bilinear
        interpolation (within 0.1 px) starts Newton on every pixel, stopped at
        1e-4 px (usually after one step; ``cv2.remap`` resolves 1/32 px).
        """
        width, height = self.size
        gu = np.append(np.arange(0.0, width - 1.0, spacing), width - 1.0)
        gv = np.append(np.arange(0.0, height - 1.0, spacing), height - 1.0)
        coarse, _ = self.normalised_from_pixels(
            np.stack(np.meshgrid(gu, gv), axis=-1).reshape(-1, 2))
        coarse = coarse.reshape(len(gv), len(gu), 2)
        u, v = np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
        i = np.minimum(np.searchsorted(gu, u, side='right') - 1, len(gu) - 2)
        j = np.minimum(np.searchsorted(gv, v, side='right') - 1, len(gv) - 2)
        a = ((u - gu[i]) / (gu[i + 1] - gu[i]))[None, :, None]
        b = ((v - gv[j]) / (gv[j + 1] - gv[j]))[:, None, None]
        rows = coarse[j][:, i] * (1.0 - a) + coarse[j][:, i + 1] * a
        below = coarse[j + 1][:, i] * (1.0 - a) + coarse[j + 1][:, i + 1] * a
        start = (rows * (1.0 - b) + below * b).reshape(-1, 2)
        V, U = np.mgrid[0:height, 0:width].astype(np.float64)
        xy, _ = self.normalised_from_pixels(np.column_stack([U.ravel(), V.ravel()]), start,
                                            tolerance=1e-4)
        K = self.matrix
        source = xy @ K[:2, :2].T + K[:2, 2]
        return source[:, 0].reshape(height, width), source[:, 1].reshape(height, width)

    def _inverse_reason(self):
        """Return why the lens is not one-to-one over the image ('' if it is).

        Checked on the image's border (every 4 px) and a 16 x 12 grid inside:
        Newton converges everywhere; the radial distortion ``r c(r^2)`` keeps
        rising out to the largest radius that the image sees (else it folds and
        two points of the scene share a pixel); the sources fit the canvas.
        """
        width, height = self.size
        u = np.arange(0.0, width, 4.0)
        v = np.arange(0.0, height, 4.0)
        border = np.concatenate([np.column_stack([u, np.zeros_like(u)]),
                                 np.column_stack([u, np.full_like(u, height - 1.0)]),
                                 np.column_stack([np.zeros_like(v), v]),
                                 np.column_stack([np.full_like(v, width - 1.0), v])])
        gu, gv = np.meshgrid(np.linspace(0.0, width - 1.0, 16), np.linspace(0.0, height - 1.0, 12))
        pixels = np.concatenate([border, np.column_stack([gu.ravel(), gv.ravel()])])
        xy, error = self.normalised_from_pixels(pixels)
        _, J = self.pixels_from_normalised(xy, jacobian=True)
        if not np.all(error < _INVERSE_TOLERANCE) or np.any(np.linalg.det(J) <= 0.0):
            return 'not invertible over the image (Newton fails, worst %.3g px)' % np.nanmax(
                error)
        k1, k2, _, _, k3 = self.distortion
        r2 = np.linspace(0.0, float(np.max(np.sum(xy ** 2, axis=1))), 200)
        slope = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + 7.0 * k3 * r2))
        if np.any(slope <= 0.05):
            return ('the radial distortion folds back (or nearly: d r_d / d r <= 0.05) at '
                    'r = %.3f, inside the image' % np.sqrt(r2[np.argmax(slope <= 0.05)]))
        K = self.matrix
        source = xy @ K[:2, :2].T + K[:2, 2]
        extent = source.max(axis=0) - source.min(axis=0)
        if np.any(extent > MAX_CANVAS_SCALE * np.array(self.size)):
            return ('its image would need a pinhole render of %d x %d pixels (more than %g x '
                    'the image)' % (extent[0], extent[1], MAX_CANVAS_SCALE))
        return ''
