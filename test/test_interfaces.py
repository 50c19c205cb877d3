"""The PointCloud2 tables of visuomotor_ros.interfaces: their bytes and their parsing.

The reference for both is the per-field reading of the bytes with ``struct``
(little-endian UINT32 id, FLOAT64 values), independent of the numpy layouts
the module uses.
"""

import re
import struct

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

from visuomotor_ros import interfaces
from visuomotor_ros.conversions import InvalidMessage

LAYOUTS = (interfaces.STEREO_FEATURES, interfaces.PREDICTED_FEATURES,
           interfaces.SERVO_PREDICTION, interfaces.PARAMETERS)


def read_fields(message, fields):
    """Return ids and values of ``fields`` read one by one with ``struct`` (the reference)."""
    by_name = {f.name: f for f in message.fields}
    data = bytes(message.data)
    ids, values = [], []
    for k in range(message.width):
        base = k * message.point_step
        ids.append(struct.unpack_from('<I', data, base + by_name[fields[0]].offset)[0])
        values.append([struct.unpack_from('<d', data, base + by_name[name].offset)[0]
                       for name in fields[1:]])
    return np.array(ids, dtype=np.int64), np.array(values).reshape(len(ids), len(fields) - 1)


@pytest.mark.parametrize('fields', LAYOUTS, ids=lambda f: '%d fields' % len(f))
def test_tables_hold_their_values_field_by_field(fields):
    rng = np.random.default_rng(60)
    for n in (0, 1, 4, 17):
        ids = rng.permutation(1000)[:n]
        values = rng.normal(scale=100.0, size=(n, len(fields) - 1))
        values[rng.random(values.shape) < 0.05] = np.nan
        message = interfaces.table_message(fields, ids, values, frame_id='f')
        assert [f.name for f in message.fields] == list(fields)
        assert message.point_step == 4 + 8 * (len(fields) - 1)
        assert message.row_step == n * message.point_step == len(message.data)
        assert message.is_dense == bool(np.all(np.isfinite(values)))
        ref_ids, ref_values = read_fields(message, fields)
        np.testing.assert_array_equal(ref_ids, ids)
        np.testing.assert_array_equal(ref_values, values)
        got_ids, got_values = interfaces.table_from_message(message, fields)
        assert got_ids.dtype == np.int64 and got_values.dtype == np.float64
        np.testing.assert_array_equal(got_ids, ids)
        np.testing.assert_array_equal(got_values, values)


def scattered_table(rng, fields, n):
    """Return a table whose fields lie at random offsets (any order, padding, extra fields)."""
    names = list(fields) + ['extra_%d' % k for k in range(int(rng.integers(0, 3)))]
    rng.shuffle(names)
    offsets, position = {}, 0
    for name in names:
        position += int(rng.integers(0, 5))      # padding, unaligned offsets
        offsets[name] = position
        position += 4 if name == fields[0] else 8
    step = position + int(rng.integers(0, 6))
    ids = rng.permutation(10 ** 6)[:n].astype(np.int64)
    values = rng.normal(scale=300.0, size=(n, len(fields) - 1))
    data = bytearray(rng.integers(0, 256, size=n * step, dtype=np.uint8).tobytes())
    for k in range(n):
        struct.pack_into('<I', data, k * step + offsets[fields[0]], int(ids[k]))
        for j, name in enumerate(fields[1:]):
            struct.pack_into('<d', data, k * step + offsets[name], values[k, j])
    message = PointCloud2(height=1, width=n, point_step=step, row_step=n * step,
                          data=bytes(data), is_bigendian=False)
    message.fields = [PointField(name=name, offset=offsets[name], count=1,
                                 datatype=PointField.UINT32 if name == fields[0]
                                 else PointField.FLOAT64)
                      for name in names]
    return message, ids, values


@pytest.mark.parametrize('fields', LAYOUTS, ids=lambda f: '%d fields' % len(f))
def test_fields_are_read_at_their_offsets_in_any_layout(fields):
    # Other publishers may order, pad and extend a table as they like: every value is read
    # at its field's offset (100 seeded layouts, each of 0 to 6 points).
    rng = np.random.default_rng(61)
    for _ in range(100):
        message, ids, values = scattered_table(rng, fields, int(rng.integers(0, 7)))
        got_ids, got_values = interfaces.table_from_message(message, fields)
        np.testing.assert_array_equal(got_ids, ids)
        np.testing.assert_array_equal(got_values, values)
        np.testing.assert_array_equal(read_fields(message, fields)[1], values)


def test_a_field_beyond_the_point_is_a_layout_error():
    rng = np.random.default_rng(62)
    message, _, _ = scattered_table(rng, interfaces.STEREO_FEATURES, 3)
    field = next(f for f in message.fields if f.name == 'ry')
    field.offset = message.point_step - 7
    with pytest.raises(InvalidMessage, match='wrong type, count or offset'):
        interfaces.table_from_message(message, interfaces.STEREO_FEATURES)


