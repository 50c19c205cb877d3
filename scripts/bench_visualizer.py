"""What the visualizer costs: CPU time of its process unwatched, then with the overlay watched.

Starts the bridge (the simulated cameras) and the visualizer as processes,
samples the visualizer's CPU time (``/proc/<pid>/stat``, user + system) for
``--seconds`` of wall time with nobody subscribed to its outputs, then as long
again with a subscriber on ``visuomotor/overlay`` and ``visuomotor/markers``,
and writes ``results/bench_visualizer.json``: CPU ms per wall second in both
phases, overlays received per second and CPU ms per overlay.
"""

import argparse
import json
import os
import tempfile
import time

from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image
from visualization_msgs.msg import MarkerArray


def cpu_seconds(pid):
    """Return the user + system CPU time (s) of process ``pid``."""
    with open('/proc/%d/stat' % pid) as stream:
        fields = stream.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def spin_for(executor, seconds):
    """Spin ``executor`` for ``seconds`` of wall time."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)


def main(argv=None):
    """Measure both phases; print and write the figures."""
    from visuomotor_ros.graph_demo import Graph, Observer
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='wall s per phase')
    parser.add_argument('--results', default='results')
    args = parser.parse_args(argv)
    graph = Graph(tempfile.mkdtemp(prefix='visuomotor-bench-visualizer-'))
    observer = Observer('bench_visualizer')
    received = {'overlay': 0, 'markers': 0}
    try:
        graph.start('bridge')
        process = graph.start('visualizer', ground_truth=True)
        observer.spin_until(lambda: observer.ee_pose is not None, 120.0)
        spin_for(observer.executor, 5.0)  # start-up done
        phases = {}
        for phase in ('unwatched', 'watched'):
            if phase == 'watched':
                observer.node.create_subscription(
                    Image, 'visuomotor/overlay',
                    lambda m: received.__setitem__('overlay', received['overlay'] + 1),
                    QoSProfile(depth=2))
                observer.node.create_subscription(
                    MarkerArray, 'visuomotor/markers',
                    lambda m: received.__setitem__('markers', received['markers'] + 1),
                    QoSProfile(depth=10))
                spin_for(observer.executor, 2.0)
                received.update(overlay=0, markers=0)
            cpu, clock = cpu_seconds(process.pid), observer.clock_ns
            spin_for(observer.executor, args.seconds)
            cpu = cpu_seconds(process.pid) - cpu
            phases[phase] = {
                'cpu_ms_per_wall_s': 1e3 * cpu / args.seconds,
                'camera_frames': round((observer.clock_ns - clock) / 1e9 * 15.0),
                'overlays_received': received['overlay'],
                'marker_arrays_received': received['markers'],
            }
        watched, unwatched = phases['watched'], phases['unwatched']
        watched['cpu_ms_per_overlay'] = (
            (watched['cpu_ms_per_wall_s'] - unwatched['cpu_ms_per_wall_s']) * args.seconds
            / max(1, watched['overlays_received']))
        report = {'seconds_per_phase': args.seconds, 'phases': phases,
                  'note': 'bridge at the config camera rate (15 Hz, real-time factor 0.5); '
                          'the visualizer with ground_truth; one overlay per period (0.1 s) '
                          'at most'}
    finally:
        observer.close()
        codes = graph.stop_all()
    report['exit_codes'] = codes
    os.makedirs(args.results, exist_ok=True)
    path = os.path.join(args.results, 'bench_visualizer.json')
    with open(path, 'w') as stream:
        json.dump(report, stream, indent=2)
    print(json.dumps(report, indent=2))
    print('written %s' % path)


if __name__ == '__main__':
    main()
