"""A pybullet world: the 7-DOF WAM, an eye-in-hand stereo rig, a table with targets.

The stand-in for the paper's robot (Sec. VIII): a Barrett WAM holding two
webcams. Nothing here imports rclpy; :mod:`visuomotor_ros.nodes.bridge` wraps
a :class:`WamWorld` in a ROS 2 node.

Frames and conventions
----------------------
* B, the base frame: the robot's mounting plane (the table top), x forward, z up.
* S, the hand frame: DH frame 7 of the WAM, the flange (``wam_hand`` in the URDF),
  ``^B E_S = core.kinematics.forward_kinematics(q)``.
* G, the rig frame: ``^S E_G = Tz(standoff) Rz(-pi/2) . grasp`` where
  ``grasp = T(offset) Ry(pan) Rx(tilt)`` (identity until :meth:`WamWorld.set_grasp`).
  Its axes are the optical axes of a camera centred on the rig: z along the
  tool axis, x to the image's right, y to the image's bottom (upright images in
  the ready pose).
* L and R, the camera (optical) frames: x right, y down, z forward (ROS's
  ``*_optical`` convention). ``^G E_L = T(-b/2, 0, 0) Ry(+toe_in) Rx(-tilt)``,
  ``^G E_R = T(+b/2, 0, 0) Ry(-toe_in) Rx(-tilt)``: toe-in turns both cameras
  towards each other, positive tilt pitches both down.
* Pixels: the pinhole model ``(u, v, 1) ~ K . (X, Y, Z)`` in the optical frame,
  with the centre of pixel (column u, row v) at integer coordinates (u, v); the
  image's top-left pixel is (0, 0) and the principal point defaults to
  ``((W - 1) / 2, (H - 1) / 2)``. The OpenGL projection handed to TinyRenderer
  is built from K so that rendered images obey this (checked by the tests).

Ground truth for tests and experiments (never for the learner): per camera K,
``^S E_C`` and the 3x4 matrix ``M = K . ^C E_S`` (pixel ~ ``M @ [P_S; 1]``),
the targets' positions in B and the hand pose ``^B E_S``.
"""

from dataclasses import dataclass, field, replace
import os
import tempfile

import cv2
import numpy as np
import pybullet
from pybullet_utils import bullet_client
import yaml

from visuomotor_ros.core.geometry import (check_finite, check_transform, invert_transform,
                                          quaternion_from_rotation, rotation_angle,
                                          rotvec_from_rotation, transform_from)
from visuomotor_ros.core.kinematics import (link_transforms, WAM_DH, WAM_READY,
                                            within_limits)
from visuomotor_ros.paths import share_file

SIDES = ('left', 'right')
#: Joint-space time scaling: quintic s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, peak ds/dtau.
PEAK_SPEED = 1.875
#: Goals are executed to this accuracy (m, rad) or reported unreachable.
IK_POSITION_TOLERANCE = 1e-6
IK_ANGLE_TOLERANCE = 1e-6
#: TinyRenderer's depth buffer holds (just below) 1 where nothing was drawn.
CLEAR_DEPTH = 0.9999995
#: TinyRenderer's clear colour: what a ray missing the table shows.
BACKGROUND = (255, 255, 255)
#: Index arrays picking the 8 corners (8, 3) out of an axis-aligned box [min, max] (2, 3).
_BOX_CORNERS = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])
_AXES = np.arange(3)
#: The 12 edges of a box, as pairs of indices into its 8 corners.
_BOX_EDGES = np.array([(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit])
#: Optical frame -> OpenGL camera frame (y up, looking along -z).
_GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


def rotation_x(angle):
    """Return the rotation about x by ``angle`` (rad), shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle):
    """Return the rotation about y by ``angle`` (rad), shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle):
    """Return the rotation about z by ``angle`` (rad), shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def check_side(side):
    """Return ``side`` if it names a camera ('left' or 'right'), else raise ``ValueError``."""
    if side not in SIDES:
        raise ValueError("camera side must be 'left' or 'right', got %r" % (side,))
    return side


def check_positive(name, value):
    """Return ``value`` as a float after checking it is finite and > 0."""
    value = float(check_finite(name, value, ()))
    if value <= 0.0:
        raise ValueError('%s must be > 0, got %g' % (name, value))
    return value


# -- cameras ---------------------------------------------------------------------------------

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


def opengl_projection(K, width, height, near, far):
    """Return the OpenGL projection matrix (4, 4) that renders through the pinhole K.

    TinyRenderer samples pixel (column u, row v from the top) at the OpenGL
    window coordinates ``(u, height - 1 - v)`` (measured on renders: not the
    usual ``(u + 0.5, height - v - 0.5)``). With pixel centres at integer
    coordinates this fixes ``x_ndc = 2 u / width - 1`` and
    ``y_ndc = 1 - 2 (v + 1) / height``, hence the matrix. Pass it to pybullet as
    ``P.T.ravel()`` (column-major).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([
        [2.0 * fx / width, 0.0, 1.0 - 2.0 * cx / width, 0.0],
        [0.0, 2.0 * fy / height, 2.0 * (cy + 1.0) / height - 1.0, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2.0 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0]])


def opengl_view(base_from_camera):
    """Return the OpenGL view matrix (4, 4) of an optical frame ``^B E_C``."""
    return _GL_FROM_OPTICAL @ invert_transform(base_from_camera)


def project_points(M, points):
    """Return the pixels (N, 2) of points (N, 3) through the 3x4 camera matrix ``M``."""
    points = check_finite('points', points, (None, 3))
    x = points @ M[:, :3].T + M[:, 3]
    return x[:, :2] / x[:, 2:3]