def test_parameters_round_trip_per_target():
    rng = np.random.default_rng(63)
    n = 5
    rows = rng.normal(size=(n, len(interfaces.PARAMETERS) - 1))
    rows[:, :4] = rng.uniform(0.0, 400.0, size=(n, 4))
    rows[:, 4] = rng.uniform(0.0, 1.0, size=n)
    ids = rng.permutation(50)[:n]
    table = interfaces.parameters_from_message(
        interfaces.table_message(interfaces.PARAMETERS, ids, rows), 640, 480)
    assert sorted(table) == sorted(int(i) for i in ids)
    for i, row in zip(ids, rows):
        state, confidence, theta = table[int(i)]
        assert isinstance(confidence, float) and confidence == row[4]
        np.testing.assert_array_equal(state, row[:4])
        np.testing.assert_array_equal(theta, np.stack([row[9:45], row[45:81]]))


@pytest.mark.parametrize('fields', [interfaces.STEREO_FEATURES, interfaces.PREDICTED_FEATURES,
                                    interfaces.PARAMETERS])
def test_serialized_tables_are_rclpys_and_read_back_without_field_objects(fields):
    """table_bytes deserializes to table_message; unpack_table reads rclpy's bytes and its own."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message, serialize_message
    rng = np.random.default_rng(21)
    packed = 0
    for n in (0, 1, 4, 9):
        for frame in ('', 'a', 'ab', 'abc', 'left_camera_optical'):
            ids = rng.choice(1000, n, replace=False)
            values = rng.normal(0.0, 100.0, (n, len(fields) - 1))
            values[:n // 2, -1] = np.nan
            stamp = Time(sec=int(rng.integers(2 ** 31)), nanosec=int(rng.integers(10 ** 9)))
            message = interfaces.table_message(fields, ids, values, stamp, frame)
            data = interfaces.table_bytes(fields, ids, values, stamp, frame)
            assert deserialize_message(data, PointCloud2) == message
            want = interfaces.table_from_message(message, fields)
            # rclpy's own bytes (its padding bytes are not zero), and a DDS sample padded to 4
            for raw in (data, serialize_message(message), data + b'\x00' * (-len(data) % 4)):
                table = interfaces.unpack_table(raw, fields)
                assert isinstance(table, interfaces.PackedTable)
                assert table.header == message.header and table.width == n
                assert table.is_dense == message.is_dense
                got = interfaces.table_from_message(table, fields)
                assert np.array_equal(got[0], want[0])
                assert np.array_equal(got[1], want[1], equal_nan=True)
                packed += 1
    print('tables read packed: %d' % packed)
    assert packed == 4 * 5 * 3


def test_serialized_features_are_the_message_rclpy_would_send():
    """features_message(serialized=True), what the tracker publishes, is rclpy's message."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message
    rng = np.random.default_rng(22)
    for n in (0, 1, 7):
        features = {int(i): rng.uniform(0.0, 640.0, 4) for i in rng.choice(500, n, False)}
        stamp = Time(sec=int(rng.integers(2 ** 31)), nanosec=int(rng.integers(10 ** 9)))
        data = interfaces.features_message(features, stamp, 'left_camera_optical',
                                           serialized=True)
        message = interfaces.features_message(features, stamp, 'left_camera_optical')
        assert isinstance(data, bytes) and deserialize_message(data, PointCloud2) == message
        read = interfaces.features_from_message(interfaces.unpack_table(
            data, interfaces.STEREO_FEATURES))
        assert sorted(read) == sorted(features)
        assert all(np.array_equal(read[i], features[i]) for i in features)


