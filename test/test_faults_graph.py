"""Faults: a target lost mid-servo, goals the robot keeps refusing, the bridge restarted.

Node level (in-process, real messages over DDS): the servo driven by the
synthetic rig's frames loses its targets and gets them back; the servo with
the real bridge and tracker in one executor (the bridge ticked by hand, 160x120
images) backs off while the bridge refuses every goal, and recovers when the
bridge restarts with its clock from 0. Graph level (the four console scripts
as processes, config/visuomotor.yaml, small images, short exploration): the
bridge is killed and started again; the tracker, learner and servo carry on.
All waits are in simulated time or have timeouts; nothing asserts wall-clock time.
"""

import os

from conftest import node_executable
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile
from test_servo_node import Harness, make_scene, motion_status, Q_AWAY, T0

from visuomotor_ros.conversions import (nanoseconds_from_stamp,
                                        stamp_from_nanoseconds)
from visuomotor_ros.graph_demo import Graph, Observer, start_graph, values_of
from visuomotor_ros.interfaces import format_stamp
from visuomotor_ros.nodes.bridge import BridgeNode
from visuomotor_ros.nodes.servo import ServoNode
from visuomotor_ros.nodes.tracker import TrackerNode

RATE = 15.0


@pytest.fixture
def scene():
    return make_scene()


def run_frames(h, seconds, ids=None, publish=True):
    """Advance simulated time frame by frame, publishing the frame at Q_AWAY; report goals done.

    Returns the stamps (ns) of the goals received meanwhile.
    """
    first = len(h.goals)
    status_pub = h.status_pub
    for _ in range(int(round(seconds * RATE))):
        h.advance(1.0 / RATE, step=1.0 / RATE)
        if publish:
            h.publish(Q_AWAY, ids=ids)
        h.drain(6)
        if h.node.motion is not None and h.node.last_goal_ns in h.goal_stamps():
            status_pub.publish(motion_status('reached', h.node.motion[0]))
            h.drain(4)
    return h.goal_stamps()[first:]


