"""The layouts of the package's own topics, on standard messages (no custom interfaces).

Every table-like topic is a ``sensor_msgs/PointCloud2`` with ``height = 1``,
one "point" per target and named FLOAT64 fields (the target id as UINT32), so
that it carries a stamp and a frame and any ROS tool can read it:

``STEREO_FEATURES`` (topic ``features``; the tracker's output)
    ``id, lx, ly, rx, ry``: target id and its image coordinates in the left
    and right images (px, origin at the centre of the top-left pixel, x right,
    y down). Stamp: the stamp of the images they were measured in.

``PREDICTED_FEATURES`` (topic ``features/predicted``; the learner)
    ``id, lx, ly, rx, ry`` predicted for this frame from the previous frame's
    state and the hand's motion since, and ``mlx, mly, mrx, mry`` measured.

``SERVO_PREDICTION`` (topic ``servo/predicted``; the servo, only when subscribed)
    ``id, lx, ly, rx, ry``: every goal target's features as the learner's
    parameters predict them after the servo's commanded step (NaN for a
    target without parameters), and ``glx, gly, grx, gry`` its goal features.
    Stamp: the stamp of the features the step was computed from.

``PARAMETERS`` (topic ``visuomotor/parameters``; the learner)
    ``id, lx, ly, rx, ry`` (the state), ``confidence`` (0..1),
    ``tiles_l, tiles_r`` (bootstrapped tiles), ``sigma_l, sigma_r`` (predicted
    std of a prediction, px) and ``theta_l_0 .. theta_l_35``,
    ``theta_r_0 .. theta_r_35``: the pixel-unit parameters of Eqs. 11-12 for
    the state, in the paper's order. NaN where a camera has no estimate.

The motion status (topic ``motion_status``; the bridge, read by the servo) is a
``diagnostic_msgs/DiagnosticStatus`` named ``wam_sim/motion``: the layout of
:func:`status_message`, each goal named by :func:`format_stamp` of its stamp.

Each layout's parsing sits beside it (``*_from_message``), with the checks of
the values parameters give in the same units (a pose, a workspace corner).
"""

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from visuomotor_ros.conversions import finite_values, InvalidMessage

STEREO_FEATURES = ('id', 'lx', 'ly', 'rx', 'ry')
PREDICTED_FEATURES = STEREO_FEATURES + ('mlx', 'mly', 'mrx', 'mry')
SERVO_PREDICTION = STEREO_FEATURES + ('glx', 'gly', 'grx', 'gry')
PARAMETERS = (STEREO_FEATURES + ('confidence', 'tiles_l', 'tiles_r', 'sigma_l', 'sigma_r')
              + tuple('theta_l_%d' % i for i in range(36))
              + tuple('theta_r_%d' % i for i in range(36)))


def _layout(fields):
    """Return the packed layout of a table: its dtype (``id`` UINT32, then FLOAT64 values).

    The dtype ``[('id', '<u4'), ('values', '<f8', (k,))]`` (``k = len(fields) - 1``)
    has the bytes of one named field after the other, so a table of n points is
    written in two assignments; the fields' offsets are ``4 + 8 j``.
    """
    return np.dtype([('id', '<u4'), ('values', '<f8', (len(fields) - 1,))])


