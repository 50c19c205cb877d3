#!/usr/bin/env python3
"""Print the bridge's throughput: stereo frames per wall-clock second, 640x480 and 320x240.

Two measurements per resolution:

* in-process: ``WamWorld.step`` + rendering both cameras + building the Image,
  CameraInfo, JointState and PoseStamped messages, pinned to one core;
* the bridge process: the console script with ``real_time_factor:=0`` (as fast
  as possible), pinned to one core; this script counts its ``/clock`` messages
  (one per stereo frame) from the other core(s).

DDS stays on loopback; the domain is ``ROS_DOMAIN_ID`` or 17 (outside the test
suite's 50-99). Usage: ``.venv/bin/python scripts/bench_bridge.py [--seconds 10]``.
"""

import argparse
import os
import shutil
import signal
import subprocess
import sys
from itertools import cycle
import time

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock

from visuomotor_ros.conversions import (camera_info_from_intrinsics, image_from_array,
                                        joint_state_from_positions, pose_stamped_from_transform,
                                        stamp_from_nanoseconds)
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_READY
from visuomotor_ros.launch_params import launched_environment
from visuomotor_ros.simulation import CameraSpec, SIDES, WamWorld, WorldConfig

RESOLUTIONS = ((640, 480, 500.0), (320, 240, 250.0))


def bench_in_process(width, height, focal_length, seconds):
    """Return stereo frames per second of the world + message building, in this process."""
    camera = CameraSpec(width=width, height=height, focal_length=focal_length)
    cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cores[0]})
    try:
        config = WorldConfig(camera=camera, velocity_limits=(VELOCITY_LIMIT,) * 7)
        return frames_per_second(config, seconds)
    finally:
        os.sched_setaffinity(0, set(cores))


def frames_per_second(config, seconds):
    """Step and render ``config``'s world for ``seconds``; return stereo frames per second."""
    width, height = config.camera.width, config.camera.height
    with WamWorld(config) as world:
        # Keep the arm moving back and forth: no frame can reuse the previous render.
        goals = cycle(back_and_forth(world.hand_pose()))
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            if not world.moving:
                world.move_to(next(goals))
            world.step(1.0 / 30.0)
            stamp = stamp_from_nanoseconds(world.time_ns)
            joint_state_from_positions(world.joint_names, world.joint_positions,
                                       world.joint_velocities, stamp)
            pose_stamped_from_transform(world.hand_pose(), stamp, 'base_link')
            for side in SIDES:
                image_from_array(world.render(side), 'rgb8', stamp, side)
                camera_info_from_intrinsics(world.intrinsics(side), width, height, stamp, side)
            frames += 1
        return frames / (time.perf_counter() - start)


#: Slow joints: each motion lasts many frames, so the one or two frames at rest
#: between a 'reached' and the next goal (which reuse the last render) hardly count.
VELOCITY_LIMIT = 0.2


def back_and_forth(home):
    """Return two hand poses 5 cm apart along the tool axis, starting from ``home``."""
    shift = np.eye(4)
    shift[2, 3] = 0.05
    return home @ shift, home


def bridge_executable():
    """Return the bridge console script's path (as ``ros2 run`` finds it)."""
    for folder in (os.path.join(sys.prefix, 'lib', 'visuomotor_ros'),
                   os.path.join(sys.prefix, 'bin')):
        path = os.path.join(folder, 'bridge')
        if os.access(path, os.X_OK):
            return path
    path = shutil.which('bridge')
    if path is None:
        raise SystemExit('the bridge console script is not installed; run `make venv`')
    return path


def bench_process(width, height, focal_length, seconds):
    """Return the /clock rate (stereo frames per wall second) of a bridge process."""
    cores = sorted(os.sched_getaffinity(0))
    process = subprocess.Popen(
        [bridge_executable(), '--ros-args', '-p', 'real_time_factor:=0.0',
         '-p', 'width:=%d' % width, '-p', 'height:=%d' % height,
         '-p', 'left_focal_length:=%r' % focal_length,
         '-p', 'right_focal_length:=%r' % focal_length,
         '-p', 'velocity_limit:=%r' % VELOCITY_LIMIT],
        env=launched_environment('bridge', os.environ),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if len(cores) > 1:
        os.sched_setaffinity(process.pid, {cores[0]})
        os.sched_setaffinity(0, set(cores[1:]))
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('bench_bridge', context=context)
    stamps = []
    node.create_subscription(Clock, '/clock', lambda m: stamps.append(time.monotonic()),
                             QoSProfile(depth=100))
    # Keep the arm moving (a resting arm's frames reuse the last render): send the
    # other goal whenever one is reached.
    goal_pub = node.create_publisher(PoseStamped, 'goal_pose', 10)
    goals = cycle(back_and_forth(forward_kinematics(WAM_READY)))

    reached = []

    def send_goal():
        goal_pub.publish(pose_stamped_from_transform(next(goals), frame_id='base_link'))

    def on_status(status):
        if status.message == 'reached':
            reached.append(status)
            send_goal()

    node.create_subscription(DiagnosticStatus, 'motion_status', on_status, QoSProfile(
        depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 60.0
        while (len(stamps) < 10 or goal_pub.get_subscription_count() == 0) \
                and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        send_goal()
        start_count, start = len(stamps), time.monotonic()
        while time.monotonic() - start < seconds:
            executor.spin_once(timeout_sec=0.1)
        if len(stamps) <= start_count or len(reached) < 2:
            raise SystemExit('the bridge did not run or move (%d frames, %d goals reached)'
                             % (len(stamps) - start_count, len(reached)))
        print('  (%d goals reached during the measurement)' % len(reached))
        return (len(stamps) - start_count) / (stamps[-1] - stamps[start_count - 1])
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        os.sched_setaffinity(0, set(cores))


def main():
    """Run both benchmarks at both resolutions and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='per measurement')
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', '17')
    print('host: %d cores available; each figure is stereo frames per wall-clock second'
          % len(os.sched_getaffinity(0)))
    for width, height, focal_length in RESOLUTIONS:
        rate = bench_in_process(width, height, focal_length, args.seconds)
        print('%dx%d in-process (step, render L+R, build messages): %6.1f stereo frames/s'
              % (width, height, rate), flush=True)
        rate = bench_process(width, height, focal_length, args.seconds)
        print('%dx%d bridge process, one core, real_time_factor 0: %6.1f stereo frames/s'
              % (width, height, rate), flush=True)


if __name__ == '__main__':
    main()