def test_servo_stops_when_the_target_is_lost_and_resumes_when_it_is_back(scene):
    h = Harness(scene, mode='servo', feature_timeout=0.5, tolerance=0.001)
    h.status_pub = h.driver.create_publisher(
        DiagnosticStatus, 'motion_status',
        QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    try:
        h.set_time(T0)
        h.goal_view()
        assert len(run_frames(h, 1.0)) >= 3, 'servoing: a command per motion'
        # Two of five targets left in view: fewer than min_targets, no command at once.
        lost_at = h.time_ns
        partial = run_frames(h, 1.0, ids=[0, 1])
        assert h.values()['hold'] == 'too_few_targets'
        assert all(stamp <= lost_at for stamp in partial), partial
        # The tracker falls silent: no command after the feature timeout (0.5 s).
        silent_at = h.time_ns
        silent = run_frames(h, 1.5, publish=False)
        assert not [s for s in silent if s > silent_at + 500_000_000]
        assert h.values()['hold'] == 'stale_features'
        # The targets are back: commands again.
        back_at = h.time_ns
        resumed = run_frames(h, 1.0)
        assert len(resumed) >= 2 and min(resumed) > back_at
        print('\ngoals: %d while lost (stamped before the loss), %d silent, %d after the '
              'targets came back' % (len(partial), len(silent), len(resumed)))
    finally:
        h.close()


class InProcessGraph:
    """Bridge (ticked by hand), tracker and servo in one executor; records goals and motions."""

    def __init__(self, **servo):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.bridge = None
        self.start_bridge()
        sim = [Parameter('use_sim_time', value=True)]
        self.tracker = TrackerNode(context=self.context, parameter_overrides=sim + [
            Parameter('qos_reliability', value='reliable')])
        values = dict(mode='explore', explore_max_translation=0.04, explore_max_rotation=0.1)
        values.update(servo)
        self.servo = ServoNode(context=self.context, parameter_overrides=sim + [
            Parameter(k, value=v) for k, v in values.items()])
        self.recorder = rclpy.create_node('recorder', context=self.context)
        self.goals, self.motions = [], []
        self.recorder.create_subscription(PoseStamped, 'goal_pose', lambda m: self.goals.append(
            nanoseconds_from_stamp(m.header.stamp)), 50)
        self.recorder.create_subscription(
            DiagnosticStatus, 'motion_status', lambda m: self.motions.append(values_of(m)),
            QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        for node in (self.tracker, self.servo, self.recorder):
            self.executor.add_node(node)

    def start_bridge(self):
        if self.bridge is not None:
            self.executor.remove_node(self.bridge)
            self.bridge.destroy_node()
        self.bridge = BridgeNode(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in dict(
                width=160, height=120, left_focal_length=125.0, right_focal_length=125.0,
                camera_rate=RATE).items()])
        self.bridge.timer.cancel()
        self.executor.add_node(self.bridge)

    def run(self, seconds, until=None):
        """Tick the bridge for ``seconds`` of simulated time (or until ``until()``)."""
        for _ in range(int(round(seconds * RATE))):
            self.bridge._on_tick()
            for _ in range(6):
                self.executor.spin_once(timeout_sec=0.001)
            if until is not None and until():
                return True
        return until is None or until()

    def servo_values(self):
        return {kv.key: kv.value for kv in self.servo.status().values}

    def outcome(self, stamp_ns):
        """Return the final state the bridge reported for goal ``stamp_ns`` (or None)."""
        key = '%d.%09d' % divmod(stamp_ns, 10 ** 9)
        states = [m['state'] for m in self.motions if m.get('goal_stamp') == key
                  and m['state'] in ('reached', 'unreachable', 'rejected', 'preempted')]
        return states[-1] if states else None

    def close(self):
        self.executor.shutdown()
        for node in (self.bridge, self.tracker, self.servo, self.recorder):
            node.destroy_node()
        rclpy.shutdown(context=self.context)


def test_refused_goals_back_off_and_the_servo_recovers_after_a_bridge_restart():
    g = InProcessGraph(retry_backoff=0.5, retry_backoff_max=8.0)
    try:
        assert g.run(20.0, until=lambda: any(
            g.outcome(s) == 'reached' for s in g.goals)), 'exploring'
        # The bridge refuses every goal (a workspace box away from the arm).
        assert g.bridge.set_parameters_atomically([
            Parameter('workspace_min', value=[2.0, 2.0, 2.0]),
            Parameter('workspace_max', value=[2.1, 2.1, 2.1])]).successful
        g.run(1.0)
        refused_from, first = g.bridge.world.time_ns, len(g.goals)
        holds = set()

        def record_hold():
            holds.add(g.servo_values()['hold'])
            return False
        g.run(12.0, until=record_hold)
        during = g.goals[first:]
        print('\ngoals sent in 12 s of refusals: %d (backoff 0.5 s doubling to 8 s; about 34 '
              'without it at a 0.3 s dwell)' % len(during))
        assert 3 <= len(during) <= 6, during
        assert all(g.outcome(s) == 'rejected' for s in during if s > refused_from)
        assert 'backoff' in holds and int(g.servo_values()['motions_failed']) >= 3
        # The bridge restarts: its clock begins at 0 again, with the default workspace.
        g.start_bridge()
        restart = len(g.goals)
        assert g.run(15.0, until=lambda: any(
            g.outcome(s) == 'reached' for s in g.goals[restart:])), (
            g.servo_values(), g.goals[-5:])
        assert max(g.goals[restart:]) < 15 * 10 ** 9, 'goals on the new clock'
        values = g.servo_values()
        assert int(values['time_jumps']) == 1 and values['refused_in_a_row'] == '0'
    finally:
        g.close()


# -- graph level -------------------------------------------------------------------------------

def test_graph_survives_a_bridge_restart(tmp_path):
    os.environ.setdefault('PYTHONUNBUFFERED', '1')
    assert node_executable('bridge')
    graph = Graph(str(tmp_path))
    observer = Observer('restart_test')
    small = dict(width=320, height=240, left_focal_length=250.0, right_focal_length=250.0,
                 real_time_factor=1.0)
    try:
        start_graph(graph, observer, bridge=small, learner={'image_width': 320,
                                                            'image_height': 240})
        assert observer.set_parameters('servo', mode='explore')[0].successful
        assert observer.wait_sim(12.0, 120.0)
        before = dict(observer.learner_values())
        goals_before = len(observer.goals_sent)
        old = graph.processes['bridge']
        old.kill()
        old.wait(timeout=30.0)
        graph.logs['bridge'].close()
        graph.start('bridge', **small)
        restarted = len(observer.learner)

        def recovered():
            values = observer.learner_values()
            return (len(observer.learner) > restarted + 2 and observer.clock_ns > 6 * 10 ** 9
                    and int(values.get('frames_learned', 0)) > int(before['frames_learned']))
        # /clock restarts from 0: wait for 6 s of the new run.
        assert observer.spin_until(lambda: 0 < observer.clock_ns < 5 * 10 ** 9, 60.0)
        assert observer.spin_until(recovered, 120.0), (before, observer.learner_values())
        after = observer.learner_values()
        servo = observer.servo_values()
        new_goals = [s for s, _ in observer.goals_sent[goals_before:] if s < 20 * 10 ** 9]
        done = {values_of(m).get('goal_stamp') for m in observer.motions
                if m.message == 'reached'}
        reached = [s for s in new_goals if format_stamp(stamp_from_nanoseconds(s)) in done]
        print('\nbefore the restart: %s frames, %s rank-1 updates; after: %s frames, %s '
              'updates; servo time_jumps %s, %d goals on the new clock, %d reached'
              % (before['frames_learned'], before['rank1_updates'], after['frames_learned'],
                 after['rank1_updates'], servo.get('time_jumps'), len(new_goals), len(reached)))
        for name in ('tracker', 'learner', 'servo'):
            assert graph.processes[name].poll() is None, graph.output(name)
        assert int(servo['time_jumps']) >= 1 and reached, servo
        assert int(after['frames_learned']) > int(before['frames_learned']), \
            'learning continues'
        observer.set_parameters('servo', mode='idle')
    finally:
        observer.close()
        codes = graph.stop_all()
    assert all(code == 0 for code in codes.values()), codes
