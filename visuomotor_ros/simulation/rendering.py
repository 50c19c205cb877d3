"""The cameras' images: TinyRenderer's window, the ray-cast table, compositing, the lens.

TinyRenderer (pybullet, DIRECT) costs per viewport pixel, so by default the
table top, which covers most of each image, is ray-cast by a compiled kernel
(:func:`_cast_table_kernel`: a homography, nearest texel, TinyRenderer's
Lambert shade, in one pass over the pixels) and TinyRenderer
draws only the window of the image that the other bodies can cover,
composited through its depth buffer. Through a lens that is no pinhole the
pinhole render of a wider view (bodies supersampled) is remapped with
``cv2.remap`` through maps computed once per lens change (:class:`_View`).
"""

from dataclasses import dataclass

import cv2
from numba import njit
import numpy as np
import pybullet

from visuomotor_ros.core.geometry import check_finite, invert_transform
from visuomotor_ros.simulation.config import SIDES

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
#: Through a lens that is no pinhole, the bodies are rendered this many times finer
#: per axis, then averaged down (anti-aliased), before the remap.
LENS_SUPERSAMPLING = 2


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


@njit('int64(float32[::1], float32[::1], float32[:, ::1], float32, uint8[:, ::1], '
      'uint8[:, ::1], boolean[:, ::1])', cache=True)
def _cast_table_kernel(x, y, coefficients, height, texture, grey, hit):
    """Ray-cast the table's texture into ``grey`` (H, W) and ``hit`` (H, W); return the misses.

    Pixel (row i, column j) has the ray ``(x[j], y[i], 1)`` (normalised, float32).
    ``coefficients`` (3, 3) float32 are the rows ``d_z``, ``column d_z`` and
    ``row d_z`` of the homography as linear functions of the ray; the texel
    is ``(floor(row), floor(column))`` of the square ``texture`` (size, size)
    where the ray meets the table (``d_z height > 0``) inside it; a miss
    leaves ``grey`` at 0. Float32 arithmetic, in the order the numpy
    expression ``(c0 x)[None, :] + (c1 y + c2)[:, None]`` takes; compiled at
    import (``cache=True``).
    """
    size = texture.shape[0]
    misses = 0
    for i in range(grey.shape[0]):
        rows = (coefficients[0, 1] * y[i] + coefficients[0, 2],
                coefficients[1, 1] * y[i] + coefficients[1, 2],
                coefficients[2, 1] * y[i] + coefficients[2, 2])
        for j in range(grey.shape[1]):
            dz = coefficients[0, 0] * x[j] + rows[0]
            column = (coefficients[1, 0] * x[j] + rows[1]) / dz
            row = (coefficients[2, 0] * x[j] + rows[2]) / dz
            inside = (dz * height > 0.0 and 0.0 <= column < size and 0.0 <= row < size)
            hit[i, j] = inside
            if inside:
                grey[i, j] = texture[np.int32(row), np.int32(column)]
            else:
                grey[i, j] = 0
                misses += 1
    return misses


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


def view_for(lens):
    """Return the :class:`_View` that renders through ``lens`` (:class:`Lens`).

    A pinhole lens renders the image itself. Otherwise the pinhole render
    covers the bounding box of the pixels that the lens's image sees (its K
    shifted to that box) and ``cv2.remap`` turns it into the lens's image:
    the maps are computed here, once per change of the lens.
    """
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


def light_options(description):
    """Return ``getCameraImage``'s lighting keywords from the scene's 'lighting' (defaults)."""
    lighting = description.get('lighting', {})
    return dict(lightDirection=lighting.get('direction', (0.4, 0.3, 1.0)),
                lightAmbientCoeff=lighting.get('ambient', 0.65),
                lightDiffuseCoeff=lighting.get('diffuse', 0.4),
                lightSpecularCoeff=lighting.get('specular', 0.0))


def shaded_texture(texture, light):
    """Return a horizontal grey texture (uint8) under TinyRenderer's Lambert shade.

    ``ambient + diffuse n.l`` for the upward normal, with ``light`` the
    keywords of :func:`light_options`.
    """
    direction = np.asarray(light['lightDirection'], dtype=float)
    shade = (light['lightAmbientCoeff']
             + light['lightDiffuseCoeff'] * max(0.0, direction[2] / np.linalg.norm(direction)))
    return np.clip(np.rint(texture * shade), 0, 255).astype(np.uint8)