# -- lens distortion -------------------------------------------------------------------------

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
#: holds only what the rig model holds (k1, k2, p1, p2); 'unmodeled' adds k3 = 0.01 (0.05 px
#: at r = 0.6, 5 px in the image corners at r = 1) and the 1 px warp.
DISTORTION_WORLDS = {
    'pinhole': {'left': NO_DISTORTION, 'right': NO_DISTORTION, 'warp_px': 0.0},
    'model_family': {'left': (-0.25, 0.05, 0.001, 0.001, 0.0),
                     'right': (-0.25, 0.05, 0.001, 0.001, 0.0), 'warp_px': 0.0},
    'unmodeled': {'left': (-0.25, 0.05, 0.001, 0.001, 0.01),
                  'right': (-0.25, 0.05, 0.001, 0.001, 0.01), 'warp_px': 1.0},
}
#: Through a lens that is no pinhole, the bodies are rendered this many times finer
#: per axis, then averaged down (anti-aliased), before the remap.
LENS_SUPERSAMPLING = 2
#: Newton's iterations and tolerance (px) when inverting a lens.
_INVERSE_ITERATIONS = 30
_INVERSE_TOLERANCE = 1e-6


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

    def normalised_from_pixels(self, pixels, start=None):
        """Invert :meth:`pixels_from_normalised` by Newton's method.

        Parameters
        ----------
        pixels : array, shape (N, 2)
            Observed pixels.
        start : array, shape (N, 2), optional
            First guess of the normalised points; by default the pixels through
            ``K^-1`` (after removing the warp).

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
            if max(np.abs(ru).max(), np.abs(rv).max()) < 1e-3 * _INVERSE_TOLERANCE:
                break
            with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
                det = a * d - b * c
                dx, dy = (d * ru - b * rv) / det, (a * rv - c * ru) / det
            x += np.where(np.isfinite(dx), dx, 0.0)
            y += np.where(np.isfinite(dy), dy, 0.0)
        u, v, _ = self._forward(x, y, False)
        return np.column_stack([x, y]), np.hypot(pu - u, pv - v)

    def source_maps(self, spacing=8):
        """Return the pinhole pixels (map_u, map_v), each (H, W), that every observed pixel sees.

        ``K (normalised_from_pixels(p), 1)`` for each pixel centre ``p`` of the
        image: what ``cv2.remap`` needs to turn the pinhole render into this
        lens's image. Solved on a grid every ``spacing`` px first; its bilinear
        interpolation starts Newton on every pixel (converged in 2-3 steps).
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
        xy, _ = self.normalised_from_pixels(np.column_stack([U.ravel(), V.ravel()]), start)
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
            return ('the radial distortion folds back at r = %.3f, inside the image'
                    % np.sqrt(r2[np.argmax(slope <= 0.05)]))
        K = self.matrix
        source = xy @ K[:2, :2].T + K[:2, 2]
        extent = source.max(axis=0) - source.min(axis=0)
        if np.any(extent > MAX_CANVAS_SCALE * np.array(self.size)):
            return ('its image would need a pinhole render of %d x %d pixels (more than %g x '
                    'the image)' % (extent[0], extent[1], MAX_CANVAS_SCALE))
        return ''


@dataclass(frozen=True)
class CameraSpec:
    """Both cameras' sensor: pinhole, square pixels, principal point at the centre.

    Attributes
    ----------
    width, height : int
        Resolution (pixels).
    focal_length : float
        Focal length (pixels); 500 px at 640 wide is a ~65 deg horizontal field of view.
    near, far : float
        Clipping distances of the renderer (m).
    noise_std : float
        Standard deviation of additive Gaussian pixel noise (grey levels, 0: none).
    """

    width: int = 640
    height: int = 480
    focal_length: float = 500.0
    near: float = 0.02
    far: float = 6.0
    noise_std: float = 0.0

    def __post_init__(self):
        """Check the ranges."""
        for name in ('width', 'height'):
            value = getattr(self, name)
            if int(value) != value or not 16 <= value <= 4096:
                raise ValueError('%s must be an integer in [16, 4096], got %r' % (name, value))
        check_positive('focal_length', self.focal_length)
        check_positive('near', self.near)
        if not self.far > self.near:
            raise ValueError('far (%g) must exceed near (%g)' % (self.far, self.near))
        if not np.isfinite(self.noise_std) or self.noise_std < 0.0:
            raise ValueError('noise_std must be >= 0, got %r' % (self.noise_std,))

    def intrinsics(self):
        """Return the default K (3, 3) of this sensor."""
        return intrinsics_matrix(self.focal_length, self.width, self.height)


@dataclass(frozen=True)
class RigSpec:
    """How the stereo rig is mounted on the flange (unknown to the learner).

    Attributes
    ----------
    baseline : float
        Distance between the two optical centres (m).
    standoff : float
        Distance of the rig (the cameras' optical centres) ahead of the flange
        along the tool axis (m): the hand frame's origin lies ``standoff``
        behind both cameras, so its depth c4 is clearly nonzero.
    toe_in : float
        Rotation of each camera towards the other (rad).
    tilt : float
        Downward pitch of both cameras (rad).
    """

    baseline: float = 0.10
    standoff: float = 0.10
    toe_in: float = float(np.radians(3.0))
    tilt: float = float(np.radians(2.0))

    def __post_init__(self):
        """Check the ranges."""
        if not 0.01 <= self.baseline <= 0.5:
            raise ValueError('baseline must be in [0.01, 0.5] m, got %r' % (self.baseline,))
        if not 0.02 <= self.standoff <= 0.5:
            raise ValueError('standoff must be in [0.02, 0.5] m, got %r' % (self.standoff,))
        for name in ('toe_in', 'tilt'):
            if not abs(getattr(self, name)) <= np.radians(20.0):
                raise ValueError('%s must be within +-20 deg, got %r rad'
                                 % (name, getattr(self, name)))

    def rig_from_camera(self, side):
        """Return ``^G E_C`` (4, 4) of the left or right camera."""
        sign = -1.0 if check_side(side) == 'left' else 1.0
        R = rotation_y(-sign * self.toe_in) @ rotation_x(-self.tilt)
        return transform_from(R, (sign * self.baseline / 2.0, 0.0, 0.0))

    def hand_from_rig(self):
        """Return the nominal rig mounting ``^S E_G`` (4, 4), before any grasp change."""
        return transform_from(rotation_z(-np.pi / 2.0), (0.0, 0.0, self.standoff))