def table_message(fields, ids, values, stamp=None, frame_id=''):
    """Return a PointCloud2 table: one point per id, ``values`` (n, len(fields) - 1) in order.

    Raises ``ValueError`` for wrong shapes, negative or duplicate ids.
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=np.float64).reshape(len(ids), len(fields) - 1)
    if np.any(ids < 0) or len(np.unique(ids)) != len(ids):
        raise ValueError('target ids must be distinct and non-negative')
    dtype = _layout(fields)
    table = np.empty(len(ids), dtype=dtype)
    table['id'] = ids
    table['values'] = values
    message = PointCloud2()
    if stamp is not None:
        message.header.stamp = stamp
    message.header.frame_id = frame_id
    message.height = 1
    message.width = len(ids)
    message.fields = [PointField(name=fields[0], offset=0, datatype=PointField.UINT32,
                                 count=1)] + [
        PointField(name=name, offset=4 + 8 * j, datatype=PointField.FLOAT64, count=1)
        for j, name in enumerate(fields[1:])]
    message.is_bigendian = False
    message.point_step = dtype.itemsize
    message.row_step = dtype.itemsize * len(ids)
    message.data = table.tobytes()
    message.is_dense = bool(np.all(np.isfinite(values)))
    return message


def table_from_message(message, fields):
    """Return ``(ids (n,), values (n, len(fields) - 1))`` of a PointCloud2 table.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` 'layout' (a
    ``ValueError``) for a malformed layout: missing or repeated fields, wrong
    types, offsets or sizes that do not match the data, or height != 1. The
    fields may lie anywhere in a point (any offsets, other fields between):
    every value column is gathered from its offset in one indexing of the bytes.
    """
    by_name = {f.name: f for f in message.fields}
    if len(by_name) != len(message.fields):
        raise InvalidMessage('layout', 'table names a field twice')
    missing = [name for name in fields if name not in by_name]
    if missing:
        raise InvalidMessage('layout', 'table lacks fields: %s' % ', '.join(missing))
    n = message.width
    if not (message.height == 1 or message.height == 0 and n == 0) or message.is_bigendian:
        raise InvalidMessage('layout', 'table must have height 1 and little-endian data')
    step = message.point_step
    if len(message.data) != n * step or (n and step <= 0):
        raise InvalidMessage('layout', 'table data is %d bytes, expected width %d x point_step '
                             '%d' % (len(message.data), n, step))
    offsets = np.empty(len(fields), dtype=np.int64)
    types = (PointField.UINT32, PointField.FLOAT64)
    for k, name in enumerate(fields):
        field = by_name[name]
        size = 4 if k == 0 else 8
        if field.datatype != types[k > 0] or field.count != 1 or field.offset + size > step:
            raise InvalidMessage('layout', 'table field %s has the wrong type, count or offset'
                                 % name)
        offsets[k] = field.offset
    if not n:
        return np.zeros(0, dtype=np.int64), np.zeros((0, len(fields) - 1))
    data = np.frombuffer(message.data, dtype=np.uint8).reshape(n, step)
    ids = np.ascontiguousarray(data[:, offsets[0] + np.arange(4)]).view('<u4')[:, 0]
    raw = data[:, offsets[1:, None] + np.arange(8)]                # (n, k, 8) bytes
    values = np.ascontiguousarray(raw).view('<f8')[..., 0].astype(np.float64)
    return ids.astype(np.int64), values


def features_message(features, stamp=None, frame_id=''):
    """Return the STEREO_FEATURES table of ``{target_id: (Lx, Ly, Rx, Ry)}``."""
    ids = sorted(features)
    values = np.array([features[i] for i in ids], dtype=np.float64).reshape(len(ids), 4)
    return table_message(STEREO_FEATURES, ids, values, stamp, frame_id)


def features_from_message(message, width=None, height=None):
    """Return ``{target_id: array (4,)}`` of a STEREO_FEATURES table.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` (a
    ``ValueError``): 'layout' for a malformed table, 'duplicate_ids',
    'non_finite' for NaN/Inf, 'outside_image' (when the image size is given)
    for coordinates outside the images.
    """
    ids, values = table_from_message(message, STEREO_FEATURES)
    if len(np.unique(ids)) != len(ids):
        raise InvalidMessage('duplicate_ids', 'features hold duplicate target ids')
    finite_values('features', values)
    if width is not None and height is not None and len(values):
        check_in_image(values, width, height, 'feature')
    return {int(i): v for i, v in zip(ids, values)}


def check_in_image(states, width, height, what):
    """Raise if stereo states (n, 4) fall outside ``width`` x ``height`` images.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` 'outside_image'
    (a ``ValueError``) naming ``what`` (e.g. 'feature').
    """
    x, y = states[:, 0::2], states[:, 1::2]
    if np.any(x < -0.5) or np.any(x > width - 0.5) or np.any(y < -0.5) \
            or np.any(y > height - 0.5):
        raise InvalidMessage('outside_image', '%s coordinates outside the %dx%d images'
                             % (what, width, height))


def parameters_from_message(message, width=None, height=None):
    """Return ``{target_id: (state (4,), confidence, theta (2, 36))}`` of a PARAMETERS table.

    Raises ``ValueError`` for a malformed table, duplicate ids, a state with
    NaN/Inf (or, with an image size, outside the images), a confidence that
    is not a number in [0, 1], or an infinite parameter (NaN marks a camera
    without an estimate and is allowed: such a target is not used).
    """
    ids, values = table_from_message(message, PARAMETERS)
    if len(np.unique(ids)) != len(ids):
        raise ValueError('parameters hold duplicate target ids')
    states, confidence = values[:, :4], values[:, 4]
    if not np.all(np.isfinite(states)):
        raise ValueError('parameter states contain NaN or Inf')
    if width is not None and len(states):
        check_in_image(states, width, height, 'parameter state')
    if not np.all((confidence >= 0.0) & (confidence <= 1.0)):
        raise ValueError('confidence must be a number in [0, 1], got %s'
                         % confidence[~((confidence >= 0.0) & (confidence <= 1.0))][:3])
    if np.any(np.isinf(values[:, 9:])):
        raise ValueError('parameters contain Inf')
    thetas = values[:, 9:].reshape(len(ids), 2, 36)
    return {i: (state, c, theta) for i, state, c, theta in zip(
        ids.tolist(), states.copy(), confidence.tolist(), thetas)}


def predicted_after(parameters, goal, motion):
    """Return ids and SERVO_PREDICTION rows (n, 8) of the goal targets after ``motion``.

    Parameters
    ----------
    parameters : mapping
        ``{target_id: (state (4,), confidence, theta (2, 36))}`` (the servo's
        PARAMETERS table of the current frame).
    goal : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}``.
    motion : array, shape (4, 4)
        The commanded step ``D`` in the hand frame (``E_goal = E @ D``); the
        features move by Eq. 12 with ``H = inv(D)``, the new hand frame seen
        from the old one's successor.

    A target without parameters (NaN) or whose prediction fails gets NaN.
    """
    from visuomotor_ros.core.geometry import invert_transform
    from visuomotor_ros.core.visuomotor import predict
    H = invert_transform(motion)
    ids = sorted(goal)
    rows = np.full((len(ids), 8), np.nan)
    for k, i in enumerate(ids):
        rows[k, 4:] = goal[i]
        if i not in parameters or not np.all(np.isfinite(parameters[i][2])):
            continue
        state, theta = parameters[i][0], parameters[i][2]
        try:
            rows[k, :4] = np.concatenate([predict(theta[c], H, state[2 * c:2 * c + 2])
                                          for c in range(2)])
        except ValueError:
            pass
    return ids, rows


# -- pose values of parameters, the motion status ----------------------------------------------
def pose_values_refusal(values):
    """Return '' if ``values`` is a pose ``x, y, z, qx, qy, qz, qw`` (7 finite) or empty."""
    if values and (len(values) != 7 or not all(np.isfinite(v) for v in values)):
        return 'give x, y, z, qx, qy, qz, qw (7 finite values) or nothing'
    return ''


def corner_refusal(values):
    """Return '' if ``values`` is a point ``x, y, z`` (3 finite values, m), else why not."""
    if len(values) != 3 or not all(np.isfinite(v) for v in values):
        return 'give x, y, z (3 finite values, m)'
    return ''


#: ``name`` of the bridge's motion status (a ``diagnostic_msgs/DiagnosticStatus``).
STATUS_NAME = 'wam_sim/motion'


def format_stamp(stamp):
    """Return a stamp as ``'sec.nanosec'`` with 9 decimals: the motion status' ``goal_stamp``.

    The bridge names each goal by its header's stamp so; the servo matches
    the status of its goal by it.
    """
    return '%d.%09d' % (stamp.sec, stamp.nanosec)


def status_message(state, goal_stamp, reason='', position_error=float('nan'),
                   angle_error=float('nan'), duration=0.0):
    """Return the ``DiagnosticStatus`` of a goal.

    Layout: ``name`` 'wam_sim/motion'; ``message`` the state ('idle', 'moving',
    'reached', 'unreachable' or 'rejected'); ``level`` OK, except ERROR for
    'unreachable' and 'rejected'; ``hardware_id`` 'wam_sim'; ``values``: 'state',
    'goal_stamp' (the goal header's stamp as 'sec.nanosec', '' for 'idle'),
    'reason', 'position_error' (m), 'angle_error' (rad), 'duration' (s of
    simulated time of the planned motion).
    """
    failed = state in ('unreachable', 'rejected')
    values = {'state': state, 'goal_stamp': goal_stamp or '', 'reason': reason,
              'position_error': '%.9g' % position_error, 'angle_error': '%.9g' % angle_error,
              'duration': '%.6f' % duration}
    return DiagnosticStatus(level=DiagnosticStatus.ERROR if failed else DiagnosticStatus.OK,
                            name=STATUS_NAME, message=state, hardware_id='wam_sim',
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])