class Renderer:
    """Renders the cameras of a :class:`PybulletScene`: RGB images (H, W, 3) uint8.

    Parameters
    ----------
    scene : PybulletScene
        The bodies (its client renders them).
    config : WorldConfig
        Its ``camera`` (clipping, noise), ``table_renderer`` and ``seed`` (of the
        pixel noise).
    lenses : dict
        ``{side: Lens}``, the cameras' initial lenses.
    description : dict
        The scene (:func:`load_scene`), for its lighting.
    """

    def __init__(self, scene, config, lenses, description):
        self._scene = scene
        self._camera = config.camera
        self._table_renderer = config.table_renderer
        self._light = light_options(description)
        self._shaded_texture = shaded_texture(scene.table_texture, self._light)
        self._views = {side: view_for(lenses[side]) for side in SIDES}
        self._cache = {}
        self._noise_rng = np.random.default_rng(config.seed)
        self.noise_std = config.camera.noise_std

    def set_lens(self, side, lens):
        """Render camera ``side`` through its new ``lens`` from now on (its maps, ~0.5 s)."""
        self._views[side] = view_for(lens)

    def set_noise(self, std):
        """Set the standard deviation of the Gaussian pixel noise (grey levels, >= 0)."""
        std = float(check_finite('noise std', std, ()))
        if std < 0.0:
            raise ValueError('noise std must be >= 0, got %g' % std)
        self.noise_std = std

    def render(self, side, key, base_from_camera):
        """Return camera ``side``'s image (H, W, 3) uint8 at the pose ``^B E_C`` (4, 4).

        The noise-free render is reused while ``key`` (what it depends on: the
        joint positions, the grasp, the lens) stays the same; the pixel noise
        is drawn afresh every call, on the lens's (distorted) image.
        """
        cached = self._cache.get(side)
        if cached is None or cached[0] != key:
            cached = (key, self._render_clean(side, base_from_camera))
            self._cache[side] = cached
        rgb = cached[1]
        if self.noise_std > 0.0:
            noisy = rgb + self._noise_rng.normal(0.0, self.noise_std, rgb.shape)
            return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return rgb.copy()

    def _render_clean(self, side, E):
        """Render camera ``side`` at ``E`` = ``^B E_C`` without noise, (H, W, 3) uint8.

        With the ray-cast table, TinyRenderer draws only the window of the image
        that the other bodies can cover (its cost is per pixel of the viewport).
        Through a lens that is no pinhole, the pinhole render of its view is
        remapped (bilinear) to the lens's image.
        """
        rgb = self._render_view(side, E)
        maps = self._views[side].maps
        if maps is None:
            return rgb
        return cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)

    def _render_view(self, side, E):
        """Render the pinhole view of camera ``side`` (:class:`_View`), (h, w, 3) uint8.

        Through a lens that is no pinhole, the bodies (TinyRenderer's part) are
        drawn :data:`LENS_SUPERSAMPLING` x finer and averaged down: anti-aliased
        edges keep their sub-pixel position through the remap's interpolation
        (aliased ones would lose it to a tracker's thresholds).
        """
        view = self._views[side]
        width, height = view.size
        scale = 1 if view.maps is None else LENS_SUPERSAMPLING
        if self._table_renderer == 'tinyrenderer':
            drawn = self._tiny_render(side, E, (0, 0, width, height), scale)[0]
            return np.ascontiguousarray(_block_mean(drawn, scale))
        grey, hit, misses = self._cast_table(side, E)
        rgb = cv2.cvtColor(grey, cv2.COLOR_GRAY2RGB)
        if misses:
            rgb[~hit] = BACKGROUND
        window = self._object_window(side, E)
        if window is not None:
            u0, v0, u1, v1 = window
            drawn, depth = self._tiny_render(side, E, window, scale)
            under = rgb[v0:v1, u0:u1]
            if scale > 1:
                under = cv2.resize(under, drawn.shape[1::-1], interpolation=cv2.INTER_NEAREST)
            np.copyto(under, drawn, where=(depth < CLEAR_DEPTH)[..., None])
            if scale > 1:
                rgb[v0:v1, u0:u1] = _block_mean(under, scale)
        return rgb

    def _tiny_render(self, side, E, window, scale=1):
        """Render the pixel window ``(u0, v0, u1, v1)`` (end exclusive) with TinyRenderer.

        Returns its RGB (h, w, 3) uint8 and depth buffer (h, w): the same pixels
        as a full render, through K shifted by the window's corner. With
        ``scale`` > 1, ``scale`` x finer: (scale h, scale w), the fine pixels
        ``scale u + (scale - 1) / 2`` (their centres tile each coarse pixel).
        """
        u0, v0, u1, v1 = window
        K = self._views[side].K.copy()
        K[0, 2] -= u0
        K[1, 2] -= v0
        K[:2] *= scale
        K[:2, 2] += (scale - 1) / 2.0
        width, height = scale * (u1 - u0), scale * (v1 - v0)
        projection = opengl_projection(K, width, height, self._camera.near, self._camera.far)
        view = opengl_view(E)
        _, _, rgba, depth, _ = self._scene.client.getCameraImage(
            width, height, view.T.ravel().tolist(), projection.T.ravel().tolist(), shadow=0,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK,
            **self._light)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
        return rgb, np.asarray(depth).reshape(height, width)

    def _object_window(self, side, E):
        """Return the window of the view covering every body but the table (None: none shows).

        From the bodies' axis-aligned boxes (targets, blocks, the arm's links):
        boxes wholly outside one plane of the view frustum are dropped; the rest,
        clipped by the near plane, project inside the bounding box of their
        corners in front of it and of their edges' crossings of it. The rig is
        never visible (it lies behind the optical centres).
        """
        view = self._views[side]
        near = self._camera.near
        C = invert_transform(E)
        points = self._scene.body_boxes()[:, _BOX_CORNERS, _AXES] @ C[:3, :3].T + C[:3, 3]
        points = points[_in_frustum(points, view.K, view.size, near)]
        if len(points) == 0:
            return None
        return _window_of(_visible_points(points, near), view.K, view.size)

    def _cast_table(self, side, E):
        """Ray-cast the table top: its shaded grey (H, W) uint8, where rays hit it (H, W), misses.

        The plane maps to the image by a homography: a pixel's texel column and
        row are ratios of two functions linear in its ray ``(x, y, 1)``. Nearest
        texel, as TinyRenderer samples; float32, one compiled pass
        (:func:`_cast_table_kernel`).
        """
        R, o = E[:3, :3], E[:3, 3]
        x, y = self._views[side].rays
        x0, y0, sx, sy = self._scene.table_box
        size = self._shaded_texture.shape[0]
        height = self._scene.table_height - o[2]
        # Along the ray d = R (x, y, 1): table point X = o + (height / d_z) d, so
        # column * d_z = size / sx ((o_x - x0) d_z + height d_x), likewise the row
        # (counted from the texture's top, v = 1).
        coefficients = np.array([R[2], (size / sx) * ((o[0] - x0) * R[2] + height * R[0]),
                                 (size / sy) * ((sy - o[1] + y0) * R[2] - height * R[1])],
                                dtype=np.float32)
        grey = np.empty((len(y), len(x)), dtype=np.uint8)
        hit = np.empty((len(y), len(x)), dtype=bool)
        misses = _cast_table_kernel(x, y, coefficients, np.float32(height),
                                    self._shaded_texture, grey, hit)
        return grey, hit, misses


