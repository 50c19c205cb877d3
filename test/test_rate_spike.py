"""Rate spike: features and joint states at 10x the graph's rate into a learner and a servo.

The learner and the servo run as their console-script processes (wall clock,
no bridge). This test publishes synthetic-rig features and the matching WAM
joint states (``test_learner_node.frames``: the ready pose every other
frame, seeded random joint offsets between), with equal stamps, at 150 Hz
(the graph's bridge runs at 15 Hz, ``config/visuomotor.yaml``), plus a goal
view for the servo, which is set to servo with an unreachable
``min_targets`` so that every control period it pairs the newest parameters
with a hand pose, computes the image error and holds ``too_few_targets``
without sending a command. Checks, from the
learner's diagnostics, the servo's status and ``/proc/<pid>/status``: the
learner's buffers stay at or below their caps (one pending features message,
``pose_buffer`` poses with the oldest evicted, the queue of visited states),
both nodes keep processing until the end of the spike (frames learned and
servo errors on fresh data keep coming), and neither node's resident memory
grows by more than a generous bound over the second half of the spike.
Nothing asserts a rate or a duration; the achieved publishing rate is printed.
"""

import time

from conftest import running_node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState, PointCloud2
from test_learner_node import frames as synthetic_frames

from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import WAM_DH
from visuomotor_ros.interfaces import features_message

NOMINAL_HZ = 15.0          # the bridge's camera_rate in config/visuomotor.yaml
SPIKE_HZ = 10 * NOMINAL_HZ
SPIKE_FRAMES = 1500        # 10 s at 150 Hz
POSE_BUFFER = 120
QUEUE_LENGTH = 48
WAITING_FRAMES = 3  # the learner's default waiting_frames
GROWTH_MB = 30.0
FRAME = 'left_camera_optical'  # the tracker's (the left image's) frame


def rss_mb(pid):
    """Return the resident memory of process ``pid`` (MB)."""
    with open('/proc/%d/status' % pid) as stream:
        for line in stream:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    raise AssertionError('no VmRSS for %d' % pid)


