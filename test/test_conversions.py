"""Tests of visuomotor_ros.conversions: messages <-> numpy, and their validation."""

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from sensor_msgs.msg import Image, JointState

from visuomotor_ros.conversions import (array_from_image, camera_info_from_intrinsics,
                                        distortion_from_camera_info, image_from_array,
                                        intrinsics_from_camera_info,
                                        InvalidMessage,
                                        joint_state_from_positions, nanoseconds_from_stamp,
                                        pose_from_transform, pose_stamped_from_transform,
                                        positions_from_joint_state, stamp_from_nanoseconds,
                                        transform_from_pose, transform_from_pose_stamped)
from visuomotor_ros.core.geometry import random_transform


# -- Time --------------------------------------------------------------------------------------

@pytest.mark.parametrize('ns', [0, 1, 999_999_999, 1_000_000_000, 33_333_333 * 30_001])
def test_stamp_round_trip(ns):
    stamp = stamp_from_nanoseconds(ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert nanoseconds_from_stamp(stamp) == ns


def test_negative_stamp_is_refused():
    with pytest.raises(ValueError, match='negative'):
        stamp_from_nanoseconds(-1)


# -- Image -------------------------------------------------------------------------------------

def test_rgb8_round_trip_keeps_pixels_and_header():
    rng = np.random.default_rng(0)
    array = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    stamp = Time(sec=12, nanosec=345)
    message = image_from_array(array, stamp=stamp, frame_id='cam')
    assert (message.height, message.width, message.step) == (5, 7, 21)
    assert message.encoding == 'rgb8' and message.header.frame_id == 'cam'
    assert message.header.stamp == stamp
    back = array_from_image(message)
    assert back.dtype == np.uint8 and back.shape == (5, 7, 3)
    np.testing.assert_array_equal(back, array)
    back[0, 0, 0] ^= 255  # a copy: the message is untouched
    np.testing.assert_array_equal(array_from_image(message), array)


def test_mono8_round_trip_and_single_channel_input():
    array = np.arange(12, dtype=np.uint8).reshape(3, 4)
    np.testing.assert_array_equal(array_from_image(image_from_array(array, 'mono8'), 'mono8'),
                                  array)
    message = image_from_array(array[:, :, None], 'mono8')
    assert message.step == 4


def test_padded_rows_are_read_without_the_padding():
    array = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    message = Image(height=2, width=3, encoding='bgr8', step=12)
    message.data = np.hstack([array.reshape(2, 9), np.full((2, 3), 77, np.uint8)]).tobytes()
    np.testing.assert_array_equal(array_from_image(message, 'bgr8'), array)


@pytest.mark.parametrize('change, match', [
    (dict(encoding='bgr8'), 'expected a rgb8 image'),
    (dict(step=8), 'step 8 is smaller'),
    (dict(height=3), 'data has 24 bytes'),
    (dict(height=0), 'empty'),
])
def test_inconsistent_images_are_refused(change, match):
    message = image_from_array(np.zeros((2, 4, 3), np.uint8))
    for key, value in change.items():
        setattr(message, key, value)
    with pytest.raises(ValueError, match=match):
        array_from_image(message)


@pytest.mark.parametrize('array, encoding, match', [
    (np.zeros((2, 2, 3), np.float32), 'rgb8', 'uint8'),
    (np.zeros((2, 2), np.uint8), 'rgb8', r'shape \(H, W, 3\)'),
    (np.zeros((2, 2, 4), np.uint8), 'rgb8', r'shape \(H, W, 3\)'),
    (np.zeros((2, 2, 3), np.uint8), 'mono8', r'shape \(H, W\)'),
    (np.zeros((2, 2, 3), np.uint8), 'rgba16', 'unsupported image encoding'),
])
def test_bad_arrays_are_refused(array, encoding, match):
    with pytest.raises(ValueError, match=match):
        image_from_array(array, encoding)


def test_unsupported_encoding_is_refused_when_reading():
    with pytest.raises(ValueError, match='unsupported'):
        array_from_image(Image(), 'yuv422')


# -- CameraInfo --------------------------------------------------------------------------------

def test_camera_info_holds_k_and_a_distortion_free_projection():
    K = np.array([[510.0, 0.0, 319.5], [0.0, 505.0, 239.5], [0.0, 0.0, 1.0]])
    info = camera_info_from_intrinsics(K, 640, 480, Time(sec=3), 'left_camera_optical')
    assert (info.width, info.height) == (640, 480)
    assert info.header.frame_id == 'left_camera_optical' and info.header.stamp.sec == 3
    np.testing.assert_array_equal(np.reshape(info.p, (3, 4))[:, :3], K)
    np.testing.assert_array_equal(np.reshape(info.r, (3, 3)), np.eye(3))
    assert list(info.d) == [0.0] * 5 and info.distortion_model == 'plumb_bob'
    np.testing.assert_array_equal(intrinsics_from_camera_info(info), K)


def test_camera_info_carries_plumb_bob_d_with_k_and_p():
    K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
    D = (-0.25, 0.05, 0.001, 0.001, 0.01)
    info = camera_info_from_intrinsics(K, 640, 480, frame_id='left', distortion=D)
    assert info.distortion_model == 'plumb_bob' and list(info.d) == list(D)
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), K)
    np.testing.assert_array_equal(np.reshape(info.p, (3, 4)), np.hstack([K, np.zeros((3, 1))]))
    np.testing.assert_array_equal(np.reshape(info.r, (3, 3)), np.eye(3))
    np.testing.assert_array_equal(distortion_from_camera_info(info), D)
    np.testing.assert_array_equal(distortion_from_camera_info(camera_info_from_intrinsics(
        K, 640, 480)), np.zeros(5))
    info.d = []
    np.testing.assert_array_equal(distortion_from_camera_info(info), np.zeros(5))
    with pytest.raises(ValueError, match='shape'):
        camera_info_from_intrinsics(K, 640, 480, distortion=(0.1, 0.0))
    with pytest.raises(ValueError, match='NaN'):
        camera_info_from_intrinsics(K, 640, 480, distortion=(np.nan,) * 5)
    info.d = [0.1, 0.0, 0.0]
    with pytest.raises(ValueError, match='shape'):
        distortion_from_camera_info(info)
    info.distortion_model = 'equidistant'
    with pytest.raises(ValueError, match="not 'plumb_bob'"):
        distortion_from_camera_info(info)


