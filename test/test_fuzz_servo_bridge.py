"""Property-based fuzzing of the servo's and the bridge's subscription callbacks.

Each node is built once per module, in-process, and its callbacks (and its
parameter changes) are called directly with generated messages: well-formed
tables with wild values, malformed layouts, any frame, stamps anywhere around
the clock, poses with any quaternion, motion statuses with any keys. No
exception may escape; every input is either taken or counted as refused (one
counter, one increment); and whatever the input, a goal the servo sends lies
in its workspace box within the per-step limits of the pose it was computed
from, and a goal the bridge executes was fresh, in its frame and in its box.
Derandomised (hypothesis' fixed seed, no example database): repeatable. The
examples add up to :data:`TOTAL` (>= 3 000) generated inputs. Each test counts
the inputs that were taken (applied, executed) and so reached the checks of
what a node does with an accepted input (``fuzzing.Reach``); the last test
requires at least half of every test's inputs to get there.
"""

from conftest import node_of
from fuzzing import check_all, mostly, parameter_values, Reach
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState, PointCloud2, PointField
from test_servo_node import FRAME, make_scene, motion_status, table

from visuomotor_ros.conversions import pose_from_transform, stamp_from_nanoseconds
from visuomotor_ros.core.geometry import invert_transform, random_transform, rotation_angle
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.interfaces import (features_message, PARAMETERS, STEREO_FEATURES,
                                       table_message)
from visuomotor_ros.nodes.bridge import BridgeNode, BridgeParams
from visuomotor_ros.nodes.servo import ServoNode, ServoParams
from visuomotor_ros.servo_machine import send
from visuomotor_ros.servoing import in_box

EXAMPLES = {'features': 600, 'parameters': 700, 'goal_features': 250, 'joints': 250,
            'poses': 250, 'motion_status': 250, 'servo_parameters': 150, 'bridge_goals': 600,
            'bridge_parameters': 150}
#: The control tick (which may run a full servo step) follows every TICK_EVERY-th input.
TICK_EVERY = 8
calls = {'n': 0}
TOTAL = sum(EXAMPLES.values())
assert TOTAL >= 3000
reach = {name: Reach(name) for name in EXAMPLES}

#: Counters of refused tables and stamps (the servo's status keys).
TABLE_REFUSALS = ('messages_wrong_frame', 'messages_future_stamp', 'messages_stale',
                  'messages_out_of_order')
BRIDGE_REFUSALS = ('goals_invalid', 'goals_wrong_frame', 'goals_stale', 'goals_future_stamp',
                   'goals_out_of_order', 'goals_outside_workspace', 'goals_unreachable')


def fuzz(name):
    """Return the hypothesis settings of fuzz test ``name`` (seeded, no database)."""
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True,
                    database=None, suppress_health_check=list(HealthCheck))


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
pixels = st.one_of(st.floats(-50.0, 700.0), floats)
frames = mostly(st.just(FRAME), st.text(max_size=8), 9)
#: Stamp offsets from the node's clock (ns): mostly fresh (up to 1 ms ahead, so accepted
#: stamps stay in order), else stale, far ahead or older than the last one.
offsets = mostly(st.integers(0, 1_000_000), st.one_of(
    st.integers(-300_000_000, -1), st.integers(-10 ** 11, -600_000_000),
    st.integers(600_000_000, 10 ** 11)))


@pytest.fixture(scope='module')
def servos():
    _, rig, home, targets = make_scene()
    goal, _ = rig.project(home, targets)
    made = [node_of(ServoNode, mode='servo', confidence_threshold=0.0, max_translation=0.02,
                    max_rotation=0.05),
            node_of(ServoNode, mode='servo', pose_source='pose')]
    for _, node in made:
        node.tick_timer.cancel()  # ticks are called by the tests
        node.set_goal(dict(enumerate(goal)))
    rng = np.random.default_rng(5)
    poses = []  # arm configurations near the ready pose and their exact parameters
    for scale in (0.0, 0.01, 0.01, 0.03, 0.05, 0.05):
        q = np.array(WAM_READY) + rng.normal(scale=scale, size=7)
        poses.append((q, table(rig, forward_kinematics(q), targets)))
    yield made[0][1], made[1][1], poses
    for context, node in made:
        node.destroy_node()
        rclpy.shutdown(context=context)


