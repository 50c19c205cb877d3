"""Safety limits on motion: per-step limits, the workspace box, joint limits, the confidence gate.

Which limit clamps and which refuses:

- per-step translation / rotation (servo ``max_translation``, ``max_rotation``):
  clamped, the step scaled down along its direction;
- workspace box (servo ``workspace_min/max``): servo goals clamped into it,
  exploration goals outside it refused (the next one is drawn); bridge
  ``workspace_min/max``: refused, motion_status 'rejected' with the reason;
- joint limits (the bridge's IK): a goal needing a joint beyond its limit is
  refused as 'unreachable';
- confidence (servo ``confidence_threshold``): targets below it are not used,
  and with fewer than ``min_targets`` left nothing is sent (hold ``low_confidence``).
"""

import numpy as np
import pytest
from rclpy.parameter import Parameter
from test_bad_input_servo_bridge import BridgeHarness
from test_servo_node import (FRAME, Harness, make_scene, motion_status,
                             parameters_table_message, Q_AWAY, T0, table)

from visuomotor_ros.conversions import (pose_stamped_from_transform, stamp_from_nanoseconds,
                                        transform_from_pose_stamped)
from visuomotor_ros.core.geometry import (invert_transform, random_transform, rotation_angle,
                                          transform_from)
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.interfaces import (features_message, PARAMETERS, parameters_from_message,
                                       table_message)
from visuomotor_ros.nodes.learner import parameter_rows
from visuomotor_ros.nodes.servo import EXPLORE_DRAWS
from visuomotor_ros.servoing import clamp_to_workspace, in_box, servo_step
from visuomotor_ros.simulation import CameraSpec, solve_ik, WamWorld, WorldConfig


@pytest.fixture
def scene():
    return make_scene()


def feed_pose(h, pose, confidence=0.9):
    """Feed a frame of the synthetic targets seen from hand ``pose`` (pose_source 'pose')."""
    _, rig, _, targets = h.scene
    stamp = stamp_from_nanoseconds(h.time_ns)
    params = table(rig, pose, targets, confidence)
    h.node.poses._on_pose(pose_stamped_from_transform(pose, stamp, 'base_link'))
    h.node._on_features(features_message({i: params[i][0] for i in params}, stamp, FRAME))
    h.node._on_parameters(parameters_table_message(params, stamp))


def sent_goal(h):
    """Return the goal (4, 4) the servo sent last, or None."""
    if not h.spin(lambda: h.node.last_goal_ns in h.goal_stamps(), 5.0):
        return None
    return transform_from_pose_stamped(h.goals[h.goal_stamps().index(h.node.last_goal_ns)])


def test_servo_steps_are_clamped_to_the_step_limits(scene):
    h = Harness(scene, mode='servo', control_period=1.0, pose_source='pose',
                max_translation=0.01, max_rotation=0.02)
    try:
        h.set_time(T0)
        home = h.goal_view()
        assert home
        _, _, home_pose, _ = scene
        pose = home_pose @ transform_from(np.eye(3), [0.05, -0.03, 0.02]) @ random_transform(
            np.random.default_rng(4), 0.2, 0.0)
        feed_pose(h, pose)
        goal = sent_goal(h)
        D = invert_transform(pose) @ goal
        print('\nstep: %.4f m, %.4f rad (limits 0.01 m, 0.02 rad); scale %s'
              % (np.linalg.norm(D[:3, 3]), rotation_angle(D[:3, :3]), h.values()['step_scale']))
        assert np.linalg.norm(D[:3, 3]) <= 0.01 + 1e-9 and rotation_angle(D[:3, :3]) <= 0.02 + 1e-9
        assert float(h.values()['step_scale']) < 1.0
    finally:
        h.close()


def test_servo_clamps_goals_into_the_workspace_and_holds_at_its_boundary(scene):
    _, _, home, _ = scene
    away = home.copy()
    away[:3, 3] += [0.03, 0.0, 0.0]  # a pure translation in the base frame
    h = Harness(scene, mode='servo', control_period=1.0, pose_source='pose',
                workspace_min=[float(away[0, 3]) - 0.01, -1.0, 0.0],
                workspace_max=[2.0, 1.0, 2.0])
    try:
        h.set_time(T0)
        h.goal_view()
        feed_pose(h, away)
        goal = sent_goal(h)
        assert goal is not None and h.count('goals_clamped') == 1
        assert in_box(goal[:3, 3], h.node.params.workspace_min, h.node.params.workspace_max)
        assert goal[0, 3] == pytest.approx(away[0, 3] - 0.01)  # on the box's face
        # At the face, with the goal beyond it: no step is left, the servo holds.
        h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
        h.node.set_parameters([Parameter('workspace_min', value=[float(away[0, 3]), -1.0, 0.0])])
        h.advance(0.02, step=0.02)
        last = h.node.last_goal_ns
        feed_pose(h, away)
        assert h.node.last_goal_ns == last, 'nothing sent'
        assert h.values()['hold'] == 'workspace', (h.values(), h.node.motion, last,
                                                   h.node.motion_done, h.time_ns)
    finally:
        h.close()


