"""The servo's logic (visuomotor_ros.servoing) and the servo node in-process.

The control step is checked against the synthetic rig's exact parameters:
with them one step of Sec. VI lands on the goal; the holds (confidence,
too few targets, stale features) and the step limits are checked directly.
"""

from dataclasses import replace
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import (joint_state_from_positions, nanoseconds_from_stamp,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core.geometry import (invert_transform, random_transform, rotation_angle,
                                          rotation_from_rotvec, transform_from)
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.interfaces import (features_message, PARAMETERS, parameters_from_message,
                                       table_message)
from visuomotor_ros.nodes.servo import ServoNode, ServoParams, WAIT_HOLDS
from visuomotor_ros.nodes.common import check_value
from visuomotor_ros.servoing import Explorer, image_error, limit_motion, servo_step


def make_scene(seed=21):
    """Return (rng, rig, home pose, 5 targets) of the synthetic rig, seeded."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig()
    home = synthetic.home_pose()
    return rng, rig, home, synthetic.scene_targets(rng, home, rig, n=5)


@pytest.fixture
def scene():
    return make_scene()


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


FRAME = 'left_camera_optical'
#: Simulated time (ns) the node-level tests start at.
T0 = 100_000_000_000


def parameters_table_message(params, stamp, frame=FRAME):
    """Return the PARAMETERS message of ``{id: (state, confidence, theta (2, 36))}``."""
    ids = sorted(params)
    rows = [np.concatenate([params[i][0], [params[i][1], 8, 8, 0.1, 0.1],
                            params[i][2][0], params[i][2][1]]) for i in ids]
    return table_message(PARAMETERS, ids, np.array(rows).reshape(len(ids), len(PARAMETERS) - 1),
                         stamp, frame)


def motion_status(state, goal_stamp, reason=''):
    """Return a bridge-like motion status of ``goal_stamp`` ('sec.nanosec')."""
    return DiagnosticStatus(message=state, values=[
        KeyValue(key='state', value=state), KeyValue(key='goal_stamp', value=goal_stamp),
        KeyValue(key='reason', value=reason)])


class Harness:
    """A servo node in-process on simulated time (a driver publishes /clock and the inputs).

    ``scene`` is the fixture's (rng, rig, home, targets): :meth:`frame` builds the
    joint states, features and parameters of the arm at ``q`` from the synthetic
    rig's exact parameters; callbacks are called directly with those messages
    (:meth:`feed`) or the messages go over DDS (:meth:`publish`).
    """

    def __init__(self, scene=None, nodes=(), **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        overrides.setdefault('use_sim_time', True)
        self.node = ServoNode(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.driver = rclpy.create_node('driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.extra = [factory(self.context) for factory in nodes]
        for node in [self.node, self.driver] + self.extra:
            self.executor.add_node(node)
        self.scene = scene
        self.goals, self.statuses = [], []
        self.driver.create_subscription(PoseStamped, 'goal_pose', self.goals.append, 10)
        self.driver.create_subscription(DiagnosticStatus, 'servo/status', self.statuses.append,
                                        10)
        self.pubs = {name: self.driver.create_publisher(kind, topic, 10) for name, kind, topic in (
            ('features', PointCloud2, 'features'),
            ('parameters', PointCloud2, 'visuomotor/parameters'),
            ('goal_features', PointCloud2, 'goal_features'),
            ('joints', JointState, 'joint_states'),
            ('clock', Clock, '/clock'))}
        self.time_ns = None

    def spin(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.01)
        return predicate()

    def drain(self, rounds=20):
        """Process what is pending (without waiting for more)."""
        for _ in range(rounds):
            self.executor.spin_once(timeout_sec=0.0)

    def set_time(self, nanoseconds):
        """Publish /clock = ``nanoseconds``; spin until the servo's clock shows it."""
        self.time_ns = int(nanoseconds)
        self.pubs['clock'].publish(Clock(clock=stamp_from_nanoseconds(self.time_ns)))
        assert self.spin(lambda: self.node.get_clock().now().nanoseconds == self.time_ns)

    def advance(self, seconds, step=0.05):
        """Let simulated time run ``seconds`` in steps of ``step`` (the ticks fire on the way)."""
        end = self.time_ns + int(round(seconds * 1e9))
        while self.time_ns < end:
            self.set_time(min(end, self.time_ns + int(step * 1e9)))
            self.drain(3)

    def goal_view(self, pose=None):
        """Make the synthetic targets' view from ``pose`` (default home) the goal; return it."""
        _, rig, home, targets = self.scene
        states, _ = rig.project(home if pose is None else pose, targets)
        goal = {i: s for i, s in enumerate(states)}
        self.node.set_goal(goal)
        return goal

    def frame(self, q, stamp_ns=None, confidence=0.9, ids=None):
        """Return (joint states, features, parameters) messages of the arm at ``q``."""
        _, rig, _, targets = self.scene
        stamp = stamp_from_nanoseconds(self.time_ns if stamp_ns is None else stamp_ns)
        pose = forward_kinematics(q)
        params = table(rig, pose, targets, confidence)
        if ids is not None:
            params = {i: params[i] for i in ids}
        return (joint_state_from_positions(WAM_DH.names, q, stamp=stamp),
                features_message({i: params[i][0] for i in params}, stamp, FRAME),
                parameters_table_message(params, stamp))

    def feed(self, q, **kwargs):
        """Call the servo's callbacks with a frame at ``q`` (joints, features, parameters)."""
        joints, features, parameters = self.frame(q, **kwargs)
        self.node.poses._on_joints(joints)
        self.node._on_features(features)
        self.node._on_parameters(parameters)

    def publish(self, q, **kwargs):
        """Publish a frame at ``q`` over DDS."""
        for name, message in zip(('joints', 'features', 'parameters'), self.frame(q, **kwargs)):
            self.pubs[name].publish(message)

    def values(self):
        """Return the servo's status values now."""
        return {kv.key: kv.value for kv in self.node.status().values}

    def count(self, key):
        return int(self.values()[key])

    def goal_stamps(self):
        return [nanoseconds_from_stamp(g.header.stamp) for g in self.goals]

    def close(self):
        self.executor.shutdown()
        for node in [self.node, self.driver] + self.extra:
            node.destroy_node()
        rclpy.shutdown(context=self.context)


#: A configuration a little away from the ready pose (the synthetic goal view is at home).
Q_AWAY = tuple(np.array(WAM_READY) + 0.02)


def test_node_servos_on_fresh_inputs_and_holds_on_stale_ones(scene):
    h = Harness(scene, mode='servo', feature_timeout=0.5)
    try:
        h.set_time(T0)
        h.goal_view()
        joints, features, parameters = h.frame(Q_AWAY)
        assert set(parameters_from_message(parameters)) == set(range(5))
        h.publish(Q_AWAY)
        assert h.spin(lambda: h.goals), 'a goal was sent'
        assert h.goals[0].header.frame_id == 'base_link'
        # The motion is never reported done: after the timeout the inputs are stale.
        h.node.set_parameters([Parameter('motion_timeout', value=0.1)])
        h.advance(0.6)
        assert h.spin(lambda: h.statuses and {kv.key: kv.value for kv in h.statuses[-1].values}
                      .get('hold') == 'stale_features')
        assert len(h.goals) == 1, 'no command on stale features'
        assert h.count('motions_timed_out') == 1
    finally:
        h.close()


def test_servo_decides_when_parameters_arrive_not_on_the_tick(scene):
    # The tick timer is cancelled: a goal can only come from the parameters' callback.
    h = Harness(scene, mode='servo', control_period=1.0)
    try:
        h.node.tick_timer.cancel()
        h.set_time(T0)
        h.goal_view()
        latencies, decisions = [], []
        for k in range(30):
            h.set_time(T0 + (k + 1) * 50_000_000)
            joints, features, parameters = h.frame(Q_AWAY)
            h.pubs['joints'].publish(joints)
            h.pubs['features'].publish(features)
            assert h.spin(lambda: h.node.features is not None
                          and h.node.features[0] == h.time_ns and h.node.poses.lookup(
                              h.time_ns)[1] == 'ok')
            sent = len(h.goals)
            started = time.perf_counter()
            h.pubs['parameters'].publish(parameters)
            while len(h.goals) == sent and time.perf_counter() - started < 10.0:
                h.executor.spin_once(timeout_sec=0.0005)
            latencies.append(time.perf_counter() - started)
            assert len(h.goals) == sent + 1, 'no goal without a tick'
            h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
            # The callback alone (parse, check, servo_step, publish), on the next frame.
            h.set_time(h.time_ns + 1_000_000)
            joints, features, parameters = h.frame(Q_AWAY)
            h.node.poses._on_joints(joints)
            h.node._on_features(features)
            started = time.perf_counter()
            h.node._on_parameters(parameters)
            decisions.append(time.perf_counter() - started)
            h.node._on_motion_status(motion_status('reached', h.node.motion[0]))
        print('\nparameters published -> goal received (in-process, DDS both ways): median '
              '%.2f ms, 90th percentile %.2f ms; the callback alone (parse, check, '
              'servo_step, publish): median %.2f ms, 90th percentile %.2f ms'
              % tuple(1e3 * f(v) for v in (latencies, decisions)
                      for f in (np.median, lambda x: np.percentile(x, 90))))
        assert h.node.iteration == 60
    finally:
        h.close()


def warnings_logged(h):
    """Return ``{kind: lines}`` the servo logged as warnings (its rate-limited log)."""
    return {kind: n for kind, n in h.node.log.logged.items() if kind not in WAIT_HOLDS}


def test_node_converges_with_an_outlier_holds_quietly_and_servos_again_when_moved(scene):
    # At the goal with one target's goal 20 px off: converged, nothing sent, the outlier
    # reported; held without parameters or poses; left when the features move away.
    h = Harness(scene, mode='servo', control_period=0.05, feature_timeout=0.5)
    try:
        h.set_time(T0)
        goal = h.goal_view()
        goal[4] = goal[4] + np.array([20.0, 0.0, 20.0, 0.0])
        h.node.set_goal(goal)
        h.feed(WAM_READY)
        values = h.values()
        assert values['hold'] == 'converged' and values['state'] == 'converged'
        assert values['outliers'].startswith('4:') and values['inliers'] == '4'
        assert h.node.motion is None and not h.goals
        # The learner stops publishing; joint states stop too; only features go on.
        _, features, _ = h.frame(WAM_READY)
        for k in range(30):
            h.set_time(T0 + (k + 1) * 50_000_000)
            _, features, _ = h.frame(WAM_READY)
            h.node._on_features(features)
            h.node._on_tick()
            assert h.values()['hold'] == 'converged', h.values()
        assert not h.goals and not warnings_logged(h), h.node.log.logged
        # Features that move by less than the tolerance keep it converged ...
        h.node._on_features(features_message(
            {i: v + 0.5 for i, v in h.node.features[1].items()},
            stamp_from_nanoseconds(h.time_ns), FRAME))
        h.node._on_tick()
        assert h.values()['hold'] == 'converged'
        # ... the arm pushed away: it servos again (a goal out on fresh parameters).
        h.set_time(h.time_ns + 50_000_000)
        h.feed(Q_AWAY)
        assert h.spin(lambda: h.goals), 'servoing again after the features moved away'
        assert h.node.converged is None and h.values()['hold'] == 'moving'
        assert not warnings_logged(h), h.node.log.logged
    finally:
        h.close()


def test_least_squares_does_not_step_away_from_a_reached_goal_in_the_node(scene):
    h = Harness(scene, mode='servo', loss='linear', control_period=1.0)
    try:
        h.set_time(T0)
        goal = h.goal_view()
        goal[2] = goal[2] + np.array([0.0, 20.0, 0.0, 20.0])
        h.node.set_goal(goal)
        for k in range(5):
            h.set_time(T0 + k * 100_000_000)
            h.feed(WAM_READY)
            assert h.values()['hold'] == 'converged'
        assert not h.goals and h.node.iteration == 0
    finally:
        h.close()


def test_waits_of_normal_operation_are_info_and_counted_not_warnings(scene):
    # Low confidence (an untrained model) and a pose that has not arrived yet are waits.
    h = Harness(scene, mode='servo', control_period=1.0)
    try:
        h.set_time(T0)
        h.goal_view()
        joints, features, parameters = h.frame(Q_AWAY, confidence=0.0)
        h.node.poses._on_joints(joints)
        h.node._on_features(features)
        h.node._on_parameters(parameters)
        assert h.values()['hold'] == 'low_confidence'
        assert h.count('low_confidence') == 1
        # Parameters newer than every joint state: the pose may still come (a wait).
        h.set_time(T0 + 50_000_000)
        _, features, parameters = h.frame(Q_AWAY)
        h.node._on_features(features)
        h.node._on_parameters(parameters)
        assert h.values()['hold'] == 'pose_wait' and h.count('pose_wait') == 1
        # No parameters at all (fresh features, the learner silent): a wait too.
        h.node.parameters = None
        h.node._on_tick()
        assert h.values()['hold'] == 'no_parameters' and h.count('no_parameters') == 1
        assert not warnings_logged(h), h.node.log.logged
        status = h.node.status()
        assert status.message == 'holding' and status.level == DiagnosticStatus.OK
        h.node.state = replace(h.node.state, report=replace(h.node.state.report,
                                                            hold='degenerate'))
        assert h.node.status().level == DiagnosticStatus.WARN
    finally:
        h.close()


def test_start_up_parameters_before_the_first_pose_wait_and_queued_poses_pair_at_once(scene):
    h = Harness(scene, mode='servo', control_period=1.0)
    try:
        h.node.tick_timer.cancel()
        h.set_time(T0 + 100_000_000)
        h.goal_view()
        # Start-up: the first joint states the servo gets are newer than the parameters.
        _, features, early = h.frame(Q_AWAY, stamp_ns=T0)
        joints, _, _ = h.frame(Q_AWAY, stamp_ns=T0 + 100_000_000)
        h.node.poses._on_joints(joints)
        h.node._on_features(features)
        h.node._on_parameters(early)
        assert h.values()['hold'] == 'pose_wait', 'a pose that never comes at start-up'
        assert not warnings_logged(h), h.node.log.logged
        # A pose the executor has not handed over yet: taken before the table would wait.
        h.set_time(T0 + 150_000_000)
        joints, features, parameters = h.frame(Q_AWAY)
        deadline = time.monotonic() + 10.0
        while h.pubs['joints'].get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.01)   # matched (the executor is not spun: nothing is taken)
        h.pubs['joints'].publish(joints)
        time.sleep(0.3)   # delivered into the subscription, not taken
        drained = h.node.poses.drained
        h.node._on_features(features)
        h.node._on_parameters(parameters)
        assert h.values()['state'] == 'moving', 'a step was sent at once: %s' % h.values()
        assert h.node.poses.drained == drained + 1 and h.count('poses_drained') == drained + 1
        assert h.spin(lambda: h.goals) and h.goal_stamps() == [h.time_ns]
    finally:
        h.close()


def test_the_status_goes_out_on_diagnostics_at_its_period(scene):
    h = Harness(scene, mode='idle', control_period=0.05, diagnostics_period=0.5)
    arrays = []
    h.driver.create_subscription(DiagnosticArray, '/diagnostics', arrays.append, 10)
    try:
        h.set_time(T0)
        h.advance(1.2)
        assert h.spin(lambda: len(arrays) >= 2)
        assert len(arrays) <= 4, 'rate-limited to diagnostics_period (simulated time)'
        status = arrays[-1].status[0]
        assert status.name.endswith('visual servo')
        assert {kv.key for kv in status.values} >= {'low_confidence', 'pose_wait',
                                                    'no_parameters', 'outliers'}
    finally:
        h.close()