@pytest.fixture(scope='module')
def bridge():
    context, node = node_of(BridgeNode, width=48, height=32, left_focal_length=40.0,
                            right_focal_length=40.0)
    node.timer.cancel()
    for _ in range(3):
        node._on_tick()
    yield node
    node.destroy_node()
    rclpy.shutdown(context=context)


def tick(node):
    """Run the node's control tick after every :data:`TICK_EVERY`-th input."""
    calls['n'] += 1
    if calls['n'] % TICK_EVERY == 0:
        node._on_tick()


def counts(node):
    return dict(node.counters())


def now_ns(node):
    return node.get_clock().now().nanoseconds


def stamp_near(node, offset):
    return stamp_from_nanoseconds(max(0, now_ns(node) + offset))


# -- tables ----------------------------------------------------------------------------------

@st.composite
def raw_tables(draw, names):
    """Draw a PointCloud2 of any layout: fields named like the table's or not, any sizes."""
    message = PointCloud2()
    chosen = draw(st.lists(st.sampled_from(list(names) + ['x', 'id ']), max_size=8))
    message.fields = [PointField(name=name, offset=draw(st.integers(0, 80)),
                                 datatype=draw(st.integers(0, 9)), count=draw(st.integers(0, 2)))
                      for name in chosen]
    message.width = draw(st.integers(0, 6))
    message.height = draw(st.integers(0, 2))
    message.point_step = draw(st.integers(0, 90))
    message.is_bigendian = draw(st.booleans())
    size = draw(st.one_of(st.just(message.width * message.point_step), st.integers(0, 400)))
    message.data = draw(st.binary(min_size=size, max_size=size))
    return message


@st.composite
def feature_tables(draw, valid=None):
    """Draw a STEREO_FEATURES table: distinct ids, coordinates plausible or wild; or any layout."""
    if draw(st.sampled_from([False] * 9 + [True])):
        return draw(raw_tables(STEREO_FEATURES))
    ids = draw(st.lists(st.integers(0, 2 ** 32 - 1), unique=True, max_size=7))
    coordinates = draw(mostly(st.just(st.floats(0.0, 479.0)), st.just(pixels)))
    values = [[draw(coordinates) for _ in range(4)] for _ in ids]
    return table_message(STEREO_FEATURES, ids, np.array(values).reshape(len(ids), 4))


@st.composite
def parameter_tables(draw, scene):
    """Draw a PARAMETERS table near the true parameters of a random pose, with wild entries."""
    if draw(st.sampled_from([False] * 9 + [True])):
        return draw(raw_tables(PARAMETERS)), None
    q, params = draw(st.sampled_from(scene))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    confidence = draw(st.floats(0.0, 1.0))
    params = {i: (state, confidence, theta) for i, (state, _, theta) in params.items()}
    ids = sorted(draw(st.sets(st.sampled_from(sorted(params)), max_size=5)))
    rows = np.array([np.concatenate([params[i][0], [params[i][1], 8, 8, 0.1, 0.1],
                                     params[i][2][0], params[i][2][1]]) for i in ids])
    rows = rows.reshape(len(ids), len(PARAMETERS) - 1)
    rows[:, 9:] *= 1.0 + draw(st.sampled_from([0.0, 0.01, 0.5])) * rng.normal(
        size=rows[:, 9:].shape)
    for _ in range(draw(st.sampled_from([0] * 6 + [1, 2, 3]))):  # a few wild entries anywhere
        if len(ids):
            rows[draw(st.integers(0, len(ids) - 1)), draw(st.integers(0, 80))] = draw(floats)
    return table_message(PARAMETERS, ids, rows), q


def assert_sent_goal_is_safe(node, pose):
    """Assert the last goal the servo sent lies in the box, within the step limits of ``pose``."""
    p = node.params
    goal = node.sent_goal
    assert in_box(goal[:3, 3], p.workspace_min, p.workspace_max)
    D = invert_transform(pose) @ goal
    assert np.linalg.norm(D[:3, 3]) <= p.max_translation + 1e-9
    assert rotation_angle(D[:3, :3]) <= p.max_rotation + 1e-9