def test_clamp_to_workspace_steps_into_the_box_from_outside():
    pose = transform_from(np.eye(3), [0.1, 0.0, 0.5])  # outside: x < 0.25
    goal = transform_from(np.eye(3), [0.0, 0.0, 0.5])
    clamped, flag = clamp_to_workspace(pose, goal, (0.25, -1, 0), (1, 1, 1), 0.05, 0.1)
    assert flag and clamped[0, 3] == pytest.approx(0.15)  # one 5 cm step towards the box
    inside, flag = clamp_to_workspace(goal, pose, (-1, -1, 0), (1, 1, 1), 0.05, 0.1)
    assert not flag and np.array_equal(inside, pose)


def test_exploration_goals_outside_the_workspace_are_refused(scene):
    home = forward_kinematics(WAM_READY)
    x, y, z = (float(v) for v in home[:3, 3])
    h = Harness(scene, mode='explore', control_period=1.0, explore_max_translation=0.1,
                workspace_min=[x - 0.04, y - 0.04, z - 0.04],
                workspace_max=[x + 0.04, y + 0.04, z + 0.04])
    try:
        h.set_time(T0)
        sent = []
        for _ in range(12):
            h.advance(0.02, step=0.02)
            h.feed(WAM_READY)
            h.node._on_tick()
            if h.node.motion is not None:
                sent.append(h.node.motion[0])
                h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
                h.advance(0.4, step=0.1)  # the dwell
        assert len(sent) >= 4 and h.count('goals_outside_workspace') >= 1
        assert h.spin(lambda: len(h.goals) >= len(sent))
        for message in h.goals:
            assert in_box(transform_from_pose_stamped(message)[:3, 3],
                          h.node.params.workspace_min, h.node.params.workspace_max)
        # A home outside the box: every draw refused, nothing sent.
        if h.node.motion is not None:  # a tick during the last dwell sent one more
            h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
        assert h.node.set_parameters_atomically([
            Parameter('workspace_min', value=[x + 0.2, -1.0, 0.0]),
            Parameter('workspace_max', value=[x + 0.5, 1.0, 2.0])]).successful
        refused, last = h.count('goals_outside_workspace'), h.node.last_goal_ns
        h.advance(0.5, step=0.1)
        h.feed(WAM_READY)
        h.node._on_tick()
        assert h.values()['hold'] == 'workspace'
        assert h.count('goals_outside_workspace') >= refused + EXPLORE_DRAWS
        assert h.node.motion is None and h.node.last_goal_ns == last
    finally:
        h.close()


def test_bridge_refuses_goals_outside_its_live_workspace():
    b = BridgeHarness()
    try:
        b.tick(3)
        x, y, z = b.node.world.hand_pose()[:3, 3]
        assert b.node.set_parameters([Parameter('workspace_max', value=[x + 0.1, 0.6, z + 0.002])]
                                     )[0].successful
        q = b.node.world.joint_positions
        b.node._on_goal(b.goal(dz=0.01))
        state, values = b.status()
        assert state == 'rejected' and 'workspace box' in values['reason']
        assert b.count('goals_outside_workspace') == 1
        b.tick(5)
        np.testing.assert_array_equal(b.node.world.joint_positions, q)
        b.node._on_goal(b.goal(dz=-0.01))  # inside: executed
        assert b.status()[0] == 'moving'
    finally:
        b.close()


