"""Conversions between ROS 2 messages and numpy arrays (we have no cv_bridge).

Organised by message type; each conversion is named ``target_from_source``
and validates what it reads, raising ``ValueError`` with an actionable message.

* ``builtin_interfaces/Time``: :func:`stamp_from_nanoseconds`, :func:`nanoseconds_from_stamp`
* ``sensor_msgs/Image``: :func:`image_from_array`, :func:`array_from_image`
* ``sensor_msgs/CameraInfo``: :func:`camera_info_from_intrinsics`,
  :func:`intrinsics_from_camera_info`, :func:`distortion_from_camera_info`
* ``geometry_msgs/Pose(Stamped)``: :func:`pose_from_transform`, :func:`transform_from_pose`,
  :func:`pose_stamped_from_transform`, :func:`transform_from_pose_stamped`,
  :func:`pose_stamped_bytes` (serialized, for ``Publisher.publish(bytes)``)
* ``sensor_msgs/JointState``: :func:`joint_state_from_positions`,
  :func:`positions_from_joint_state`
* ``visualization_msgs/Marker``: :func:`marker_from_points`, :func:`marker_from_text`

Refusals of incoming messages raise :class:`InvalidMessage` (a ``ValueError``)
whose ``kind`` names the problem, so that a node can count each kind.
"""

import struct

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped
import numpy as np
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker

from visuomotor_ros.core.geometry import (check_finite, check_transform,
                                          quaternion_from_rotation, rotation_from_quaternion,
                                          transform_from)

#: Encodings this module converts, with their channel count (all 8 bits per channel).
ENCODINGS = {'rgb8': 3, 'bgr8': 3, 'mono8': 1}
#: How far a quaternion's norm may be from 1 before a pose is refused.
QUATERNION_TOLERANCE = 1e-3
#: The encapsulation header of little-endian CDR, first of a serialized message (the
#: nodes' own serialized messages: interfaces.table_bytes, pose_stamped_bytes).
CDR_LE = b'\x00\x01\x00\x00'


class InvalidMessage(ValueError):
    """A message refused by a conversion; ``kind`` names the problem for a node's counters.

    Kinds: 'encoding', 'empty', 'step', 'data_size' (images); 'joint_count',
    'joint_names', 'joint_limits' (joint states); 'quaternion', 'frame_id'
    (poses); 'non_finite' (any); 'layout', 'duplicate_ids', 'outside_image'
    (feature tables, see :mod:`visuomotor_ros.interfaces`).
    """

    def __init__(self, kind, text):
        super().__init__(text)
        self.kind = kind


def finite_values(kind_name, value, shape=None):
    """Return :func:`check_finite` of ``value``, raising :class:`InvalidMessage` 'non_finite'.

    A wrong shape is a 'layout' problem; NaN/Inf (or non-numeric values) 'non_finite'.
    """
    try:
        return check_finite(kind_name, value, shape)
    except ValueError as error:
        kind = 'layout' if 'shape' in str(error) else 'non_finite'
        raise InvalidMessage(kind, str(error)) from None


# -- builtin_interfaces/Time -----------------------------------------------------------------

