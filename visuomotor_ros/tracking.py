"""Images -> stereo target points with OpenCV (no rclpy): the tracker node's logic.

Two ways to find the targets, both returning stereo features
``{target_id: (Lx, Ly, Rx, Ry)}`` in pixels (centre of the top-left pixel at
(0, 0), x right, y down), the layout of ``interfaces.STEREO_FEATURES``:

* :class:`ColourDetector` finds the scene's coloured targets in every frame:
  per colour an HSV threshold, connected components, a saturation-weighted
  centroid (sub-pixel by construction). Ids are the colours' indices, so they
  agree between the cameras and over time without any matching.
* :class:`StereoTemplateTracker` tracks user-chosen points with templates, as
  the paper's SSD trackers (Sec. VIII: "trackers were initialized on a
  target"): normalised cross-correlation in a window around the predicted
  position, a quadratic fit of the score's peak, then Lucas-Kanade steps on
  the sum of squared differences for the sub-pixel position. A poor score
  marks a target lost; lost targets are searched for in the whole image.

A target found in one camera only is no stereo feature: :func:`stereo_features`
keeps the ids found in both.
"""

from dataclasses import dataclass

import cv2
import numpy as np

#: Hues (degrees) of the default scene's targets, in their order (red, green, blue,
#: yellow, magenta, cyan): ``hues_from_colours(WamWorld().target_colours())``, rounded.
SCENE_HUES = (0.0, 120.0, 233.0, 55.0, 304.0, 184.0)