def ready_for_a_step(node):
    """Report the motion in flight reached, as the bridge would."""
    if node.motion is not None:
        node._on_motion_status(motion_status('reached', node.motion[0]))


@fuzz('features')
@given(table=feature_tables(), frame=frames, offset=offsets)
def test_servo_features_are_taken_or_counted(servos, table, frame, offset):
    servo = servos[0]
    reach['features'].generated()
    table.header.frame_id = frame
    table.header.stamp = stamp_near(servo, offset)
    before, old = counts(servo), servo.features
    servo._on_features(table)
    after = counts(servo)
    refused = sum(after[k] - before[k] for k in TABLE_REFUSALS + ('features_rejected',))
    taken = servo.features is not old
    assert refused + taken == 1, (before, after)
    if taken:
        reach['features'].reached()
        stamp, features = servo.features
        values = np.array(list(features.values())).reshape(-1, 4)
        assert np.all(np.isfinite(values)) and np.all(values >= -0.5)
        assert np.all(values[:, 0::2] <= 639.5) and np.all(values[:, 1::2] <= 479.5)
    tick(servo)


@fuzz('parameters')
@given(data=st.data(), frame=frames, offset=offsets)
def test_servo_parameters_are_taken_or_counted_and_goals_stay_safe(servos, data, frame, offset):
    servo, _, scene = servos
    reach['parameters'].generated()
    message, q = data.draw(parameter_tables(scene))
    ready_for_a_step(servo)
    stamp = stamp_near(servo, offset if data.draw(st.booleans()) else 0)
    message.header.stamp, message.header.frame_id = stamp, frame
    if q is not None:  # the hand pose and features of the same stamp, as the graph has them
        joints = JointState(name=list(WAM_DH.names), position=[float(v) for v in q])
        joints.header.stamp = stamp
        servo.poses._on_joints(joints)
    features = features_message({0: [300.0, 200.0, 280.0, 200.0]}, stamp, FRAME)
    servo._on_features(features)
    before, old, sent = counts(servo), servo.parameters, servo.last_goal_ns
    servo._on_parameters(message)
    after = counts(servo)
    refused = sum(after[k] - before[k] for k in TABLE_REFUSALS + ('parameter_tables_rejected',))
    assert refused + (servo.parameters is not old) == 1, (before, after)
    if servo.parameters is not old:
        reach['parameters'].reached()
    if servo.last_goal_ns != sent:  # the parameters' callback decided a step at once
        pose, status = servo.poses.lookup(servo.parameters[0])
        assert status == 'ok'
        assert_sent_goal_is_safe(servo, pose)


@fuzz('goal_features')
@given(table=feature_tables(), frame=frames)
def test_servo_goal_features_are_taken_or_counted(servos, table, frame):
    servo = servos[1]
    reach['goal_features'].generated()
    table.header.frame_id = frame
    before, old = counts(servo), servo.goal
    servo._on_goal_features(table)
    after = counts(servo)
    refused = sum(after[k] - before[k] for k in ('messages_wrong_frame', 'goal_features_rejected'))
    assert refused + (servo.goal is not old) == 1
    if servo.goal is not old:
        reach['goal_features'].reached()
    values = np.array(list(servo.goal.values())).reshape(-1, 4)
    assert len(values) and np.all(np.isfinite(values))
    tick(servo)


joint_names = mostly(st.just(list(WAM_DH.names)), st.lists(
    st.sampled_from(list(WAM_DH.names) + ['other']), max_size=9))
joint_positions = mostly(st.tuples(*(st.floats(lo, hi) for lo, hi in zip(
    WAM_DH.lower, WAM_DH.upper))).map(list), st.lists(floats, max_size=9))


@fuzz('joints')
@given(names=joint_names, positions=joint_positions, offset=offsets)
def test_servo_joint_states_are_taken_or_counted(servos, names, positions, offset):
    servo = servos[0]
    reach['joints'].generated()
    message = JointState(name=names, position=positions)
    message.header.stamp = stamp_near(servo, offset)
    before, held = counts(servo)['poses_rejected'], dict(servo.poses.poses)
    servo.poses._on_joints(message)
    refused = counts(servo)['poses_rejected'] - before
    assert refused in (0, 1) and (refused == 1) == (servo.poses.poses == held)
    if not refused:
        reach['joints'].reached()
    assert all(np.all(np.isfinite(E)) for E in servo.poses.poses.values())
    assert len(servo.poses.poses) <= servo.params.pose_buffer


