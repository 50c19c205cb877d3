"""Ground truth for tests and experiments (never for the learner): true cameras, projections.

:class:`GroundTruth` holds what defines the true cameras at any hand pose:
the rig's mounting (:class:`RigSpec`) with the current grasp change, each
camera's :class:`Lens`, and the targets' positions in B. From them: per
camera K, the lens, ``^S E_C`` and the 3x4 matrix ``M = K . ^C E_S`` (the
pinhole pixel ~ ``M @ [P_S; 1]``, from which the true parameters of Eqs. 11-12
follow), and the observed pixels through the whole lens.
"""

from dataclasses import replace

import numpy as np

from visuomotor_ros.core.geometry import check_finite, invert_transform
from visuomotor_ros.simulation.config import check_positive, check_side, Grasp, SIDES
from visuomotor_ros.simulation.lens import check_distortion, check_warp


def project_points(M, points):
    """Return the pixels (N, 2) of points (N, 3) through the 3x4 camera matrix ``M``."""
    points = check_finite('points', points, (None, 3))
    x = points @ M[:, :3].T + M[:, 3]
    return x[:, :2] / x[:, 2:3]


class GroundTruth:
    """The true rig, lenses and targets of a world; hand poses ``^B E_S`` come as arguments.

    Parameters
    ----------
    config : WorldConfig
        Its ``rig`` and the cameras' initial lenses.
    description : dict
        The scene (:func:`load_scene`): the targets.

    Attributes
    ----------
    rig : RigSpec
        The rig's nominal mounting on the flange.
    grasp : Grasp
        The current grasp change (identity at start).
    lenses : dict
        ``{side: Lens}``, each camera's current lens.
    target_names : tuple of str
    targets : array, shape (N, 3)
        The targets' centres in B.
    target_radii : array, shape (N,)
        Their radii (m).
    target_colours : array, shape (N, 3)
        Their RGB colours in [0, 1], as in the scene file.
    """

    def __init__(self, config, description):
        self.rig = config.rig
        self.grasp = Grasp()
        self.lenses = {side: config.lens(side) for side in SIDES}
        targets = description['targets']
        self.target_names = tuple(t['name'] for t in targets)
        self.targets = np.array([t['position'] for t in targets], dtype=float)
        self.target_radii = np.array([t['radius'] for t in targets])
        self.target_colours = np.array([t['rgb'] for t in targets], dtype=float)

    def lens(self, side):
        """Return camera ``side``'s :class:`Lens` (K, plumb_bob distortion, warp)."""
        return self.lenses[check_side(side)]

    def hand_from_rig(self):
        """Return the rig mounting ``^S E_G`` (4, 4), grasp change included."""
        return self.rig.hand_from_rig() @ self.grasp.transform()

    def hand_from_camera(self, side):
        """Return ``^S E_C`` (4, 4) of camera ``side`` (optical frame)."""
        return self.hand_from_rig() @ self.rig.rig_from_camera(side)

    def camera_matrix(self, side):
        """Return ``M = K . ^C E_S`` (3, 4): pixel ~ ``M @ [P_S; 1]`` for a point in S.

        ``M[2, 3]`` is c4, the depth of the hand frame's origin in the camera.
        With lens distortion this is the pinhole part: the observed pixel is
        :meth:`pixels_from_hand_points`.
        """
        return self.lens(side).matrix @ invert_transform(self.hand_from_camera(side))[:3]

    def pixels_from_hand_points(self, side, points):
        """Return the observed pixels (N, 2) of points (N, 3) in the hand frame S.

        The projection through camera ``side``'s whole lens (:meth:`Lens.project`:
        pinhole, plumb_bob distortion, warp), at any hand pose (the points are
        in S). Points must lie in front of the camera.
        """
        points = check_finite('points', points, (None, 3))
        E = invert_transform(self.hand_from_camera(side))
        return self.lenses[side].project(points @ E[:3, :3].T + E[:3, 3])

    def targets_in_hand(self, hand_pose):
        """Return the targets' centres (N, 3) in the hand frame S at ``hand_pose`` (4, 4)."""
        E = invert_transform(hand_pose)
        return self.targets @ E[:3, :3].T + E[:3, 3]

    def target_depths(self, side, hand_pose):
        """Return the targets' depths (N,) in camera ``side`` (m) at ``hand_pose`` (4, 4)."""
        E = invert_transform(hand_pose @ self.hand_from_camera(side))
        return self.targets @ E[2, :3] + E[2, 3]

    def changed_lens(self, side, focal_length=None, distortion=None, warp_px=None):
        """Return camera ``side``'s lens with the given values replaced (None: kept; checked).

        Raises ``ValueError`` for an invalid value or lens (see :class:`Lens`).
        """
        lens = self.lens(side)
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