def test_ik_honours_the_joint_limits():
    # The wrist centre's distance from the shoulder depends on the elbow (J4) only; 0.255 m
    # needs J4 near -2.9 rad, beyond its limit of -0.9 (J4 = 3.1 gets no closer than 0.27 m).
    shoulder = np.array([0.0, 0.0, WAM_DH.base_height])
    goal = transform_from(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
                          shoulder + [0.255 + WAM_DH.d[-1], 0.0, 0.0])
    result = solve_ik(goal, np.array(WAM_READY))
    assert not result.success and 'joint limits' in result.reason
    assert np.all(result.q >= WAM_DH.lower) and np.all(result.q <= WAM_DH.upper)
    q = np.array(WAM_READY)
    q[3] = -2.9
    assert solve_ik(forward_kinematics(q), np.array(WAM_READY)).success is False
    with WamWorld(WorldConfig(camera=CameraSpec(width=64, height=48, focal_length=50.0))) as w:
        status = w.move_to(goal)
        assert status.state == 'unreachable' and 'joint limits' in status.reason
        rng = np.random.default_rng(3)
        reached = 0
        for _ in range(6):
            target = forward_kinematics(WAM_READY) @ random_transform(rng, 0.6, 0.2)
            if w.move_to(target).state != 'moving':
                continue
            while w.moving:
                w.step(0.05)
                assert np.all(w.joint_positions >= np.array(WAM_DH.lower) - 1e-12)
                assert np.all(w.joint_positions <= np.array(WAM_DH.upper) + 1e-12)
            reached += w.status.state == 'reached'
        assert reached >= 3


def test_confidence_gates_the_command(scene):
    h = Harness(scene, mode='servo', control_period=1.0, confidence_threshold=0.5)
    try:
        h.set_time(T0)
        h.goal_view()
        h.feed(Q_AWAY, confidence=0.499)
        assert h.node.motion is None and h.values()['hold'] == 'low_confidence'
        assert h.count('low_confidence') >= 1
        h.advance(0.02, step=0.02)
        h.feed(Q_AWAY, confidence=0.5)  # at the threshold: used
        assert h.node.motion is not None and h.values()['targets'] == '5'
        h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
        # Two confident targets of five: fewer than min_targets (3), nothing is sent.
        h.advance(0.02, step=0.02)
        _, rig, _, targets = scene
        params = table(rig, forward_kinematics(Q_AWAY), targets, 0.9)
        for i in (2, 3, 4):
            params[i] = (params[i][0], 0.1, params[i][2])
        last = h.node.last_goal_ns
        h.node.poses._on_joints(h.frame(Q_AWAY)[0])
        h.node._on_parameters(parameters_table_message(params, stamp_from_nanoseconds(h.time_ns)))
        assert h.node.last_goal_ns == last and h.values()['hold'] == 'low_confidence'
        assert '2 of 5' in h.values()['reason']
    finally:
        h.close()


def test_an_untrained_learner_gives_zero_confidence_and_the_servo_holds(scene):
    # The measure the servo gates on: VisuomotorLearner.confidence(state).value, the
    # PARAMETERS confidence column (min over cameras of coverage / (1 + sigma_px^2)).
    _, rig, home, targets = scene
    learner = VisuomotorLearner(LearnerConfig(mode='extended', tilings=4,
                                              tile_widths=(128.0,) * 4))
    states, _ = rig.project(home @ random_transform(np.random.default_rng(2), 0.1, 0.03),
                            targets)
    ids, rows, _ = parameter_rows(learner, {i: s for i, s in enumerate(states)})
    parameters = parameters_from_message(table_message(PARAMETERS, ids, rows))
    assert all(entry[1] == 0.0 for entry in parameters.values())
    goal_states, _ = rig.project(home, targets)
    step = servo_step(home, parameters, dict(enumerate(goal_states)), 0.1, 1e-6, 0.05, 0.15)
    assert step.hold == 'low_confidence' and step.goal_pose is None


def test_clamp_to_workspace_inside_test_agrees_with_the_clip():
    # The goal inside the box is returned as np.clip would leave it; outside, clipped.
    rng = np.random.default_rng(41)
    pose = forward_kinematics(WAM_READY)
    low, high = (0.25, -0.6, 0.15), (1.0, 0.6, 1.0)
    seen = set()
    for k in range(300):
        goal = pose.copy()
        goal[:3, 3] = rng.uniform(-0.2, 1.2, 3)
        if k % 10 == 0:
            goal[:3, 3] = [low[0], high[1], 0.5]             # on the faces: inside
        got, clamped = clamp_to_workspace(pose, goal, low, high, 0.05, 0.15)
        outside = not np.array_equal(np.clip(goal[:3, 3], low, high), goal[:3, 3])
        assert clamped == outside
        if not outside:
            assert got is goal or np.array_equal(got, goal)
        seen.add(outside)
    assert seen == {False, True}