@dataclass(frozen=True)
class Grasp:
    """A change of the grasp on the rig (Fig. 5 of the paper), in the rig frame G.

    ``^S E_G = ^S E_G0 . T(offset) . Ry(pan) . Rx(tilt)``: pan turns the rig about
    its vertical (image y) axis, tilt about its horizontal (image x) axis.
    """

    pan: float = 0.0
    tilt: float = 0.0
    offset: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        """Check the values (finite, offset of 3, within +-30 deg and 0.1 m)."""
        offset = check_finite('grasp offset', self.offset, (3,))
        object.__setattr__(self, 'offset', tuple(float(v) for v in offset))
        for name in ('pan', 'tilt'):
            value = float(check_finite('grasp ' + name, getattr(self, name), ()))
            if abs(value) > np.radians(30.0):
                raise ValueError('grasp %s must be within +-30 deg, got %g rad' % (name, value))
            object.__setattr__(self, name, value)
        if np.linalg.norm(offset) > 0.1:
            raise ValueError('grasp offset must be within 0.1 m, got %s' % (offset,))

    def transform(self):
        """Return ``T(offset) Ry(pan) Rx(tilt)`` (4, 4)."""
        return transform_from(rotation_y(self.pan) @ rotation_x(self.tilt), self.offset)


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world; the same config gives the same world.

    Attributes
    ----------
    camera : CameraSpec
        Both cameras' sensor.
    rig : RigSpec
        The rig's mounting on the flange.
    start : tuple of float, length 7
        Initial joint positions (rad); the ready pose by default.
    velocity_limits : tuple of float, length 7
        Per-joint speed limits of the joint-space motions (rad/s).
    seed : int
        Seeds the pixel noise and the IK restarts.
    scene : str or None
        Scene YAML; ``sim/scene.yaml`` of the package by default.
    urdf : str or None
        Arm URDF; ``sim/wam.urdf`` of the package by default.
    table_renderer : str
        'raycast' (default): the table top, a textured plane covering most of
        each image, is ray-cast in numpy and TinyRenderer draws only the window
        the other bodies can cover, composited through its depth buffer (its
        cost is per viewport pixel: ~5x faster). 'tinyrenderer': TinyRenderer
        draws the whole image, table included. Both give the same image up to
        texel rounding (checked by the tests).
    left_distortion, right_distortion : tuple of 5 floats
        Each camera's plumb_bob lens distortion ``(k1, k2, p1, p2, k3)`` (OpenCV's
        model, ``CameraInfo.d``); all zero (the default): a pinhole camera, and the
        images are exactly those of a world without this option.
    warp_px : float
        Amplitude (px, each pixel component's peak, in [0, 5]) of a smooth image
        warp that both cameras add after their plumb_bob distortion: the
        "unmodelled" distortion that neither the learners' rig model nor a
        ``CameraInfo`` holds (:meth:`Lens.warp`: ~2 periods across the image,
        other phases per camera). 0 (the default): none.
    """

    camera: CameraSpec = field(default_factory=CameraSpec)
    rig: RigSpec = field(default_factory=RigSpec)
    start: tuple = WAM_READY
    velocity_limits: tuple = (1.0, 1.0, 1.2, 1.2, 1.5, 1.5, 1.5)
    seed: int = 0
    scene: str = None
    urdf: str = None
    table_renderer: str = 'raycast'
    left_distortion: tuple = NO_DISTORTION
    right_distortion: tuple = NO_DISTORTION
    warp_px: float = 0.0

    def __post_init__(self):
        """Check the start configuration, the speed limits, the seed, the renderer, the lenses."""
        if self.table_renderer not in ('raycast', 'tinyrenderer'):
            raise ValueError("table_renderer must be 'raycast' or 'tinyrenderer', got %r"
                             % (self.table_renderer,))
        start = check_finite('start configuration', self.start, (WAM_DH.dof,))
        if not within_limits(start):
            raise ValueError('start configuration %s violates the joint limits'
                             % np.round(start, 4).tolist())
        object.__setattr__(self, 'start', tuple(float(v) for v in start))
        limits = check_finite('velocity limits', np.broadcast_to(
            np.asarray(self.velocity_limits, dtype=float), (WAM_DH.dof,)), (WAM_DH.dof,))
        if np.any(limits <= 0.0) or np.any(limits > 5.0):
            raise ValueError('velocity limits must be in (0, 5] rad/s')
        object.__setattr__(self, 'velocity_limits', tuple(float(v) for v in limits))
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError('seed must be a non-negative integer, got %r' % (self.seed,))
        for side in SIDES:
            lens = self.lens(side)
            object.__setattr__(self, side + '_distortion', lens.distortion)
        object.__setattr__(self, 'warp_px', lens.warp_px)

    def lens(self, side):
        """Return camera ``side``'s initial :class:`Lens` (raises ``ValueError`` if invalid)."""
        camera = self.camera
        return Lens(camera.intrinsics(), (camera.width, camera.height),
                    getattr(self, check_side(side) + '_distortion'), self.warp_px,
                    WARP_PHASES[side])


# -- inverse kinematics ----------------------------------------------------------------------

@dataclass(frozen=True)
class IKResult:
    """The outcome of :func:`solve_ik`.

    Attributes
    ----------
    q : array, shape (n,)
        The best joint positions found (within the limits).
    success : bool
        True if ``q`` reaches the goal within the tolerances.
    position_error, angle_error : float
        Residual of ``q`` (m, rad).
    reason : str
        Why it failed ('' on success).
    """

    q: np.ndarray
    success: bool
    position_error: float
    angle_error: float
    reason: str = ''


def frames_with_base(q, dh=WAM_DH):
    """Return DH frames 0..n (n + 1, 4, 4): frame 0 is the first joint's frame in B."""
    frames = np.empty((dh.dof + 1, 4, 4))
    frames[0] = np.eye(4)
    frames[0, 2, 3] = dh.base_height
    frames[1:] = link_transforms(q, dh)
    return frames


def geometric_jacobian(frames):
    """Return the hand's geometric Jacobian (6, n) ``[v; w]`` in B from DH frames 0..n."""
    z = frames[:-1, :3, 2]
    p = frames[:-1, :3, 3]
    return np.vstack([np.cross(z, frames[-1, :3, 3] - p).T, z.T])


def pose_error(goal, E):
    """Return the position and rotation-vector errors (6,) taking pose ``E`` to ``goal``."""
    rotation = rotvec_from_rotation(goal[:3, :3] @ E[:3, :3].T)
    return np.concatenate([goal[:3, 3] - E[:3, 3], rotation])


def _refine(goal, q, dh, lower, upper, iterations):
    """Damped least squares from ``q``, clamped to the joint limits; return (q, error (6,))."""
    for _ in range(iterations):
        frames = frames_with_base(q, dh)
        error = pose_error(goal, frames[-1])
        if (np.linalg.norm(error[:3]) < IK_POSITION_TOLERANCE * 1e-2
                and np.linalg.norm(error[3:]) < IK_ANGLE_TOLERANCE * 1e-2):
            break
        J = geometric_jacobian(frames)
        damping = 1e-2 * min(1.0, np.linalg.norm(error)) + 1e-6
        dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), error)
        # Joints at a limit that would be pushed outward are frozen for this step.
        blocked = ((q <= lower) & (dq < 0.0)) | ((q >= upper) & (dq > 0.0))
        if np.any(blocked):
            J[:, blocked] = 0.0
            dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), error)
        largest = np.abs(dq).max()
        if largest > 0.3:
            dq *= 0.3 / largest
        q = np.clip(q + dq, lower, upper)
    return q, pose_error(goal, frames_with_base(q, dh)[-1])


