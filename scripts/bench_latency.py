#!/usr/bin/env python3
"""Benchmark the latency from a features message to the servo's goal message, over DDS.

A learner node and a servo node run as real processes (loopback DDS, own
domain). The learner starts from a checkpoint trained here on the synthetic
rig (no calibration is given to the nodes); the servo is in servo mode with a
goal view. This script plays the robot and the tracker: it publishes the hand
pose and the stereo features of a start pose, waits for the servo's goal,
reports that motion 'reached', moves its synthetic hand to the goal and,
``--gap`` s later (the learner has finished learning the last frame by then),
publishes the next features — so each sample is one full pass
features -> learner (learn + parameters) -> servo (solve) -> goal. As in
the graph, the hand pose of a frame comes before its features
(``POSE_LEAD_S``: the bridge publishes it with the images, the tracker its
features after the image work), and the features go out as the tracker
sends them, serialized (``features_message(serialized=True)``).

Figures (wall time, this process's clock at publish and at receipt; the
probe node of this process spins the nodes' ``DirectExecutor``, so that no
executor work of its own is in them), in two sets of ``--samples`` passes:

- features -> goal (end to end), median / p90 / max, against the goals of 5 ms
  (median) and 10 ms (p90): the first set, the probe not subscribed to the
  PARAMETERS topic, so that the learner's answer has the servo as its only
  reader, as on the graph's path (the two sets alternate in ``BLOCKS``
  blocks, after ``WARMUP`` passes that are not kept: :func:`alternate`);
- features -> parameters (the learner's share): the second set, the probe
  subscribed to PARAMETERS too (``Probe.watch_parameters``). That second
  reader is one more delivery in the learner's publish and one more process
  woken beside the servo on the two cores, so this set's features -> goal is
  reported apart (``features_to_goal_watched_ms``);
- the transport floor (``floor_ms``): the same figures of both sets through
  two stand-in processes that answer at once with prebuilt serialized
  messages of the same sizes (the nodes' ``DirectExecutor``, the same topics,
  taken raw as the nodes take them), measured first in the same run: what DDS
  and the nodes' executor take without any work of the nodes.

``--stages`` measures instead, in this process and without DDS, what each
node does on the path (the same functions in the same order: the learner's
reading of the serialized features message (``unpack_table``) and its parsing,
:func:`~visuomotor_ros.nodes.learner.parameter_rows` and its parts, the
serialized PARAMETERS message (``table_bytes``); the servo's reading and
parsing of it, its machine's clock step (the node's ``_now``) and decision
with ``servo_step`` and ``solve_transform`` in it, the goal message's bytes
(``pose_stamped_bytes``: the node publishes them serialized)), in CPU time of this thread
(``time.thread_time``, what a shared machine inflates least) and wall time,
median / p90 per stage; the learning of each frame follows its parameters, as
in the node, but is not on the path. Run back to back, the stages are warm;
``--idle S`` sleeps S seconds before each frame (once its message is made), as
a node waits for its next message: a core left idle loses its caches (and a
virtual machine's core may be given to another), and what the path costs
then, cold, is what it costs in the graph.

``--hops`` runs the end-to-end passes with the nodes under
:func:`traced_node` (the real nodes, their callback on the path and the
publish of their answer timed) and splits each pass of the first set (the
probe off PARAMETERS) into ``HOPS``: the deliveries (each with its publish
call, ``CALLS``) and each node's work.

Usage: ``python scripts/bench_latency.py [--samples N] [--budget B] [--quick]
[--stages [--idle S] | --hops] [--results DIR]``; writes ``bench_latency.json``
(``--stages``: ``bench_latency_stages.json``, with ``--idle``
``bench_latency_stages_idle.json``; ``--hops``: ``bench_latency_hops.json``) in
``--results`` (default ``results/``; ``--quick``, a smoke run of 10 samples,
writes to a temporary folder unless ``--results`` is given) and appends one
line per run to the ``_history.jsonl`` beside it.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '31')  # outside the tests' 50-99

GOAL_MS = 5.0      # median, features -> goal (issue: <= 5 ms median, <= 10 ms p90)
GOAL_P90_MS = 10.0
FRAME = 'left_camera_optical'  # the servo's default features_frame
#: The hand pose is published this long before its features (s): in the graph it comes with
#: the images and the features after the tracker's work, so it is not on the path.
POSE_LEAD_S = 0.02
#: Seconds the probe waits after subscribing to PARAMETERS or dropping it (for the match).
WATCH_S = 2.0
#: The passes off and on PARAMETERS alternate in this many blocks each (a slow drift of the
#: shared machine falls on both sets), after WARMUP passes that are not kept.
BLOCKS = 5
WARMUP = 5


def train_checkpoint(path, budget, seed, frames=300):
    """Train the node's default learner on the synthetic rig; save it; return (rig, targets)."""
    from visuomotor_ros import synthetic
    from visuomotor_ros.core.learner import VisuomotorLearner
    from visuomotor_ros.nodes.learner import learner_config, LearnerParams
    params = LearnerParams(budget=budget)
    learner = VisuomotorLearner(learner_config(params))
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=0.25)
    home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, home, rig, n=4)
    for k, E in enumerate(synthetic.explore_poses(rng, home, frames, 0.15, 0.06)):
        learner.observe(rig.observe(E, targets, rng), E)
        if (k + 1) % 100 == 0:
            print('  training the checkpoint: %d/%d frames' % (k + 1, frames), flush=True)
    learner.save(path)
    return rig, targets, home


