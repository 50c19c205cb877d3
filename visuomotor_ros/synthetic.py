"""A synthetic projective stereo rig on the hand: exact ground truth for the core.

Two pinhole cameras are mounted ahead of the hand frame S, so the hand's
origin lies off both principal planes (``c4 != 0``). Targets are fixed in the
base frame. The rig knows every camera matrix, so it gives the exact 36
parameters of any target at any hand pose (:meth:`SyntheticRig.true_parameters`),
against which the learner is tested. No rclpy, no pybullet: pure numpy.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_READY


def camera_mount(x, z, toe_in, tilt):
    """Return ``^S E_C`` of a camera at (x, 0, z) in the hand frame, looking along +z.

    ``toe_in`` rotates the camera about its y axis towards the rig's centre
    line, ``tilt`` about its x axis (radians).
    """
    R = (geometry.rotation_from_rotvec([0.0, -np.sign(x) * toe_in, 0.0])
         @ geometry.rotation_from_rotvec([tilt, 0.0, 0.0]))
    return geometry.transform_from(R, [x, 0.0, z])


@dataclass
class SyntheticRig:
    """Stereo cameras on the hand and targets in the base frame.

    Attributes
    ----------
    width, height : int
        Image size (pixels).
    focal : float
        Focal length (pixels).
    baseline : float
        Distance between the camera centres (m).
    ahead : float
        How far ahead of the hand frame's origin the cameras sit (m).
    toe_in, tilt : float
        Mounting angles (rad).
    noise : float
        Standard deviation of the Gaussian pixel noise of :meth:`observe`.
    distortion : array, shape (2, 5) or (2, 12), optional
        OpenCV distortion coefficients per camera (left, right), applied to the
        normalised coordinates exactly as ``cv2.projectPoints`` does: plumb_bob
        ``(k1, k2, p1, p2, k3)``, or OpenCV's 12-coefficient model ``(k1, k2, p1,
        p2, k3, k4, k5, k6, s1, s2, s3, s4)`` (rational radial and thin prism: a
        distortion outside plumb_bob). ``None`` (default): pinhole cameras.
    warp : float
        Amplitude (px) of a smooth local image warp applied after the lens,
        ``x += warp sin(2 pi y / warp_period)``, ``y += warp sin(2 pi x /
        warp_period)``: an effect no global lens model holds. 0 (default): none.
    warp_period : float
        Its period (px).
    """

    width: int = 640
    height: int = 480
    focal: float = 500.0
    baseline: float = 0.10
    ahead: float = 0.10
    toe_in: float = np.radians(3.0)
    tilt: float = np.radians(2.0)
    noise: float = 0.0
    distortion: object = None
    warp: float = 0.0
    warp_period: float = 160.0

    def __post_init__(self):
        """Build the intrinsics and the two mountings; check the distortion."""
        if self.distortion is not None:
            self.distortion = geometry.check_finite('distortion', self.distortion, (2, None))
            if self.distortion.shape[1] not in (5, 12):
                raise ValueError('distortion must have 5 or 12 coefficients per camera')
        self.K = np.array([[self.focal, 0.0, (self.width - 1) / 2.0],
                           [0.0, self.focal, (self.height - 1) / 2.0],
                           [0.0, 0.0, 1.0]])
        self.mounts = [camera_mount(-self.baseline / 2, self.ahead, self.toe_in, self.tilt),
                       camera_mount(self.baseline / 2, self.ahead, self.toe_in, self.tilt)]

    def camera_matrices(self):
        """Return the two 3x4 matrices ``K ^C E_S`` (left, right), shape (2, 3, 4)."""
        return np.stack([self.K @ geometry.invert_transform(m)[:3] for m in self.mounts])

    def project(self, E_BS, P_B):
        """Return the noise-free stereo points of base-frame points at hand pose ``E_BS``.

        Parameters
        ----------
        E_BS : array, shape (4, 4)
            Hand pose ``^B E_S``.
        P_B : array, shape (n, 3)

        Returns
        -------
        s : array, shape (n, 4)
            ``(Lx, Ly, Rx, Ry)`` per point.
        depth : array, shape (n, 2)
            Depth of each point in each camera (m).
        """
        P_B = np.atleast_2d(np.asarray(P_B, dtype=np.float64))
        P_S = (geometry.invert_transform(E_BS) @ np.c_[P_B, np.ones(len(P_B))].T)
        out = np.empty((len(P_B), 4))
        depth = np.empty((len(P_B), 2))
        for k, M in enumerate(self.camera_matrices()):
            p = M @ P_S
            if self.distortion is None:
                out[:, 2 * k:2 * k + 2] = (p[:2] / p[2]).T
            else:
                pixels = (p[:2] / p[2]).T
                normalised = (pixels - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
                distorted = distort(normalised, self.distortion[k])
                out[:, 2 * k:2 * k + 2] = distorted @ self.K[:2, :2].T + self.K[:2, 2]
            if self.warp:
                x, y = out[:, 2 * k].copy(), out[:, 2 * k + 1].copy()
                out[:, 2 * k] += self.warp * np.sin(2.0 * np.pi * y / self.warp_period)
                out[:, 2 * k + 1] += self.warp * np.sin(2.0 * np.pi * x / self.warp_period)
            depth[:, k] = p[2]
        return out, depth

    def true_cameras(self):
        """Return the true ``K`` (2, 3, 3), ``^C E_S`` (2, 4, 4) and distortion (2, 5 or 12)."""
        distortion = np.zeros((2, 5)) if self.distortion is None else self.distortion.copy()
        return (np.stack([self.K, self.K]),
                np.stack([geometry.invert_transform(m) for m in self.mounts]), distortion)

    def visible(self, s, depth, margin=8.0):
        """Return a mask (n,) of points in front of both cameras and inside both images."""
        inside = ((s[:, 0::2] >= margin) & (s[:, 0::2] <= self.width - 1 - margin)
                  & (s[:, 1::2] >= margin) & (s[:, 1::2] <= self.height - 1 - margin))
        return np.all(inside, axis=1) & np.all(depth > 0.05, axis=1)

    def observe(self, E_BS, P_B, rng=None):
        """Return ``{target_id: (Lx, Ly, Rx, Ry)}`` of the visible targets, with pixel noise."""
        s, depth = self.project(E_BS, P_B)
        if self.noise > 0.0:
            if rng is None:
                raise ValueError('a noisy rig needs an rng')
            s = s + rng.normal(scale=self.noise, size=s.shape)
        mask = self.visible(s, depth)
        return {int(i): s[i] for i in np.flatnonzero(mask)}

    def true_parameters(self, E_BS, P_B):
        """Return the exact parameters (2, 36) of base point ``P_B`` (3,) at hand pose ``E_BS``."""
        P_S = (geometry.invert_transform(E_BS) @ np.append(P_B, 1.0))[:3]
        return np.stack([visuomotor.parameters_from_camera(M, P_S)
                         for M in self.camera_matrices()])


def distort(x, coefficients):
    """Return distorted normalised points (n, 2), exactly as ``cv2.projectPoints``.

    Parameters
    ----------
    x : array, shape (n, 2)
        Undistorted normalised coordinates ``(X/Z, Y/Z)``.
    coefficients : array, shape (4,), (5,) or (12,)
        ``(k1, k2, p1, p2[, k3[, k4, k5, k6, s1, s2, s3, s4]])``, OpenCV's order.
    """
    c = np.zeros(12)
    c[:len(coefficients)] = coefficients
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = c
    u, v = x[:, 0], x[:, 1]
    r2 = u * u + v * v
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    return np.stack([u * radial + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u)
                     + r2 * (s1 + r2 * s2),
                     v * radial + p1 * (r2 + 2.0 * v * v) + 2.0 * p2 * u * v
                     + r2 * (s3 + r2 * s4)], axis=1)


def home_pose():
    """Return the default home pose of the hand: the WAM's ready pose."""
    return forward_kinematics(WAM_READY)


