"""Bad input into the servo and the bridge: each refused, logged (rate-limited) and counted.

Every case feeds one bad message (or parameter change) to a node built
in-process, asserts that the specific counter of the node's status
(``servo/status`` values, the bridge's ``/diagnostics``) went up by one, that
the node is still up, and that it then acts on good input: the servo sends a
goal for a good frame, the bridge starts a motion for a good goal. The servo
runs on simulated time driven by a test /clock, so stamps are exact.
"""

import math

from conftest import refusal_at_start
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
import rclpy
from sensor_msgs.msg import JointState, PointCloud2, PointField
from test_servo_node import (FRAME, Harness, make_scene, motion_status,
                             parameters_table_message, Q_AWAY, T0, table)

from visuomotor_ros.conversions import pose_stamped_from_transform, stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import forward_kinematics
from visuomotor_ros.interfaces import features_message, STEREO_FEATURES, table_message
from visuomotor_ros.nodes.bridge import BridgeNode
from visuomotor_ros.nodes.servo import ServoNode

NAN, INF = float('nan'), float('inf')


@pytest.fixture(scope='module')
def scene():
    return make_scene()


@pytest.fixture(scope='module')
def servo(scene):
    h = Harness(scene, mode='servo', control_period=1.0)
    h.set_time(T0)
    h.goal_view()
    yield h
    h.close()


@pytest.fixture(scope='module')
def pose_servo(scene):
    h = Harness(scene, mode='servo', control_period=1.0, pose_source='pose')
    h.set_time(T0)
    h.goal_view()
    yield h
    h.close()


def pose_message(q, stamp_ns, frame='base_link'):
    return pose_stamped_from_transform(forward_kinematics(q), stamp_from_nanoseconds(stamp_ns),
                                       frame)


def acts(h):
    """Assert the servo sends a goal for a good frame (after reporting the last one reached)."""
    if h.node.motion is not None:
        h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
    h.advance(0.02, step=0.02)
    sent = h.node.last_goal_ns
    if h.node.params.pose_source == 'pose':
        h.node.poses._on_pose(pose_message(Q_AWAY, h.time_ns))
        _, features, parameters = h.frame(Q_AWAY)
        h.node._on_features(features)
        h.node._on_parameters(parameters)
    else:
        h.feed(Q_AWAY)
    assert h.node.motion is not None and h.node.motion[2] == 'servo', h.values()
    assert h.node.last_goal_ns > sent
    assert h.spin(lambda: h.node.last_goal_ns in h.goal_stamps()), 'the goal went out'


def duplicate_ids(message):
    """Return ``message`` (a table of >= 2 rows) with its second row's id set to the first's."""
    data = np.frombuffer(bytes(message.data), dtype=np.uint8).copy().reshape(
        message.width, message.point_step)
    data[1, 0:4] = data[0, 0:4]
    message.data = data.tobytes()
    return message


def wrong_layout(message):
    message.fields[1].datatype = PointField.FLOAT32
    return message


def bad_size(message):
    message.point_step += 4
    return message


def features_of(h, stamp_ns=None, frame=FRAME, edit=None):
    _, features, _ = h.frame(Q_AWAY, stamp_ns)
    features.header.frame_id = frame
    return edit(features) if edit else features


def parameters_of(h, stamp_ns=None, frame=FRAME, edit=None):
    _, _, parameters = h.frame(Q_AWAY, stamp_ns)
    parameters.header.frame_id = frame
    return edit(parameters) if edit else parameters


def features_with(values, stamp_ns, frame=FRAME):
    ids = list(range(len(values)))
    return table_message(STEREO_FEATURES, ids, values, stamp_from_nanoseconds(stamp_ns), frame)


def parameters_with(h, column, value):
    """Return this frame's parameters with one column of the first row set to ``value``."""
    _, rig, _, targets = h.scene
    params = table(rig, forward_kinematics(Q_AWAY), targets)
    state, confidence, theta = params[0]
    if column == 'state':
        state = state.copy()
        state[1] = value
    elif column == 'confidence':
        confidence = value
    else:
        theta = theta.copy()
        theta[1, 5] = value
    params[0] = (state, confidence, theta)
    return parameters_table_message(params, stamp_from_nanoseconds(h.time_ns))


GOOD = [300.0, 200.0, 280.0, 200.0]