@st.composite
def pose_messages(draw):
    message = PoseStamped()
    message.header.frame_id = draw(mostly(st.just('base_link'), st.text(max_size=6), 9))
    position = message.pose.position
    coordinate = draw(mostly(st.just(st.floats(-2, 2)), st.just(floats), 9))
    position.x, position.y, position.z = (draw(coordinate) for _ in range(3))
    q = draw(mostly(st.lists(st.floats(0.1, 1), min_size=4, max_size=4).map(
        lambda v: list(np.asarray(v) / np.linalg.norm(v))),
        st.lists(floats, min_size=4, max_size=4)))
    o = message.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return message


@fuzz('poses')
@given(message=pose_messages(), offset=offsets)
def test_servo_hand_poses_are_taken_or_counted(servos, message, offset):
    servo = servos[1]
    reach['poses'].generated()
    message.header.stamp = stamp_near(servo, offset)
    before, held = counts(servo)['poses_rejected'], dict(servo.poses.poses)
    servo.poses._on_pose(message)
    refused = counts(servo)['poses_rejected'] - before
    assert refused in (0, 1) and (refused == 1) == (servo.poses.poses == held)
    if not refused:
        reach['poses'].reached()
    for E in servo.poses.poses.values():
        np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-6)
    tick(servo)


@fuzz('motion_status')
@given(state=st.sampled_from(['reached', 'unreachable', 'rejected', 'preempted', 'moving',
                              'idle', '', 'bogus']),
       own=st.booleans(), extra=st.lists(st.tuples(st.text(max_size=5), st.text(max_size=5)),
                                         max_size=3))
def test_servo_motion_statuses_never_break_it(servos, state, own, extra):
    servo = servos[1]
    reach['motion_status'].generated()
    if servo.motion is None:
        servo.state, _ = send(servo.state, np.eye(4), 'servo', now_ns(servo))
    key = servo.motion[0] if own else '1.000000000'
    message = motion_status(state, key)
    message.values += [KeyValue(key=k, value=v) for k, v in extra]
    failures = servo.failures
    servo._on_motion_status(message)
    if not any(k in ('state', 'goal_stamp') for k, _ in extra):  # else the extra keys win
        reach['motion_status'].reached()
        ended = own and state in ('reached', 'unreachable', 'rejected', 'preempted')
        assert (servo.motion is None) == ended
        expected = {'reached': 0, 'unreachable': failures + 1, 'rejected': failures + 1}
        assert servo.failures == (expected.get(state, failures) if ended else failures)
    tick(servo)
    assert isinstance(servo.status(), DiagnosticStatus)


def change_parameter(node, name, value):
    """Set one parameter; assert it is applied or refused with a reason and counted once."""
    before, old = counts(node)['parameters_refused'], node.params
    result = node.set_parameters([Parameter(name, value=value)])[0]
    refused = counts(node)['parameters_refused'] - before
    assert refused == (not result.successful)
    if result.successful:
        expected = tuple(value) if isinstance(value, list) else value
        assert getattr(node.params, name) == expected
    else:
        assert node.params == old and result.reason
    return result.successful


LIVE_SERVO = ['mode', 'tolerance', 'confidence_threshold', 'min_targets', 'feature_timeout',
              'max_translation', 'max_rotation', 'workspace_min', 'workspace_max', 'loss',
              'robust_scale', 'motion_timeout', 'retry_backoff', 'settle_time',
              'explore_dwell', 'control_period', 'image_width']
values = st.one_of(floats, st.integers(-10, 10 ** 4), st.text(max_size=6), st.booleans(),
                   st.lists(st.floats(-2, 2), max_size=4), st.sampled_from(
                       ['idle', 'servo', 'huber', 'cauchy']))


@fuzz('servo_parameters')
@given(data=st.data(), name=st.sampled_from(LIVE_SERVO))
def test_servo_parameter_changes_are_applied_or_counted(servos, data, name):
    value = data.draw(parameter_values(ServoParams, name, values))
    servo = servos[0]
    reach['servo_parameters'].generated()
    if change_parameter(servo, name, value):
        reach['servo_parameters'].reached()
    tick(servo)
    if servo.params.mode != 'servo':
        servo.set_parameters([Parameter('mode', value='servo')])


