"""Faults: checkpoint writes killed mid-way; learner and tracker processes killed, restarted.

- A writer process (this file run as a script) learns and saves a large
  learner over and over, logging a digest of every state before saving it;
  it is SIGKILLed at seeded random moments, several times, each time
  restarting from the file on disk. The file always loads and equals one of
  the logged states (the last or the one before), however the kill fell.
- The learner node, killed with SIGKILL and restarted with the same
  ``checkpoint_path``, resumes from its last periodic checkpoint (tiles and
  counters as in the file) and goes on learning.
- The tracker, killed and restarted, tracks the next images (it keeps no state).
"""

import hashlib
import os
import signal
import subprocess
import sys
import time

from conftest import node_executable
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image, JointState, PointCloud2
from test_bad_input_tracker import pair
from test_model_files import model_state

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.interfaces import features_from_message, features_message

WRITER_CONFIG = LearnerConfig(mode='extended', tilings=8, capacity=2048, budget=500,
                              queue_length=16)


def digest(learner):
    """Return a SHA-256 of every state array of ``learner`` (:func:`model_state`)."""
    h = hashlib.sha256()
    for name, value in sorted(model_state(learner).items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(value).tobytes())
    return h.hexdigest()


def writer(path, log_path):
    """Learn and save to ``path`` forever; log each state's digest (fsynced) before saving it."""
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), 'little') % 1000)
    rig = synthetic.SyntheticRig()
    home = np.array(WAM_READY)
    targets = synthetic.scene_targets(np.random.default_rng(2), forward_kinematics(home), rig,
                                      n=12)
    learner = VisuomotorLearner(WRITER_CONFIG)
    if os.path.exists(path):
        learner.load(path)  # resume, like a restarted learner node
    with open(log_path, 'a') as log:
        while True:
            q = home + rng.uniform(-0.15, 0.15, 7)
            learner.observe(rig.observe(forward_kinematics(q), targets), forward_kinematics(q))
            learner.flush()
            log.write(digest(learner) + '\n')
            log.flush()
            os.fsync(log.fileno())
            learner.save(path)


