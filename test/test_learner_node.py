"""The learner node in-process: pairing by stamp, outputs, refusals, checkpoints, a process.

Frames come from the synthetic rig (exact projections) with the hand pose as
WAM joint states, driven through an executor; waits have timeouts.
"""

import subprocess
import threading
import time

from conftest import node_executable, refusal_at_start
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.interfaces import (features_message, PARAMETERS, PREDICTED_FEATURES,
                                       table_from_message)
from visuomotor_ros.nodes.learner import LearnerNode

# The tiles' learner (mode extended) unless a test says otherwise (the hybrid: below).
SMALL = dict(mode='extended', tilings=4, capacity=512, budget=2000, queue_length=16)


class Harness:
    """A learner node and a driver node publishing features and joint states."""

    def __init__(self, **overrides):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = LearnerNode(context=self.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in dict(SMALL, **overrides).items()])
        self.driver = rclpy.create_node('driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        for node in (self.node, self.driver):
            self.executor.add_node(node)
        self.out = {'parameters': [], 'predicted': [], 'diagnostics': []}
        for key, topic, kind in (('parameters', 'visuomotor/parameters', PointCloud2),
                                 ('predicted', 'features/predicted', PointCloud2),
                                 ('diagnostics', '/diagnostics', DiagnosticArray)):
            self.driver.create_subscription(kind, topic, self.out[key].append, 50)
        self.features_pub = self.driver.create_publisher(PointCloud2, 'features', 10)
        self.joints_pub = self.driver.create_publisher(
            type(joint_state_from_positions(['a'], [0.0])), 'joint_states', 10)

    def spin(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def call(self, name):
        client = self.driver.create_client(Trigger, name)
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(Trigger.Request())
        assert self.spin(future.done)
        return future.result()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.driver.destroy_node()
        rclpy.shutdown(context=self.context)


def frames(count, seed=31):
    """Yield (stamp ns, joints q, features) of the synthetic rig around the ready pose."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig()
    home = np.array(WAM_READY)
    targets = synthetic.scene_targets(rng, forward_kinematics(home), rig, n=4)
    for k in range(count):
        q = home + (0.0 if k % 2 == 0 else rng.uniform(-0.12, 0.12, 7))
        yield 1_000_000_000 + k * 50_000_000, q, rig.observe(forward_kinematics(q), targets)


def test_pairs_by_stamp_and_publishes_parameters_and_predictions():
    h = Harness()
    try:
        for stamp_ns, q, features in frames(120):
            stamp = stamp_from_nanoseconds(stamp_ns)
            h.features_pub.publish(features_message(features, stamp))  # before its pose
            h.joints_pub.publish(joint_state_from_positions(WAM_DH.names, q, stamp=stamp))
            assert h.spin(lambda: h.out['parameters'] and table_from_message(
                h.out['parameters'][-1], PARAMETERS)[0].size and
                h.out['parameters'][-1].header.stamp == stamp)
        ids, values = table_from_message(h.out['parameters'][-1], PARAMETERS)
        assert ids.tolist() == [0, 1, 2, 3]
        h.node.learning.wait()  # the parameters come first, the learning after
        assert h.node.learner.stats.frames == 120
        ids, rows = table_from_message(h.out['predicted'][-1], PREDICTED_FEATURES)
        assert len(ids) == 4, 'predicted next to measured once tiles exist'
        # 120 frames of large random motions: a rough model; the accuracy is test_graph's.
        assert np.all(np.isfinite(rows)) and np.abs(rows[:, :4] - rows[:, 4:]).mean() < 10.0
        assert np.all(values[:, 4] > 0.0), 'confidence of bootstrapped states'
        status = h.node.diagnostics()
        values = {kv.key: kv.value for kv in status.values}
        assert values['tilings'] == '4' and int(values['rank1_updates']) > 0
        assert 0.0 < float(values['prediction_error_px']) < 10.0
    finally:
        h.close()


def test_poses_queued_while_the_learner_was_busy_pair_the_next_features_at_once():
    """The executor hands over one pose per wait; the features callback takes the rest.

    30 joint states reach the learner while it does not spin (as while it
    learns a slow frame), then the features of the newest one: they are
    learned in their own callback, without waiting for 29 more executor waits.
    """
    h = Harness()
    listener = rclpy.create_node('listener', context=h.context)
    listening = SingleThreadedExecutor(context=h.context)
    listening.add_node(listener)
    heard = []
    listener.create_subscription(type(joint_state_from_positions(['a'], [0.0])), 'joint_states',
                                 heard.append, 50)
    try:
        recorded = list(frames(30))
        for stamp_ns, q, _ in recorded:
            h.joints_pub.publish(joint_state_from_positions(
                WAM_DH.names, q, stamp=stamp_from_nanoseconds(stamp_ns)))
        deadline = time.monotonic() + 10.0
        while len(heard) < 30 and time.monotonic() < deadline:
            listening.spin_once(timeout_sec=0.02)  # delivered (to the listener at least)
        assert len(heard) == 30
        stamp_ns, _, features = recorded[-1]
        h.features_pub.publish(features_message(features, stamp_from_nanoseconds(stamp_ns)))
        pending = []
        deadline = time.monotonic() + 10.0
        while h.node.counts['frames'] == 0 and time.monotonic() < deadline:
            h.executor.spin_once(timeout_sec=0.02)
            pending.append(len(h.node.waiting))
        assert h.node.counts['frames'] == 1
        assert max(pending) == 0, 'the features never waited for their pose: %s' % pending
        assert h.node.poses.drained >= 1
        assert {kv.key: kv.value for kv in h.node.diagnostics().values}['poses_drained'] == str(
            h.node.poses.drained)
    finally:
        listening.shutdown()
        listener.destroy_node()
        h.close()


class RecordingLogger:
    """Stands in for a node's logger: records (level, line)."""

    def __init__(self):
        self.lines = []

    def warning(self, line):
        self.lines.append(('warning', line))

    def info(self, line):
        self.lines.append(('info', line))


def test_features_sent_before_the_first_pose_arrived_are_dropped_without_a_warning():
    h = Harness()
    h.node.log.logger = logger = RecordingLogger()
    try:
        (first, _, features), (second, q, _) = frames(2)
        h.joints_pub.publish(joint_state_from_positions(
            WAM_DH.names, q, stamp=stamp_from_nanoseconds(second)))
        assert h.spin(lambda: h.node.poses.poses)
        h.features_pub.publish(features_message(features, stamp_from_nanoseconds(first)))
        assert h.spin(lambda: h.node.log.counts.get('features_unpaired'))
        assert logger.lines == [('info', logger.lines[0][1])]
        assert 'before the first pose received' in logger.lines[0][1]
        assert h.node.counts['frames'] == 0
    finally:
        h.close()


def test_features_that_come_while_a_frame_is_learned_wait_and_are_taken_up_after_it():
    h = Harness()
    release = threading.Event()
    try:
        sent = list(frames(3))
        for stamp_ns, q, features in sent[:1]:  # a first frame, learned
            stamp = stamp_from_nanoseconds(stamp_ns)
            h.joints_pub.publish(joint_state_from_positions(WAM_DH.names, q, stamp=stamp))
            h.features_pub.publish(features_message(features, stamp))
            assert h.spin(lambda: len(h.out['parameters']) == 1)
        h.node.learning.wait()
        h.node.learning.submit(release.wait, 20.0)  # a learning that lasts
        for stamp_ns, q, features in sent[1:]:
            stamp = stamp_from_nanoseconds(stamp_ns)
            h.joints_pub.publish(joint_state_from_positions(WAM_DH.names, q, stamp=stamp))
            h.features_pub.publish(features_message(features, stamp))
        # The executor is not held up: it takes both frames and their poses, and waits.
        assert h.spin(lambda: len(h.node.waiting) == 2 and len(h.node.poses.poses) == 3)
        assert len(h.out['parameters']) == 1 and h.node.counts['frames'] == 1
        release.set()  # learned: the guard condition hands the waiting frames over, in order
        assert h.spin(lambda: len(h.out['parameters']) == 3)
        h.node.learning.wait()
        assert [m.header.stamp.nanosec for m in h.out['parameters']] == [
            stamp_from_nanoseconds(s).nanosec for s, _, _ in sent]
        values = {kv.key: kv.value for kv in h.node.diagnostics().values}
        assert values['frames_learned'] == '3' and values['frames_dropped'] == '0'
        assert values['pending_features'] == '0'
    finally:
        release.set()
        h.close()


def test_refuses_bad_input_and_counts_it():
    h = Harness()
    try:
        stamp = stamp_from_nanoseconds(5_000_000_000)
        h.features_pub.publish(features_message({0: (1e6, 0.0, 0.0, 0.0)}, stamp))
        bad = joint_state_from_positions(['x'], [0.0], stamp=stamp)
        h.joints_pub.publish(bad)
        assert h.spin(lambda: h.node.log.counts.get('features_outside_image') and
                      h.node.log.counts.get('poses_joint_names'))
        values = {kv.key: kv.value for kv in h.node.diagnostics().values}
        assert values['features_rejected'] == '1' and values['poses_rejected'] == '1'
        assert values['features_outside_image'] == '1' and values['poses_joint_names'] == '1'
        assert h.node.learner.stats.frames == 0
    finally:
        h.close()


def test_checkpoints_save_reset_and_refuse_another_configuration(tmp_path):
    path = str(tmp_path / 'learner.npz')
    other = VisuomotorLearner(LearnerConfig(tilings=2, capacity=512))
    other.save(path)
    h = Harness(checkpoint_path=path)
    try:
        assert h.node.learner.config.tilings == 4, 'a file of another configuration is refused'
        for stamp_ns, q, features in frames(20):
            h.node.process(stamp_ns, features, forward_kinematics(q),
                           features_message(features).header)
        assert h.call('/learner/save').success
        restored = VisuomotorLearner(h.node.learner.config)
        restored.load(path)
        assert restored.stats.rank1_updates == 0 or restored.tile_counts()[0] > 0
        assert restored.tile_counts()[0] == h.node.learner.tile_counts()[0]
        assert h.call('/learner/reset').success
        assert h.node.learner.tile_counts()[0] == 0
    finally:
        h.close()
    reloaded = Harness(checkpoint_path=path)
    try:
        assert reloaded.node.learner.tile_counts()[0] == restored.tile_counts()[0]
    finally:
        reloaded.close()


def test_process_honours_a_parameter_file_and_refuses_out_of_range(ros_env, tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text('/**/learner:\n  ros__parameters:\n    tilings: 6\n'
                      '    diagnostics_period: 0.1\n')
    process = subprocess.Popen([node_executable('learner'), '--ros-args', '--params-file',
                                str(params)], env=ros_env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('watcher', context=context)
    seen = []
    node.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not seen:
            executor.spin_once(timeout_sec=0.05)
        assert seen, 'no diagnostics from the learner process'
        values = {kv.key: kv.value for kv in seen[-1].status[0].values}
        assert values['tilings'] == '6'
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        process.terminate()
        process.wait(timeout=30.0)
    refused = subprocess.run([node_executable('learner'), '--ros-args', '-p', 'tilings:=1000'],
                             env=ros_env, capture_output=True, text=True, timeout=60.0)
    assert refused.returncode == 2
    assert 'tilings' in refused.stdout + refused.stderr


@pytest.mark.parametrize('override', [{'tile_widths': [1.0, 2.0]}, {'pose_source': 'tf'}])
def test_bad_structural_values_are_refused(override):
    refusal_at_start(LearnerNode, override)
