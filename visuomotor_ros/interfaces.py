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

import struct

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from numba import njit, types
import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from visuomotor_ros.conversions import (CDR_LE, finite_values, InvalidMessage,
                                        nanoseconds_from_stamp)
from visuomotor_ros.core.geometry import all_finite, compiled_check, float_array_types
from visuomotor_ros.servo_machine import goal_key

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


def _table_rows(fields, ids, values):
    """Return the packed rows (n,) of a table (:func:`_layout`) and whether all values are finite.

    Raises ``ValueError`` for wrong shapes, negative or duplicate ids.
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    values = np.asarray(values, dtype=np.float64).reshape(len(ids), len(fields) - 1)
    listed = ids.tolist()
    if listed and min(listed) < 0 or len(set(listed)) != len(listed):
        raise ValueError('target ids must be distinct and non-negative')
    table = np.empty(len(ids), dtype=_layout(fields))
    table['id'] = ids
    table['values'] = values
    return table, all_finite(values)


def _point_fields(fields):
    """Return the PointFields of a table layout: ``id`` UINT32 at 0, FLOAT64 values from 4."""
    return [PointField(name=fields[0], offset=0, datatype=PointField.UINT32, count=1)] + [
        PointField(name=name, offset=4 + 8 * j, datatype=PointField.FLOAT64, count=1)
        for j, name in enumerate(fields[1:])]


def table_message(fields, ids, values, stamp=None, frame_id=''):
    """Return a PointCloud2 table: one point per id, ``values`` (n, len(fields) - 1) in order.

    Raises ``ValueError`` for wrong shapes, negative or duplicate ids.
    """
    table, dense = _table_rows(fields, ids, values)
    message = PointCloud2()
    if stamp is not None:
        message.header.stamp = stamp
    message.header.frame_id = frame_id
    message.height = 1
    message.width = len(table)
    message.fields = _point_fields(fields)
    message.is_bigendian = False
    message.point_step = table.dtype.itemsize
    message.row_step = table.dtype.itemsize * len(table)
    message.data = table.tobytes()
    message.is_dense = dense
    return message


# -- a table's serialized form (CDR), written and read without a Python object per field -------
#
# The bytes rclpy's ``serialize_message`` gives a PointCloud2 (little-endian CDR, each value
# aligned to its size from the start of the payload, after the 4-byte encapsulation header):
# stamp (int32, uint32), frame_id (uint32 length with the NUL, chars, NUL), padding to 4,
# height, width, the fields (uint32 count; per field its name as a string, padding, uint32
# offset, uint8 datatype, padding, uint32 count), is_bigendian, padding, point_step,
# row_step, data (uint32 length, bytes), is_dense; a sample taken from DDS may carry up to
# 3 more bytes (padded to 4). Every field block starts aligned to 4, so a layout's field
# block is the same bytes in every message: built once per layout.
_PACKED = {}     # fields (tuple) -> PackedLayout


class PackedLayout:
    """A table layout's serialized field block, its PointFields and its value offsets.

    Attributes
    ----------
    fields : tuple of str
    block : bytes
        The serialized ``fields`` sequence of every table of this layout (padding zero).
    mask : array of uint8
        0 at the block's padding bytes, 255 elsewhere (a writer may leave any bytes
        in the padding: rclpy does).
    point_fields : list of PointField
        The same fields as messages (shared by the tables read through it: do not modify).
    dtype : numpy.dtype
        The packed points (:func:`_layout`).
    point_step : int
    offsets : array of int, shape (len(fields),)
        Byte offset of each field in a point.
    """

    def __init__(self, fields):
        self.fields = tuple(fields)
        self.point_fields = _point_fields(self.fields)
        parts, masks = [struct.pack('<I', len(self.point_fields))], [b'\xff' * 4]
        for field in self.point_fields:
            name = field.name.encode() + b'\x00'
            pad = -len(name) % 4
            parts.append(struct.pack('<I', len(name)) + name + b'\x00' * pad)
            parts.append(struct.pack('<IB3xI', field.offset, field.datatype, field.count))
            masks.append(b'\xff' * (4 + len(name)) + b'\x00' * pad + b'\xff' * 5
                         + b'\x00' * 3 + b'\xff' * 4)
        self.block = b''.join(parts)
        self.mask = np.frombuffer(b''.join(masks), dtype=np.uint8)
        # The block and its mask as integers: one AND and one comparison check a message's.
        self._block = int.from_bytes(self.block, 'little')
        self._mask = int.from_bytes(self.mask.tobytes(), 'little')
        self.dtype = _layout(self.fields)
        self.point_step = self.dtype.itemsize
        self.offsets = np.array([f.offset for f in self.point_fields], dtype=np.int64)

    def matches(self, view, at):
        """Return whether the bytes of ``view`` (memoryview) from ``at`` hold this field block."""
        if len(view) < at + len(self.block):
            return False
        got = int.from_bytes(view[at:at + len(self.block)], 'little')
        return got & self._mask == self._block


def packed_layout(fields):
    """Return the :class:`PackedLayout` of a table layout (built once per layout)."""
    fields = tuple(fields)
    if fields not in _PACKED:
        _PACKED[fields] = PackedLayout(fields)
    return _PACKED[fields]


def table_bytes(fields, ids, values, stamp=None, frame_id=''):
    """Return the serialized :func:`table_message` (the bytes rclpy's publish would send).

    For ``Publisher.publish(bytes)``: the same bytes as
    ``rclpy.serialization.serialize_message(table_message(...))``, without
    building a PointField object per field (the PARAMETERS table has 86).
    Raises ``ValueError`` as :func:`table_message`.
    """
    table, dense = _table_rows(fields, ids, values)
    layout = packed_layout(fields)
    frame = frame_id.encode() + b'\x00'
    sec, nanosec = (stamp.sec, stamp.nanosec) if stamp is not None else (0, 0)
    data = table.tobytes()
    # int32 sec and uint32 nanosec wrap as rclpy's conversion wraps them (a stamp past 2038).
    return b''.join((
        CDR_LE, struct.pack('<III', sec & 0xFFFFFFFF, nanosec & 0xFFFFFFFF, len(frame)), frame,
        b'\x00' * (-len(frame) % 4), struct.pack('<II', 1, len(table)), layout.block,
        struct.pack('<?3xIII', False, layout.point_step, layout.point_step * len(table),
                    len(data)), data, struct.pack('<?', dense)))


class PackedTable:
    """A PointCloud2 table read from its serialized bytes, in a layout of :func:`packed_layout`.

    Has what :func:`table_from_message` and the nodes read of a PointCloud2
    (``header``, ``height``, ``width``, ``fields``, ``is_bigendian``,
    ``point_step``, ``row_step``, ``data``, ``is_dense``) and its ``layout``.
    """

    __slots__ = ('header', 'height', 'width', 'fields', 'is_bigendian', 'point_step',
                 'row_step', 'data', 'is_dense', 'layout')


def unpack_table(data, fields):
    """Return the table of serialized PointCloud2 ``data`` (bytes), for ``fields``' layout.

    A table whose field block is :func:`packed_layout`'s of ``fields`` (what
    :func:`table_bytes` and :func:`table_message` write) is read as a
    :class:`PackedTable`, its values left in the bytes; any other is
    deserialized by rclpy into a PointCloud2, which :func:`table_from_message`
    then checks as always; a PointCloud2 given (not bytes) is returned as it
    is. Raises :class:`~visuomotor_ros.conversions.InvalidMessage` 'layout'
    for bytes that are not a PointCloud2.
    """
    if isinstance(data, PointCloud2):
        return data
    layout = packed_layout(fields)
    view = memoryview(data)
    try:
        if bytes(view[:4]) != CDR_LE:
            raise ValueError('not little-endian CDR')
        sec, nanosec, size = struct.unpack_from('<iII', view, 4)
        frame = bytes(view[16:16 + size])
        at = 16 + size + (-(16 + size) % 4)     # height, after the padding
        end = at + 8 + len(layout.block)
        if size < 1 or frame[-1:] != b'\x00' or not layout.matches(view, at + 8):
            raise ValueError('another layout')
        height, width = struct.unpack_from('<II', view, at)
        is_bigendian, point_step, row_step, length = struct.unpack_from('<?3xIII', view, end)
        start = end + 16
        if not 0 <= len(view) - (start + length + 1) < 4:   # DDS may pad the sample to 4
            raise ValueError('sizes do not add up')
        header = Header(frame_id=frame[:-1].decode())
        header.stamp.sec, header.stamp.nanosec = sec, nanosec
    except (ValueError, struct.error, UnicodeDecodeError):
        try:
            return deserialize_message(bytes(view), PointCloud2)
        except Exception as error:  # rclpy raises what its C layer reports
            raise InvalidMessage('layout', 'not a serialized PointCloud2: %s' % error)
    table = PackedTable()
    table.header, table.height, table.width = header, height, width
    table.fields, table.layout = layout.point_fields, layout
    table.is_bigendian, table.point_step, table.row_step = is_bigendian, point_step, row_step
    table.data = view[start:start + length]
    table.is_dense = bool(view[start + length])
    return table


def table_from_message(message, fields):
    """Return ``(ids (n,), values (n, len(fields) - 1))`` of a PointCloud2 table.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` 'layout' (a
    ``ValueError``) for a malformed layout: missing or repeated fields, wrong
    types, offsets or sizes that do not match the data, or height != 1. The
    fields may lie anywhere in a point (any offsets, other fields between):
    every value column is gathered from its offset in one indexing of the bytes.
    """
    layout = getattr(message, 'layout', None)  # a PackedTable: its fields are known
    known = layout is not None and layout.fields == tuple(fields)
    by_name = {} if known else {f.name: f for f in message.fields}
    if not known and len(by_name) != len(message.fields):
        raise InvalidMessage('layout', 'table names a field twice')
    missing = [] if known else [name for name in fields if name not in by_name]
    if missing:
        raise InvalidMessage('layout', 'table lacks fields: %s' % ', '.join(missing))
    n = message.width
    if not (message.height == 1 or message.height == 0 and n == 0) or message.is_bigendian:
        raise InvalidMessage('layout', 'table must have height 1 and little-endian data')
    step = message.point_step
    if len(message.data) != n * step or (n and step <= 0):
        raise InvalidMessage('layout', 'table data is %d bytes, expected width %d x point_step '
                             '%d' % (len(message.data), n, step))
    if known and step >= layout.point_step:
        offsets = layout.offsets
    else:
        offsets = np.empty(len(fields), dtype=np.int64)
        types = (PointField.UINT32, PointField.FLOAT64)
        by_name = by_name or {f.name: f for f in message.fields}
        for k, name in enumerate(fields):
            field = by_name[name]
            size = 4 if k == 0 else 8
            if field.datatype != types[k > 0] or field.count != 1 \
                    or field.offset + size > step:
                raise InvalidMessage('layout', 'table field %s has the wrong type, count or '
                                     'offset' % name)
            offsets[k] = field.offset
    if not n:
        return np.zeros(0, dtype=np.int64), np.zeros((0, len(fields) - 1))
    if known and step == layout.point_step:   # packed: one view of the bytes
        rows = np.frombuffer(message.data, dtype=layout.dtype, count=n)
        return rows['id'].astype(np.int64), rows['values'].astype(np.float64)
    data = np.frombuffer(message.data, dtype=np.uint8).reshape(n, step)
    ids = np.ascontiguousarray(data[:, offsets[0] + np.arange(4)]).view('<u4')[:, 0]
    raw = data[:, offsets[1:, None] + np.arange(8)]                # (n, k, 8) bytes
    values = np.ascontiguousarray(raw).view('<f8')[..., 0].astype(np.float64)
    return ids.astype(np.int64), values


def features_message(features, stamp=None, frame_id='', serialized=False):
    """Return the STEREO_FEATURES table of ``{target_id: (Lx, Ly, Rx, Ry)}``.

    ``serialized``: its bytes for ``Publisher.publish`` (:func:`table_bytes`)
    instead of the message.
    """
    ids = sorted(features)
    values = np.array([features[i] for i in ids], dtype=np.float64).reshape(len(ids), 4)
    build = table_bytes if serialized else table_message
    return build(STEREO_FEATURES, ids, values, stamp, frame_id)


def features_from_message(message, width=None, height=None):
    """Return ``{target_id: array (4,)}`` of a STEREO_FEATURES table.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` (a
    ``ValueError``): 'layout' for a malformed table, 'duplicate_ids',
    'non_finite' for NaN/Inf, 'outside_image' (when the image size is given)
    for coordinates outside the images.
    """
    ids, values = table_from_message(message, STEREO_FEATURES)
    listed = ids.tolist()
    if len(set(listed)) != len(listed):
        raise InvalidMessage('duplicate_ids', 'features hold duplicate target ids')
    finite_values('features', values)
    if width is not None and height is not None and len(values):
        check_in_image(values, width, height, 'feature')
    return dict(zip(listed, values))


def check_in_image(states, width, height, what):
    """Raise if stereo states (n, 4) fall outside ``width`` x ``height`` images.

    Raises :class:`~visuomotor_ros.conversions.InvalidMessage` 'outside_image'
    (a ``ValueError``) naming ``what`` (e.g. 'feature').
    """
    if compiled_check(_outside_image, np.asarray(states, dtype=np.float64), width / 2.0,
                      height / 2.0):
        raise InvalidMessage('outside_image', '%s coordinates outside the %dx%d images'
                             % (what, width, height))


@njit([types.boolean(a, types.float64, types.float64) for a in float_array_types((2,))],
      cache=True)
def _outside_image(states, half_width, half_height):
    """Compiled: whether a stereo state (n, 4) lies outside the images.

    -0.5 <= x <= width - 0.5 (y: height) as one comparison per coordinate,
    ``|x - (half - 0.5)| > half``; NaN is never outside.
    """
    for row in range(states.shape[0]):
        for column in range(states.shape[1]):
            half = half_width if column % 2 == 0 else half_height
            if abs(states[row, column] - (half - 0.5)) > half:
                return True
    return False


def parameters_from_message(message, width=None, height=None):
    """Return ``{target_id: (state (4,), confidence, theta (2, 36))}`` of a PARAMETERS table.

    Raises ``ValueError`` for a malformed table, duplicate ids, a state with
    NaN/Inf (or, with an image size, outside the images), a confidence that
    is not a number in [0, 1], or an infinite parameter (NaN marks a camera
    without an estimate and is allowed: such a target is not used).
    """
    ids, values = table_from_message(message, PARAMETERS)
    listed = ids.tolist()
    if len(set(listed)) != len(listed):
        raise ValueError('parameters hold duplicate target ids')
    states, confidence = values[:, :4], values[:, 4]
    fault = _parameters_fault(np.ascontiguousarray(values))
    if fault == 1:
        raise ValueError('parameter states contain NaN or Inf')
    if width is not None and len(states):
        check_in_image(states, width, height, 'parameter state')
    if fault == 2:
        raise ValueError('confidence must be a number in [0, 1], got %s'
                         % confidence[~((confidence >= 0.0) & (confidence <= 1.0))][:3])
    if fault == 3:
        raise ValueError('parameters contain Inf')
    thetas = values[:, 9:].reshape(len(ids), 2, 36)
    return {i: (state, c, theta) for i, state, c, theta in zip(
        listed, states.copy(), confidence.tolist(), thetas)}


@njit([types.int64(a) for a in float_array_types((2,))[:2]], cache=True)
def _parameters_fault(values):
    """Compiled checks of PARAMETERS values (n, 81), the first fault found in this order.

    0 none; 1 a state (columns 0-3) NaN or Inf; 2 a confidence (column 4)
    not in [0, 1] (NaN included); 3 an infinite parameter (columns 9-80;
    NaN allowed).
    """
    fault = 0
    for row in range(values.shape[0]):
        for column in range(4):
            if not np.isfinite(values[row, column]):
                return 1
        if fault == 0 or fault > 2:
            if not (0.0 <= values[row, 4] <= 1.0):
                fault = 2
        if fault == 0:
            for column in range(9, values.shape[1]):
                if np.isinf(values[row, column]):
                    fault = 3
                    break
    return fault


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
    the status of its goal by it (``servo_machine.goal_key``, the one
    formatting, here given a message's stamp).
    """
    return goal_key(nanoseconds_from_stamp(stamp))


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