def test_serialized_tables_wrap_stamps_out_of_range_as_rclpy_does():
    """A stamp whose seconds leave int32 (5e9 s: after 2038) is written as rclpy writes it."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message, serialize_message
    for sec, nanosec in ((5_000_000_000, 577467721), (-3, 7), (2 ** 31 - 1, 999_999_999)):
        stamp = Time()
        stamp.sec, stamp.nanosec = sec, nanosec
        values = np.ones((2, len(interfaces.PARAMETERS) - 1))
        message = interfaces.table_message(interfaces.PARAMETERS, [1, 2], values, stamp, 'f')
        data = interfaces.table_bytes(interfaces.PARAMETERS, [1, 2], values, stamp, 'f')
        assert deserialize_message(data, PointCloud2) == deserialize_message(
            serialize_message(message), PointCloud2)
        assert interfaces.unpack_table(data, interfaces.PARAMETERS).header == \
            deserialize_message(serialize_message(message), PointCloud2).header


def test_other_layouts_and_bad_bytes_take_rclpys_way_or_are_refused():
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message
    features = interfaces.features_message({3: (1.0, 2.0, 3.0, 4.0)}, Time(sec=1), 'left')
    data = serialize_message(features)
    # another layout: rclpy deserializes it and table_from_message judges it as always
    other = interfaces.unpack_table(data, interfaces.PARAMETERS)
    assert isinstance(other, PointCloud2) and other == features
    with pytest.raises(InvalidMessage, match='lacks fields') as error:
        interfaces.table_from_message(other, interfaces.PARAMETERS)
    assert error.value.kind == 'layout'
    assert interfaces.unpack_table(features, interfaces.STEREO_FEATURES) is features
    for bad in (b'', b'\x00\x01\x00\x00', data[:-9], b'\xff' * 40):
        with pytest.raises(InvalidMessage) as error:
            interfaces.unpack_table(bad, interfaces.STEREO_FEATURES)
        assert error.value.kind == 'layout'
    # a packed table whose data does not match its width is refused as a message would be
    bad_width = bytearray(interfaces.table_bytes(interfaces.STEREO_FEATURES, [1, 2],
                                                 np.ones((2, 4)), Time(), 'left'))
    at = 4 + 12 + len(b'left\x00') + 3 + 4        # the width, after the frame's padding
    struct.pack_into('<I', bad_width, at, 3)
    table = interfaces.unpack_table(bytes(bad_width), interfaces.STEREO_FEATURES)
    assert isinstance(table, interfaces.PackedTable) and table.width == 3
    with pytest.raises(InvalidMessage, match='expected width 3'):
        interfaces.table_from_message(table, interfaces.STEREO_FEATURES)


def test_check_in_image_decides_as_the_bounds_say():
    """The compiled image test against -0.5 <= x <= width - 0.5 (y: height), at the edges.

    Coordinates drawn on and around the four bounds (exactly on them, a few
    ulps either side, far out), in the layouts the nodes pass (a table's
    values, the state columns of a PARAMETERS table, read only).
    """
    rng = np.random.default_rng(5)
    width, height = 640, 480
    bounds = np.array([[-0.5, width - 0.5], [-0.5, height - 0.5]] * 2)   # per column
    outcomes = {True: 0, False: 0}
    for trial in range(600):
        n = int(rng.integers(1, 6))
        states = rng.uniform(0.0, 1.0, (n, 4)) * bounds[:, 1]
        row, column = rng.integers(n), rng.integers(4)
        edge = bounds[column, rng.integers(2)]
        states[row, column] = edge + rng.choice([0.0, 1e-13, -1e-13, 0.5, -0.5, 1e3, -1e3])
        expected = bool(np.any((states < bounds[:, 0]) | (states > bounds[:, 1])))
        outcomes[expected] += 1
        table = np.zeros((n, 9))
        table[:, :4] = states
        frozen = states.copy()
        frozen.flags.writeable = False
        for version in (states, table[:, :4], frozen):
            if expected:
                with pytest.raises(InvalidMessage, match='outside the 640x480 images'):
                    interfaces.check_in_image(version, width, height, 'feature')
            else:
                interfaces.check_in_image(version, width, height, 'feature')
    print('states outside / inside: %d / %d' % (outcomes[True], outcomes[False]))
    assert min(outcomes.values()) >= 150


def reference_parameters_refusal(values, width, height):
    """Return the refusal (message start) numpy's checks gave a PARAMETERS table, or None."""
    states, confidence = values[:, :4], values[:, 4]
    if not np.isfinite(states).all():
        return 'parameter states contain NaN or Inf'
    if np.any((states < -0.5) | (states > np.array([width, height] * 2) - 0.5)):
        return 'parameter state coordinates outside'
    if not np.all((confidence >= 0.0) & (confidence <= 1.0)):
        return 'confidence must be a number in [0, 1]'
    if np.any(np.isinf(values[:, 9:])):
        return 'parameters contain Inf'
    return None


def test_parameters_refusals_come_in_numpys_order():
    """The compiled PARAMETERS checks refuse what numpy's did, with the same first fault.

    Tables of 1 to 5 rows with up to three faults of four kinds (a NaN/Inf
    state, a state outside the images, a confidence outside [0, 1] or NaN, an
    infinite parameter) at random rows; NaN parameters stay allowed.
    """
    rng = np.random.default_rng(65)
    seen = {}
    for trial in range(500):
        n = int(rng.integers(1, 6))
        values = rng.normal(size=(n, len(interfaces.PARAMETERS) - 1))
        values[:, :4] = rng.uniform(0.0, 400.0, size=(n, 4))
        values[:, 4] = rng.uniform(0.0, 1.0, size=n)
        values[rng.integers(n), 9 + rng.integers(72)] = np.nan   # allowed
        for _ in range(int(rng.integers(0, 4))):
            row = rng.integers(n)
            kind = rng.integers(4)
            if kind == 0:
                values[row, rng.integers(4)] = [np.nan, np.inf, -np.inf][rng.integers(3)]
            elif kind == 1:
                values[row, rng.integers(4)] = 900.0
            elif kind == 2:
                values[row, 4] = [np.nan, -0.1, 1.5][rng.integers(3)]
            else:
                values[row, 9 + rng.integers(72)] = [np.inf, -np.inf][rng.integers(2)]
        want = reference_parameters_refusal(values, 640, 480)
        seen[want] = seen.get(want, 0) + 1
        message = interfaces.table_message(interfaces.PARAMETERS, range(n), values)
        if want is None:
            assert len(interfaces.parameters_from_message(message, 640, 480)) == n
        else:
            with pytest.raises(ValueError, match=re.escape(want)):
                interfaces.parameters_from_message(message, 640, 480)
    print('refusals by kind: %s' % seen)
    assert len(seen) == 5 and min(seen.values()) >= 30