SERVO_CASES = {
    # name: (callback, message factory (harness -> message), counter)
    'features NaN': ('_on_features', lambda h: features_with(
        [[NAN, 1, 2, 3], GOOD, GOOD], h.time_ns), 'features_rejected'),
    'features Inf': ('_on_features', lambda h: features_with(
        [[1, INF, 2, 3], GOOD, GOOD], h.time_ns), 'features_rejected'),
    'features outside the image': ('_on_features', lambda h: features_with(
        [[700.0, 10, 20, 30], GOOD], h.time_ns), 'features_rejected'),
    'features negative coordinate': ('_on_features', lambda h: features_with(
        [[-3.0, 10, 20, 30], GOOD], h.time_ns), 'features_rejected'),
    'features duplicate ids': ('_on_features', lambda h: features_of(h, edit=duplicate_ids),
                               'features_rejected'),
    'features empty message': ('_on_features', lambda h: PointCloud2(),
                               'features_rejected'),
    'features malformed layout': ('_on_features', lambda h: features_of(h, edit=wrong_layout),
                                  'features_rejected'),
    'features data size': ('_on_features', lambda h: features_of(h, edit=bad_size),
                           'features_rejected'),
    'features no target': ('_on_features', lambda h: features_message(
        {}, stamp_from_nanoseconds(h.time_ns), FRAME), 'features_empty'),
    'features wrong frame': ('_on_features', lambda h: features_of(h, frame='right_camera'),
                             'messages_wrong_frame'),
    'features stale': ('_on_features', lambda h: features_of(h, h.time_ns - 600_000_000),
                       'messages_stale'),
    'features from the future': ('_on_features', lambda h: features_of(
        h, h.time_ns + 600_000_000), 'messages_future_stamp'),
    'parameters NaN state': ('_on_parameters', lambda h: parameters_with(h, 'state', NAN),
                             'parameter_tables_rejected'),
    'parameters state outside the image': ('_on_parameters', lambda h: parameters_with(
        h, 'state', 1e4), 'parameter_tables_rejected'),
    'parameters NaN confidence': ('_on_parameters', lambda h: parameters_with(
        h, 'confidence', NAN), 'parameter_tables_rejected'),
    'parameters confidence above 1': ('_on_parameters', lambda h: parameters_with(
        h, 'confidence', 1.5), 'parameter_tables_rejected'),
    'parameters Inf theta': ('_on_parameters', lambda h: parameters_with(h, 'theta', INF),
                             'parameter_tables_rejected'),
    'parameters duplicate ids': ('_on_parameters', lambda h: parameters_of(
        h, edit=duplicate_ids), 'parameter_tables_rejected'),
    'parameters empty message': ('_on_parameters', lambda h: PointCloud2(),
                                 'parameter_tables_rejected'),
    'parameters malformed layout': ('_on_parameters', lambda h: parameters_of(
        h, edit=wrong_layout), 'parameter_tables_rejected'),
    'parameters wrong frame': ('_on_parameters', lambda h: parameters_of(h, frame='world'),
                               'messages_wrong_frame'),
    'parameters stale': ('_on_parameters', lambda h: parameters_of(h, h.time_ns - 10 ** 9),
                         'messages_stale'),
    'parameters from the future': ('_on_parameters', lambda h: parameters_of(
        h, h.time_ns + 10 ** 9), 'messages_future_stamp'),
    'goal features NaN': ('_on_goal_features', lambda h: features_with(
        [[NAN, 1, 2, 3], GOOD, GOOD], h.time_ns), 'goal_features_rejected'),
    'goal features outside the image': ('_on_goal_features', lambda h: features_with(
        [[10, 10, 20, 500.0], GOOD, GOOD], h.time_ns), 'goal_features_rejected'),
    'goal features duplicate ids': ('_on_goal_features', lambda h: features_of(
        h, edit=duplicate_ids), 'goal_features_rejected'),
    'goal features without targets': ('_on_goal_features', lambda h: features_message(
        {}, stamp_from_nanoseconds(h.time_ns), FRAME), 'goal_features_rejected'),
    'goal features malformed': ('_on_goal_features', lambda h: PointCloud2(),
                                'goal_features_rejected'),
    'goal features wrong frame': ('_on_goal_features', lambda h: features_of(
        h, frame='base_link'), 'messages_wrong_frame'),
}


