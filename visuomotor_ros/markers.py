"""The geometry of the markers topic (pure numpy) and the MarkerArray it makes.

What ``visuomotor/markers`` shows, each set in a namespace of its own:

- ``learner/*``: the targets' 3-D positions and the cameras' poses as the
  learner's rig model estimates them (:func:`rig_geometry`), in ``base_link``
  through the forward kinematics (and in the hand frame, ``*_hand``);
- ``servo/*``: the hand now, the servo's next step (an arrow to the goal
  pose it sent) and that goal pose's axes;
- ``truth/*`` (simulation): the same from the world's ground truth, in grey.

Poses are 4x4 rigid transforms; ``^B E_S`` the hand in the base, ``^S E_C``
a camera (optical frame: z along the view, x right, y down) in the hand.
"""

import numpy as np

from visuomotor_ros.core.geometry import check_finite, check_transform

#: RGBA colours per set.
COLOURS = {'learner': (0.1, 0.8, 0.2, 1.0), 'servo': (1.0, 0.55, 0.0, 1.0),
           'truth': (0.65, 0.65, 0.65, 0.8)}
#: Colours of the x, y, z axes.
AXIS_COLOURS = ((0.9, 0.1, 0.1, 1.0), (0.1, 0.9, 0.1, 1.0), (0.1, 0.3, 1.0, 1.0))


def transform_points(E, points):
    """Return ``points`` (n, 3) mapped by the rigid transform ``E`` (4, 4)."""
    E = check_transform(E, 'transform')
    points = check_finite('points', points).reshape(-1, 3)
    return points @ E[:3, :3].T + E[:3, 3]


def axes_segments(E, length=0.05):
    """Return the axes of pose ``E`` as 3 segments: points (6, 3), from origin to x, y, z tips."""
    E = check_transform(E, 'pose')
    origin = E[:3, 3]
    tips = origin + length * E[:3, :3].T
    return np.stack([origin, tips[0], origin, tips[1], origin, tips[2]])