def solve_ik(goal, q_start, dh=WAM_DH, seed=0, restarts=24, iterations=120, accept=None):
    """Return joint positions within the limits reaching the hand pose ``goal``.

    Damped least squares on the DH kinematics, started from ``q_start``, then
    from the ready pose, then from ``restarts`` seeded random configurations;
    the first start that converges wins (so the arm prefers nearby solutions).

    Parameters
    ----------
    goal : array, shape (4, 4)
        ``^B E_S`` to reach.
    q_start : array, shape (n,)
        The current joint positions.
    dh : DHTable
        The arm.
    seed : int
        Seeds the random restarts (the same call gives the same answer).
    restarts, iterations : int
        Random restarts and DLS iterations per start.
    accept : callable, optional
        ``accept(q) -> str``: '' if a converged solution is acceptable, else a
        reason (e.g. a collision); rejected solutions do not stop the search.

    Returns
    -------
    IKResult
    """
    goal = check_transform(goal, 'goal pose')
    lower, upper = np.asarray(dh.lower), np.asarray(dh.upper)
    rng = np.random.default_rng(seed)
    ready = WAM_READY if dh.dof == len(WAM_READY) else q_start
    starts = [np.clip(np.asarray(q, dtype=float), lower, upper) for q in (q_start, ready)]
    starts += list(rng.uniform(lower, upper, size=(restarts, dh.dof)))
    best, rejection = None, ''
    for q0 in starts:
        q, error = _refine(goal, q0, dh, lower, upper, iterations)
        p_err, a_err = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
        if p_err < IK_POSITION_TOLERANCE and a_err < IK_ANGLE_TOLERANCE:
            reason = accept(q) if accept is not None else ''
            if not reason:
                return IKResult(q, True, p_err, a_err)
            rejection = reason
        if best is None or p_err + 0.1 * a_err < best[1] + 0.1 * best[2]:
            best = (q, p_err, a_err)
    if rejection:
        return IKResult(best[0], False, best[1], best[2], rejection)
    return IKResult(best[0], False, best[1], best[2],
                    'no solution within the joint limits (best residual %.1f mm, %.2f deg)'
                    % (best[1] * 1e3, np.degrees(best[2])))


# -- motion ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class MotionStatus:
    """The state of the arm's motion towards the last goal.

    Attributes
    ----------
    state : str
        'idle' (no goal yet), 'moving', 'reached' or 'unreachable'.
    goal_id : object
        The caller's token of the goal (e.g. its stamp), echoed back.
    reason : str
        Why the goal is unreachable ('' otherwise).
    position_error, angle_error : float
        Final error of a reached goal (m, rad); NaN otherwise.
    duration : float
        Duration of the planned joint motion (s of simulated time).
    """

    state: str = 'idle'
    goal_id: object = None
    reason: str = ''
    position_error: float = float('nan')
    angle_error: float = float('nan')
    duration: float = 0.0


@dataclass(frozen=True)
class _Trajectory:
    """A joint-space motion with quintic time scaling, starting at ``start_ns``."""

    q0: np.ndarray
    q1: np.ndarray
    start_ns: int
    duration_ns: int
    goal: np.ndarray
    goal_id: object

    def at(self, time_ns):
        """Return the positions (n,), velocities (n,) and whether the motion is over."""
        tau = min(1.0, max(0.0, (time_ns - self.start_ns) / self.duration_ns))
        s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
        ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 / (self.duration_ns * 1e-9)
        delta = self.q1 - self.q0
        if tau >= 1.0:
            return self.q1.copy(), np.zeros_like(delta), True
        return self.q0 + s * delta, ds * delta, False


# -- the world -------------------------------------------------------------------------------

def load_scene(path=None):
    """Return the scene description (dict) from YAML, ``sim/scene.yaml`` by default."""
    with open(path or share_file('sim', 'scene.yaml')) as stream:
        scene = yaml.safe_load(stream)
    names = [t['name'] for t in scene['targets']]
    if len(set(names)) != len(names):
        raise ValueError('target names must be unique, got %s' % names)
    for target in scene['targets']:
        check_finite('target %s position' % target['name'], target['position'], (3,))
        check_finite('target %s colour' % target['name'], target['rgb'], (3,))
        check_positive('target %s radius' % target['name'], target['radius'])
    return scene