def test_a_checkpoint_write_killed_at_any_moment_never_corrupts_the_file(tmp_path):
    path, log_path = str(tmp_path / 'learner.npz'), str(tmp_path / 'digests.log')
    rng = np.random.default_rng(2026)
    mid_write, rounds = 0, 0
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [os.path.dirname(__file__)] + sys.path))
    while rounds < 4 or (mid_write < 2 and rounds < 10):
        rounds += 1
        saved = len(open(log_path).read().split()) if os.path.exists(log_path) else 0
        process = subprocess.Popen([sys.executable, __file__, path, log_path], env=env,
                                   stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 120.0
            # Wait for two new states (one saved for sure), then kill at a random moment.
            while len(open(log_path).read().split()) < saved + 2 if os.path.exists(
                    log_path) else True:
                assert process.poll() is None, process.stderr.read().decode()
                assert time.monotonic() < deadline
                time.sleep(0.01)
            time.sleep(float(rng.uniform(0.0, 0.6)))
        finally:
            process.send_signal(signal.SIGKILL)
            process.wait()
            process.stderr.close()
        leftovers = [name for name in os.listdir(str(tmp_path)) if name.endswith('.tmp')]
        mid_write += bool(leftovers)
        for name in leftovers:
            os.unlink(str(tmp_path / name))
        digests = open(log_path).read().split()
        loaded = VisuomotorLearner(WRITER_CONFIG)
        loaded.load(path)  # never raises: the file is always complete
        assert digest(loaded) in digests[-2:], 'the file is one of the last two saved states'
    print('%d kills, %d during a write (a temporary file left), %d states saved; %d tiles held'
          % (rounds, mid_write, len(digests), loaded.tile_counts()[0]))
    assert mid_write >= 1, 'no kill fell during a write'


class Driver:
    """Publishes frames of the synthetic rig (joint states, features) and reads diagnostics."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('fault_driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.status = []
        self.node.create_subscription(
            DiagnosticArray, '/diagnostics', lambda m: self.status.extend(
                s for s in m.status if s.name.endswith('visuomotor learner')), 10)
        self.joints = self.node.create_publisher(JointState, 'joint_states', 50)
        self.features = self.node.create_publisher(PointCloud2, 'features', 10)
        rng = np.random.default_rng(17)
        self.rng, self.rig = rng, synthetic.SyntheticRig()
        self.targets = synthetic.scene_targets(rng, forward_kinematics(WAM_READY), self.rig, n=4)
        self.stamp = 1_000_000_000

    def spin(self, predicate, timeout=60.0):
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def values(self):
        return {kv.key: kv.value for kv in self.status[-1].values} if self.status else {}

    def frames(self, count):
        for k in range(count):
            self.stamp += 50_000_000
            q = np.array(WAM_READY) + (0.0 if k % 2 else self.rng.uniform(-0.12, 0.12, 7))
            stamp = stamp_from_nanoseconds(self.stamp)
            self.joints.publish(joint_state_from_positions(WAM_DH.names, q, stamp=stamp))
            self.features.publish(features_message(
                self.rig.observe(forward_kinematics(q), self.targets), stamp))
            self.spin(lambda: False, timeout=0.06)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def start_learner(path, env, log):
    args = ['--ros-args', '-p', 'mode:=extended', '-p', 'tilings:=4', '-p', 'capacity:=512',
            '-p', 'budget:=2000',
            '-p', 'queue_length:=16', '-p', 'checkpoint_path:=%s' % path,
            '-p', 'checkpoint_period:=0.5', '-p', 'diagnostics_period:=0.2']
    return subprocess.Popen([node_executable('learner')] + args, env=env, stdout=log,
                            stderr=subprocess.STDOUT)


def test_the_learner_killed_and_restarted_resumes_from_its_checkpoint(ros_env, tmp_path):
    path = str(tmp_path / 'learner.npz')
    log = open(str(tmp_path / 'learner.log'), 'w+')
    driver = Driver()
    process = start_learner(path, ros_env, log)
    try:
        assert driver.spin(lambda: driver.status), 'no diagnostics from the learner'
        assert driver.spin(lambda: driver.node.count_subscribers('features') > 0)
        driver.frames(40)
        assert driver.spin(lambda: int(driver.values().get('frames_learned', 0)) >= 30 and int(
            driver.values().get('checkpoints_saved', 0)) >= 2), driver.values()
        process.send_signal(signal.SIGKILL)
        process.wait()
        on_disk = VisuomotorLearner(LearnerConfig(mode='extended', tilings=4, capacity=512,
                                                  budget=2000,
                                                  queue_length=16,
                                                  tile_widths=(128.0,) * 4))
        on_disk.load(path)
        tiles, updates = on_disk.tile_counts()[0], on_disk.stats.rank1_updates
        assert tiles > 0 and updates > 0
        driver.status.clear()
        process = start_learner(path, ros_env, log)
        assert driver.spin(lambda: driver.status), 'no diagnostics after the restart'
        values = driver.values()
        assert int(values['tiles_held']) == tiles, 'resumed from the checkpoint'
        assert int(values['rank1_updates']) == updates and values['checkpoints_refused'] == '0'
        assert driver.spin(lambda: driver.node.count_subscribers('features') > 0)

        def learned_more():
            # Frames keep coming (a restarted node busy with its first frames drops the
            # ones that wait: depth 1) until the learner has learned from some.
            driver.frames(2)
            return int(driver.values().get('rank1_updates', 0)) > updates

        assert driver.spin(learned_more, timeout=120.0), 'learning goes on'
        print('learner killed after %d rank-1 updates on disk (%d tiles); restarted with them, '
              'then %s' % (updates, tiles, driver.values()['rank1_updates']))
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        driver.close()
        log.close()
    assert process.returncode == 0, open(str(tmp_path / 'learner.log')).read()


if __name__ == '__main__':
    writer(sys.argv[1], sys.argv[2])


def test_the_tracker_killed_and_restarted_tracks_again(ros_env, tmp_path):
    driver = Driver()
    seen = {}
    driver.node.create_subscription(PointCloud2, 'features', lambda m: seen.__setitem__(
        m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec, m), 10)
    publishers = [driver.node.create_publisher(Image, 'stereo/%s/image_raw' % side, 5)
                  for side in ('left', 'right')]
    log = open(str(tmp_path / 'tracker.log'), 'w+')

    def tracked(process):
        """Publish image pairs until three more features messages came (or a timeout)."""
        count, deadline = len(seen), time.monotonic() + 60.0
        while len(seen) < count + 3 and time.monotonic() < deadline:
            assert process.poll() is None, 'the tracker died'
            driver.stamp += 50_000_000
            for publisher, message in zip(publishers, pair(driver.stamp)):
                publisher.publish(message)
            driver.spin(lambda: False, timeout=0.05)
        return len(seen) >= count + 3

    process = None
    try:
        for attempt in range(2):
            process = subprocess.Popen([node_executable('tracker')], env=ros_env, stdout=log,
                                       stderr=subprocess.STDOUT)
            assert tracked(process), 'no features from the tracker (attempt %d)' % attempt
            features = features_from_message(seen[max(seen)])
            assert sorted(features) == list(range(6))
            if attempt == 0:
                process.send_signal(signal.SIGKILL)
                process.wait()
    finally:
        if process is not None and process.poll() is None:
            process.send_signal(signal.SIGINT)
            process.wait(timeout=30.0)
        driver.close()
        log.close()