def frustum_segments(E, depth=0.05, half_width=0.032, half_height=0.024):
    """Return a camera's viewing pyramid as 8 segments: points (16, 3).

    Four edges from the optical centre to the corners of the rectangle at
    ``depth`` along the optical axis (z), then the rectangle's four sides.
    The defaults draw a ~65 x 50 degree field of view, 5 cm deep.
    """
    E = check_transform(E, 'camera pose')
    corners = np.array([[sx * half_width, sy * half_height, depth]
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    corners = transform_points(E, corners)
    centre = E[:3, 3]
    points = []
    for k in range(4):
        points += [centre, corners[k]]
    for k in range(4):
        points += [corners[k], corners[(k + 1) % 4]]
    return np.array(points)


def rig_geometry(camera_poses, points, hand_pose=None):
    """Return the learner's rig as drawn: camera segments and target points, in one frame.

    Parameters
    ----------
    camera_poses : array, shape (2, 4, 4)
        ``^S E_C`` of the left and right cameras (the rig model's ``camera_poses()``).
    points : array, shape (n, 3)
        Targets in the hand frame (the rig model's ``triangulate``).
    hand_pose : array, shape (4, 4), optional
        ``^B E_S``: with it, everything is mapped into the base frame.

    Returns
    -------
    segments : array, shape (2 * 22, 3)
        Each camera's frustum (16 points) and axes (6 points), left then right.
    points : array, shape (n, 3)
    """
    camera_poses = np.asarray(camera_poses, dtype=float)
    if camera_poses.shape != (2, 4, 4):
        raise ValueError('camera_poses must have shape (2, 4, 4), got %s'
                         % (camera_poses.shape,))
    points = check_finite('points', points).reshape(-1, 3)
    if hand_pose is not None:
        hand_pose = check_transform(hand_pose, 'hand pose')
        camera_poses = np.stack([hand_pose @ E for E in camera_poses])
        points = transform_points(hand_pose, points)
    segments = np.concatenate([np.concatenate([frustum_segments(E), axes_segments(E, 0.03)])
                               for E in camera_poses])
    return segments, points


def step_geometry(hand_pose, goal_pose):
    """Return the servo's step: arrow points (2, 3) from the hand to the goal, goal axes (6, 3)."""
    hand_pose = check_transform(hand_pose, 'hand pose')
    goal_pose = check_transform(goal_pose, 'goal pose')
    return np.stack([hand_pose[:3, 3], goal_pose[:3, 3]]), axes_segments(goal_pose, 0.06)


def axis_colours(segments):
    """Return per-point RGBA (n, 4) for ``k`` axes triads of 6 points each (x, y, z)."""
    count = len(segments) // 6
    return np.array([AXIS_COLOURS[(k // 2) % 3] for k in range(6 * count)])


def rig_markers(camera_poses, ids, points, hand_pose, stamp, base_frame='base_link',
                hand_frame='hand', set_name='learner'):
    """Return the ``MarkerArray`` of a rig (cameras and targets), in the base and hand frames.

    ``set_name`` is the namespace prefix and colour ('learner' or 'truth').
    Namespaces: ``<set>/cameras``, ``<set>/targets`` (base frame) and
    ``<set>/cameras_hand``, ``<set>/targets_hand`` (hand frame).
    """
    from visualization_msgs.msg import MarkerArray
    from visuomotor_ros.conversions import marker_from_points, marker_from_text
    colour = COLOURS[set_name]
    array = MarkerArray()
    for suffix, frame, pose in (('', base_frame, hand_pose), ('_hand', hand_frame, None)):
        segments, where = rig_geometry(camera_poses, points, pose)
        array.markers.append(marker_from_points('%s/cameras%s' % (set_name, suffix), 0,
                                                'lines', segments, colour, frame, stamp, 0.003))
        array.markers.append(marker_from_points('%s/targets%s' % (set_name, suffix), 0,
                                                'spheres', where, colour, frame, stamp, 0.02))
        for k, (i, p) in enumerate(zip(ids, where)):
            array.markers.append(marker_from_text('%s/ids%s' % (set_name, suffix), k, str(i),
                                                  p + (0.0, 0.0, 0.03), colour, frame, stamp))
    return array


def _triangulated(rig, states):
    """Return the rig's hand-frame points (n, 3) of ``states``; NaN for those it cannot place.

    The rig model refuses a whole batch when one state triangulates behind a
    camera: then each state is triangulated alone.
    """
    if not len(states):
        return np.zeros((0, 3))
    try:
        return np.asarray(rig.triangulate(states), dtype=float).reshape(-1, 3)
    except ValueError:
        points = np.full((len(states), 3), np.nan)
        for k, state in enumerate(states):
            try:
                points[k] = rig.triangulate(state[None])[0]
            except ValueError:
                pass
        return points


def publish_learner_markers(publisher, rig, features, hand_pose, stamp, base_frame='base_link',
                            hand_frame='hand'):
    """Publish the learner's rig estimate on ``publisher`` if it has subscribers and can.

    For the learner node (one call per learned frame): ``rig`` is the rig
    model (``camera_poses() -> (2, 4, 4)``, ``triangulate(states (n, 4)) ->
    (n, 3)``, ``observable``), ``features`` ``{id: (4,)}`` the frame's states,
    ``hand_pose`` its FK pose ``^B E_S``. Returns whether it published.
    """
    if not publisher.get_subscription_count() or not getattr(rig, 'observable', False):
        return False
    ids = sorted(features)
    states = np.array([features[i] for i in ids], dtype=float).reshape(-1, 4)
    try:
        cameras = rig.camera_poses()
        points = _triangulated(rig, states)
        seen = np.all(np.isfinite(points), axis=1)  # targets it cannot place are left out
        array = rig_markers(cameras, [i for i, ok in zip(ids, seen) if ok], points[seen],
                            hand_pose, stamp, base_frame, hand_frame)
    except ValueError:
        return False  # an estimate not usable yet (e.g. a degenerate rig)
    publisher.publish(array)
    return True
