"""What defines a world: the sensor, the rig's mounting, the grasp change, the world's config.

Frozen, validated dataclasses (no pybullet): the same :class:`WorldConfig`
gives the same world. The frames they name are those of the package's
docstring (:mod:`visuomotor_ros.simulation`).
"""

from dataclasses import dataclass, field

import numpy as np

from visuomotor_ros.core.geometry import check_finite, transform_from
from visuomotor_ros.core.kinematics import WAM_DH, WAM_READY, within_limits
from visuomotor_ros.simulation.lens import intrinsics_matrix, Lens, NO_DISTORTION, WARP_PHASES

SIDES = ('left', 'right')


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