def check_image(image, channels=3, name='image'):
    """Return ``image`` as a C-contiguous uint8 array (H, W, channels), or raise ValueError."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError('%s must be uint8, got %s' % (name, image.dtype))
    if image.ndim == 2 and channels == 1:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] != channels or image.shape[0] < 1 \
            or image.shape[1] < 1:
        raise ValueError('%s must have shape (H, W, %d), got %s'
                         % (name, channels, image.shape))
    return np.ascontiguousarray(image)


def check_stereo_pair(left, right):
    """Return the pair as checked uint8 RGB images of the same size, or raise ValueError."""
    left, right = check_image(left, name='left image'), check_image(right, name='right image')
    if left.shape != right.shape:
        raise ValueError('left and right images differ in size: %dx%d vs %dx%d'
                         % (left.shape[1], left.shape[0], right.shape[1], right.shape[0]))
    return left, right


def hues_from_colours(colours):
    """Return the hues (N,) in degrees [0, 360) of RGB colours (N, 3) in [0, 1]."""
    colours = np.asarray(colours, dtype=np.float32).reshape(1, -1, 3)
    return cv2.cvtColor(colours, cv2.COLOR_RGB2HSV)[0, :, 0].astype(np.float64) % 360.0


def stereo_features(left, right):
    """Return ``{id: array (4,) [Lx, Ly, Rx, Ry]}`` for the ids found in both cameras.

    Parameters
    ----------
    left, right : dict of int -> array, shape (2,)
        Per camera, the image point (u, v) of each target found.
    """
    return {i: np.concatenate([left[i], right[i]]).astype(np.float64)
            for i in sorted(set(left) & set(right))}


# -- colour detection ------------------------------------------------------------------------

@dataclass(frozen=True)
class DetectorSettings:
    """Thresholds of the colour detector.

    Attributes
    ----------
    hues : tuple of float
        Hue of each target (degrees, [0, 360)); the index is the target id.
    hue_tolerance : float
        A pixel is of a target's colour if its hue is within this (degrees).
    min_saturation, min_value : float
        A pixel must be at least this saturated and bright (0-255) to count:
        the table is grey, and the hue of dark pixels is noise.
    saturation_ramp : float
        Edge pixels (mixed with the background) weigh in the centroid by
        ``clip((S - min_saturation) / saturation_ramp + 0.5, 0, 1)``: a pixel at
        the threshold counts one half.
    min_area, max_area : int
        Blobs (pixels above the threshold) outside these sizes are rejected.
    border_margin : int
        Blobs reaching within this many pixels of the image border are
        rejected: partly outside the image, their centroid would be biased.
    """

    hues: tuple = SCENE_HUES
    hue_tolerance: float = 15.0
    min_saturation: float = 80.0
    min_value: float = 40.0
    saturation_ramp: float = 40.0
    min_area: int = 12
    max_area: int = 40000
    border_margin: int = 1

    def __post_init__(self):
        """Check the ranges (ValueError with the offending value)."""
        hues = np.asarray(self.hues, dtype=float)
        if hues.ndim != 1 or not np.all(np.isfinite(hues)):
            raise ValueError('hues must be a list of finite angles (degrees), got %r'
                             % (self.hues,))
        if not 0.0 < self.hue_tolerance <= 90.0:
            raise ValueError('hue_tolerance must be in (0, 90] degrees, got %r'
                             % (self.hue_tolerance,))
        for name in ('min_saturation', 'min_value'):
            if not 0.0 <= getattr(self, name) <= 255.0:
                raise ValueError('%s must be in [0, 255], got %r' % (name, getattr(self, name)))
        if not self.saturation_ramp > 0.0:
            raise ValueError('saturation_ramp must be > 0, got %r' % (self.saturation_ramp,))
        if not 1 <= self.min_area <= self.max_area:
            raise ValueError('need 1 <= min_area <= max_area, got %r and %r'
                             % (self.min_area, self.max_area))
        if self.border_margin < 0:
            raise ValueError('border_margin must be >= 0, got %r' % (self.border_margin,))


@dataclass(frozen=True)
class Blob:
    """A detected target in one image: its centroid (u, v) (px) and area (pixels)."""

    centre: np.ndarray
    area: int


def colour_weights(hsv, hues, settings):
    """Return the membership weights (k, H, W) float32 in [0, 1] of each pixel in k colours.

    Parameters
    ----------
    hsv : array of float32, shape (H, W, 3)
        Hue in degrees, saturation and value in 0-255.
    hues : sequence of float, length k
        The colours' hues (degrees).

    The saturation ramp and the value threshold are the same for every colour
    and are computed once; only the hue differs per colour.
    """
    hues = np.asarray(hues, dtype=np.float32).reshape(-1, 1, 1)
    difference = np.abs((hsv[..., 0] - hues + 180.0) % 360.0 - 180.0)
    ramp = (hsv[..., 1] - np.float32(settings.min_saturation)) / np.float32(
        settings.saturation_ramp) + np.float32(0.5)
    weight = np.repeat(np.clip(ramp, 0.0, 1.0)[None], len(hues), axis=0)
    weight[(difference > settings.hue_tolerance) | (hsv[..., 2] < settings.min_value)] = 0.0
    return weight


def find_blob(weight, settings, origin=(0, 0), image_size=None):
    """Return the largest acceptable :class:`Blob` of a weight map (h, w), or None.

    The blob is a connected component (8-connectivity) of the pixels of weight
    >= 1/2; its centroid is weighted by ``weight`` over the component grown by
    one pixel, so edge pixels below the threshold contribute their share.

    Parameters
    ----------
    weight : array, shape (h, w)
        Membership weights of a window of the image.
    settings : DetectorSettings
    origin : (u0, v0)
        The window's top-left pixel in the image.
    image_size : (width, height), optional
        The image's size, for the border test (default: the window's).
    """
    height, width = weight.shape
    u0, v0 = origin
    image_width, image_height = image_size if image_size is not None else (width, height)
    mask = (weight >= 0.5).astype(np.uint8)
    if not mask.any():
        return None  # not of this colour (most windows, for all but one colour)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    margin = settings.border_margin
    best = None
    for label in range(1, count):
        x, y, w, h, area = stats[label]
        if not settings.min_area <= area <= settings.max_area:
            continue
        if (u0 + x < margin or v0 + y < margin or u0 + x + w > image_width - margin
                or v0 + y + h > image_height - margin):
            continue  # touches the border: partly outside the image
        if best is None or area > stats[best, cv2.CC_STAT_AREA]:
            best = label
    if best is None:
        return None
    x, y, w, h, area = stats[best]
    x0, y0 = max(0, x - 1), max(0, y - 1)
    x1, y1 = min(width, x + w + 1), min(height, y + h + 1)
    window = labels[y0:y1, x0:x1]
    grown = cv2.dilate((window == best).astype(np.uint8), np.ones((3, 3), np.uint8))
    # Grown pixels that belong to another component stay out.
    keep = (grown > 0) & ((window == best) | (window == 0))
    w_patch = np.where(keep, weight[y0:y1, x0:x1], 0.0).astype(np.float64)
    total = w_patch.sum()
    v, u = np.mgrid[y0:y1, x0:x1]
    centre = np.array([(w_patch * u).sum() / total + u0, (w_patch * v).sum() / total + v0])
    return Blob(centre, int(area))


class ColourDetector:
    """Finds each coloured target in an RGB image; the id is the colour's index.

    Only windows around saturated, bright regions are examined (a cheap first
    pass on the 8-bit HSV image), so the cost grows with the targets' area,
    not the image's.

    Parameters
    ----------
    settings : DetectorSettings
    """

    def __init__(self, settings=None):
        self.settings = settings if settings is not None else DetectorSettings()

    def _candidates(self, image):
        """Return the windows (u0, v0, u1, v1) around connected saturated regions."""
        s = self.settings
        hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
        lowest = max(0.0, s.min_saturation - 0.5 * s.saturation_ramp)
        # S >= floor(lowest) and V >= floor(min_value) (whole numbers in 0-255, inclusive).
        candidate = cv2.inRange(hsv, (0, int(np.floor(lowest)), int(np.floor(s.min_value))),
                                (255, 255, 255))
        count, _, stats, _ = cv2.connectedComponentsWithStats(candidate, connectivity=8)
        height, width = image.shape[:2]
        windows = []
        for x, y, w, h, area in stats[1:count]:
            if area >= s.min_area:
                windows.append((max(0, x - 2), max(0, y - 2), min(width, x + w + 2),
                                min(height, y + h + 2)))
        return windows

    def detect(self, image):
        """Return ``{id: Blob}`` of the targets found in an RGB image (H, W, 3) uint8.

        Per colour, the largest blob within the area limits and clear of the
        border wins.
        """
        image = check_image(image)
        size = image.shape[1], image.shape[0]
        found = {}
        for u0, v0, u1, v1 in self._candidates(image):
            window = image[v0:v1, u0:u1].astype(np.float32) * np.float32(1.0 / 255.0)
            hsv = cv2.cvtColor(window, cv2.COLOR_RGB2HSV)
            hsv[..., 1:] *= np.float32(255.0)
            weights = colour_weights(hsv, self.settings.hues, self.settings)
            for target_id, weight in enumerate(weights):
                blob = find_blob(weight, self.settings, (u0, v0), size)
                if blob is not None and (target_id not in found
                                         or blob.area > found[target_id].area):
                    found[target_id] = blob
        return found

    def points(self, image):
        """Return ``{id: array (2,)}``, the centroids of the targets found in ``image``."""
        return {i: blob.centre for i, blob in self.detect(image).items()}

    def track(self, left, right):
        """Return the stereo features ``{id: (Lx, Ly, Rx, Ry)}`` of an image pair."""
        left, right = check_stereo_pair(left, right)
        return stereo_features(self.points(left), self.points(right))


# -- template (SSD) tracking -----------------------------------------------------------------

@dataclass(frozen=True)
class TemplateSettings:
    """Settings of the template tracker.

    Attributes
    ----------
    template_size : int
        Side of the square template (pixels, odd), centred on the tracked point.
    search_radius : int
        The template is searched within this many pixels of the predicted
        position (the last one plus the last frame-to-frame motion).
    lost_threshold : float
        A match whose normalised cross-correlation is below this loses the target.
    recover_threshold : float
        A lost target is found again where the whole image matches its
        template at least this well.
    refine_iterations : int
        Lucas-Kanade (Gauss-Newton on the SSD) steps after the quadratic peak fit.
    """

    template_size: int = 31
    search_radius: int = 24
    lost_threshold: float = 0.7
    recover_threshold: float = 0.85
    refine_iterations: int = 5

    def __post_init__(self):
        """Check the ranges (ValueError with the offending value)."""
        if self.template_size % 2 != 1 or not 5 <= self.template_size <= 101:
            raise ValueError('template_size must be odd, in [5, 101], got %r'
                             % (self.template_size,))
        if not 1 <= self.search_radius <= 1000:
            raise ValueError('search_radius must be in [1, 1000], got %r'
                             % (self.search_radius,))
        if not -1.0 <= self.lost_threshold <= self.recover_threshold <= 1.0:
            raise ValueError('need -1 <= lost_threshold <= recover_threshold <= 1, got %r and %r'
                             % (self.lost_threshold, self.recover_threshold))
        if not 0 <= self.refine_iterations <= 20:
            raise ValueError('refine_iterations must be in [0, 20], got %r'
                             % (self.refine_iterations,))


def quadratic_peak(scores, row, column):
    """Return the sub-pixel offset (dx, dy) of a peak from a parabola fit per axis.

    ``scores[row, column]`` is the integer maximum; an axis whose neighbours
    fall outside ``scores``, or without curvature, keeps offset 0.
    """
    offset = np.zeros(2)
    for axis, (r, c) in enumerate(((0, 1), (1, 0))):
        index = (row, column)
        if not 0 < index[1 - axis] < scores.shape[1 - axis] - 1:
            continue
        before = scores[row - r, column - c]
        after = scores[row + r, column + c]
        curvature = before - 2.0 * scores[row, column] + after
        if curvature < 0.0:
            offset[axis] = float(np.clip(0.5 * (before - after) / curvature, -0.5, 0.5))
    return offset


def _patch(image, centre, size):
    """Return the (size, size, C) float32 patch of ``image`` centred on ``centre`` (bilinear)."""
    patch = cv2.getRectSubPix(image, (size, size), (float(centre[0]), float(centre[1])))
    return patch.reshape(size, size, -1)


def refine_ssd(image, template, start, iterations):
    """Return the position minimising the SSD of ``template`` around ``start`` (Lucas-Kanade).

    Gauss-Newton on the translation with the template's gradients (the
    inverse-compositional form: the Hessian is computed once).

    Parameters
    ----------
    image : array of float32, shape (H, W, C)
    template : array of float32, shape (s, s, C)
    start : array, shape (2,)
        Initial position (u, v) of the template's centre.
    iterations : int
    """
    size = template.shape[0]
    gx = cv2.Sobel(template, cv2.CV_32F, 1, 0, ksize=3, scale=0.125).reshape(size, size, -1)
    gy = cv2.Sobel(template, cv2.CV_32F, 0, 1, ksize=3, scale=0.125).reshape(size, size, -1)
    inner = (slice(1, -1), slice(1, -1))
    J = np.stack([gx[inner].ravel(), gy[inner].ravel()], axis=1).astype(np.float64)
    hessian = J.T @ J
    if np.linalg.cond(hessian) > 1e8:
        return np.asarray(start, dtype=float)
    position = np.asarray(start, dtype=float).copy()
    for _ in range(iterations):
        error = (_patch(image, position, size) - template)[inner].ravel().astype(np.float64)
        step = np.linalg.solve(hessian, J.T @ error)
        position -= step
        if np.abs(step).max() < 1e-3:
            break
    return position


class TemplateTracker:
    """Tracks image points of one camera by template matching; each point keeps its id.

    Parameters
    ----------
    settings : TemplateSettings
    """

    def __init__(self, settings=None):
        self.settings = settings if settings is not None else TemplateSettings()
        self.templates, self.offsets = {}, {}
        self.positions, self.velocities, self.scores = {}, {}, {}
        self.lost = set()

    @staticmethod
    def _prepare(image):
        """Return an image as float32 (H, W, C) for matching."""
        image = np.asarray(image)
        if image.ndim == 2:
            image = image[:, :, None]
        return np.ascontiguousarray(image, dtype=np.float32)

    def initialise(self, image, points):
        """Start tracking ``points`` ``{id: (u, v)}`` with templates cut from ``image``.

        Replaces every earlier target. A template is cut at the nearest pixel
        (no interpolation blur), the point's sub-pixel offset from its centre
        is kept. Raises ``ValueError`` if a template would not fit inside the
        image or has no texture to track.
        """
        image = self._prepare(image)
        height, width = image.shape[:2]
        half = self.settings.template_size // 2
        templates = {}
        for target_id, point in points.items():
            point = np.asarray(point, dtype=float).reshape(2)
            if not (np.all(np.isfinite(point)) and half <= point[0] <= width - 1 - half
                    and half <= point[1] <= height - 1 - half):
                raise ValueError('point %d at %s: its %dx%d template does not fit in the '
                                 '%dx%d image' % (target_id, np.round(point, 2).tolist(),
                                                  2 * half + 1, 2 * half + 1, width, height))
            u, v = (int(c) for c in np.rint(point))
            template = image[v - half:v + half + 1, u - half:u + half + 1].copy()
            if float(template.std()) < 1.0:
                raise ValueError('point %d at %s: the template is uniform, nothing to track'
                                 % (target_id, np.round(point, 2).tolist()))
            templates[int(target_id)] = (template, point, point - (u, v))
        self.templates = {i: t for i, (t, _, _) in templates.items()}
        self.positions = {i: p for i, (_, p, _) in templates.items()}
        self.offsets = {i: o for i, (_, _, o) in templates.items()}
        self.velocities = {i: np.zeros(2) for i in templates}
        self.scores = {i: 1.0 for i in templates}
        self.lost = set()

    def _match(self, image, template, centre, radius):
        """Return (position (2,), score) of the best match within ``radius`` of ``centre``.

        ``radius`` None searches the whole image. Returns (None, -1) when the
        window cannot hold the template.
        """
        size = template.shape[0]
        half = size // 2
        height, width = image.shape[:2]
        if radius is None:
            x0, y0, x1, y1 = 0, 0, width, height
        else:
            cx, cy = int(round(centre[0])), int(round(centre[1]))
            x0, y0 = max(0, cx - radius - half), max(0, cy - radius - half)
            x1, y1 = min(width, cx + radius + half + 1), min(height, cy + radius + half + 1)
        if x1 - x0 < size or y1 - y0 < size:
            return None, -1.0
        scores = cv2.matchTemplate(image[y0:y1, x0:x1], template, cv2.TM_CCOEFF_NORMED)
        _, score, _, (column, row) = cv2.minMaxLoc(scores)
        if not np.isfinite(score):
            return None, -1.0
        position = np.array([x0 + column + half, y0 + row + half], dtype=float)
        position += quadratic_peak(scores, row, column)
        position = refine_ssd(image, template, position, self.settings.refine_iterations)
        inside = (half <= position[0] <= width - 1 - half
                  and half <= position[1] <= height - 1 - half)
        return (position, float(score)) if inside else (None, -1.0)

    def update(self, image):
        """Track every target into ``image``; return ``{id: array (2,)}`` of those not lost."""
        image = self._prepare(image)
        s = self.settings
        found = {}
        for target_id, template in self.templates.items():
            offset = self.offsets[target_id]
            if target_id in self.lost:
                position, score = self._match(image, template, None, None)
                self.scores[target_id] = score
                if position is None or score < s.recover_threshold:
                    continue
                self.lost.discard(target_id)
                velocity = np.zeros(2)
            else:
                predicted = self.positions[target_id] + self.velocities[target_id] - offset
                position, score = self._match(image, template, predicted, s.search_radius)
                if position is None or score < s.lost_threshold:
                    self.lost.add(target_id)
                    self.velocities[target_id] = np.zeros(2)
                    self.scores[target_id] = score
                    continue
                velocity = position + offset - self.positions[target_id]
            position = position + offset
            self.positions[target_id], self.velocities[target_id] = position, velocity
            self.scores[target_id] = score
            found[target_id] = position.copy()
        return found


class StereoTemplateTracker:
    """Two :class:`TemplateTracker` (left, right) sharing the targets' ids.

    Parameters
    ----------
    settings : TemplateSettings
    """

    def __init__(self, settings=None):
        self.settings = settings if settings is not None else TemplateSettings()
        self.left, self.right = TemplateTracker(self.settings), TemplateTracker(self.settings)

    @property
    def initialised(self):
        """True once targets were given (:meth:`initialise`)."""
        return bool(self.left.templates)

    def initialise(self, left, right, features):
        """Start tracking ``features`` ``{id: (Lx, Ly, Rx, Ry)}`` in the pair (left, right).

        Raises ``ValueError`` (and keeps the previous targets) if a point does not fit.
        """
        left, right = check_stereo_pair(left, right)
        points = {int(i): np.asarray(f, dtype=float).reshape(4) for i, f in features.items()}
        new_left, new_right = TemplateTracker(self.settings), TemplateTracker(self.settings)
        new_left.initialise(left, {i: p[:2] for i, p in points.items()})
        new_right.initialise(right, {i: p[2:] for i, p in points.items()})
        self.left, self.right = new_left, new_right

    def track(self, left, right):
        """Return the stereo features ``{id: (Lx, Ly, Rx, Ry)}`` of the next image pair."""
        left, right = check_stereo_pair(left, right)
        return stereo_features(self.left.update(left), self.right.update(right))
