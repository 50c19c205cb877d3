"""The full-graph demo: bridge, tracker, learner and servo as processes on the simulated WAM.

Run ``python -m visuomotor_ros.graph_demo`` (``make demo``). Headless: the
four console scripts start as separate processes (DDS on loopback), the servo
explores until the learner's rig model is observable, the goal view is
captured at home, the arm is sent to a seeded displaced pose (~5-10 cm, ~10
degrees) with the servo idle, then the servo brings it back. Then the grasp
on the rig changes live (the bridge's grasp parameters: 3 deg pan, 3 deg tilt,
1 cm), the servo explores until the rig model has re-learned, and servos
again to a goal view captured with the new grasp. Progress goes
to stdout every few seconds; the summary to ``results/demo.json`` with plots
``results/demo_prediction_error.png``, ``results/demo_servo_error.png`` and
``results/demo_stereo_goal.png``. The visualizer runs too: ``results/demo_overlay.png`` is
the overlay topic's picture after the servo's first step. Every topic is recorded to a bag
(``demo.mcap`` in the log folder the demo prints, or ``--bag``; images thinned to one stereo
pair per simulated second), and the learner learned offline from it is compared with the
learner node's checkpoint (``bag`` in ``demo.json``).

:class:`Graph` (the processes) and :class:`Observer` (an rclpy node watching
and driving them) are reused by ``test/test_graph.py``.
"""

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, PointCloud2
from std_srvs.srv import Trigger

from visuomotor_ros.conversions import (array_from_image, nanoseconds_from_stamp,
                                        pose_stamped_from_transform, stamp_from_nanoseconds,
                                        transform_from_pose_stamped)
from visuomotor_ros.core.geometry import (invert_transform, rotation_angle,
                                          rotation_from_rotvec, transform_from)
from visuomotor_ros.interfaces import features_from_message, PREDICTED_FEATURES, \
    table_from_message
from visuomotor_ros.launch_params import launched_environment
from visuomotor_ros.paths import share_file

NODES = ('bridge', 'tracker', 'learner', 'servo')
#: A node's log line of a warning or worse.
LOG_PROBLEM = re.compile(r'\[(WARN|ERROR|FATAL)\]')


def node_command(name):
    """Return the command starting console script ``name`` (as ``ros2 run`` would find it)."""
    for folder in (os.path.join(sys.prefix, 'lib', 'visuomotor_ros'),
                   os.path.join(sys.prefix, 'bin')):
        path = os.path.join(folder, name)
        if os.access(path, os.X_OK):
            return [path]
    path = shutil.which(name)
    if path is not None:
        return [path]
    return [sys.executable, '-m', 'visuomotor_ros.nodes.' + name]


def overrides_yaml(node_name, params):
    """Return a parameter file's text setting ``params`` of ``node_name`` (in any namespace).

    Passed after the main file, its values win: a ``-p`` override is global
    (``/**``) and loses against the main file's node-specific ``/**/<node>`` entries.
    """
    lines = ['/**/%s:' % node_name, '  ros__parameters:']
    for name, value in params.items():
        lines.append('    %s: %s' % (name, json.dumps(value)))
    return '\n'.join(lines) + '\n'


def discovery_env(env=None):
    """Return an environment keeping DDS on this machine (unless already set)."""
    env = dict(os.environ if env is None else env)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    return env


class Graph:
    """The node processes, each started with the parameter file and its overrides.

    Parameters
    ----------
    log_dir : str
        Where each node's output goes (``<name>.log``).
    params_file : str, optional
        Default: the installed ``config/visuomotor.yaml``.
    env : dict, optional
    """

    def __init__(self, log_dir, params_file=None, env=None):
        self.log_dir = log_dir
        self.params_file = params_file or share_file('config', 'visuomotor.yaml')
        self.env = discovery_env(env)
        self.processes, self.logs = {}, {}

    def start(self, name, **overrides):
        """Start node ``name`` with ``use_sim_time`` and ``overrides``; return the process."""
        log = open(os.path.join(self.log_dir, name + '.log'), 'w+')
        command = node_command(name) + ['--ros-args', '--params-file', self.params_file]
        if overrides:
            path = os.path.join(self.log_dir, name + '_overrides.yaml')
            with open(path, 'w') as stream:
                stream.write(overrides_yaml(name, overrides))
            command += ['--params-file', path]
        env = launched_environment(name, self.env)  # as the launch files start it
        self.processes[name] = subprocess.Popen(command, env=env, stdout=log,
                                                stderr=subprocess.STDOUT)
        self.logs[name] = log
        return self.processes[name]

    def output(self, name):
        """Return what node ``name`` has printed so far."""
        log = self.logs[name]
        if not log.closed:
            log.flush()
        with open(log.name) as stream:
            return stream.read()

    def stop(self, name, timeout=30.0):
        """SIGINT node ``name``; return its exit code (None if it had to be killed)."""
        code = stop_process(self.processes[name], timeout)
        self.logs[name].close()
        return code

    def stop_all(self):
        """Stop every node still known (servo first, bridge last); return exit codes by name."""
        codes = {}
        order = [n for n in reversed(NODES) if n in self.processes] + [
            n for n in self.processes if n not in NODES]
        for name in order:
            if not self.logs[name].closed:
                codes[name] = self.stop(name)
        return codes


