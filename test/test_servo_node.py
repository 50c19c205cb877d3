"""The servo's logic (visuomotor_ros.servoing) and the servo node in-process.

The control step is checked against the synthetic rig's exact parameters:
with them one step of Sec. VI lands on the goal; the holds (confidence,
too few targets, stale features) and the step limits are checked directly.
"""

import time

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
from visuomotor_ros.core.geometry import (invert_transform, random_transform, rotation_angle,
                                          rotation_from_rotvec, transform_from)
from visuomotor_ros.core.kinematics import WAM_DH, WAM_READY
from visuomotor_ros.interfaces import features_message, PARAMETERS, table_message
from visuomotor_ros.nodes.servo import parameters_from_message, ServoNode, ServoParams
from visuomotor_ros.nodes.common import check_value
from visuomotor_ros.servoing import Explorer, image_error, limit_motion, servo_step


@pytest.fixture
def scene():
    rng = np.random.default_rng(21)
    rig = synthetic.SyntheticRig()
    home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, home, rig, n=5)
    return rng, rig, home, targets


def table(rig, pose, targets, confidence=0.9):
    states, _ = rig.project(pose, targets)
    return {i: (states[i], confidence, rig.true_parameters(pose, targets[i]))
            for i in range(len(targets))}


def test_one_step_with_exact_parameters_reaches_the_goal(scene):
    rng, rig, home, targets = scene
    goal_states, _ = rig.project(home, targets)
    goal = {i: s for i, s in enumerate(goal_states)}
    pose = home @ random_transform(rng, 0.1, 0.03)
    step = servo_step(pose, table(rig, pose, targets), goal, 0.01, 0.5, 1.0, 1.0)
    assert step.hold == '' and step.scale == 1.0 and step.targets == 5
    D = invert_transform(home) @ step.goal_pose
    assert np.linalg.norm(D[:3, 3]) < 1e-6 and rotation_angle(D[:3, :3]) < 1e-6
    at_goal = servo_step(home, table(rig, home, targets), goal, 0.01, 0.5, 1.0, 1.0)
    assert at_goal.hold == 'converged' and at_goal.error < 1e-9


def test_holds_low_confidence_too_few_targets_and_limits_steps(scene):
    rng, rig, home, targets = scene
    goal_states, _ = rig.project(home, targets)
    goal = {i: s for i, s in enumerate(goal_states)}
    pose = home @ transform_from(rotation_from_rotvec([0.0, 0.2, 0.0]), [0.05, 0.0, 0.0])
    params = table(rig, pose, targets, confidence=0.01)
    assert servo_step(pose, params, goal, 0.1, 0.05, 1.0, 1.0).hold == 'low_confidence'
    few = {i: params[i] for i in (0, 1)}
    assert servo_step(pose, few, goal, 0.1, 0.0, 1.0, 1.0).hold == 'too_few_targets'
    step = servo_step(pose, table(rig, pose, targets), goal, 0.1, 0.5, 0.01, 0.05)
    D = invert_transform(pose) @ step.goal_pose
    assert np.linalg.norm(D[:3, 3]) <= 0.01 + 1e-9 and rotation_angle(D[:3, :3]) <= 0.05 + 1e-9
    assert step.scale < 1.0
    flat = {i: (params[i][0], 0.9, np.zeros((2, 36))) for i in params}
    assert servo_step(pose, flat, goal, 0.1, 0.5, 1.0, 1.0).hold == 'degenerate'


def test_limit_motion_keeps_direction_and_refuses_bad_limits():
    D = transform_from(rotation_from_rotvec([0.4, 0.0, 0.0]), [0.0, 0.2, 0.0])
    limited, scale = limit_motion(D, 0.05, 1.0)
    assert scale == pytest.approx(0.25)
    assert np.allclose(limited[:3, 3], [0.0, 0.05, 0.0])
    assert rotation_angle(limited[:3, :3]) == pytest.approx(0.1)
    assert limit_motion(np.eye(4), 0.1, 0.1)[1] == 1.0
    with pytest.raises(ValueError, match='positive'):
        limit_motion(D, 0.0, 0.1)
    assert np.isnan(image_error({0: np.zeros(4)}, {1: np.zeros(4)})[0])
    assert image_error({0: np.ones(4)}, {0: np.zeros(4), 1: np.zeros(4)}) == (1.0, [0])