def executable(name):
    """Return the path of a console script of the package (colcon or pip layout)."""
    for folder in (os.path.join(sys.prefix, 'lib', 'visuomotor_ros'),
                   os.path.join(sys.prefix, 'bin')):
        path = os.path.join(folder, name)
        if os.access(path, os.X_OK):
            return path
    raise FileNotFoundError('no %s executable under %s' % (name, sys.prefix))


class Probe:
    """The script's node: publishes poses and features, receives parameters and goals."""

    def __init__(self, node):
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import PointCloud2
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        self.node = node
        self.pose_pub = node.create_publisher(PoseStamped, 'ee_pose', 10)
        self.features_pub = node.create_publisher(PointCloud2, 'features', 10)
        self.goal_features_pub = node.create_publisher(PointCloud2, 'goal_features', 10)
        self.status_pub = node.create_publisher(
            DiagnosticStatus, 'motion_status',
            QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.event = threading.Event()
        self.parameters_at = None
        self.goal = None
        self.parameters_sub = None
        node.create_subscription(PoseStamped, 'goal_pose', self._on_goal, 10, raw=True)

    def watch_parameters(self, on):
        """Subscribe to PARAMETERS (``on``: the learner's share is timed) or drop the subscription.

        Only the arrival time counts: taken raw, not converted (the conversion of
        86 fields would compete for the cores with the servo it measures). Waits
        ``WATCH_S`` after either, for the learner's publisher to match the
        subscription or to drop it.
        """
        from sensor_msgs.msg import PointCloud2
        if on and self.parameters_sub is None:
            self.parameters_sub = self.node.create_subscription(
                PointCloud2, 'visuomotor/parameters', self._on_parameters, 10, raw=True)
            time.sleep(WATCH_S)
        elif not on and self.parameters_sub is not None:
            self.node.destroy_subscription(self.parameters_sub)
            self.parameters_sub = None
            time.sleep(WATCH_S)

    def _on_parameters(self, message):
        if self.parameters_at is None:
            self.parameters_at = time.perf_counter()

    def _on_goal(self, data):
        from geometry_msgs.msg import PoseStamped
        from rclpy.serialization import deserialize_message
        received = time.perf_counter()  # on arrival; read after
        self.goal = (received, deserialize_message(data, PoseStamped))
        self.event.set()


def alternate(probe, samples, one_pass):
    """Return ``samples`` records of passes off PARAMETERS and ``samples`` on, alternating.

    ``one_pass()`` makes one pass and returns its record, or None when no goal
    came. After ``WARMUP`` passes that are not kept, the two sets are made in
    ``BLOCKS`` blocks each, off then on, each block trying at most four times
    its size; the probe is off PARAMETERS on return.
    """
    size = -(-samples // BLOCKS)
    for _ in range(WARMUP):
        one_pass()
    sets = {False: [], True: []}
    for block in range(BLOCKS):
        for watched in (False, True):
            probe.watch_parameters(watched)
            kept, want, tries = sets[watched], min(samples, (block + 1) * size), 0
            while len(kept) < want and tries < 4 * size:
                tries += 1
                record = one_pass()
                if record is not None:
                    kept.append(record)
    probe.watch_parameters(False)
    return sets[False], sets[True]


def figures(values, largest=False):
    """Return ``{median, p90}`` of ``values`` (with ``max`` if ``largest``); None if empty."""
    if not len(values):
        return None
    out = {'median': float(np.median(values)), 'p90': float(np.percentile(values, 90))}
    return dict(out, max=float(np.max(values))) if largest else out


def write_report(report, output, keys):
    """Write ``report`` to ``output`` (.json); add its ``keys`` to ``<output>_history.jsonl``."""
    os.makedirs(os.path.dirname(output) or '.', exist_ok=True)
    with open(output, 'w') as stream:
        json.dump(report, stream, indent=2)
    with open(output[:-len('.json')] + '_history.jsonl', 'a') as stream:
        stream.write(json.dumps({key: report[key] for key in keys}) + '\n')


#: ``--hops``: per node, its callback on the path and the topic of the answer it publishes.
TRACED = {'learner': ('_on_features', 'visuomotor/parameters'),
          'servo': ('_on_parameters', 'goal_pose')}
#: ``--hops``: the segments of one pass, in order; they add up to the pass' features -> goal.
#: A delivery starts with the publish call: the reader may start before the call returns.
HOPS = ('probe: publish, delivery to the learner', 'learner: features taken to PARAMETERS sent',
        'PARAMETERS: publish, delivery to the servo', 'servo: PARAMETERS taken and parsed',
        'servo: decision to goal sent', 'goal: publish, delivery to the probe')
#: ``--hops``: the nodes' publish calls, each within its delivery (not added to the segments).
CALLS = ('of it: learner: PARAMETERS publish call', 'of it: servo: goal publish call')


def traced_node(name, trace, ros_args):
    """Run node ``name`` (its console script's ``main``) with its path timed; write ``trace``.

    The node is the real one, unchanged, in a process of its own: only its
    callback on the path (``TRACED``), its machine steps on parameters
    (servo) and the publish of its answer are wrapped, each recording
    ``time.perf_counter()`` (the monotonic clock every process shares) at
    start and end. Written as JSON when the node exits (SIGINT).
    """
    import atexit
    import importlib
    from rclpy.publisher import Publisher
    module = importlib.import_module('visuomotor_ros.nodes.' + name)
    node_class = module.LearnerNode if name == 'learner' else module.ServoNode
    callback, topic = TRACED[name]
    events = []

    def timed(kind, function, keep=lambda *args: True):
        def wrapper(*args):
            start = time.perf_counter()
            try:
                return function(*args)
            finally:
                if keep(*args):
                    events.append((kind, start, time.perf_counter()))
        return wrapper

    setattr(node_class, callback, timed('callback', getattr(node_class, callback)))
    Publisher.publish = timed('publish', Publisher.publish,
                              lambda publisher, _: publisher.topic_name.endswith('/' + topic))
    if name == 'servo':
        node_class._step = timed('step', node_class._step,
                                 lambda _, event, now: isinstance(event, module.ParametersIn))

    def write():
        with open(trace, 'w') as stream:
            json.dump(events, stream)
    atexit.register(write)
    module.main(['--ros-args', *ros_args])


def hop_segments(passes, learner, servo):
    """Return each pass' segments (ms; rows of ``HOPS`` then ``CALLS``) from the nodes' traces.

    ``passes``: (sent, received) of each features -> goal pass of the probe;
    ``learner``, ``servo``: their ``traced_node`` events. Each event of a pass
    is the first of its kind after the one before it (a reader's callback
    after the start of the publish it answers: it may start before that call
    returns); a pass without all of its events is left out.
    """
    def first(events, kind, after, before):
        return next((e for e in events if e[0] == kind and after < e[1] < before), None)
    learner, servo = (sorted(events, key=lambda e: e[1]) for events in (learner, servo))
    rows = []
    for sent, received in passes:
        taken = first(learner, 'callback', sent, received)
        answer = taken and first(learner, 'publish', taken[1], received)
        parameters = answer and first(servo, 'callback', answer[1], received)
        decision = parameters and first(servo, 'step', parameters[1], received)
        goal = decision and first(servo, 'publish', decision[1], received)
        if goal is None:
            continue
        marks = (sent, taken[1], answer[1], parameters[1], decision[1], goal[1], received)
        rows.append([(b - a) * 1e3 for a, b in zip(marks, marks[1:])]
                    + [(answer[2] - answer[1]) * 1e3, (goal[2] - goal[1]) * 1e3])
    return np.array(rows).reshape(-1, len(HOPS) + len(CALLS))


def relay(kind, targets):
    """Run a stand-in node doing no work: 'learner' answers features, 'servo' parameters.

    The transport floor of the path (``floor_ms`` in the report): the same
    topics, messages of the same sizes (``targets`` rows of PARAMETERS) and
    the same executor as the real nodes (their ``DirectExecutor``), each
    message taken serialized and answered at once with prebuilt bytes.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import PointCloud2
    from visuomotor_ros.interfaces import PARAMETERS, table_bytes
    from visuomotor_ros.nodes.executor import DirectExecutor

    rclpy.init()
    node = rclpy.create_node('bench_latency_relay_' + kind)
    if kind == 'learner':
        publisher = node.create_publisher(PointCloud2, 'visuomotor/parameters', 10)
        answer_bytes = table_bytes(PARAMETERS, range(targets),
                                   np.zeros((targets, len(PARAMETERS) - 1)), frame_id=FRAME)
        topic, depth = 'features', 3
    else:
        publisher = node.create_publisher(PoseStamped, 'goal_pose', 10)
        goal = PoseStamped()
        goal.pose.orientation.w = 1.0
        answer_bytes = serialize_message(goal)
        topic, depth = 'visuomotor/parameters', 5
    node.create_subscription(PointCloud2, topic, lambda data: publisher.publish(answer_bytes),
                             QoSProfile(depth=depth), raw=True)
    executor = DirectExecutor()   # the nodes' executor
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        executor.shutdown()
        rclpy.try_shutdown()


def floor(probe, samples, features, gap):
    """Return features -> goal, then features -> parameters and -> goal watched (ms), via relays.

    The first list is of the passes with the probe off PARAMETERS, the other two
    of those with it on (:func:`alternate`).
    """
    from visuomotor_ros.conversions import stamp_from_nanoseconds
    from visuomotor_ros.graph_demo import stop_process
    from visuomotor_ros.interfaces import features_message
    from visuomotor_ros.launch_params import launched_environment
    processes = [subprocess.Popen([sys.executable, os.path.abspath(__file__), '--relay', kind,
                                   '--relay-targets', str(len(features))],
                                  env=launched_environment(kind, os.environ))
                 for kind in ('learner', 'servo')]

    def one_pass():
        message = features_message(features, stamp_from_nanoseconds(time.time_ns()), FRAME,
                                   serialized=True)
        probe.event.clear()
        probe.parameters_at, probe.goal = None, None
        sent = time.perf_counter()
        probe.features_pub.publish(message)
        got = probe.event.wait(2.0)
        record = got and ((probe.goal[0] - sent) * 1e3, None if probe.parameters_at is None
                          else (probe.parameters_at - sent) * 1e3)
        time.sleep(gap)
        return record or None

    try:
        time.sleep(3.0)  # discovery
        off, on = alternate(probe, samples, one_pass)
    finally:
        probe.watch_parameters(False)
        for process in processes:
            stop_process(process, 20.0)   # killed if stuck in its shutdown
    return ([goal for goal, _ in off], [share for _, share in on if share is not None],
            [goal for goal, _ in on])


def run(samples, budget, seed, output, gap=0.3, hops=False):
    """Measure ``samples`` features -> goal passes; return the report.

    ``hops``: the nodes run under :func:`traced_node`, and the report adds
    the segments (``hops_ms``, ``HOPS``) of each pass off PARAMETERS.
    """
    import rclpy
    from visuomotor_ros.conversions import (pose_stamped_from_transform,
                                            stamp_from_nanoseconds, transform_from_pose_stamped)
    from visuomotor_ros.core import geometry
    from visuomotor_ros.graph_demo import stop_process
    from visuomotor_ros.interfaces import features_message, format_stamp, status_message
    from visuomotor_ros.launch_params import launched_environment
    from visuomotor_ros.nodes.executor import DirectExecutor

    folder = tempfile.mkdtemp(prefix='bench_latency_')
    checkpoint = os.path.join(folder, 'learner.npz')
    print('training a learner checkpoint on the synthetic rig ...', flush=True)
    rig, targets, home = train_checkpoint(checkpoint, budget, seed)
    rng = np.random.default_rng(seed + 1)
    common = ['-p', 'pose_source:=pose', '-p', 'use_sim_time:=false']
    arguments = {
        'learner': [*common, '-p', 'checkpoint_path:=%s' % checkpoint,
                    '-p', 'checkpoint_period:=0.0', '-p', 'budget:=%d' % budget],
        'servo': [*common, '-p', 'mode:=servo', '-p', 'tolerance:=0.05',
                  '-p', 'confidence_threshold:=0.0'],
    }
    traces = {name: os.path.join(folder, name + '_trace.json') for name in arguments}
    commands = {name: ([sys.executable, os.path.abspath(__file__), '--traced', name,
                        traces[name], *values] if hops
                       else [executable(name), '--ros-args', *values])
                for name, values in arguments.items()}
    goal_view = dataclasses.replace(rig, noise=0.0).observe(home, targets)
    rclpy.init()
    node = rclpy.create_node('bench_latency_probe')
    probe = Probe(node)
    # The nodes' executor: rclpy's would add its own work on every message taken here, to
    # each figure (and compete for the cores with the nodes measured).
    executor = DirectExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    processes = {}
    logs = {name: open(os.path.join(folder, name + '.log'), 'w') for name in commands}
    E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)

    def one_pass():
        """Make a pass; return (features -> goal, -> parameters or None (ms), (sent, received))."""
        nonlocal E
        probe.goal_features_pub.publish(features_message(goal_view, frame_id=FRAME))
        stamp = stamp_from_nanoseconds(time.time_ns())
        probe.pose_pub.publish(pose_stamped_from_transform(E, stamp, 'base_link'))
        features = rig.observe(E, targets, rng)
        data = features_message(features, stamp, FRAME, serialized=True)
        time.sleep(POSE_LEAD_S)
        probe.event.clear()
        probe.parameters_at, probe.goal = None, None
        sent = time.perf_counter()
        probe.features_pub.publish(data)
        if not probe.event.wait(2.0):
            # converged (no goal) or not ready: restart from a new start pose
            E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
            return None
        received, message = probe.goal
        share = None if probe.parameters_at is None else (probe.parameters_at - sent) * 1e3
        error = float(np.mean([np.abs(features[i] - goal_view[i]).mean()
                               for i in goal_view if i in features]))
        E = transform_from_pose_stamped(message)
        probe.status_pub.publish(status_message('reached', format_stamp(message.header.stamp)))
        time.sleep(gap)
        if error < 0.3:
            E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
        return (received - sent) * 1e3, share, (sent, received)

    try:
        print('the transport floor (relays that do no work) ...', flush=True)
        floor_goal, floor_parameters, floor_watched = floor(probe, samples, goal_view, gap)
        processes = {name: subprocess.Popen(command, stdout=logs[name],
                                            stderr=subprocess.STDOUT,
                                            env=launched_environment(name, os.environ))
                     for name, command in commands.items()}
        time.sleep(3.0)  # discovery
        print('the nodes: %d passes off PARAMETERS, %d on, alternating ...'
              % (samples, samples), flush=True)
        off, on = alternate(probe, samples, one_pass)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        codes = {name: stop_process(process, 20.0) for name, process in processes.items()}
        for stream in logs.values():
            stream.close()
    latencies = [goal for goal, _, _ in off]
    passes = [times for _, _, times in off]
    watched = [goal for goal, _, _ in on]
    learner_share = [share for _, share, _ in on if share is not None]
    if not latencies:
        raise RuntimeError('no goal received; logs in %s' % folder)
    lat = np.array(latencies)
    report = {
        'samples': len(lat), 'samples_watched': len(watched), 'budget': budget, 'seed': seed,
        'gap_s': gap,
        'features_to_goal_ms': figures(lat, largest=True),
        'features_to_parameters_ms': figures(learner_share),
        'features_to_goal_watched_ms': figures(watched, largest=True),
        'floor_ms': {'features_to_goal': figures(floor_goal),
                     'features_to_parameters': figures(floor_parameters),
                     'features_to_goal_watched': figures(floor_watched)}
        if floor_goal and floor_parameters and floor_watched else None,
        'goal_ms': GOAL_MS,
        'goal_p90_ms': GOAL_P90_MS,
        'goal_met': bool(np.median(lat) <= GOAL_MS and np.percentile(lat, 90) <= GOAL_P90_MS),
        'exit_codes': codes,
        'logs': folder,
    }
    keys = ['time', 'samples', 'budget', 'gap_s', 'features_to_goal_ms',
            'features_to_parameters_ms', 'features_to_goal_watched_ms', 'floor_ms', 'goal_met']
    if hops:
        with open(traces['learner']) as learner, open(traces['servo']) as servo:
            segments = hop_segments(passes, json.load(learner), json.load(servo))
        report['hops_passes'] = len(segments)
        report['hops_ms'] = ({name: figures(column)
                              for name, column in zip(HOPS + CALLS, segments.T)}
                             if len(segments) else None)
        keys += ['hops_passes', 'hops_ms']
    report['time'] = time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())
    write_report(report, output, keys)
    return report


class StageClock:
    """Per-stage CPU (``thread_time``) and wall (``perf_counter``) milliseconds."""

    def __init__(self):
        self.cpu, self.wall = {}, {}

    def time(self, name, function, *args):
        """Return ``function(*args)``, its CPU and wall time added to stage ``name``."""
        cpu, wall = time.thread_time(), time.perf_counter()
        value = function(*args)
        self.cpu.setdefault(name, []).append((time.thread_time() - cpu) * 1e3)
        self.wall.setdefault(name, []).append((time.perf_counter() - wall) * 1e3)
        return value

    def add(self, other):
        """Append the times of ``other`` (a StageClock) to this one's."""
        for mine, theirs in ((self.cpu, other.cpu), (self.wall, other.wall)):
            for name, values in theirs.items():
                mine.setdefault(name, []).extend(values)

    def report(self, path):
        """Return ``{stage: {cpu_ms, wall_ms: {median, p90}}}`` and the ``path`` stages' sum."""
        out = {name: {'cpu_ms': figures(self.cpu[name]), 'wall_ms': figures(self.wall[name])}
               for name in self.cpu}
        out['path (sum of its stages)'] = {
            'cpu_ms': figures(np.sum([self.cpu[name] for name in path], axis=0)),
            'wall_ms': figures(np.sum([self.wall[name] for name in path], axis=0))}
        return out


#: The stages on the path features -> goal, in order (``--stages``); the others are parts of
#: them (``of ...``) or off the path.
PATH = ('learner: take features (unpack_table)', 'learner: features_from_message',
        'learner: parameter_rows', 'learner: table_bytes (PARAMETERS, serialized)',
        'servo: take PARAMETERS (unpack_table)', 'servo: parameters_from_message',
        'servo: step (Clock, in _now)', 'servo: step (ParametersIn)',
        'servo: goal serialized (pose_stamped_bytes)')


def stages(samples, budget, seed, output, gap=0.3, idle=0.0):
    """Time each node's work on the path in-process (no DDS); return the report.

    ``idle`` (s): the thread sleeps that long before each frame, as a node waits
    for its next message (a core that idles loses its caches: the cold figures).
    """
    from rclpy.serialization import serialize_message
    from visuomotor_ros.conversions import pose_stamped_bytes, stamp_from_nanoseconds
    from visuomotor_ros.core import geometry
    from visuomotor_ros.core.consistency import mistracked, mistracked_targets
    from visuomotor_ros.core.learner import VisuomotorLearner
    from visuomotor_ros.core.solver import solve_transform
    from visuomotor_ros.interfaces import (features_from_message, features_message, PARAMETERS,
                                           parameters_from_message, STEREO_FEATURES,
                                           table_bytes, unpack_table)
    from visuomotor_ros.nodes.learner import learner_config, LearnerParams, parameter_rows
    from visuomotor_ros.nodes.servo import ServoParams
    from visuomotor_ros.servo_machine import (Clock, FeaturesIn, HandPose, initial_state,
                                              Inputs, ParametersIn, SetGoal, step)
    from visuomotor_ros.servoing import servo_step

    folder = tempfile.mkdtemp(prefix='bench_latency_')
    checkpoint = os.path.join(folder, 'learner.npz')
    print('training a learner checkpoint on the synthetic rig ...', flush=True)
    rig, targets, home = train_checkpoint(checkpoint, budget, seed)
    learner = VisuomotorLearner(learner_config(LearnerParams(budget=budget)))
    learner.load(checkpoint)
    # The bench's servo: servo mode, tolerance 0.05 px, every confidence used.
    params = dataclasses.replace(ServoParams(), mode='servo', tolerance=0.05,
                                 confidence_threshold=0.0)
    goal_view = dataclasses.replace(rig, noise=0.0).observe(home, targets)
    rng = np.random.default_rng(seed + 1)
    clock = StageClock()
    E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
    now = time.time_ns()
    while len(clock.cpu.get(PATH[-1], ())) < samples:
        now += int(gap * 1e9)
        features = rig.observe(E, targets, rng)
        data = serialize_message(features_message(features, stamp_from_nanoseconds(now), FRAME))
        if idle:
            time.sleep(idle)   # after making the frame, which would warm the path's code
        sample = StageClock()
        # The learner node: takes the message serialized; _on_features -> process, up to
        # publishing the parameters (serialized by table_bytes, as the node does).
        message = sample.time(PATH[0], unpack_table, data, STEREO_FEATURES)
        parsed = sample.time(PATH[1], features_from_message, message, 640, 480)
        ids, rows, _ = sample.time(PATH[2], parameter_rows, learner, parsed, E)
        states = np.array([parsed[i] for i in ids])
        # What parameter_rows does in a rig mode: one rig_rating (the compiled pass, the
        # tracking residuals with it), then the mis-tracking rule on the residuals.
        rating = sample.time('  of it: rig_rating (with the tracking residuals)',
                             learner.rig_rating, states, ids, E)
        sample.time('  of it: mistracked (the rule)', mistracked, rating[4],
                    learner.config.residual_gate_px)
        # The learner's other ways to the same numbers (not on the node's path).
        sample.time('  of it: rig_confidences', learner.rig_confidences, states)
        sample.time('  of it: mistracked_targets', mistracked_targets, learner, ids, states, E)
        data = sample.time(PATH[3], table_bytes, PARAMETERS, ids, rows, message.header.stamp,
                           FRAME)
        # The servo node: takes the parameters serialized; _on_parameters -> the machine's
        # decision -> the goal message, published.
        table = sample.time(PATH[4], unpack_table, data, PARAMETERS)
        parameters = sample.time(PATH[5], parameters_from_message, table, 640, 480)
        state = initial_state()
        for event in (Clock(), SetGoal(goal_view), FeaturesIn(now, FRAME, parsed)):
            state, _ = step(state, Inputs(event, now, params, HandPose(), None))
        # The node's _now() steps the machine with the clock before each event.
        state, _ = sample.time(PATH[6], step, state, Inputs(Clock(), now, params))
        state, out = sample.time(PATH[7], step, state, Inputs(
            ParametersIn(now, FRAME, parameters), now, params, HandPose(E, 'ok'), now))
        sample.time('  of it: servo_step', servo_step, E, parameters, goal_view,
                    params.tolerance, params.confidence_threshold, params.max_translation,
                    params.max_rotation, params.min_targets, params.loss,
                    params.robust_scale, params.outlier_threshold)
        used = [i for i in sorted(parameters) if i in goal_view]
        sample.time('  of it: solve_transform', solve_transform,
                    np.stack([parameters[i][2] for i in used]),
                    np.stack([parameters[i][0] for i in used]),
                    np.stack([goal_view[i] for i in used]), None, params.loss,
                    params.robust_scale)
        # After the parameters the learner learns the frame (off the path).
        sample.time('learner: observe (after publishing)', learner.observe, parsed, E)
        if out.command is None:  # converged or held: no goal, a new start pose
            E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
            continue
        # The node publishes the goal's bytes (publish then serializes nothing).
        sample.time(PATH[8], pose_stamped_bytes, out.command.pose,
                    stamp_from_nanoseconds(out.command.stamp_ns), 'base_link')
        clock.add(sample)
        error = np.mean([np.abs(features[i] - goal_view[i]).mean() for i in goal_view])
        E = out.command.pose if error >= 0.3 else home @ geometry.random_transform(
            rng, np.radians(8.0), 0.04)
    report = {'samples': samples, 'budget': budget, 'seed': seed, 'idle_s': idle,
              'path_stages': list(PATH),
              'stages': clock.report(PATH),
              'time': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}
    write_report(report, output, ('time', 'samples', 'budget', 'idle_s', 'stages'))
    return report


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--samples', type=int, default=50)
    parser.add_argument('--budget', type=int, default=4000,
                        help="learner's rank-1 updates per frame (the graph's YAML: 4000)")
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--gap', type=float, default=0.3,
                        help='seconds between a goal and the next features, so the learner has '
                        'finished learning the previous frame (0.05 measures a busy learner)')
    parser.add_argument('--quick', action='store_true',
                        help='a smoke run (10 samples), into a temporary folder')
    parser.add_argument('--stages', action='store_true',
                        help="time each node's work on the path in this process, without DDS "
                        '(CPU and wall time per stage)')
    parser.add_argument('--idle', type=float, default=0.0,
                        help='with --stages: seconds the thread sleeps before each frame, as a '
                        'node idles between messages (the cold figures; written to '
                        'bench_latency_stages_idle.json)')
    parser.add_argument('--hops', action='store_true',
                        help='run the nodes with their path timed (traced_node) and add each '
                        "segment's share (hops_ms); written to bench_latency_hops.json")
    parser.add_argument('--relay', choices=('learner', 'servo'), help=argparse.SUPPRESS)
    parser.add_argument('--relay-targets', type=int, default=4, help=argparse.SUPPRESS)
    parser.add_argument('--results', default=None,
                        help='folder of bench_latency.json and its history (default results/, '
                             'a temporary folder with --quick)')
    if sys.argv[1:2] == ['--traced']:   # --traced NAME TRACE ROS_ARGS...: a node under --hops
        traced_node(sys.argv[2], sys.argv[3], sys.argv[4:])
        return
    args = parser.parse_args()
    if args.relay:
        relay(args.relay, args.relay_targets)
        return
    if args.quick:
        args.samples = min(args.samples, 10)
    folder = args.results or (tempfile.mkdtemp(prefix='bench_latency_') if args.quick
                              else 'results')
    if args.stages:
        output = os.path.join(folder, 'bench_latency_stages.json')
        if args.idle:
            output = os.path.join(folder, 'bench_latency_stages_idle.json')
        report = stages(args.samples, args.budget, args.seed, output, args.gap, args.idle)
        print('\n%-52s %-16s %s' % ('stage (ms, median / p90)', 'CPU (thread_time)', 'wall'))
        for name, figures in report['stages'].items():
            print('%-52s %-16s %s' % (name, *('%.3f / %.3f' % (figures[clock]['median'],
                                                               figures[clock]['p90'])
                                              for clock in ('cpu_ms', 'wall_ms'))))
        print('wrote %s' % output)
        return
    output = os.path.join(folder, 'bench_latency_hops.json' if args.hops
                          else 'bench_latency.json')
    report = run(args.samples, args.budget, args.seed, output, args.gap, args.hops)
    goal, learn = report['features_to_goal_ms'], report['features_to_parameters_ms']
    print('\n%-40s %s' % ('figure', 'measured'))
    if learn:
        print('%-40s %.2f / %.2f ms (median / p90)'
              % ('features -> parameters (learner)', learn['median'], learn['p90']))
    print('%-40s %.2f / %.2f / %.2f ms (median / p90 / max)'
          % ('features -> goal (end to end)', goal['median'], goal['p90'], goal['max']))
    watched = report['features_to_goal_watched_ms']
    if watched:
        print('%-40s %.2f / %.2f / %.2f ms (median / p90 / max)'
              % ('  the same, probe on PARAMETERS too', watched['median'], watched['p90'],
                 watched['max']))
    if report['floor_ms']:
        for name, figures in report['floor_ms'].items():
            print('%-40s %.2f / %.2f ms (median / p90)'
                  % ('transport floor: %s' % name.replace('_', ' '), figures['median'],
                     figures['p90']))
    for name, figures in (report.get('hops_ms') or {}).items():
        print('%-40s %.2f / %.2f ms (median / p90)' % ('  ' + name, figures['median'],
                                                       figures['p90']))
    verdict = 'met' if report['goal_met'] else 'NOT met'
    print('%-40s %.0f ms median, %.0f ms p90: %s' % ('goal', GOAL_MS, GOAL_P90_MS, verdict))
    print('exit codes: %s' % report['exit_codes'])
    print('wrote %s' % output)


if __name__ == '__main__':
    main()