def stop_process(process, timeout=30.0):
    """SIGINT ``process`` (a ``subprocess.Popen``) if it runs; return its exit code.

    A process still running ``timeout`` s later is killed, and None returned
    (a node stuck in its shutdown must not outlive the run that started it).
    """
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        return None


def log_problems(text):
    """Return the WARN/ERROR/FATAL lines and traceback headers of a node's output."""
    return [line.strip() for line in text.splitlines()
            if LOG_PROBLEM.search(line) or line.startswith('Traceback')]


def values_of(status):
    """Return the key/values of a ``DiagnosticStatus`` as a dict."""
    return {kv.key: kv.value for kv in status.values}


class Observer:
    """An rclpy node that watches the graph and drives it (goals, modes, the goal capture)."""

    def __init__(self, name='graph_observer'):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context,
                                      parameter_overrides=[Parameter('use_sim_time',
                                                                     value=True)])
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.clock_ns = 0
        self.learner, self.servo, self.motions = [], [], []
        self.predictions, self.goals_sent = [], []
        self.ee_pose = None
        self.features = None
        self.images = {}
        reliable = QoSProfile(depth=20)
        node = self.node
        node.create_subscription(Clock, '/clock', self._on_clock, reliable)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 reliable)
        node.create_subscription(DiagnosticStatus, 'servo/status', self._on_servo, reliable)
        node.create_subscription(
            DiagnosticStatus, 'motion_status', self.motions.append,
            QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_subscription(PoseStamped, 'ee_pose', self._on_pose, reliable)
        node.create_subscription(PoseStamped, 'goal_pose', self._on_goal, reliable)
        node.create_subscription(PointCloud2, 'features', self._on_features, reliable)
        node.create_subscription(PointCloud2, 'features/predicted', self._on_predicted,
                                 reliable)
        for side in ('left', 'right'):
            node.create_subscription(Image, 'stereo/%s/image_raw' % side,
                                     lambda m, side=side: self.images.__setitem__(side, m),
                                     qos_profile_sensor_data)
        self.goal_pub = node.create_publisher(PoseStamped, 'goal_pose', 10)

    # -- recording ---------------------------------------------------------------------------
    def _on_clock(self, message):
        self.clock_ns = nanoseconds_from_stamp(message.clock)

    def _on_diagnostics(self, message):
        for status in message.status:
            if 'visuomotor learner' in status.name:
                self.learner.append((self.clock_ns, values_of(status)))

    def _on_servo(self, message):
        values = values_of(message)
        if not self.servo or self.servo[-1][1] != values:
            self.servo.append((self.clock_ns, values))

    def _on_pose(self, message):
        self.ee_pose = (nanoseconds_from_stamp(message.header.stamp),
                        transform_from_pose_stamped(message))

    def _on_goal(self, message):
        self.goals_sent.append((nanoseconds_from_stamp(message.header.stamp), self.clock_ns))

    def _on_features(self, message):
        self.features = (nanoseconds_from_stamp(message.header.stamp),
                         features_from_message(message))

    def _on_predicted(self, message):
        ids, rows = table_from_message(message, PREDICTED_FEATURES)
        if len(ids) and np.abs(rows[:, :4] - rows[:, 4:]).max() > 1e-6:  # skip a still arm
            self.predictions.append((nanoseconds_from_stamp(message.header.stamp),
                                     float(np.abs(rows[:, :4] - rows[:, 4:]).mean())))

    # -- waiting -----------------------------------------------------------------------------
    def spin_until(self, predicate, timeout, progress=None):
        """Spin until ``predicate()`` holds or ``timeout`` wall seconds pass; return it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.05)
            if progress is not None:
                progress()
        return bool(predicate())

    def wait_sim(self, seconds, timeout, progress=None):
        """Spin until simulated time advanced by ``seconds``; return whether it did."""
        target = self.clock_ns + int(seconds * 1e9)
        return self.spin_until(lambda: self.clock_ns >= target, timeout, progress)

    def wait_features_since(self, stamp_ns, timeout=30.0):
        """Spin until tracked features stamped at or after ``stamp_ns`` arrived; return whether.

        The tracker may lag the simulation under load: a goal view captured at a
        pose must come from features of that pose.
        """
        return self.spin_until(lambda: self.features is not None
                               and self.features[0] >= stamp_ns, timeout)

    def servo_values(self):
        """Return the servo's latest status values (empty before any)."""
        return self.servo[-1][1] if self.servo else {}

    def learner_values(self):
        """Return the learner's latest diagnostics values (empty before any)."""
        return self.learner[-1][1] if self.learner else {}

    # -- driving -----------------------------------------------------------------------------
    def call(self, service_type, name, request, timeout=30.0):
        """Call a service; return its response (None on timeout)."""
        client = self.node.create_client(service_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                return None
            future = client.call_async(request)
            self.spin_until(future.done, timeout)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, node_name, timeout=30.0, **params):
        """Set parameters of ``node_name`` through its service; return the results."""
        request = SetParameters.Request()
        request.parameters = [Parameter(k, value=v).to_parameter_msg()
                              for k, v in params.items()]
        response = self.call(SetParameters, '/%s/set_parameters' % node_name, request, timeout)
        return None if response is None else response.results

    def capture_goal(self, timeout=30.0):
        """Call ``/servo/capture_goal``; return the Trigger response."""
        return self.call(Trigger, '/servo/capture_goal', Trigger.Request(), timeout)

    def move_arm(self, pose, timeout):
        """Send ``pose`` to the bridge; wait until it is reached; return the final state."""
        # Newer than any goal seen on goal_pose (the servo's clock may be ahead of
        # ours): the bridge refuses a goal not newer than the last one it accepted.
        newest = max([stamp for stamp, _ in self.goals_sent], default=0)
        stamp_ns = max(self.clock_ns, newest, 1) + 7
        key = '%d.%09d' % divmod(stamp_ns, 1_000_000_000)
        self.goal_pub.publish(pose_stamped_from_transform(
            pose, stamp_from_nanoseconds(stamp_ns), 'base_link'))
        done = []

        def finished():
            for status in self.motions:
                values = values_of(status)
                if values.get('goal_stamp') == key and status.message in (
                        'reached', 'unreachable', 'rejected'):
                    done.append(status.message)
                    return True
            return False
        self.spin_until(finished, timeout)
        return done[0] if done else 'timeout'

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def displaced_pose(home, seed, translation=0.06, angle=np.radians(10.0)):
    """Return ``home @ D`` with a seeded D of exactly ``translation`` m and ``angle`` rad."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    R = rotation_from_rotvec(angle * axis / np.linalg.norm(axis))
    return home @ transform_from(R, translation * direction / np.linalg.norm(direction))


def pose_error(a, b):
    """Return (translation m, rotation rad) between two poses (4, 4)."""
    D = invert_transform(a) @ b
    return float(np.linalg.norm(D[:3, 3])), rotation_angle(D[:3, :3])


def start_graph(graph, observer, timeout=120.0, bridge=None, learner=None, servo=None):
    """Start the four nodes; return once the learner publishes diagnostics and features flow."""
    graph.start('bridge', **(bridge or {}))
    graph.start('tracker')
    graph.start('learner', **(learner or {}))
    graph.start('servo', **(servo or {}))
    ok = observer.spin_until(lambda: observer.learner and observer.features is not None
                             and observer.ee_pose is not None and observer.servo, timeout)
    if not ok:
        raise RuntimeError('the graph did not come up; logs in %s' % graph.log_dir)


def explore(observer, seconds, timeout, progress=None):
    """Put the servo in explore mode for ``seconds`` of simulated time, then idle."""
    results = observer.set_parameters('servo', mode='explore')
    if not results or not results[0].successful:
        raise RuntimeError('servo refused explore mode: %s' % results)
    if not observer.wait_sim(seconds, timeout, progress):
        raise RuntimeError('simulated time stalled while exploring')
    observer.set_parameters('servo', mode='idle')


def servo_to_goal(observer, max_iterations, timeout, progress=None):
    """Switch the servo to servo mode; wait until it converges or gives up; return a record.

    Returns the per-iteration image errors, the final status values and whether it converged.
    """
    start = len(observer.servo)
    observer.set_parameters('servo', mode='servo')

    def done():
        values = observer.servo_values()
        return len(observer.servo) > start and values.get('mode') == 'servo' and (
            values.get('state') == 'converged'
            or int(values.get('iteration', 0)) > max_iterations)
    converged = observer.spin_until(done, timeout, progress)
    errors = {}
    for _, values in observer.servo[start:]:
        if values.get('mode') == 'servo' and values.get('image_error_px') != 'nan':
            errors.setdefault(int(values['iteration']), float(values['image_error_px']))
    final = observer.servo_values()
    observer.set_parameters('servo', mode='idle')
    return {'errors': [errors[k] for k in sorted(errors)], 'final': final,
            'converged': converged and final.get('state') == 'converged'}


def hold_at_goal(observer, seconds, progress=None):
    """Servo at the reached goal for ``seconds`` (wall), then idle as long; return the states.

    What a user's session ends with: the servo holds ``converged`` while the
    goal holds, then is switched to ``idle``. Returns the servo states seen in
    each half (``servo/status`` ``state``).
    """
    seen = {}
    for mode in ('servo', 'idle'):
        start = len(observer.servo)
        observer.set_parameters('servo', mode=mode)
        observer.spin_until(lambda: False, seconds, progress)
        seen[mode] = sorted({values.get('state', '') for _, values in observer.servo[start:]
                             if values.get('mode') == mode})
    return {'seconds_each': seconds, 'servo_states_in_servo_mode': seen['servo'],
            'servo_states_in_idle_mode': seen['idle']}


def start_recording(observer, path, thin_period=1.0):
    """Record every topic of the graph to the bag ``path`` (a :class:`BagRecording`).

    Images are thinned to one stereo pair per ``thin_period`` seconds of their
    stamps. Start it before the graph, so that the first messages are recorded too.
    """
    from visuomotor_ros.recording import BagRecording
    return BagRecording(path, thin_period)


def start_recorded_graph(graph, observer, recording, timeout=120.0, bridge=None, learner=None,
                         servo=None, learned_topic='/visuomotor/parameters'):
    """Start the four nodes so that the bag holds every frame the learner learns.

    The tracker (the source of the frames) starts only once the recorder is
    subscribed to the learner's parameters (one message per learned frame)
    and matched with the learner's publisher; then as :func:`start_graph`.
    """
    graph.start('bridge', **(bridge or {}))
    graph.start('learner', **(learner or {}))
    graph.start('servo', **(servo or {}))
    if not observer.spin_until(lambda: recording.recorder.matched(learned_topic)
                               and recording.recorder.matched('/joint_states'), timeout):
        raise RuntimeError('the recorder did not subscribe to %s; logs in %s'
                           % (learned_topic, graph.log_dir))
    graph.start('tracker')
    ok = observer.spin_until(lambda: observer.learner and observer.features is not None
                             and observer.ee_pose is not None and observer.servo, timeout)
    if not ok:
        raise RuntimeError('the graph did not come up; logs in %s' % graph.log_dir)


def stop_recording(observer, graph, recorder, timeout=60.0,
                   parameters_topic='/visuomotor/parameters'):
    """Stop the tracker, let the learner finish, close the bag; return the frames it learned.

    With the tracker stopped no frame is left to learn; the bag is closed once
    the learner's diagnostics (published after the stop) count as many learned
    frames as the bag holds of its parameters, one per learned frame, so that
    the bag holds every frame the learner learned (see
    :mod:`visuomotor_ros.learn_from_bag`). Returns the learner's count
    (``frames_learned``), or -1 if its diagnostics did not come.
    """
    graph.stop('tracker')
    start = len(observer.learner)

    def settled():
        if len(observer.learner) < start + 2:
            return False
        learned = int(observer.learner[-1][1].get('frames_learned', -1))
        return learned == recorder.writer.counts.get(parameters_topic, 0)
    observer.spin_until(settled, timeout)
    frames = int(observer.learner[-1][1].get('frames_learned', -1)) if \
        len(observer.learner) > start else -1
    recorder.close()
    return frames


class OverlaySnapshots:
    """Keeps the first overlay (``visuomotor/overlay``) stamped after the servo's first step.

    The step is the first ``goal_pose`` the observer saw stamped after
    ``after_ns``; the picture then shows where the learner predicts the
    targets to go, before the arm moved. The newest overlay is kept too.
    """

    def __init__(self, observer, after_ns, topic='visuomotor/overlay'):
        self.observer, self.after_ns = observer, after_ns
        self.first = self.later = self.newest = None
        self.subscription = observer.node.create_subscription(Image, topic, self._on_image,
                                                              QoSProfile(depth=5))

    def _on_image(self, message):
        self.newest = message
        if self.first is not None:
            return
        steps = [stamp for stamp, _ in self.observer.goals_sent if stamp > self.after_ns]
        if steps and nanoseconds_from_stamp(message.header.stamp) > min(steps):
            if self.observer.servo_values().get('iteration') == '1':
                self.first = message   # during the first step
            elif self.later is None:
                self.later = message   # a loaded host drew nothing during it

    def picture(self):
        """Return the overlay during the first step (else the first after it, or the newest)."""
        for picture in (self.first, self.later, self.newest):
            if picture is not None:
                return picture
        return None


def write_overlay_png(path, message):
    """Write an overlay message (bgr8) as a PNG; return the path."""
    import cv2
    if not cv2.imwrite(path, array_from_image(message, 'bgr8')):
        raise OSError('cannot write %s' % path)
    return path


def finish_recording(observer, graph, recording, checkpoint, bag):
    """Close the bag, stop the learner, learn offline from the bag; return the bag's record.

    The record holds the exit codes of the tracker and the learner (stopped here).

    The offline learner (:mod:`visuomotor_ros.learn_from_bag`) replays the frames the
    learner node learned; the record says how far its file is from the node's checkpoint.
    """
    from visuomotor_ros.learn_from_bag import (checkpoint_difference, frames_from_bag, learn,
                                               learner_params_from_file)
    from visuomotor_ros.recording import bag_topics
    learned = stop_recording(observer, graph, recording)
    codes = {'tracker': graph.processes['tracker'].returncode,
             'learner': graph.stop('learner')}  # the learner saves its checkpoint
    params = learner_params_from_file(graph.params_file)
    frames, source, unpaired = frames_from_bag(bag, params)
    offline = checkpoint + '.offline.npz'
    learn(frames, params).save(offline)
    topics = bag_topics(bag)
    try:
        difference = checkpoint_difference(checkpoint, offline)
    except ValueError as error:  # not the same model: say how
        difference = 'the files differ: %s' % error
    return {'path': os.path.abspath(bag), 'megabytes': os.path.getsize(bag) / 1e6,
            'topics': {topic: count for topic, (_, count) in sorted(topics.items())},
            'frames_learned_online': learned, 'frames_replayed': len(frames),
            'frames_without_pose': unpaired, 'joint_states_filled_in': dict(recording.filled),
            'offline_vs_online_largest_difference': difference,
            'exit_codes': codes}


def _progress_printer(observer, period):
    last = [0.0]

    def progress():
        now = time.monotonic()
        if now - last[0] < period:
            return
        last[0] = now
        values, servo = observer.learner_values(), observer.servo_values()
        print('  t_sim %6.1f s | rig model observable %s (%s frames, reprojection %s px) | '
              'live prediction error %s px | servo %s %s' % (
                  observer.clock_ns / 1e9, values.get('rig_observable', '-'),
                  values.get('rig_frames', '-'), values.get('rig_reprojection_rms_px', '-'),
                  values.get('prediction_error_px', '-'), servo.get('mode', '-'),
                  servo.get('hold', '')), flush=True)
    return progress


def _plots(results_dir, observer, record, goal_images):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    t = np.array([p[0] for p in observer.predictions]) / 1e9
    e = np.array([p[1] for p in observer.predictions])
    figure, axis = plt.subplots(figsize=(7, 3.5))
    if len(e):
        axis.plot(t, e, '.', ms=2, alpha=0.4, label='per frame')
        window = min(50, len(e))
        axis.plot(t[window - 1:], np.convolve(e, np.ones(window) / window, 'valid'),
                  label='running mean (%d frames)' % window)
    axis.set(xlabel='simulated time (s)', ylabel='mean |predicted - measured| (px)',
             yscale='log', title='Live prediction error of the learner')
    axis.legend()
    figure.tight_layout()
    figure.savefig(os.path.join(results_dir, 'demo_prediction_error.png'), dpi=110)
    plt.close(figure)
    figure, axis = plt.subplots(figsize=(5, 3.5))
    errors = record['errors']
    axis.semilogy(range(len(errors)), errors, 'o-')
    axis.axhline(record['tolerance'], color='grey', ls='--', label='tolerance')
    axis.set(xlabel='servo iteration', ylabel='mean |s - s*| (px)', title='Servo image error')
    axis.legend()
    figure.tight_layout()
    figure.savefig(os.path.join(results_dir, 'demo_servo_error.png'), dpi=110)
    plt.close(figure)
    if goal_images:
        figure, axes = plt.subplots(1, 2, figsize=(10, 4))
        for axis, side in zip(axes, ('left', 'right')):
            axis.imshow(goal_images[side])
            axis.set_title('%s camera at the goal' % side)
            axis.axis('off')
        figure.tight_layout()
        figure.savefig(os.path.join(results_dir, 'demo_stereo_goal.png'), dpi=100)
        plt.close(figure)


#: The live grasp change of the demo (Fig. 5 of the paper): 3 deg pan, 3 deg tilt, 1 cm.
GRASP_CHANGE = {'grasp_pan': float(np.radians(3.0)), 'grasp_tilt': float(np.radians(3.0)),
                'grasp_offset': [0.01, 0.0, 0.0]}


def explore_until_observable(observer, max_seconds, timeout, progress=None, alarms=0):
    """Explore until the learner's rig model is observable; return the simulated seconds.

    Observable after at least ``alarms`` change alarms (re-learning after a grasp
    change), judged on learner diagnostics stamped after the start. Returns None
    if it is not within ``max_seconds`` of simulated time; the servo is idle after.
    """
    start = observer.clock_ns
    results = observer.set_parameters('servo', mode='explore')
    if not results or not results[0].successful:
        raise RuntimeError('servo refused explore mode: %s' % results)

    def ready():
        fresh = [v for t, v in observer.learner if t > start]
        return bool(fresh) and fresh[-1].get('rig_observable') == 'True' and int(
            fresh[-1].get('rig_change_alarms', 0)) >= alarms

    observer.spin_until(lambda: ready() or observer.clock_ns - start >= max_seconds * 1e9,
                        timeout, progress)
    observer.set_parameters('servo', mode='idle')
    return (observer.clock_ns - start) / 1e9 if ready() else None


def servo_episode(observer, home, seed, max_iterations, timeout, progress=None,
                  overlays=False):
    """Capture the goal view at ``home``, displace the arm (seeded), servo back; return a record.

    With ``overlays`` the record holds the overlay picture after the servo's first step.
    """
    assert observer.move_arm(home, 60.0) == 'reached', 'the arm did not return home'
    observer.wait_sim(0.5, 30.0)
    assert observer.wait_features_since(observer.clock_ns), 'no features at home'
    capture = observer.capture_goal()
    print('goal captured at home: %s' % capture.message, flush=True)
    goal_images = {side: array_from_image(m) for side, m in observer.images.items()}
    displaced = displaced_pose(home, seed)
    state = observer.move_arm(displaced, 60.0)
    offset = pose_error(home, displaced)
    print('arm displaced by %.1f mm, %.1f deg: %s' % (
        1000 * offset[0], np.degrees(offset[1]), state), flush=True)
    observer.wait_sim(0.5, 30.0)
    snapshots = OverlaySnapshots(observer, observer.clock_ns) if overlays else None
    record = servo_to_goal(observer, max_iterations, timeout, progress)
    observer.wait_sim(0.3, 30.0)
    final = pose_error(home, observer.ee_pose[1])
    record.update(goal_images=goal_images, offset=offset, final_pose=final,
                  overlay=snapshots.picture() if snapshots else None)
    return record


def episode_summary(record):
    """Return the JSON figures of one servo episode."""
    return {
        'displacement_mm_deg': [1000 * record['offset'][0],
                                float(np.degrees(record['offset'][1]))],
        'servo_converged': record['converged'],
        'servo_iterations': int(record['final'].get('iteration', 0)),
        'servo_image_errors_px': record['errors'],
        'final_image_error_px': float(record['final'].get('image_error_px', 'nan')),
        'final_pose_error_mm_deg': [1000 * record['final_pose'][0],
                                    float(np.degrees(record['final_pose'][1]))],
    }


def run_demo(max_explore_seconds=30.0, seed=3, results_dir='results', tolerance=0.05,
             max_iterations=10, timeout=600.0, bag=None, thin_period=1.0, hold_seconds=0.0,
             name='demo', pictures=True):
    """Run the whole demo; return the summary dict (also written to ``results/<name>.json``).

    Explores only until the learner's rig model is observable (at most
    ``max_explore_seconds`` of simulated time), captures the goal view, is
    displaced and servos back; then changes the grasp on the rig live (the
    bridge's grasp parameters, :data:`GRASP_CHANGE`), explores until the rig
    model has re-learned, and servos again to a goal view captured with the
    new grasp; with ``hold_seconds``, it then holds at that goal and idles
    (:func:`hold_at_goal`). Every topic goes to the bag ``bag`` (default
    ``<log folder>/demo.mcap``), images thinned to one stereo pair per
    ``thin_period`` s of simulated time. ``log_problems`` lists every node's
    WARN/ERROR lines. The summary is written to ``<results_dir>/<name>.json``, the
    pictures (``pictures``) to ``<results_dir>/demo_*.png``.
    """
    os.makedirs(results_dir, exist_ok=True)
    log_dir = tempfile.mkdtemp(prefix='visuomotor-demo-')
    bag = bag or os.path.join(log_dir, 'demo.mcap')
    checkpoint = os.path.join(log_dir, 'learner.npz')
    started = time.monotonic()
    graph = Graph(log_dir)
    observer = Observer()
    summary, stopped = {}, {}
    recording = start_recording(observer, bag, thin_period)
    try:
        print('starting bridge, tracker, learner, servo, visualizer (logs in %s); recording '
              'every topic to %s' % (log_dir, bag), flush=True)
        start_recorded_graph(graph, observer, recording, servo={'tolerance': tolerance},
                             learner={'checkpoint_path': checkpoint, 'checkpoint_period': 0.0})
        graph.start('visualizer', ground_truth=True)
        summary, first = _demo_episodes(observer, max_explore_seconds, seed, tolerance,
                                        max_iterations, timeout, started)
        if hold_seconds > 0.0:
            print('holding at the goal for %g s, then idle for %g s'
                  % (hold_seconds, hold_seconds), flush=True)
            summary['hold'] = hold_at_goal(observer, hold_seconds)
        if pictures:
            _demo_pictures(results_dir, observer, first, tolerance, summary)
        summary['bag'] = finish_recording(observer, graph, recording, checkpoint, bag)
        stopped = summary['bag'].pop('exit_codes')
        recording = None
    finally:
        if recording is not None:
            recording.close()
        observer.close()
        codes = graph.stop_all()
        summary['exit_codes'] = dict(stopped, **codes)
    summary['log_problems'] = {name: log_problems(graph.output(name))
                               for name in graph.processes}
    summary['log_problem_counts'] = {name: len(lines)
                                     for name, lines in summary['log_problems'].items()}
    with open(os.path.join(results_dir, name + '.json'), 'w') as stream:
        json.dump(summary, stream, indent=2)
    return summary


def _demo_episodes(observer, max_explore_seconds, seed, tolerance, max_iterations, timeout,
                   started):
    """Explore, servo, change the grasp, re-explore, servo again; return (summary, first).

    ``first`` is the record of the first servo episode (:func:`servo_episode`,
    with overlays); the summary's wall time counts from ``started``
    (``time.monotonic()``).
    """
    progress = _progress_printer(observer, 5.0)
    home = observer.ee_pose[1]
    print('exploring until the rig model is observable (at most %g s of simulated time)'
          % max_explore_seconds, flush=True)
    explored = explore_until_observable(observer, max_explore_seconds, timeout, progress)
    learned = dict(observer.learner_values())
    print('rig model observable after %s s of simulated time' % explored, flush=True)
    first = servo_episode(observer, home, seed, max_iterations, timeout, progress,
                          overlays=True)
    relearned, after, second = _after_grasp_change(observer, home, seed + 1,
                                                   max_explore_seconds, max_iterations,
                                                   timeout, progress)
    return {
        'explore_seconds_sim': explored,
        'rig_frames': int(learned.get('rig_frames', 0)),
        'rig_reprojection_rms_px': float(learned.get('rig_reprojection_rms_px', 'nan')),
        'live_prediction_error_px': float(learned.get('prediction_error_px', 'nan')),
        'live_prediction_error_lx_ly_rx_ry_px': [
            float(v) for v in learned.get('prediction_error_lx_ly_rx_ry_px', '').split()],
        **episode_summary(first),
        'servo_tolerance_px': tolerance,
        'grasp_change': GRASP_CHANGE,
        'grasp_change_alarms': int(after.get('rig_change_alarms', 0)),
        'reexplore_seconds_sim': relearned,
        'after_grasp_change': episode_summary(second),
        'wall_seconds': time.monotonic() - started,
    }, first


def _after_grasp_change(observer, home, seed, max_explore_seconds, max_iterations, timeout,
                        progress):
    """Change the grasp live (:data:`GRASP_CHANGE`), re-learn, servo with a new goal view.

    Returns the simulated seconds it explored, the learner's values after it
    re-learned, and the servo episode's record (displaced by ``seed``).
    """
    print('changing the grasp on the rig live: %s' % GRASP_CHANGE, flush=True)
    results = observer.set_parameters('bridge', **GRASP_CHANGE)
    if not results or not all(r.successful for r in results):
        raise RuntimeError('the bridge refused the grasp change: %s' % results)
    alarms = int(observer.learner_values().get('rig_change_alarms', 0)) + 1
    relearned = explore_until_observable(observer, max_explore_seconds, timeout, progress,
                                         alarms=alarms)
    after = dict(observer.learner_values())
    print('rig model re-learned after %s s of simulated time' % relearned, flush=True)
    return relearned, after, servo_episode(observer, home, seed, max_iterations, timeout,
                                           progress)


def _demo_pictures(results_dir, observer, first, tolerance, summary):
    """Write the demo's plots and its overlay picture (its path into ``summary``)."""
    first['tolerance'] = tolerance
    _plots(results_dir, observer, first, first['goal_images'])
    if first['overlay'] is not None:
        summary['overlay'] = write_overlay_png(os.path.join(results_dir, 'demo_overlay.png'),
                                               first['overlay'])


def main(argv=None):
    """Run the demo and print its summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--max-explore-seconds', type=float, default=30.0,
                        help='simulated seconds of exploration at most, each time (it stops '
                             'as soon as the rig model is observable)')
    parser.add_argument('--seed', type=int, default=3, help='seed of the displaced pose')
    parser.add_argument('--results', default='results', help='output folder')
    parser.add_argument('--tolerance', type=float, default=0.05,
                        help='servo tolerance (px); the node default is 1 px')
    parser.add_argument('--bag', default=None,
                        help='the bag to write (default: demo.mcap in the log folder)')
    parser.add_argument('--thin-period', type=float, default=1.0,
                        help='simulated seconds between the stereo pairs kept in the bag')
    parser.add_argument('--hold-seconds', type=float, default=0.0,
                        help='after the second episode, servo at its goal for this many wall '
                             'seconds, then idle as long (a session to count warnings over)')
    parser.add_argument('--name', default='demo', help='the summary: <results>/<name>.json')
    parser.add_argument('--no-pictures', action='store_true', help='write no demo_*.png')
    args = parser.parse_args(argv)
    summary = run_demo(args.max_explore_seconds, args.seed, args.results, args.tolerance,
                       bag=args.bag, thin_period=args.thin_period,
                       hold_seconds=args.hold_seconds, name=args.name,
                       pictures=not args.no_pictures)
    print('\nsummary')
    for key, value in summary.items():
        print('  %s: %s' % (key, value))
    pictures = '' if args.no_pictures else ' and demo_*.png'
    print('written %s/%s.json%s' % (args.results, args.name, pictures))
    if 'bag' in summary:
        print('bag of %d topics: %s (open it in Foxglove, or `ros2 bag info` it)' % (
            len(summary['bag']['topics']), summary['bag']['path']))


if __name__ == '__main__':
    main()