def test_bad_intrinsics_are_refused():
    with pytest.raises(ValueError, match='fx, fy > 0'):
        camera_info_from_intrinsics(np.diag([0.0, 1.0, 1.0]), 10, 10)
    with pytest.raises(ValueError, match='NaN'):
        camera_info_from_intrinsics(np.full((3, 3), np.nan), 10, 10)
    info = camera_info_from_intrinsics(np.eye(3), 10, 10)
    info.k = [0.0] * 9
    with pytest.raises(ValueError, match='no calibration'):
        intrinsics_from_camera_info(info)


# -- Pose and PoseStamped ----------------------------------------------------------------------

def test_pose_round_trip_over_random_transforms():
    rng = np.random.default_rng(1)
    for _ in range(200):
        E = random_transform(rng, np.pi, 2.0)
        pose = pose_from_transform(E)
        q = [pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0.0
        np.testing.assert_allclose(transform_from_pose(pose), E, atol=1e-12)


def test_pose_stamped_round_trip_checks_the_frame():
    E = random_transform(np.random.default_rng(2), 1.0, 0.5)
    message = pose_stamped_from_transform(E, Time(sec=5, nanosec=7), 'base_link')
    assert message.header.frame_id == 'base_link' and message.header.stamp.nanosec == 7
    np.testing.assert_allclose(transform_from_pose_stamped(message, 'base_link'), E, atol=1e-12)
    np.testing.assert_allclose(transform_from_pose_stamped(message), E, atol=1e-12)
    with pytest.raises(ValueError, match="frame 'base_link', expected 'world'"):
        transform_from_pose_stamped(message, 'world')


@pytest.mark.parametrize('field, value, match', [
    ('position.x', float('nan'), 'position contains NaN'),
    ('orientation.w', float('inf'), 'orientation contains NaN or Inf'),
    ('orientation.w', 2.0, 'not unit'),
    ('orientation.w', 0.0, 'zero'),
])
def test_bad_poses_are_refused(field, value, match):
    message = PoseStamped()
    message.pose.orientation.w = 1.0
    part, name = field.split('.')
    setattr(getattr(message.pose, part), name, value)
    with pytest.raises(ValueError, match=match):
        transform_from_pose_stamped(message)


def test_non_rigid_matrix_is_refused():
    with pytest.raises(ValueError, match='rigid'):
        pose_from_transform(np.diag([1.0, 1.0, -1.0, 1.0]))


# -- JointState --------------------------------------------------------------------------------

def test_joint_state_round_trip_in_any_order():
    names = ['j%d' % i for i in range(1, 8)]
    q = np.linspace(-1.0, 1.0, 7)
    message = joint_state_from_positions(names, q, velocities=-q, stamp=Time(sec=9))
    assert list(message.name) == names and message.header.stamp.sec == 9
    np.testing.assert_array_equal(message.velocity, -q)
    np.testing.assert_array_equal(positions_from_joint_state(message, names), q)
    np.testing.assert_array_equal(positions_from_joint_state(message, names[::-1]), q[::-1])
    assert list(joint_state_from_positions(names, q).velocity) == []


def test_bad_joint_states_are_refused():
    with pytest.raises(ValueError, match=r'shape \(2,\)'):
        joint_state_from_positions(['a', 'b'], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='NaN'):
        joint_state_from_positions(['a'], [float('nan')])
    message = JointState(name=['a', 'b'], position=[1.0, 2.0])
    with pytest.raises(ValueError, match='lacks joints c'):
        positions_from_joint_state(message, ['a', 'c'])
    message.position = [1.0]
    with pytest.raises(ValueError, match='2 names but 1 positions'):
        positions_from_joint_state(message, ['a'])
    message = JointState(name=['a'], position=[float('inf')])
    with pytest.raises(ValueError, match='NaN'):
        positions_from_joint_state(message, ['a'])


# -- kinds of refusals -------------------------------------------------------------------------

def _kind(call):
    with pytest.raises(InvalidMessage) as error:
        call()
    return error.value.kind


def test_every_refusal_names_its_kind():
    image = image_from_array(np.zeros((4, 5, 3), dtype=np.uint8))
    assert _kind(lambda: array_from_image(image, 'bgr8')) == 'encoding'
    short = image_from_array(np.zeros((4, 5, 3), dtype=np.uint8))
    short.step = 14
    assert _kind(lambda: array_from_image(short)) == 'step'
    short.step, short.data = 15, bytes(59)
    assert _kind(lambda: array_from_image(short)) == 'data_size'
    short.data = b''
    assert _kind(lambda: array_from_image(short)) == 'empty'
    pose = pose_stamped_from_transform(np.eye(4), frame_id='base_link')
    assert _kind(lambda: transform_from_pose_stamped(pose, 'world')) == 'frame_id'
    pose.pose.orientation.w = 0.0
    assert _kind(lambda: transform_from_pose(pose.pose)) == 'quaternion'
    pose.pose.position.x = float('nan')
    assert _kind(lambda: transform_from_pose(pose.pose)) == 'non_finite'
    names = ['a', 'b']
    joints = joint_state_from_positions(names, [0.0, 2.0])
    assert _kind(lambda: positions_from_joint_state(joints, ['a', 'c'])) == 'joint_names'
    assert _kind(lambda: positions_from_joint_state(joints, names, [-1.0, -1.0], [1.0, 1.0],
                                                    0.5)) == 'joint_limits'
    assert positions_from_joint_state(joints, names, [-1.0, -1.0], [1.0, 1.0], 1.0)[1] == 2.0
    joints.name = ['a', 'a']
    assert _kind(lambda: positions_from_joint_state(joints, names)) == 'joint_names'
    joints.position = [0.0]
    assert _kind(lambda: positions_from_joint_state(joints, names)) == 'joint_count'
    assert issubclass(InvalidMessage, ValueError)


def test_pose_stamped_bytes_are_rclpy_s_serialization():
    """Bit for bit rclpy's bytes but the padding, for many poses, stamps and frame ids.

    rclpy leaves whatever was in its buffer in the padding before the position
    (``pose_stamped_bytes`` writes zeros there): those bytes are compared as
    zero-or-anything, all others exactly; the bytes read back are the message.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from visuomotor_ros.conversions import pose_stamped_bytes
    rng = np.random.default_rng(77)
    frames = ['', 'b', 'base_link', 'left_camera_optical', 'wörld', 'x' * 13]
    paddings = set()
    for k in range(400):
        E = random_transform(rng, np.pi if k % 2 else 0.3, 2.0)
        if k % 7 == 0:
            E[:3, :3] = np.diag([1.0, -1.0, -1.0]) if k % 14 else np.eye(3)  # trace <= 0, 3
        stamp = None if k % 50 == 0 else stamp_from_nanoseconds(
            int(rng.integers(0, 2 ** 31 - 1)) * 1_000_000_000 + int(rng.integers(0, 10 ** 9)))
        frame = frames[k % len(frames)] + 'y' * (k // len(frames) % 8)
        message = pose_stamped_from_transform(E, stamp, frame)
        data, want = pose_stamped_bytes(E, stamp, frame), serialize_message(message)
        assert len(data) == len(want)
        start = 16 + len(frame.encode()) + 1                 # after the frame id's NUL
        pad = -(start - 4) % 8
        assert data[:start] == want[:start] and data[start + pad:] == want[start + pad:]
        assert data[start:start + pad] == bytes(pad)
        paddings.add(pad)
        assert deserialize_message(data, PoseStamped) == message
    assert paddings == set(range(8))
    with pytest.raises(ValueError, match='pose is not a rigid transform'):
        pose_stamped_bytes(np.diag([1.0, 1.0, -1.0, 1.0]))