def _in_frustum(points, K, size, near):
    """Return which boxes (m,) of corners ``points`` (m, 8, 3) in C are not wholly outside.

    A box is dropped when all its corners lie behind the near plane, or all
    left, right, above or below the view of K (3, 3) and ``size`` (width, height).
    """
    width, height = size
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    outside = [z <= near,  # behind the near plane, then left, right, top, bottom
               K[0, 0] * x + (K[0, 2] + 0.5) * z < 0.0,
               K[0, 0] * x + (K[0, 2] + 0.5 - width) * z > 0.0,
               K[1, 1] * y + (K[1, 2] + 0.5) * z < 0.0,
               K[1, 1] * y + (K[1, 2] + 0.5 - height) * z > 0.0]
    return ~np.any([side_out.all(axis=1) for side_out in outside], axis=0)


def _visible_points(points, near):
    """Return the boxes' corners (m, 8, 3) in front of the near plane and their edges' crossings.

    Shape (k, 3): what of the boxes the camera can see lies in their convex hull.
    """
    z = points[..., 2]
    a, b = _BOX_EDGES.T
    crossing = (z[:, a] > near) != (z[:, b] > near)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = ((near - z[:, a]) / (z[:, b] - z[:, a]))[..., None]
    clipped = points[:, a] + t * (points[:, b] - points[:, a])
    return np.concatenate([points[z > near], clipped[crossing]])


def _window_of(visible, K, size):
    """Return the pixel window ``(u0, v0, u1, v1)`` covering points (k, 3) in C, or None.

    Their projections' bounding box through K, widened by 2 px and clipped to the
    image of ``size`` (width, height); None if it is empty.
    """
    width, height = size
    pixels = visible[:, :2] / visible[:, 2:] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2])
    u0 = max(0, int(np.floor(pixels[:, 0].min())) - 2)
    v0 = max(0, int(np.floor(pixels[:, 1].min())) - 2)
    u1 = min(width, int(np.ceil(pixels[:, 0].max())) + 3)
    v1 = min(height, int(np.ceil(pixels[:, 1].max())) + 3)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1