@pytest.mark.parametrize('case', sorted(SERVO_CASES))
def test_servo_refuses_bad_tables_and_stamps(servo, case):
    callback, factory, counter = SERVO_CASES[case]
    goal = dict(servo.node.goal)
    before = servo.count(counter)
    servo.advance(0.02, step=0.02)
    getattr(servo.node, callback)(factory(servo))
    assert servo.count(counter) == before + 1, (case, servo.values())
    assert servo.node.goal.keys() == goal.keys()  # a refused goal view changes nothing
    acts(servo)


def test_servo_refuses_out_of_order_stamps(servo):
    for name, callback in (('features', '_on_features'), ('parameters', '_on_parameters')):
        servo.advance(0.1, step=0.1)
        _, features, parameters = servo.frame(Q_AWAY)
        getattr(servo.node, callback)(features if name == 'features' else parameters)
        before = servo.count('messages_out_of_order')
        _, features, parameters = servo.frame(Q_AWAY, servo.time_ns - 50_000_000)
        getattr(servo.node, callback)(features if name == 'features' else parameters)
        assert servo.count('messages_out_of_order') == before + 1
    acts(servo)


JOINT_CASES = {
    'NaN position': lambda m: m.position.__setitem__(2, NAN),
    'missing joint': lambda m: (m.name.pop(), m.position.pop()),
    'names and positions differ': lambda m: m.position.append(0.0),
}


@pytest.mark.parametrize('case', sorted(JOINT_CASES))
def test_servo_refuses_bad_joint_states(servo, case):
    servo.advance(0.02, step=0.02)
    joints, _, _ = servo.frame(Q_AWAY)
    message = JointState(header=joints.header, name=list(joints.name),
                         position=list(joints.position))
    JOINT_CASES[case](message)
    before = servo.count('poses_rejected')
    servo.node.poses._on_joints(message)
    assert servo.count('poses_rejected') == before + 1
    acts(servo)


POSE_CASES = {
    'NaN position': lambda m: setattr(m.pose.position, 'y', NAN),
    'Inf orientation': lambda m: setattr(m.pose.orientation, 'x', INF),
    'zero quaternion': lambda m: [setattr(m.pose.orientation, k, 0.0) for k in 'xyzw'],
    'non-unit quaternion': lambda m: setattr(m.pose.orientation, 'w', 2.0),
    'wrong frame': lambda m: setattr(m.header, 'frame_id', 'hand'),
}


@pytest.mark.parametrize('case', sorted(POSE_CASES))
def test_servo_refuses_bad_hand_poses(pose_servo, case):
    h = pose_servo
    h.advance(0.02, step=0.02)
    message = pose_message(Q_AWAY, h.time_ns)
    POSE_CASES[case](message)
    before = h.count('poses_rejected')
    h.node.poses._on_pose(message)
    assert h.count('poses_rejected') == before + 1
    acts(h)