def stamp_from_nanoseconds(nanoseconds):
    """Return a ``builtin_interfaces/Time`` for a time in integer nanoseconds (>= 0)."""
    nanoseconds = int(nanoseconds)
    if nanoseconds < 0:
        raise ValueError('a stamp cannot be negative, got %d ns' % nanoseconds)
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def nanoseconds_from_stamp(stamp):
    """Return the integer nanoseconds of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# -- sensor_msgs/Image -----------------------------------------------------------------------

def check_encoding(encoding):
    """Return ``encoding`` if this module converts it, else raise ``ValueError``."""
    if encoding not in ENCODINGS:
        raise ValueError('unsupported image encoding %r; supported: %s'
                         % (encoding, ', '.join(sorted(ENCODINGS))))
    return encoding


def image_from_array(array, encoding='rgb8', stamp=None, frame_id=''):
    """Return a ``sensor_msgs/Image`` holding ``array``.

    Parameters
    ----------
    array : array of uint8, shape (H, W, 3) for rgb8/bgr8 or (H, W) for mono8
        The pixels, row 0 at the top.
    encoding : str
        'rgb8' (default), 'bgr8' or 'mono8'.
    stamp : builtin_interfaces/Time, optional
        The header stamp.
    frame_id : str
        The header frame (the camera's optical frame).
    """
    channels = ENCODINGS[check_encoding(encoding)]
    array = np.asarray(array)
    if array.dtype != np.uint8:
        raise ValueError('image array must be uint8, got %s' % array.dtype)
    if channels == 1 and array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    expected = (2,) if channels == 1 else (3,)
    if array.ndim not in expected or (channels > 1 and array.shape[2] != channels):
        raise ValueError('a %s image must have shape %s, got %s'
                         % (encoding, '(H, W)' if channels == 1 else '(H, W, %d)' % channels,
                            array.shape))
    message = Image()
    if stamp is not None:
        message.header.stamp = stamp
    message.header.frame_id = frame_id
    message.height, message.width = int(array.shape[0]), int(array.shape[1])
    message.encoding = encoding
    message.is_bigendian = 0
    message.step = message.width * channels
    message.data = np.ascontiguousarray(array).tobytes()
    return message


def array_from_image(message, encoding='rgb8'):
    """Return the pixels of a ``sensor_msgs/Image`` as a uint8 array (a copy).

    The message must carry ``encoding``; rows may be padded (``step`` larger
    than ``width * channels``). Returns shape (H, W, 3) for rgb8/bgr8, (H, W)
    for mono8.

    Raises
    ------
    ValueError
        If the encoding differs, or step, width, height and the data size disagree.
    """
    check_encoding(encoding)
    if message.encoding != encoding:
        raise InvalidMessage('encoding', 'expected a %s image, got encoding %r'
                             % (encoding, message.encoding))
    channels = ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.frombuffer(message.data, dtype=np.uint8)
    if height == 0 or width == 0 or data.size == 0:
        raise InvalidMessage('empty', 'image is empty (%d x %d, %d bytes)'
                             % (width, height, data.size))
    if step < width * channels:
        raise InvalidMessage('step', 'image step %d is smaller than width * channels = %d'
                             % (step, width * channels))
    if data.size != step * height:
        raise InvalidMessage('data_size', 'image data has %d bytes, step * height = %d'
                             % (data.size, step * height))
    rows = data.reshape(height, step)[:, :width * channels]
    shape = (height, width) if channels == 1 else (height, width, channels)
    return rows.reshape(shape).copy()


# -- sensor_msgs/CameraInfo ------------------------------------------------------------------

def camera_info_from_intrinsics(K, width, height, stamp=None, frame_id='', distortion=None):
    """Return a ``sensor_msgs/CameraInfo`` of a camera with plumb_bob lens distortion.

    ROS conventions (REP 104, ``image_proc``): ``distortion_model`` 'plumb_bob',
    ``D = (k1, k2, p1, p2, k3)`` (OpenCV's model: ``cv2.projectPoints`` with K and
    D gives the raw image's pixels), ``K`` the raw image's camera matrix; no
    rectification (``R = I``: a single, unrectified camera) and ``P = [K | 0]``,
    the projection of the undistorted image that ``image_proc`` makes with K
    kept. Distortion that plumb_bob cannot express (the simulation's
    unmodelled warp) is not in the message.

    Parameters
    ----------
    K : array, shape (3, 3)
        ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, pixel centres at integer coordinates.
    width, height : int
        Image size (pixels).
    stamp : builtin_interfaces/Time, optional
    frame_id : str
        The camera's optical frame.
    distortion : array, shape (5,), optional
        ``(k1, k2, p1, p2, k3)``; None (the default): a distortion-free pinhole (D = 0).
    """
    K = check_finite('K', K, (3, 3))
    if K[0, 0] <= 0.0 or K[1, 1] <= 0.0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise ValueError('K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0')
    D = np.zeros(5) if distortion is None else check_finite(
        'distortion (k1, k2, p1, p2, k3)', distortion, (5,))
    message = CameraInfo()
    if stamp is not None:
        message.header.stamp = stamp
    message.header.frame_id = frame_id
    message.width, message.height = int(width), int(height)
    message.distortion_model = 'plumb_bob'
    message.d = D.tolist()
    message.k = K.ravel().tolist()
    message.r = np.eye(3).ravel().tolist()
    message.p = np.hstack([K, np.zeros((3, 1))]).ravel().tolist()
    return message


def intrinsics_from_camera_info(message):
    """Return K (3, 3) of a ``sensor_msgs/CameraInfo``, refusing an uncalibrated one (K = 0)."""
    K = check_finite('CameraInfo.k', np.asarray(message.k, dtype=float), (9,)).reshape(3, 3)
    if K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
        raise ValueError('CameraInfo holds no calibration (fx or fy <= 0)')
    return K


def distortion_from_camera_info(message):
    """Return the plumb_bob coefficients ``(k1, k2, p1, p2, k3)`` (5,) of a ``CameraInfo``.

    An empty D (an uncalibrated camera, by the ROS convention) is no distortion.
    Raises ``ValueError`` for another distortion model, a D of another length or NaN.
    """
    if message.distortion_model != 'plumb_bob':
        raise ValueError("CameraInfo distortion model %r is not 'plumb_bob'"
                         % message.distortion_model)
    if len(message.d) == 0:
        return np.zeros(5)
    return check_finite('CameraInfo.d', np.asarray(message.d, dtype=float), (5,))


# -- geometry_msgs/Pose and PoseStamped ------------------------------------------------------

def pose_from_transform(E):
    """Return a ``geometry_msgs/Pose`` of the rigid transform ``E`` (4, 4)."""
    E = check_transform(E, 'pose')
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in E[:3, 3])
    q = quaternion_from_rotation(E[:3, :3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in q)
    return pose


def transform_from_pose(pose, tolerance=QUATERNION_TOLERANCE):
    """Return the 4x4 transform of a ``geometry_msgs/Pose``.

    Raises
    ------
    InvalidMessage
        'non_finite' for NaN/Inf, 'quaternion' for a quaternion whose norm is
        further than ``tolerance`` from 1 (e.g. the all-zero quaternion of an unset pose).
    """
    p, o = pose.position, pose.orientation
    t = finite_values('pose position', (p.x, p.y, p.z), (3,))
    q = finite_values('pose orientation', (o.x, o.y, o.z, o.w), (4,))
    try:
        R = rotation_from_quaternion(q, tolerance)
    except ValueError as error:
        raise InvalidMessage('quaternion', str(error)) from None
    return transform_from(R, t)


def pose_stamped_from_transform(E, stamp=None, frame_id=''):
    """Return a ``geometry_msgs/PoseStamped`` of ``E`` (4, 4) in frame ``frame_id``."""
    message = PoseStamped()
    if stamp is not None:
        message.header.stamp = stamp
    message.header.frame_id = frame_id
    message.pose = pose_from_transform(E)
    return message


def pose_stamped_bytes(E, stamp=None, frame_id=''):
    """Return the serialized :func:`pose_stamped_from_transform` (the bytes publish would send).

    For ``Publisher.publish(bytes)``: the same bytes as
    ``rclpy.serialization.serialize_message(pose_stamped_from_transform(E, stamp,
    frame_id))`` (little-endian CDR: the stamp, the frame id's length and its
    NUL-ended bytes, padding to 8, the position and the quaternion as float64),
    without building the message. ``E`` (4, 4); ``stamp`` a
    ``builtin_interfaces/Time`` or None. Raises ``ValueError`` as
    :func:`pose_from_transform`.
    """
    E = check_transform(E, 'pose')
    q = quaternion_from_rotation(E[:3, :3])
    frame = frame_id.encode() + b'\x00'
    sec, nanosec = (stamp.sec, stamp.nanosec) if stamp is not None else (0, 0)
    # int32 sec and uint32 nanosec wrap as rclpy's conversion wraps them (as table_bytes).
    return b''.join((CDR_LE, struct.pack('<III', sec & 0xFFFFFFFF, nanosec & 0xFFFFFFFF,
                                         len(frame)), frame, b'\x00' * (-(12 + len(frame)) % 8),
                     struct.pack('<7d', E[0, 3], E[1, 3], E[2, 3], q[0], q[1], q[2], q[3])))


def transform_from_pose_stamped(message, frame_id=None, tolerance=QUATERNION_TOLERANCE):
    """Return the 4x4 transform of a ``geometry_msgs/PoseStamped``.

    If ``frame_id`` is given, the message must be expressed in it (no tf here):
    a pose in another frame raises ``ValueError``.
    """
    if frame_id is not None and message.header.frame_id != frame_id:
        raise InvalidMessage('frame_id', 'pose is in frame %r, expected %r'
                             % (message.header.frame_id, frame_id))
    return transform_from_pose(message.pose, tolerance)


# -- sensor_msgs/JointState ------------------------------------------------------------------

def joint_state_from_positions(names, positions, velocities=None, stamp=None):
    """Return a ``sensor_msgs/JointState``.

    Parameters
    ----------
    names : sequence of str, length n
    positions : array, shape (n,)
        Joint positions (rad).
    velocities : array, shape (n,), optional
        Joint velocities (rad/s); left empty when not given.
    stamp : builtin_interfaces/Time, optional
    """
    names = [str(name) for name in names]
    positions = check_finite('joint positions', positions, (len(names),))
    message = JointState()
    if stamp is not None:
        message.header.stamp = stamp
    message.name = names
    message.position = positions.tolist()
    if velocities is not None:
        message.velocity = check_finite('joint velocities', velocities, (len(names),)).tolist()
    return message


def positions_from_joint_state(message, names, lower=None, upper=None, margin=0.0):
    """Return the positions (n,) of joints ``names`` from a ``sensor_msgs/JointState``.

    The message may list the joints in any order and hold others too. With
    ``lower`` and ``upper`` (n,) the positions must lie within them (+ ``margin``).

    Raises
    ------
    InvalidMessage
        'joint_count' if name and position lengths differ, 'joint_names' if a
        joint is missing or named twice, 'non_finite' for NaN/Inf,
        'joint_limits' for a position outside the limits.
    """
    if len(message.position) != len(message.name):
        raise InvalidMessage('joint_count', 'JointState has %d names but %d positions'
                             % (len(message.name), len(message.position)))
    index = {name: i for i, name in enumerate(message.name)}
    if len(index) != len(message.name):
        raise InvalidMessage('joint_names', 'JointState names a joint twice')
    missing = [name for name in names if name not in index]
    if missing:
        raise InvalidMessage('joint_names', 'JointState lacks joints %s' % ', '.join(missing))
    q = finite_values('joint positions', [message.position[index[name]] for name in names],
                      (len(names),))
    if lower is not None and upper is not None:
        outside = [name for name, v, lo, hi in zip(names, q, lower, upper)
                   if not lo - margin <= v <= hi + margin]
        if outside:
            raise InvalidMessage('joint_limits', 'joints %s outside the limits of the DH table'
                                 % ', '.join(outside))
    return q


# -- visualization_msgs/Marker ---------------------------------------------------------------

#: Marker types of :func:`marker_from_points`.
MARKER_KINDS = {'lines': Marker.LINE_LIST, 'spheres': Marker.SPHERE_LIST,
                'arrow': Marker.ARROW, 'points': Marker.POINTS}


def _colour(rgba):
    r, g, b, a = (float(v) for v in rgba)
    return ColorRGBA(r=r, g=g, b=b, a=a)


def marker_from_points(ns, marker_id, kind, points, colour, frame_id, stamp=None, scale=0.01,
                       colours=None):
    """Return a ``visualization_msgs/Marker`` drawing ``points`` (n, 3) in ``frame_id``.

    Parameters
    ----------
    ns : str
        Namespace (with ``marker_id``, the marker's identity).
    marker_id : int
    kind : str
        'lines' (LINE_LIST: consecutive pairs are segments), 'spheres'
        (SPHERE_LIST), 'points' (POINTS) or 'arrow' (ARROW from ``points[0]``
        to ``points[1]``).
    points : array, shape (n, 3)
        Metres, in ``frame_id``.
    colour : tuple of 4 float
        RGBA in [0, 1].
    frame_id : str
    stamp : builtin_interfaces/Time, optional
    scale : float
        Line width, sphere diameter or arrow shaft diameter (m).
    colours : array, shape (n, 4), optional
        A colour per point.
    """
    if kind not in MARKER_KINDS:
        raise ValueError('kind must be one of %s, got %r' % (', '.join(MARKER_KINDS), kind))
    points = check_finite('marker points', points).reshape(-1, 3)
    if kind == 'lines' and len(points) % 2:
        raise ValueError('a line list needs an even number of points, got %d' % len(points))
    if kind == 'arrow' and len(points) != 2:
        raise ValueError('an arrow needs 2 points (tail, head), got %d' % len(points))
    marker = Marker()
    if stamp is not None:
        marker.header.stamp = stamp
    marker.header.frame_id = frame_id
    marker.ns, marker.id, marker.type = ns, int(marker_id), MARKER_KINDS[kind]
    marker.action = Marker.ADD
    marker.pose.orientation.w = 1.0
    scale = float(scale)
    if kind == 'arrow':
        marker.scale.x, marker.scale.y, marker.scale.z = scale, 2.0 * scale, 3.0 * scale
    else:
        marker.scale.x = marker.scale.y = marker.scale.z = scale
    marker.color = _colour(colour)
    marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
    if colours is not None:
        colours = check_finite('marker colours', colours, (len(points), 4))
        marker.colors = [_colour(c) for c in colours]
    return marker


def marker_from_text(ns, marker_id, text, position, colour, frame_id, stamp=None, height=0.02):
    """Return a TEXT_VIEW_FACING ``visualization_msgs/Marker`` at ``position`` (3,)."""
    position = check_finite('marker position', position, (3,))
    marker = Marker()
    if stamp is not None:
        marker.header.stamp = stamp
    marker.header.frame_id = frame_id
    marker.ns, marker.id, marker.type = ns, int(marker_id), Marker.TEXT_VIEW_FACING
    marker.action = Marker.ADD
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (
        float(v) for v in position)
    marker.pose.orientation.w = 1.0
    marker.scale.z = float(height)
    marker.color = _colour(colour)
    marker.text = str(text)
    return marker