# -- the bridge ------------------------------------------------------------------------------

@st.composite
def bridge_goals(draw, bridge):
    E = bridge.world.hand_pose()
    kind = draw(st.sampled_from([0] * 8 + [1, 2]))
    if kind == 0:  # a small move of the hand: executable
        rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
        message = PoseStamped()
        message.pose = pose_from_transform(E @ random_transform(rng, 0.1, 0.03))
    else:
        message = draw(pose_messages())
    message.header.frame_id = draw(mostly(st.just('base_link'), st.text(max_size=6), 9))
    offset = draw(mostly(st.integers(0, 50_000_000), offsets))
    stamp = max(0, bridge.world.time_ns + offset)
    if 0 <= offset <= 50_000_000:
        # A fresh stamp is newer than the last accepted goal (the world's clock stands
        # still here, so a fresh stamp would otherwise often be out of order).
        stamp = max(stamp, bridge._last_goal_ns + 1)
    message.header.stamp = stamp_from_nanoseconds(stamp)
    return message


@fuzz('bridge_goals')
@given(data=st.data())
def test_bridge_goals_are_executed_or_counted(bridge, data):
    reach['bridge_goals'].generated()
    message = data.draw(bridge_goals(bridge))
    before, received = counts(bridge), bridge.log.counts.get('goals_received', 0)
    last = bridge._last_goal_ns
    bridge._on_goal(message)
    after = counts(bridge)
    refused = sum(after[k] - before[k] for k in BRIDGE_REFUSALS)
    assert after['goals_received'] == received + 1
    accepted = bridge._last_goal_ns != last
    assert refused + (accepted and bridge.world.status.state == 'moving') == 1, (before, after)
    if accepted:
        reach['bridge_goals'].reached()
        p = bridge.params
        assert message.header.frame_id == p.base_frame
        assert abs(bridge.world.time_ns - bridge._last_goal_ns) <= p.max_goal_age * 1e9
        position = message.pose.position
        assert in_box((position.x, position.y, position.z), p.workspace_min, p.workspace_max)
    bridge._on_tick()
    q = bridge.world.joint_positions
    assert np.all(q >= np.array(WAM_DH.lower) - 1e-12) and np.all(
        q <= np.array(WAM_DH.upper) + 1e-12)


LIVE_BRIDGE = ['real_time_factor', 'left_focal_length', 'noise_std', 'grasp_pan',
               'grasp_tilt', 'grasp_offset', 'workspace_min', 'workspace_max', 'max_goal_age',
               'camera_rate', 'width']


@fuzz('bridge_parameters')
@given(data=st.data(), name=st.sampled_from(LIVE_BRIDGE))
def test_bridge_parameter_changes_are_applied_or_counted(bridge, data, name):
    value = data.draw(parameter_values(BridgeParams, name, values))
    if name == 'real_time_factor' and isinstance(value, float) and 0.0 < value < 1e-3:
        value = 0.0   # a known crash, kept out of the fuzzing: see the xfail test below
    old = bridge.params
    reach['bridge_parameters'].generated()
    if change_parameter(bridge, name, value):
        reach['bridge_parameters'].reached()
        # Put the world back to a usable state for the goals that follow.
        bridge.set_parameters([Parameter(name, value=getattr(old, name) if not isinstance(
            getattr(old, name), tuple) else list(getattr(old, name)))])
    bridge._on_tick()


@pytest.mark.xfail(strict=True, raises=TypeError, reason='bridge bug found by this fuzzing: a '
                   'tiny real_time_factor (in its range 0..20) makes a timer period beyond '
                   'int64 and the post-set callback raises TypeError')
def test_bridge_takes_a_tiny_real_time_factor(bridge):
    change_parameter(bridge, 'real_time_factor', 1e-300)


def test_every_fuzz_test_reached_its_property_with_half_of_its_inputs():
    """Of the tests above run in this session: >= 50 % of the inputs were taken and checked."""
    print('fuzzed servo and bridge inputs: %d in all' % check_all(reach.values()))