def scene_targets(rng, E_home, rig, n=4, depth_range=(0.45, 0.7)):
    """Return ``n`` base-frame targets (n, 3) visible in both cameras at ``E_home``.

    Targets are drawn in the middle part of both images at depths in
    ``depth_range`` in front of the rig (seeded by ``rng``).
    """
    targets = []
    centre = rig.mounts[0][:3, 3] / 2.0 + rig.mounts[1][:3, 3] / 2.0
    while len(targets) < n:
        z = rng.uniform(*depth_range)
        P_S = centre + np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z])
        P_B = (E_home @ np.append(P_S, 1.0))[:3]
        s, depth = rig.project(E_home, P_B[None])
        if rig.visible(s, depth, margin=60.0)[0]:
            targets.append(P_B)
    return np.array(targets)


def explore_poses(rng, E_home, count, max_angle=0.3, max_translation=0.10, home_every=2):
    """Yield ``count`` hand poses exploring around ``E_home``, returning to it regularly.

    Every ``home_every``-th pose is ``E_home`` itself; the others are
    ``E_home @ D`` for random motions D within ``max_angle`` and
    ``max_translation`` (in the hand frame).
    """
    for k in range(count):
        if home_every and k % home_every == 0:
            yield E_home.copy()
        else:
            yield E_home @ geometry.random_transform(rng, max_angle, max_translation)


def held_out_motions(rng, rig, E_home, P_B, count, max_angle=0.3, max_translation=0.10):
    """Return ``count`` test motions from ``E_home`` after which every target is visible.

    Each item is ``(H, s)``: the motion ``^{S2}E_{S1}`` (S1 = home) and the
    noise-free stereo points (n, 4) after it.
    """
    tests = []
    while len(tests) < count:
        E = E_home @ geometry.random_transform(rng, max_angle, max_translation)
        s, depth = rig.project(E, P_B)
        if rig.visible(s, depth).all():
            tests.append((geometry.invert_transform(E) @ E_home, s))
    return tests


def prediction_error(learner, home_states, tests):
    """Return the learner's mean absolute prediction error (4,) from ``home_states`` (n, 4).

    Also returns the fraction of predictions it could not make (no learned
    tile, or the point would cross behind the camera under the parameters);
    the mean is over the others, NaN if there are none.
    """
    errors, failed = [], 0
    for H, s in tests:
        for i in range(len(home_states)):
            try:
                errors.append(np.abs(learner.predict(home_states[i], H) - s[i]))
            except ValueError:
                failed += 1
    mean = np.mean(errors, axis=0) if errors else np.full(4, np.nan)
    return mean, failed / max(len(tests) * len(home_states), 1)