class Driver:
    """Publishes the spike and records the learner's diagnostics and the servo's status."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('spike_driver', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.learner, self.servo = [], []
        qos = QoSProfile(depth=50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      qos)
        self.node.create_subscription(DiagnosticStatus, 'servo/status', self._on_servo, qos)
        self.features_pub = self.node.create_publisher(PointCloud2, 'features', 10)
        self.goal_pub = self.node.create_publisher(PointCloud2, 'goal_features', 10)
        self.joints_pub = self.node.create_publisher(JointState, 'joint_states', 10)
        self.phase = 'start'

    def _on_diagnostics(self, message):
        for status in message.status:
            if 'visuomotor learner' in status.name:
                self.learner.append((self.phase, {kv.key: kv.value for kv in status.values}))

    def _on_servo(self, message):
        self.servo.append((self.phase, {kv.key: kv.value for kv in message.values}))

    def spin(self, predicate, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not predicate():
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def test_learner_and_servo_stay_bounded_under_ten_times_the_feature_rate(tmp_path, ros_env):
    common = ['-p', 'use_sim_time:=false', '-p', 'pose_buffer:=%d' % POSE_BUFFER]
    learner_args = ['--ros-args'] + common + ['-p', 'queue_length:=%d' % QUEUE_LENGTH,
                                              '-p', 'diagnostics_period:=0.5']
    servo_args = ['--ros-args'] + common + ['-p', 'mode:=servo', '-p', 'min_targets:=1000',
                                            '-p', 'control_period:=0.05']
    driver = Driver()
    names = WAM_DH.names
    try:
        with running_node('learner', learner_args, ros_env, str(tmp_path / 'learner.log')) \
                as learner, running_node('servo', servo_args, ros_env,
                                         str(tmp_path / 'servo.log')) as servo:
            assert driver.spin(lambda: driver.learner and driver.servo, 60.0), \
                'no diagnostics from the learner or no servo status'
            frames = [(q, f) for _, q, f in synthetic_frames(SPIKE_FRAMES)]
            goal = frames[0][1]
            assert driver.spin(lambda: (driver.goal_pub.publish(features_message(
                goal, stamp_from_nanoseconds(time.time_ns()), FRAME)) or driver.servo[-1][1].get(
                'goal_targets') == str(len(goal))), 30.0), 'the servo took no goal'
            memory = []
            started = time.monotonic()
            for k, (q, features) in enumerate(frames):
                driver.phase = 'first' if k < SPIKE_FRAMES // 2 else 'second'
                stamp = stamp_from_nanoseconds(time.time_ns())
                driver.joints_pub.publish(joint_state_from_positions(names, q, stamp=stamp))
                driver.features_pub.publish(features_message(features, stamp, FRAME))
                if k % 50 == 0:
                    memory.append((driver.phase, rss_mb(learner.pid), rss_mb(servo.pid)))
                due = started + (k + 1) / SPIKE_HZ
                while True:  # serve callbacks until the next frame is due
                    driver.executor.spin_once(timeout_sec=0.0)
                    if time.monotonic() >= due:
                        break
                    time.sleep(min(0.002, max(0.0, due - time.monotonic())))
            achieved = SPIKE_FRAMES / (time.monotonic() - started)
            driver.phase = 'after'
            end = len(driver.learner)
            assert driver.spin(lambda: len(driver.learner) >= end + 2, 30.0)
            memory.append(('after', rss_mb(learner.pid), rss_mb(servo.pid)))
            logs = [(tmp_path / name).read_text() for name in ('learner.log', 'servo.log')]
    finally:
        driver.close()

    during = [v for phase, v in driver.learner if phase in ('first', 'second', 'after')]
    final = driver.learner[-1][1]
    print('\npublished %d frames at %.0f Hz (target %.0f Hz); learner: %s frames learned, '
          '%s dropped, pose buffer %s/%s (%s evicted), queue %s/%s; RSS (start, half, end) '
          'learner %.1f %.1f %.1f MB, servo %.1f %.1f %.1f MB' % (
              SPIKE_FRAMES, achieved, SPIKE_HZ, final['frames_learned'],
              final['frames_dropped'], final['pose_buffer_length'],
              final['pose_buffer_capacity'], final['poses_evicted'], final['queue_length'],
              final['queue_capacity'], memory[0][1], memory[len(memory) // 2][1],
              memory[-1][1], memory[0][2], memory[len(memory) // 2][2], memory[-1][2]))
    # Buffers at or below their caps in every diagnostics message of the spike.
    assert len(during) >= 5
    for values in during:
        assert int(values['pending_features']) <= WAITING_FRAMES, values
        assert int(values['pose_buffer_length']) <= POSE_BUFFER, values
        assert int(values['queue_length']) <= QUEUE_LENGTH, values
    # The pose buffer is bounded by its cap, not by a lack of poses.
    assert int(final['pose_buffer_length']) == POSE_BUFFER
    assert int(final['poses_evicted']) > 0
    assert int(final['features_rejected']) == 0 and int(final['poses_rejected']) == 0
    # The learner keeps learning to the end of the spike.
    second = [int(v['frames_learned']) for phase, v in driver.learner if phase == 'second']
    first = [int(v['frames_learned']) for phase, v in driver.learner if phase == 'first']
    assert first and second and max(second) > max(first), (first, second)
    assert int(final['rig_frames']) > 0   # the default (hybrid) learner's rig model
    # The servo kept pairing fresh parameters with poses until the end: image errors on new
    # data (too_few_targets is computed after the freshness and pose checks).
    errors = {v['image_error_px'] for phase, v in driver.servo
              if phase == 'second' and v.get('hold') == 'too_few_targets'}
    assert len(errors) >= 3, [v for _, v in driver.servo[-5:]]
    # Resident memory: bounded growth over the second half and after the spike.
    for column, name in ((1, 'learner'), (2, 'servo')):
        half = [m[column] for m in memory if m[0] in ('second', 'after')]
        assert max(half) - half[0] < GROWTH_MB, (name, half)
    for text in logs:
        assert '[ERROR]' not in text and 'Traceback' not in text, text[-2000:]