def test_explorer_alternates_home_within_limits_and_shrinks_on_rejection():
    home = synthetic.home_pose()
    first = Explorer(home, 0.3, 0.1, seed=5)
    goals = [first.next_goal() for _ in range(20)]
    again = Explorer(home, 0.3, 0.1, seed=5)
    assert all(np.array_equal(a, again.next_goal()) for a in goals), 'seeded'
    for k, goal in enumerate(goals):
        D = invert_transform(home) @ goal
        if k % 2 == 0:
            assert np.allclose(D, np.eye(4))
        else:
            assert np.linalg.norm(D[:3, 3]) <= 0.1 + 1e-12
            assert rotation_angle(D[:3, :3]) <= 0.3 + 1e-12
    first.report(False)
    assert first.rejected == 1 and first.size == pytest.approx(0.8)


def test_parameter_spec_refuses_out_of_range_values():
    by_name = {f.name: f for f in ServoParams.__dataclass_fields__.values()}
    assert 'must be in' in check_value(by_name['tolerance'], -1.0)
    assert 'one of' in check_value(by_name['mode'], 'dance')
    assert check_value(by_name['mode'], 'servo') == ''
    assert check_value(by_name['home_pose'], (1.0, 2.0))


class Harness:
    """A servo node in-process, with a driver node publishing its inputs."""

    def __init__(self, **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = ServoNode(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.driver = rclpy.create_node('driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self.goals, self.statuses = [], []
        self.driver.create_subscription(PoseStamped, 'goal_pose', self.goals.append, 10)
        self.driver.create_subscription(DiagnosticStatus, 'servo/status', self.statuses.append,
                                        10)
        self.pubs = {name: self.driver.create_publisher(kind, topic, 10) for name, kind, topic in (
            ('features', type(features_message({})), 'features'),
            ('parameters', type(features_message({})), 'visuomotor/parameters'),
            ('joints', type(joint_state_from_positions(['a'], [0.0])), 'joint_states'))}

    def spin(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.driver.destroy_node()
        rclpy.shutdown(context=self.context)


def test_node_servos_on_fresh_inputs_and_holds_on_stale_ones(scene):
    rng, rig, home, targets = scene
    h = Harness(mode='servo', feature_timeout=0.5)
    try:
        goal_states, _ = rig.project(home, targets)
        h.node.set_goal({i: s for i, s in enumerate(goal_states)})
        q = np.array(WAM_READY) + 0.02
        from visuomotor_ros.core.kinematics import forward_kinematics
        pose = forward_kinematics(q)
        params = table(rig, pose, targets)
        ids = sorted(params)
        rows = [np.concatenate([params[i][0], [params[i][1], 8, 8, 0.1, 0.1],
                                params[i][2][0], params[i][2][1]]) for i in ids]
        now = h.node.get_clock().now().nanoseconds
        stamp = stamp_from_nanoseconds(now)
        message = table_message(PARAMETERS, ids, rows, stamp)
        assert set(parameters_from_message(message)) == set(ids)
        h.pubs['joints'].publish(joint_state_from_positions(WAM_DH.names, q, stamp=stamp))
        h.pubs['features'].publish(features_message({i: params[i][0] for i in ids}, stamp))
        h.pubs['parameters'].publish(message)
        assert h.spin(lambda: h.goals), 'a goal was sent'
        assert h.goals[0].header.frame_id == 'base_link'
        # The motion is never reported done: after the timeout the inputs are stale.
        h.node.set_parameters([Parameter('motion_timeout', value=0.1)])
        assert h.spin(lambda: h.statuses and {kv.key: kv.value for kv in h.statuses[-1].values}
                      .get('hold') == 'stale_features')
        assert len(h.goals) == 1, 'no command on stale features'
    finally:
        h.close()