def test_servo_forgets_the_old_timeline_when_the_clock_jumps_back(servo):
    acts(servo)  # a motion in flight, stamped on the old timeline
    assert servo.node.motion is not None
    before = servo.count('time_jumps')
    servo.set_time(T0 // 2)
    servo.node._on_tick()
    assert servo.count('time_jumps') == before + 1
    assert servo.node.motion is None and servo.node.features is None
    servo.advance(0.02, step=0.02)
    servo.feed(Q_AWAY)  # the new timeline's frame: acted on at once
    stamp = servo.node.last_goal_ns
    assert T0 // 2 < stamp < T0 // 2 + 10 ** 9, 'goals carry the new clock'
    assert servo.spin(lambda: stamp in servo.goal_stamps())
    servo.set_time(T0 + 10 ** 9)  # back to the module's timeline (forwards: no jump)
    assert servo.count('time_jumps') == before + 1


SERVO_PARAMETER_CASES = [
    ('out of range', [Parameter('tolerance', value=-1.0)], 'tolerance'),
    ('wrong type', [Parameter('max_translation', value='far')], 'max_translation'),
    ('not a choice', [Parameter('mode', value='dance')], 'mode'),
    ('read-only', [Parameter('control_period', value=0.1)], 'control_period'),
    ('empty box', [Parameter('workspace_min', value=[0.5, 0.0, 0.5]),
                   Parameter('workspace_max', value=[0.4, 1.0, 1.0])], 'workspace_min'),
    ('NaN corner', [Parameter('workspace_max', value=[NAN, 1.0, 1.0])], 'workspace_max'),
    ('short corner', [Parameter('workspace_max', value=[1.0, 1.0])], 'workspace_max'),
]


@pytest.mark.parametrize('case, parameters, name', SERVO_PARAMETER_CASES,
                         ids=[c[0] for c in SERVO_PARAMETER_CASES])
def test_servo_refuses_bad_parameter_changes_at_runtime(servo, case, parameters, name):
    old = getattr(servo.node.params, name)
    before = servo.count('parameters_refused')
    result = servo.node.set_parameters_atomically(parameters)
    assert not result.successful and result.reason
    assert servo.count('parameters_refused') == before + 1
    assert getattr(servo.node.params, name) == old
    acts(servo)


# -- the bridge --------------------------------------------------------------------------------

class BridgeHarness:
    """The bridge in-process (64x48 images), its tick driven by hand."""

    def __init__(self, **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        values = dict(width=64, height=48, left_focal_length=50.0, right_focal_length=50.0)
        values.update(overrides)
        self.node = BridgeNode(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in values.items()])
        self.node.timer.cancel()
        self.sign = 1.0

    def tick(self, n=1):
        for _ in range(n):
            self.node._on_tick()

    def goal(self, dz=None, stamp_ns=None, frame='base_link'):
        """Return a goal a few mm from the hand, stamped now unless ``stamp_ns``."""
        E = self.node.world.hand_pose()
        self.sign = -self.sign
        E[2, 3] += self.sign * 0.004 if dz is None else dz
        stamp = self.node.world.time_ns if stamp_ns is None else stamp_ns
        return pose_stamped_from_transform(E, stamp_from_nanoseconds(stamp), frame)

    def status(self):
        message, values = self.node._last_status
        return message, dict(values)

    def count(self, key):
        return {kv.key: int(kv.value) for kv in self.node.diagnostics().values
                if kv.key not in ('sim_time', 'motion')}[key]

    def acts(self):
        """Assert a good goal starts a motion (and is reported moving)."""
        self.tick()
        received = self.count('goals_received')
        self.node._on_goal(self.goal())
        assert self.node.world.status.state == 'moving', self.node.world.status
        assert self.status()[0] == 'moving' and self.count('goals_received') == received + 1
        self.tick(3)

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture(scope='module')
def bridge():
    b = BridgeHarness(max_goal_age=1.0)
    b.tick(45)
    yield b
    b.close()


def edit_pose(edit):
    def factory(b):
        message = b.goal()
        edit(message.pose)
        return message
    return factory


def far_goal(b, position):
    message = b.goal()
    message.pose.position.x, message.pose.position.y, message.pose.position.z = position
    return message


BRIDGE_CASES = {
    'NaN position': (edit_pose(lambda p: setattr(p.position, 'x', NAN)), 'goals_invalid',
                     'NaN'),
    'Inf orientation': (edit_pose(lambda p: setattr(p.orientation, 'z', -INF)),
                        'goals_invalid', 'NaN or Inf'),
    'zero quaternion': (edit_pose(lambda p: [setattr(p.orientation, k, 0.0) for k in 'xyzw']),
                        'goals_invalid', 'quaternion'),
    'non-unit quaternion': (edit_pose(lambda p: setattr(p.orientation, 'w', 3.0)),
                            'goals_invalid', 'unit'),
    'wrong frame': (lambda b: b.goal(frame='hand'), 'goals_wrong_frame', "'hand'"),
    'empty frame': (lambda b: b.goal(frame=''), 'goals_wrong_frame', 'expected'),
    'stale stamp': (lambda b: b.goal(stamp_ns=0), 'goals_stale', 'stale'),
    'stamp from the future': (lambda b: b.goal(stamp_ns=b.node.world.time_ns + 10 ** 10),
                              'goals_future_stamp', 'after the simulated time'),
    'out of order stamp': (lambda b: b.goal(stamp_ns=b.node._last_goal_ns),
                           'goals_out_of_order', 'out of order'),
    'outside the workspace box': (lambda b: far_goal(b, (0.6, 0.0, 0.05)),
                                  'goals_outside_workspace', 'workspace box'),
    'out of reach': (lambda b: far_goal(b, (0.95, 0.0, 0.95)), 'goals_unreachable',
                     'out of reach'),
}


@pytest.mark.parametrize('case', sorted(BRIDGE_CASES))
def test_bridge_refuses_bad_goals(bridge, case):
    factory, counter, reason = BRIDGE_CASES[case]
    bridge.acts()
    before = bridge.count(counter)
    bridge.node.world.stop()
    q = bridge.node.world.joint_positions
    bridge.node._on_goal(factory(bridge))
    assert bridge.count(counter) == before + 1
    state, values = bridge.status()
    assert state in ('rejected', 'unreachable') and reason in values['reason'], values
    bridge.tick(2)
    np.testing.assert_array_equal(bridge.node.world.joint_positions, q)  # held still
    bridge.acts()


BRIDGE_PARAMETER_CASES = [
    ('NaN grasp pan', [Parameter('grasp_pan', value=NAN)]),
    ('Inf noise', [Parameter('noise_std', value=INF)]),
    ('wrong type', [Parameter('left_focal_length', value='wide')]),
    ('grasp offset too long', [Parameter('grasp_offset', value=[0.2, 0.0, 0.0])]),
    ('grasp offset NaN', [Parameter('grasp_offset', value=[NAN, 0.0, 0.0])]),
    ('grasp offset short', [Parameter('grasp_offset', value=[0.0, 0.0])]),
    ('read-only', [Parameter('camera_rate', value=10.0)]),
    ('empty workspace', [Parameter('workspace_max', value=[0.2, 1.0, 1.0])]),
    ('NaN workspace', [Parameter('workspace_min', value=[NAN, 0.0, 0.0])]),
    ('negative goal age', [Parameter('max_goal_age', value=-1.0)]),
]


@pytest.mark.parametrize('case, parameters', BRIDGE_PARAMETER_CASES,
                         ids=[c[0] for c in BRIDGE_PARAMETER_CASES])
def test_bridge_refuses_bad_parameter_changes(bridge, case, parameters):
    old = bridge.node.params
    before = bridge.count('parameters_refused')
    results = bridge.node.set_parameters(parameters)
    assert not results[0].successful and results[0].reason
    assert bridge.count('parameters_refused') == before + 1
    assert bridge.node.params == old
    bridge.acts()


@pytest.mark.parametrize('node, overrides, error', [
    (ServoNode, {'tolerance': 0.0}, ParameterException),
    (ServoNode, {'min_targets': 'three'}, ParameterException),
    (ServoNode, {'mode': 'dance'}, ValueError),
    (ServoNode, {'workspace_min': [1.0, 0.0, 0.0], 'workspace_max': [0.5, 1.0, 1.0]},
     ValueError),
    (ServoNode, {'image_width': 4}, ParameterException),
    (BridgeNode, {'camera_rate': 0.0}, ParameterException),
    (BridgeNode, {'width': 'wide'}, ParameterException),
    (BridgeNode, {'workspace_min': [1.0, 0.0, 0.0], 'workspace_max': [0.5, 1.0, 1.0]},
     ValueError),
    (BridgeNode, {'start_configuration': [3.0, 0.6, 0.0, 1.9, 0.0, 0.0, 0.0]}, ValueError),
])
def test_nodes_refuse_bad_parameters_at_start(node, overrides, error):
    """In-process: the constructor raises, so ``run`` exits with code 2 and the reason."""
    refusal_at_start(node, overrides, error)


def test_bridge_publishes_its_counters_once_per_simulated_second(bridge):
    listener = rclpy.create_node('diagnostics_listener', context=bridge.context)
    arrays = []
    listener.create_subscription(DiagnosticArray, '/diagnostics', arrays.append, 10)
    executor = rclpy.executors.SingleThreadedExecutor(context=bridge.context)
    executor.add_node(listener)
    try:
        rate = int(bridge.node.params.camera_rate)
        for _ in range(300):
            if any('wam_sim bridge' in s.name for a in arrays for s in a.status):
                break
            bridge.tick(rate // 4)
            executor.spin_once(timeout_sec=0.02)
        status = [s for a in arrays for s in a.status if 'wam_sim bridge' in s.name][-1]
        values = {kv.key: kv.value for kv in status.values}
        assert int(values['goals_received']) >= 1 and 'goals_stale' in values
        assert math.isfinite(float(values['sim_time']))
    finally:
        executor.shutdown()
        listener.destroy_node()


def test_refused_goal_leaves_no_trace_in_the_goal_order(bridge):
    """A refused goal's stamp does not count as accepted: the next fresh goal is taken."""
    bridge.tick()
    last = bridge.node._last_goal_ns
    bridge.node._on_goal(far_goal(bridge, (0.6, 0.0, 0.0)))
    assert bridge.node._last_goal_ns == last
    bridge.acts()
