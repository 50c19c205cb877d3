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
features -> learner (learn + parameters) -> servo (solve) -> goal.

Figures (wall time, this process's clock at publish and at receipt):

- features -> parameters (the learner's share, incl. its learning of the frame),
- features -> goal (end to end), median / p90 / max, against the goal of 5 ms.

Usage: ``python scripts/bench_latency.py [--samples N] [--budget B] [--quick]
[--results DIR]``; writes ``bench_latency.json`` and appends one line per run to
``bench_latency_history.jsonl`` in ``--results`` (default ``results/``; ``--quick``,
a smoke run of 10 samples, writes to a temporary folder unless ``--results`` is given).
"""

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '31')  # outside the tests' 50-99

GOAL_MS = 5.0
FRAME = 'left_camera_optical'  # the servo's default features_frame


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
        node.create_subscription(PointCloud2, 'visuomotor/parameters', self._on_parameters, 10)
        node.create_subscription(PoseStamped, 'goal_pose', self._on_goal, 10)

    def _on_parameters(self, message):
        if self.parameters_at is None:
            self.parameters_at = time.perf_counter()

    def _on_goal(self, message):
        self.goal = (time.perf_counter(), message)
        self.event.set()


def run(samples, budget, seed, output, gap=0.3):
    """Measure ``samples`` features -> goal passes; return the report."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from visuomotor_ros.conversions import (pose_stamped_from_transform,
                                            stamp_from_nanoseconds, transform_from_pose_stamped)
    from visuomotor_ros.core import geometry
    from visuomotor_ros.interfaces import features_message, format_stamp, status_message

    folder = tempfile.mkdtemp(prefix='bench_latency_')
    checkpoint = os.path.join(folder, 'learner.npz')
    print('training a learner checkpoint on the synthetic rig ...', flush=True)
    rig, targets, home = train_checkpoint(checkpoint, budget, seed)
    rng = np.random.default_rng(seed + 1)
    common = ['-p', 'pose_source:=pose', '-p', 'use_sim_time:=false']
    commands = {
        'learner': [executable('learner'), '--ros-args', *common,
                    '-p', 'checkpoint_path:=%s' % checkpoint, '-p', 'checkpoint_period:=0.0',
                    '-p', 'budget:=%d' % budget],
        'servo': [executable('servo'), '--ros-args', *common, '-p', 'mode:=servo',
                  '-p', 'tolerance:=0.05', '-p', 'confidence_threshold:=0.0'],
    }
    goal_view = dataclasses.replace(rig, noise=0.0).observe(home, targets)
    latencies, learner_share, errors = [], [], []
    logs = {name: open(os.path.join(folder, name + '.log'), 'w') for name in commands}
    processes = {name: subprocess.Popen(command, stdout=logs[name], stderr=subprocess.STDOUT)
                 for name, command in commands.items()}
    rclpy.init()
    node = rclpy.create_node('bench_latency_probe')
    probe = Probe(node)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        time.sleep(3.0)  # discovery
        start = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
        E = start
        sample = 0
        tries = 0
        while sample < samples and tries < samples * 4:
            tries += 1
            probe.goal_features_pub.publish(features_message(goal_view, frame_id=FRAME))
            now = time.time_ns()
            stamp = stamp_from_nanoseconds(now)
            probe.pose_pub.publish(pose_stamped_from_transform(E, stamp, 'base_link'))
            features = rig.observe(E, targets, rng)
            probe.event.clear()
            probe.parameters_at, probe.goal = None, None
            sent = time.perf_counter()
            probe.features_pub.publish(features_message(features, stamp, FRAME))
            if not probe.event.wait(2.0):
                # converged (no goal) or not ready: restart from a new start pose
                E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
                continue
            received, message = probe.goal
            latencies.append((received - sent) * 1e3)
            if probe.parameters_at is not None:
                learner_share.append((probe.parameters_at - sent) * 1e3)
            errors.append(float(np.mean([np.abs(features[i] - goal_view[i]).mean()
                                         for i in goal_view if i in features])))
            sample += 1
            E = transform_from_pose_stamped(message)
            probe.status_pub.publish(status_message('reached', format_stamp(
                message.header.stamp)))
            time.sleep(gap)
            if errors[-1] < 0.3:
                E = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
            if sample % 10 == 0:
                print('  %d/%d samples, median %.2f ms'
                      % (sample, samples, np.median(latencies)), flush=True)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        for process in processes.values():
            process.send_signal(signal.SIGINT)
        codes = {name: process.wait(timeout=20) for name, process in processes.items()}
        for stream in logs.values():
            stream.close()
    if not latencies:
        raise RuntimeError('no goal received; logs in %s' % folder)
    lat = np.array(latencies)
    report = {
        'samples': len(lat), 'budget': budget, 'seed': seed, 'gap_s': gap,
        'features_to_goal_ms': {'median': float(np.median(lat)),
                                'p90': float(np.percentile(lat, 90)), 'max': float(lat.max())},
        'features_to_parameters_ms': {'median': float(np.median(learner_share)),
                                      'p90': float(np.percentile(learner_share, 90))}
        if learner_share else None,
        'goal_ms': GOAL_MS,
        'goal_met': bool(np.median(lat) <= GOAL_MS),
        'exit_codes': codes,
        'logs': folder,
    }
    report['time'] = time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())
    os.makedirs(os.path.dirname(output) or '.', exist_ok=True)
    with open(output, 'w') as stream:
        json.dump(report, stream, indent=2)
    history = os.path.join(os.path.dirname(output) or '.', 'bench_latency_history.jsonl')
    with open(history, 'a') as stream:
        stream.write(json.dumps({key: report[key] for key in (
            'time', 'samples', 'budget', 'gap_s', 'features_to_goal_ms',
            'features_to_parameters_ms', 'goal_met')}) + '\n')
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
    parser.add_argument('--results', default=None,
                        help='folder of bench_latency.json and its history (default results/, '
                             'a temporary folder with --quick)')
    args = parser.parse_args()
    if args.quick:
        args.samples = min(args.samples, 10)
    folder = args.results or (tempfile.mkdtemp(prefix='bench_latency_') if args.quick
                              else 'results')
    args.output = os.path.join(folder, 'bench_latency.json')
    report = run(args.samples, args.budget, args.seed, args.output, args.gap)
    goal, learn = report['features_to_goal_ms'], report['features_to_parameters_ms']
    print('\n%-40s %s' % ('figure', 'measured'))
    if learn:
        print('%-40s %.2f / %.2f ms (median / p90)'
              % ('features -> parameters (learner)', learn['median'], learn['p90']))
    print('%-40s %.2f / %.2f / %.2f ms (median / p90 / max)'
          % ('features -> goal (end to end)', goal['median'], goal['p90'], goal['max']))
    print('%-40s %.0f ms: %s' % ('goal', GOAL_MS, 'met' if report['goal_met'] else 'NOT met'))
    print('exit codes: %s' % report['exit_codes'])
    print('wrote %s' % args.output)


if __name__ == '__main__':
    main()