def grey_texture(pixels, texel_size, checker, grey, seed):
    """Return a desaturated RGB texture (pixels, pixels, 3) uint8: checker times smooth noise."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0.0, 1.0, size=(pixels // 16 + 2, pixels // 16 + 2))
    # Bilinear up-sampling of the coarse noise: smooth blobs, then fine grain on top.
    u = np.arange(pixels) / 16.0
    i = u.astype(int)
    w = u - i
    rows = coarse[i] * (1.0 - w)[:, None] + coarse[i + 1] * w[:, None]
    smooth = rows[:, i] * (1.0 - w) + rows[:, i + 1] * w
    cells = (np.arange(pixels) * texel_size // checker).astype(int)
    board = ((cells[:, None] + cells[None, :]) % 2).astype(float)
    value = 0.35 * board + 0.45 * smooth + 0.2 * rng.uniform(size=(pixels, pixels))
    level = grey[0] + (grey[1] - grey[0]) * value
    return np.repeat(np.round(level).astype(np.uint8)[:, :, None], 3, axis=2)


def tga_bytes(image):
    """Return an RGB image (H, W, 3) uint8 as an uncompressed TGA file (bytes)."""
    height, width = image.shape[:2]
    # Image type 2 (true colour), 24 bits per pixel, descriptor 0x20: row 0 at the top.
    header = bytes([0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, width & 255, width >> 8,
                    height & 255, height >> 8, 24, 0x20])
    return header + np.ascontiguousarray(image[..., ::-1]).tobytes()


def _block_mean(image, scale):
    """Return the mean of each ``scale`` x ``scale`` block of an image (sH, sW, 3) uint8."""
    if scale == 1:
        return image
    size = (image.shape[1] // scale, image.shape[0] // scale)
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class _View:
    """How a world renders one camera: a pinhole render, remapped through the lens if any.

    ``K`` (3, 3) and ``size`` (width, height) of the pinhole render; ``rays``,
    the normalised coordinates (x (W,), y (H,)) of its pixel columns and rows;
    ``maps``, ``cv2.remap``'s fixed-point maps from the lens's image to the
    render (None: the render is the image).
    """

    K: np.ndarray
    size: tuple
    rays: tuple
    maps: tuple = None


class WamWorld:
    """The simulated WAM with its eye-in-hand stereo rig, in its own pybullet client.

    Time is simulated and advances only through :meth:`step`; the arm moves only
    along joint-space trajectories executed over that time (it never jumps).
    Several worlds can live in one process.

    Parameters
    ----------
    config : WorldConfig
        The world; ``WorldConfig()`` gives the default rig, cameras and scene.
    """

    def __init__(self, config=None):
        self.config = config if config is not None else WorldConfig()
        self._dh = WAM_DH
        self._client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self._time_ns = 0
        self._q = np.array(self.config.start)
        self._qd = np.zeros(self._dh.dof)
        self._dirty = True
        self._trajectory = None
        self._status = MotionStatus()
        self._grasp = Grasp()
        self._noise_rng = np.random.default_rng(self.config.seed)
        self._noise_std = self.config.camera.noise_std
        self._render_cache = {}
        self._lenses = {side: self.config.lens(side) for side in SIDES}
        self._scene = load_scene(self.config.scene)
        self._table_height = float(self._scene['table']['top_height'])
        self._build()

    # -- construction ------------------------------------------------------------------------
    def _build(self):
        """Load the arm, the rig and the scene into the client."""
        c = self._client
        self._robot = c.loadURDF(self.config.urdf or share_file('sim', 'wam.urdf'),
                                 useFixedBase=True, flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        self._joint_indices = []
        for j in range(c.getNumJoints(self._robot)):
            info = c.getJointInfo(self._robot, j)
            if info[2] == pybullet.JOINT_REVOLUTE:
                self._joint_indices.append(j)
            if info[12].decode() == 'wam_hand':
                self._hand_index = j
        if len(self._joint_indices) != self._dh.dof:
            raise ValueError('the URDF has %d revolute joints, expected %d'
                             % (len(self._joint_indices), self._dh.dof))
        self._build_rig()
        self._build_table()
        self._target_names = []
        self._static_boxes = np.empty((0, 2, 3))
        positions = []
        for target in self._scene['targets']:
            self._target_names.append(target['name'])
            positions.append(target['position'])
            self._add_target(target)
        self._targets = np.array(positions, dtype=float)
        self._target_radii = np.array([t['radius'] for t in self._scene['targets']])
        lighting = self._scene.get('lighting', {})
        self._light = dict(lightDirection=lighting.get('direction', (0.4, 0.3, 1.0)),
                           lightAmbientCoeff=lighting.get('ambient', 0.65),
                           lightDiffuseCoeff=lighting.get('diffuse', 0.4),
                           lightSpecularCoeff=lighting.get('specular', 0.0))
        # TinyRenderer's Lambert shading of the (horizontal) table: ambient + diffuse n.l.
        light = np.asarray(self._light['lightDirection'], dtype=float)
        shade = (self._light['lightAmbientCoeff']
                 + self._light['lightDiffuseCoeff'] * max(0.0, light[2] / np.linalg.norm(light)))
        self._shaded_texture = np.clip(np.rint(self._table_texture * shade), 0,
                                       255).astype(np.uint8)
        self._views = {side: self._view_for(side) for side in SIDES}

    def _build_rig(self):
        """Create the rig's visual body: a bar and two camera housings, behind the optics."""
        rig = self.config.rig
        half = rig.baseline / 2.0
        c = self._client
        shape = c.createVisualShapeArray(
            shapeTypes=[pybullet.GEOM_BOX] * 3,
            halfExtents=[[half + 0.02, 0.012, 0.01], [0.018, 0.015, 0.012],
                         [0.018, 0.015, 0.012]],
            visualFramePositions=[[0.0, 0.0, -0.05], [-half, 0.0, -0.02], [half, 0.0, -0.02]],
            rgbaColors=[[0.2, 0.2, 0.22, 1.0]] * 3)
        self._rig_body = c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape)

    def _build_table(self):
        """Create the table top: a textured grid of quads at the mounting plane.

        A grid rather than one quad: TinyRenderer scans each triangle's screen
        bounding box, so a few large triangles cost far more than many small ones.
        """
        table = self._scene['table']
        cx, cy = table['centre']
        sx, sy = np.asarray(table['size']) / 2.0
        n = int(table.get('grid', 8))
        X, Y = np.meshgrid(np.linspace(cx - sx, cx + sx, n + 1),
                           np.linspace(cy - sy, cy + sy, n + 1), indexing='ij')
        vertices = np.stack([X.ravel(), Y.ravel(), np.full(X.size, self._table_height)], axis=1)
        uvs = np.stack([(X.ravel() - cx + sx) / (2.0 * sx), (Y.ravel() - cy + sy) / (2.0 * sy)],
                       axis=1)
        corner = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
        # Counter-clockwise seen from above: TinyRenderer culls back faces.
        indices = np.stack([corner, corner + n + 2, corner + 1,
                            corner, corner + n + 1, corner + n + 2], axis=1)
        c = self._client
        shape = c.createVisualShape(pybullet.GEOM_MESH, vertices=vertices.tolist(),
                                    indices=indices.ravel().tolist(), uvs=uvs.tolist(),
                                    normals=[[0.0, 0.0, 1.0]] * len(vertices),
                                    rgbaColor=[1.0, 1.0, 1.0, 1.0])
        self._table_body = c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape)
        spec = table.get('texture', {})
        pixels = int(spec.get('pixels', 512))
        image = grey_texture(pixels, 2.0 * max(sx, sy) / pixels, spec.get('checker', 0.1),
                             spec.get('grey', (80, 180)), spec.get('seed', 7))
        # For the ray cast: the table's corner, size, and its texture as TinyRenderer
        # maps it (u along x -> columns, v along y -> rows from the bottom), pre-shaded.
        self._table_box = np.array([cx - sx, cy - sy, 2.0 * sx, 2.0 * sy])
        self._table_texture = image[:, :, 0]
        if self.config.table_renderer == 'raycast':
            c.changeVisualShape(self._table_body, -1, rgbaColor=[1.0, 1.0, 1.0, 0.0])
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, 'table.tga')
            with open(path, 'wb') as stream:
                stream.write(tga_bytes(image))
            texture = c.loadTexture(path)
        c.changeVisualShape(self._table_body, -1, textureUniqueId=texture)

    def _add_target(self, target):
        """Create a coloured sphere, on a grey block when it has a pedestal."""
        c = self._client
        position = np.asarray(target['position'], dtype=float)
        radius = float(target['radius'])
        shape = c.createVisualShape(pybullet.GEOM_SPHERE, radius=radius,
                                    rgbaColor=list(target['rgb']) + [1.0])
        box = [[position - radius, position + radius]]
        self._static_boxes = np.concatenate([self._static_boxes, box])
        c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape,
                          basePosition=position.tolist())
        height = float(target.get('pedestal', 0.0))
        if height > 0.0:
            block = c.createVisualShape(pybullet.GEOM_BOX,
                                        halfExtents=[0.02, 0.02, height / 2.0],
                                        rgbaColor=[0.55, 0.55, 0.55, 1.0])
            centre = np.array([position[0], position[1], self._table_height + height / 2.0])
            c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=block,
                              basePosition=centre.tolist())
            half = np.array([0.02, 0.02, height / 2.0])
            self._static_boxes = np.concatenate([self._static_boxes,
                                                 [[centre - half, centre + half]]])

    def _view_for(self, side):
        """Return the :class:`_View` that renders camera ``side`` through its lens.

        A pinhole lens renders the image itself. Otherwise the pinhole render
        covers the bounding box of the pixels that the lens's image sees (its K
        shifted to that box) and ``cv2.remap`` turns it into the lens's image:
        the maps are computed here, once per change of the lens.
        """
        lens = self._lenses[side]
        K, (width, height), maps = lens.matrix, lens.size, None
        if not lens.pinhole:
            map_u, map_v = lens.source_maps()
            u0, v0 = int(np.floor(map_u.min())) - 2, int(np.floor(map_v.min())) - 2
            width = int(np.ceil(map_u.max())) + 3 - u0
            height = int(np.ceil(map_v.max())) + 3 - v0
            K = K.copy()
            K[0, 2] -= u0
            K[1, 2] -= v0
            maps = cv2.convertMaps((map_u - u0).astype(np.float32),
                                   (map_v - v0).astype(np.float32), cv2.CV_16SC2)
        rays = (((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32),
                ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32))
        return _View(K, (width, height), rays, maps)

    def close(self):
        """Disconnect the pybullet client (idempotent)."""
        if self._client is not None:
            self._client.disconnect()
            self._client = None

    def __enter__(self):
        """Return the world, for ``with WamWorld() as world:``."""
        return self

    def __exit__(self, *exc_info):
        """Close the world."""
        self.close()

    # -- state -------------------------------------------------------------------------------
    @property
    def time_ns(self):
        """Simulated time in nanoseconds since the world started (int)."""
        return self._time_ns

    @property
    def time(self):
        """Simulated time in seconds (float)."""
        return self._time_ns * 1e-9

    @property
    def joint_names(self):
        """Joint names (tuple of 7 str), as in ``sensor_msgs/JointState``."""
        return self._dh.names

    @property
    def joint_positions(self):
        """Current joint positions (7,) (rad); a copy."""
        return self._q.copy()

    @property
    def joint_velocities(self):
        """Current joint velocities (7,) (rad/s); a copy."""
        return self._qd.copy()

    @property
    def status(self):
        """The :class:`MotionStatus` of the last goal."""
        return self._status

    @property
    def moving(self):
        """True while a motion is being executed."""
        return self._trajectory is not None

    @property
    def grasp(self):
        """The current :class:`Grasp`."""
        return self._grasp

    @property
    def noise_std(self):
        """Standard deviation of the pixel noise (grey levels)."""
        return self._noise_std

    @property
    def image_size(self):
        """(width, height) of both cameras' images."""
        return self.config.camera.width, self.config.camera.height

    # -- ground truth ------------------------------------------------------------------------
    def hand_pose(self):
        """Return the hand pose ``^B E_S`` (4, 4) from the DH forward kinematics."""
        return link_transforms(self._q, self._dh)[-1]

    def intrinsics(self, side):
        """Return camera ``side``'s K (3, 3); a copy."""
        return self._lenses[check_side(side)].matrix

    def lens(self, side):
        """Return camera ``side``'s :class:`Lens` (K, plumb_bob distortion, warp)."""
        return self._lenses[check_side(side)]

    def distortion(self, side):
        """Return camera ``side``'s plumb_bob coefficients ``(k1, k2, p1, p2, k3)``, shape (5,)."""
        return np.array(self._lenses[check_side(side)].distortion)

    @property
    def warp_px(self):
        """Amplitude (px) of the left camera's unmodelled warp (:meth:`set_warp` sets both)."""
        return self._lenses['left'].warp_px

    def hand_from_rig(self):
        """Return the rig mounting ``^S E_G`` (4, 4), grasp change included."""
        return self.config.rig.hand_from_rig() @ self._grasp.transform()

    def hand_from_camera(self, side):
        """Return ``^S E_C`` (4, 4) of camera ``side`` (optical frame)."""
        return self.hand_from_rig() @ self.config.rig.rig_from_camera(side)

    def base_from_camera(self, side):
        """Return ``^B E_C`` (4, 4) of camera ``side`` in the current configuration."""
        return self.hand_pose() @ self.hand_from_camera(side)

    def camera_matrix(self, side):
        """Return ``M = K . ^C E_S`` (3, 4): pixel ~ ``M @ [P_S; 1]`` for a point in S.

        ``M[2, 3]`` is c4, the depth of the hand frame's origin in the camera.
        With lens distortion this is the pinhole part: the observed pixel is
        :meth:`pixels_from_hand_points`.
        """
        return self.intrinsics(side) @ invert_transform(self.hand_from_camera(side))[:3]

    def pixels_from_hand_points(self, side, points):
        """Return the observed pixels (N, 2) of points (N, 3) in the hand frame S.

        The ground-truth projection through camera ``side``'s whole lens
        (:meth:`Lens.project`: pinhole, plumb_bob distortion, warp), at any hand
        pose (the points are in S). Points must lie in front of the camera.
        """
        points = check_finite('points', points, (None, 3))
        E = invert_transform(self.hand_from_camera(side))
        return self._lenses[side].project(points @ E[:3, :3].T + E[:3, 3])

    @property
    def target_names(self):
        """Names of the targets (tuple of str), in the order of :meth:`target_positions`."""
        return tuple(self._target_names)

    def target_positions(self):
        """Return the targets' centres in the base frame B, shape (N, 3); a copy."""
        return self._targets.copy()

    def target_colours(self):
        """Return the targets' RGB colours (N, 3) in [0, 1], as in the scene file."""
        return np.array([t['rgb'] for t in self._scene['targets']], dtype=float)

    def target_radii(self):
        """Return the targets' radii (N,) (m)."""
        return self._target_radii.copy()

    def target_positions_in_hand(self):
        """Return the targets' centres in the hand frame S, shape (N, 3)."""
        E = invert_transform(self.hand_pose())
        return self._targets @ E[:3, :3].T + E[:3, 3]

    def target_pixels(self, side):
        """Return the ground-truth pixels (N, 2) of the targets' centres in camera ``side``.

        Through the lens: ``cv2.projectPoints`` with the camera's D, then the warp.
        """
        return self.pixels_from_hand_points(side, self.target_positions_in_hand())

    def target_depths(self, side):
        """Return the targets' depths (N,) in camera ``side`` (m)."""
        E = invert_transform(self.base_from_camera(side))
        return self._targets @ E[2, :3] + E[2, 3]

    def pybullet_link_frames(self):
        """Return pybullet's frames of the 7 moving links and the hand (8, 4, 4), in B.

        Link i's frame is DH frame i-1 rotated by q_i (see ``sim/generate_wam_urdf.py``);
        the last is DH frame 7, the hand. For checking the URDF against the DH table.
        """
        self._sync()
        frames = []
        for index in self._joint_indices + [self._hand_index]:
            state = self._client.getLinkState(self._robot, index, computeForwardKinematics=True)
            R = np.array(self._client.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            frames.append(transform_from(R, state[4]))
        return np.array(frames)

    # -- runtime changes ---------------------------------------------------------------------
    def set_grasp(self, pan=0.0, tilt=0.0, offset=(0.0, 0.0, 0.0)):
        """Change the grasp on the rig: pan/tilt it (rad) and shift it (m, rig frame).

        Absolute, not cumulative: ``set_grasp()`` restores the nominal mounting.
        """
        self._grasp = Grasp(pan, tilt, offset)
        self._dirty = True

    def set_focal_length(self, side, focal_length):
        """Change camera ``side``'s focal length (pixels, fx = fy); the principal point stays.

        Raises ``ValueError`` (and changes nothing) if the lens would not be
        invertible over the image with it (see :class:`Lens`).
        """
        self.set_lens(side, focal_length=focal_length)

    def set_distortion(self, side, coefficients):
        """Change camera ``side``'s plumb_bob distortion ``(k1, k2, p1, p2, k3)`` (5,).

        Raises ``ValueError`` (and changes nothing) for invalid coefficients or
        a lens not invertible over the image.
        """
        self.set_lens(side, distortion=coefficients)

    def set_warp(self, amplitude):
        """Change the unmodelled warp's amplitude (px, in [0, 5]) of both cameras."""
        lenses = {side: self._changed_lens(side, warp_px=amplitude) for side in SIDES}
        for side in SIDES:
            self._install_lens(side, lenses[side])

    def set_lens(self, side, focal_length=None, distortion=None, warp_px=None):
        """Change camera ``side``'s focal length, distortion and warp at once (None: kept).

        The render's maps are recomputed once here when the lens is no pinhole
        (~0.5 s at 640 x 480), never per frame; nothing happens if nothing
        changes. Raises ``ValueError`` (and changes nothing) if the new lens is
        invalid (see :class:`Lens`).
        """
        self._install_lens(side, self._changed_lens(side, focal_length, distortion, warp_px))

    def _changed_lens(self, side, focal_length=None, distortion=None, warp_px=None):
        """Return camera ``side``'s lens with the given values replaced (checked)."""
        lens = self._lenses[check_side(side)]
        changes = {}
        if focal_length is not None:
            K = lens.matrix
            K[0, 0] = K[1, 1] = check_positive('focal length', focal_length)
            changes['K'] = K
        if distortion is not None:
            changes['distortion'] = tuple(check_distortion(distortion))
        if warp_px is not None:
            changes['warp_px'] = check_warp(warp_px)
        return replace(lens, **changes)

    def _install_lens(self, side, lens):
        """Install camera ``side``'s new lens and its view (nothing to do if unchanged)."""
        if lens != self._lenses[side]:
            self._lenses[side] = lens
            self._views[side] = self._view_for(side)

    def set_noise(self, std):
        """Set the standard deviation of the Gaussian pixel noise (grey levels, >= 0)."""
        std = float(check_finite('noise std', std, ()))
        if std < 0.0:
            raise ValueError('noise std must be >= 0, got %g' % std)
        self._noise_std = std

    # -- motion ------------------------------------------------------------------------------
    def check_clearance(self, q):
        """Return '' if configuration ``q`` keeps the arm and the rig above the table, else why.

        Checks the joint origins from the elbow on, the flange and both cameras
        against the table top plus a 3 cm margin (a coarse collision check).
        """
        frames = link_transforms(q, self._dh)
        points = [frames[i, :3, 3] for i in range(2, self._dh.dof)]
        for side in SIDES:
            points.append((frames[-1] @ self.hand_from_camera(side))[:3, 3])
        lowest = min(p[2] for p in points)
        if lowest < self._table_height + 0.03:
            return ('the arm or the rig would hit the table (a point %.3f m above its top)'
                    % (lowest - self._table_height))
        return ''

    def move_to(self, goal, goal_id=None):
        """Plan and start a motion of the hand to ``goal`` = ``^B E_S`` (4, 4).

        Solves the IK within the joint limits, then moves in joint space with the
        quintic time scaling, as fast as the per-joint velocity limits allow.
        An unreachable goal leaves the current motion (or rest) untouched.

        Returns
        -------
        MotionStatus
            'moving', or 'unreachable' with the reason.

        Raises
        ------
        ValueError
            If ``goal`` is not a rigid transform (NaN, non-orthonormal, ...).
        """
        goal = check_transform(goal, 'goal pose')
        reason = self._reach_reason(goal)
        result = None
        if not reason:
            result = solve_ik(goal, self._q, self._dh, seed=self.config.seed,
                              accept=self.check_clearance)
            reason = result.reason
        if reason:
            self._status = MotionStatus('unreachable', goal_id, reason)
            return self._status
        delta = np.abs(result.q - self._q)
        duration = max(1e-3, PEAK_SPEED * float(np.max(delta / self.config.velocity_limits)))
        self._trajectory = _Trajectory(self._q.copy(), result.q, self._time_ns,
                                       int(round(duration * 1e9)), goal, goal_id)
        self._status = MotionStatus('moving', goal_id, duration=duration)
        return self._status

    def _reach_reason(self, goal):
        """Return why ``goal`` is out of the arm's reach ('' if it may be reachable)."""
        dh = self._dh
        wrist = goal[:3, 3] - dh.d[-1] * goal[:3, 2]
        shoulder = np.array([0.0, 0.0, dh.base_height])
        reach = np.hypot(dh.d[2], dh.a[2]) + np.hypot(dh.d[4], dh.a[3])
        distance = float(np.linalg.norm(wrist - shoulder))
        if distance > reach:
            return ('out of reach: the wrist centre would be %.3f m from the shoulder, '
                    'the arm reaches %.3f m' % (distance, reach))
        return ''

    def step(self, dt):
        """Advance simulated time by ``dt`` seconds (> 0), moving the arm along its motion."""
        dt_ns = int(round(check_positive('time step', dt) * 1e9))
        self._time_ns += max(1, dt_ns)
        if self._trajectory is None:
            return
        q, qd, done = self._trajectory.at(self._time_ns)
        self._q, self._qd, self._dirty = q, qd, True
        if done:
            goal, goal_id = self._trajectory.goal, self._trajectory.goal_id
            E = self.hand_pose()
            self._status = MotionStatus(
                'reached', goal_id, '', float(np.linalg.norm(goal[:3, 3] - E[:3, 3])),
                float(rotation_angle(goal[:3, :3] @ E[:3, :3].T)),
                self._trajectory.duration_ns * 1e-9)
            self._trajectory = None

    def stop(self):
        """Abandon the current motion: the arm stays where it is (velocities drop to 0)."""
        self._trajectory = None
        self._qd = np.zeros(self._dh.dof)

    # -- rendering ---------------------------------------------------------------------------
    def _sync(self):
        """Push the joint positions and the rig pose to pybullet if they changed."""
        if not self._dirty:
            return
        c = self._client
        for index, value in zip(self._joint_indices, self._q):
            c.resetJointState(self._robot, index, float(value))
        E = self.hand_pose() @ self.hand_from_rig()
        c.resetBasePositionAndOrientation(self._rig_body, E[:3, 3].tolist(),
                                          quaternion_from_rotation(E[:3, :3]).tolist())
        self._dirty = False

    def render(self, side):
        """Render camera ``side``: an RGB image (H, W, 3) uint8 (row 0 at the top).

        While nothing moves (arm at rest, same grasp and lens) the noise-free
        render is reused; the pixel noise is drawn afresh every call, on the
        lens's (distorted) image.
        """
        check_side(side)
        self._sync()
        key = (self._q.tobytes(), self._grasp, self._lenses[side])
        cached = self._render_cache.get(side)
        if cached is None or cached[0] != key:
            cached = (key, self._render_clean(side))
            self._render_cache[side] = cached
        rgb = cached[1]
        if self._noise_std > 0.0:
            noisy = rgb + self._noise_rng.normal(0.0, self._noise_std, rgb.shape)
            return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return rgb.copy()

    def _render_clean(self, side):
        """Render camera ``side`` without noise, (H, W, 3) uint8.

        With the ray-cast table, TinyRenderer draws only the window of the image
        that the other bodies can cover (its cost is per pixel of the viewport).
        Through a lens that is no pinhole, the pinhole render of its view is
        remapped (bilinear) to the lens's image.
        """
        rgb = self._render_view(side)
        maps = self._views[side].maps
        if maps is None:
            return rgb
        return cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)

    def _render_view(self, side):
        """Render the pinhole view of camera ``side`` (:class:`_View`), (h, w, 3) uint8.

        Through a lens that is no pinhole, the bodies (TinyRenderer's part) are
        drawn :data:`LENS_SUPERSAMPLING` x finer and averaged down: anti-aliased
        edges keep their sub-pixel position through the remap's interpolation
        (aliased ones would lose it to a tracker's thresholds).
        """
        view = self._views[side]
        width, height = view.size
        scale = 1 if view.maps is None else LENS_SUPERSAMPLING
        if self.config.table_renderer == 'tinyrenderer':
            drawn = self._tiny_render(side, (0, 0, width, height), scale)[0]
            return np.ascontiguousarray(_block_mean(drawn, scale))
        grey, hit = self._cast_table(side)
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        rgb[...] = grey[..., None]
        if not hit.all():
            rgb[~hit] = BACKGROUND
        window = self._object_window(side)
        if window is not None:
            u0, v0, u1, v1 = window
            drawn, depth = self._tiny_render(side, window, scale)
            under = rgb[v0:v1, u0:u1]
            if scale > 1:
                under = cv2.resize(under, drawn.shape[1::-1], interpolation=cv2.INTER_NEAREST)
            np.copyto(under, drawn, where=(depth < CLEAR_DEPTH)[..., None])
            if scale > 1:
                rgb[v0:v1, u0:u1] = _block_mean(under, scale)
        return rgb

    def _tiny_render(self, side, window, scale=1):
        """Render the pixel window ``(u0, v0, u1, v1)`` (end exclusive) with TinyRenderer.

        Returns its RGB (h, w, 3) uint8 and depth buffer (h, w): the same pixels
        as a full render, through K shifted by the window's corner. With
        ``scale`` > 1, ``scale`` x finer: (scale h, scale w), the fine pixels
        ``scale u + (scale - 1) / 2`` (their centres tile each coarse pixel).
        """
        u0, v0, u1, v1 = window
        camera = self.config.camera
        K = self._views[side].K.copy()
        K[0, 2] -= u0
        K[1, 2] -= v0
        K[:2] *= scale
        K[:2, 2] += (scale - 1) / 2.0
        width, height = scale * (u1 - u0), scale * (v1 - v0)
        projection = opengl_projection(K, width, height, camera.near, camera.far)
        view = opengl_view(self.base_from_camera(side))
        _, _, rgba, depth, _ = self._client.getCameraImage(
            width, height, view.T.ravel().tolist(), projection.T.ravel().tolist(), shadow=0,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK,
            **self._light)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
        return rgb, np.asarray(depth).reshape(height, width)

    def _object_window(self, side):
        """Return the window of the view covering every body but the table (None: none shows).

        From the bodies' axis-aligned boxes (targets, blocks, the arm's links):
        boxes wholly outside one plane of the view frustum are dropped; the rest,
        clipped by the near plane, project inside the bounding box of their
        corners in front of it and of their edges' crossings of it. The rig is
        never visible (it lies behind the optical centres).
        """
        view = self._views[side]
        width, height = view.size
        near = self.config.camera.near
        K = view.K
        boxes = [self._static_boxes]
        boxes += [np.array(self._client.getAABB(self._robot, link))[None]
                  for link in range(-1, self._client.getNumJoints(self._robot))]
        E = invert_transform(self.base_from_camera(side))
        points = np.concatenate(boxes)[:, _BOX_CORNERS, _AXES] @ E[:3, :3].T + E[:3, 3]
        x, y, z = points[..., 0], points[..., 1], points[..., 2]
        outside = [z <= near,  # behind the near plane, then left, right, top, bottom
                   K[0, 0] * x + (K[0, 2] + 0.5) * z < 0.0,
                   K[0, 0] * x + (K[0, 2] + 0.5 - width) * z > 0.0,
                   K[1, 1] * y + (K[1, 2] + 0.5) * z < 0.0,
                   K[1, 1] * y + (K[1, 2] + 0.5 - height) * z > 0.0]
        shown = ~np.any([side_out.all(axis=1) for side_out in outside], axis=0)
        points, z = points[shown], z[shown]
        if len(points) == 0:
            return None
        a, b = _BOX_EDGES.T
        crossing = (z[:, a] > near) != (z[:, b] > near)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = ((near - z[:, a]) / (z[:, b] - z[:, a]))[..., None]
        clipped = points[:, a] + t * (points[:, b] - points[:, a])
        visible = np.concatenate([points[z > near], clipped[crossing]])
        pixels = visible[:, :2] / visible[:, 2:] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
        u0 = max(0, int(np.floor(pixels[:, 0].min())) - 2)
        v0 = max(0, int(np.floor(pixels[:, 1].min())) - 2)
        u1 = min(width, int(np.ceil(pixels[:, 0].max())) + 3)
        v1 = min(height, int(np.ceil(pixels[:, 1].max())) + 3)
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def _cast_table(self, side):
        """Ray-cast the table top: its shaded grey (H, W) uint8 and where rays hit it (H, W).

        The plane maps to the image by a homography: a pixel's texel column and
        row are ratios of two functions linear in its ray ``(x, y, 1)``. Nearest
        texel, as TinyRenderer samples; float32 for speed.
        """
        E = self.base_from_camera(side)
        R, o = E[:3, :3], E[:3, 3]
        x, y = self._views[side].rays
        x0, y0, sx, sy = self._table_box
        size = self._shaded_texture.shape[0]
        height = self._table_height - o[2]
        # Along the ray d = R (x, y, 1): table point X = o + (height / d_z) d, so
        # column * d_z = size / sx ((o_x - x0) d_z + height d_x), likewise the row
        # (counted from the texture's top, v = 1).
        column_row = ((size / sx) * ((o[0] - x0) * R[2] + height * R[0]),
                      (size / sy) * ((sy - o[1] + y0) * R[2] - height * R[1]))

        def linear(c):
            c = c.astype(np.float32)
            return (c[0] * x)[None, :] + (c[1] * y + c[2])[:, None]

        dz = linear(R[2])
        with np.errstate(divide='ignore', invalid='ignore'):
            column, row = (linear(c) / dz for c in column_row)
        hit = ((dz * np.float32(height) > 0.0) & (column >= 0.0) & (column < size)
               & (row >= 0.0) & (row < size))
        index = np.clip(row.astype(np.int32), 0, size - 1) * size
        index += np.clip(column.astype(np.int32), 0, size - 1)
        return np.take(self._shaded_texture.ravel(), index), hit

    def render_stereo(self):
        """Return the left and right images (each (H, W, 3) uint8) of the same instant."""
        return self.render('left'), self.render('right')
