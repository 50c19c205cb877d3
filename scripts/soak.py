#!/usr/bin/env python3
"""Soak run: the real node graph explores for N simulated frames; memory, rates, warnings.

Starts bridge, tracker, learner and servo as the console-script processes
(``config/visuomotor.yaml`` plus a parameter file of overrides per node that
this script writes: small images, a faster bridge, a tile store small enough
that the least-recently-used eviction works all along), puts the servo in
explore mode and lets the graph run until the bridge has produced
``--frames`` stereo frames (default 100 000). Every ``--sample-period`` wall
seconds it records each node's resident memory (``VmRSS``/``VmHWM`` of
``/proc/<pid>/status``) and CPU time (utime + stime of ``/proc/<pid>/stat``;
also this script's and the whole machine's busy time, ``/proc/stat``: ``cpu``
in the JSON gives per node the CPU ms per stereo frame and the share of the
cores, what the rest of the machine used, and ``steal``, the time the
hypervisor ran something else while this machine's cores wanted to run: a
virtual machine's host stalling it, per sample in the timeline), the learner's diagnostics
(rank-1 updates, frames, tiles held, ...), the frame rates and the servo's
exploration counters. Tile
evictions are measured from the learner's periodic checkpoints (keys held in
one checkpoint and gone in the next were evicted; a lower bound) and from a
``tiles_evicted`` diagnostic when the learner publishes one. At the end every
node gets SIGINT and its exit code is reported; every WARN/ERROR line (and
traceback) of the nodes' logs is collected.

Writes ``<results>/soak.json`` (settings, peak memory per node, memory slope
over the second half, updates per second over time, rate statistics, tiles
and evictions, warnings, exit codes) and ``<results>/soak.png`` (memory per
node, throughput and tiles over the frames). Usage::

    nice -n 10 .venv/bin/python scripts/soak.py              # 100 000 frames
    .venv/bin/python scripts/soak.py --frames 3000 --capacity 256

Defaults: 320x240 images (f = 250 px), bridge at 30 simulated Hz as fast as
it can (``real_time_factor`` 0: about 60 frames per wall second on the
shared 2-core machine, 100 000 frames in ~30 min), learner tiles 64 px
(the YAML's 128 px at 640x480), 8 tilings, budget 4000, capacity 320 tiles
(full after ~3 000 frames, evicting from then on), a checkpoint every 20 s of
simulated time.

The real-time check of the paper's configuration (issue 11: 30 Hz, 640x480,
real time, the default hybrid learner; ``real_time`` in the JSON: the
learner's ``frames_learned`` against the tracker's ``pairs_processed``)::

    .venv/bin/python scripts/soak.py --name realtime --mode hybrid --frames 18000
        --width 640 --height 480 --focal-length 500 --real-time-factor 1  # (one line)

DDS stays on loopback; the domain is ``ROS_DOMAIN_ID`` or 23 (outside the
test suite's 50-99). SIGINT/SIGTERM (or ``--max-minutes``) end the run early
and the report is still written, marked incomplete. Exit status: 0 if the run
completed with every node exiting 0 and no ERROR line, else 1.

The capacity must exceed the tiles one frame's samples need at once (up to
~170 at 320x240 with 64 px tiles and 8 tilings): below that the learner
refuses such frames (a WARN line, ``features_rejected``).
"""

import argparse
import json
import os
import re
import signal
import sys
import tempfile
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
import numpy as np

NODES = ('bridge', 'tracker', 'learner', 'servo')
BUFFER_KEY = re.compile(r'pending|buffer|queue|dropped|backlog')
LEARNER_COUNTERS = ('rank1_updates', 'frames_learned', 'frames_dropped', 'tiles_held',
                    'tiles_bootstrapped_left', 'tiles_bootstrapped_right', 'queue_length',
                    'features_rejected', 'poses_rejected', 'features_unpaired')


def memory_of(pid):
    """Return (VmRSS, VmHWM) of process ``pid`` in MB, or None if it is gone."""
    values = {}
    try:
        with open('/proc/%d/status' % pid) as stream:
            for line in stream:
                key, _, rest = line.partition(':')
                if key in ('VmRSS', 'VmHWM'):
                    values[key] = int(rest.split()[0]) / 1024.0
    except OSError:
        return None
    if len(values) < 2:
        return None
    return values['VmRSS'], values['VmHWM']


def cpu_seconds_from_stat(text, ticks_per_second):
    """Return user + system CPU seconds from the text of a ``/proc/<pid>/stat`` file.

    The command name (field 2) is in parentheses and may hold spaces or
    parentheses itself, so the fields are counted from the last ``)``: utime
    and stime are fields 14 and 15 (clock ticks).
    """
    fields = text[text.rindex(')') + 1:].split()
    return (int(fields[11]) + int(fields[12])) / float(ticks_per_second)


def cpu_seconds_of(pid):
    """Return the CPU seconds (user + system, all threads) process ``pid`` used, or None."""
    try:
        with open('/proc/%d/stat' % pid) as stream:
            return cpu_seconds_from_stat(stream.read(), os.sysconf('SC_CLK_TCK'))
    except (OSError, ValueError, IndexError):
        return None


def machine_cpu_seconds(text=None):
    """Return the busy and the stolen CPU seconds of the whole machine from ``/proc/stat``.

    Busy is everything but idle and iowait on the first (``cpu``) line:
    user, nice, system, irq, softirq and steal; steal (the 8th value) is the
    time a virtual machine's cores waited for its host, which ran something
    else.
    """
    if text is None:
        with open('/proc/stat') as stream:
            text = stream.readline()
    ticks = [int(v) for v in text.split()[1:9]]
    tick = float(os.sysconf('SC_CLK_TCK'))
    return (sum(ticks) - ticks[3] - ticks[4]) / tick, ticks[7] / tick


def cpu_use(samples, cpus, period_s, part=None):
    """Return who used the CPU between two samples: per node, the graph, the rest of the machine.

    Parameters
    ----------
    samples : list of dict
        Each with ``wall`` (s), ``frames``, ``cpu`` (``{node: CPU seconds}``),
        ``monitor_cpu`` (this script's CPU seconds), ``machine_cpu`` (busy
        CPU seconds of the whole machine) and ``machine_steal`` (of them, those
        its host took).
    cpus : int
        Cores of the machine: a share of 1.0 is all of them busy.
    period_s : float
        Simulated seconds per frame (1 / camera_rate): the CPU a frame has is
        ``cpus * period_s`` at real time.
    part : tuple of float, optional
        ``(first, last)`` fraction of the frames run, e.g. ``(0.5, 1.0)`` for
        the second half; default the whole run.

    Returns
    -------
    dict or None
        ``frames``, ``wall_s``, ``cpu_ms_per_frame_available`` (``1000 * cpus *
        period_s``), ``nodes`` (``{node: {cpu_s, ms_per_frame, share_of_cores}}``),
        and the same figures for ``graph`` (the nodes' sum), ``monitor`` (this
        script), ``steal`` (the host's), ``others`` (the rest of the machine's
        busy time: other users) and ``machine``. None with fewer than two
        usable samples.
    """
    total = samples[-1]['frames'] if samples else 0
    first, last = part or (0.0, 1.0)
    window = [s for s in samples if first * total <= s['frames'] <= last * total]
    if len(window) < 2:
        return None
    a, b = window[0], window[-1]
    frames, wall = b['frames'] - a['frames'], b['wall'] - a['wall']
    if frames <= 0 or wall <= 0.0:
        return None

    def figures(seconds):
        return {'cpu_s': round(seconds, 3), 'ms_per_frame': round(1e3 * seconds / frames, 3),
                'share_of_cores': round(seconds / (wall * cpus), 4)}
    nodes = {name: figures(b['cpu'][name] - a['cpu'][name])
             for name in b['cpu'] if name in a['cpu']}
    graph = sum(b['cpu'][name] - a['cpu'][name] for name in nodes)
    monitor = b['monitor_cpu'] - a['monitor_cpu']
    machine = b['machine_cpu'] - a['machine_cpu']
    steal = b['machine_steal'] - a['machine_steal']
    return {'frames': frames, 'wall_s': round(wall, 3), 'cpus': cpus,
            'cpu_ms_per_frame_available': round(1e3 * cpus * period_s, 3),
            'nodes': nodes, 'graph': figures(graph), 'monitor': figures(monitor),
            'steal': figures(steal),
            'others': figures(max(0.0, machine - steal - graph - monitor)),
            'machine': figures(machine)}


def numeric(values):
    """Return the entries of a diagnostics dict that parse as numbers, as floats."""
    out = {}
    for key, value in values.items():
        try:
            out[key] = float(value)
        except (TypeError, ValueError):
            continue
    return out


def problem_kind(line):
    """Return a log line with its time stamp and numbers blanked, to count kinds."""
    line = re.sub(r'^\[(\w+)\] \[[\d.]+\] ', r'[\1] ', line)
    return re.sub(r'\d+(\.\d+)?', '#', line)[:160]


def linear_slope(x, y):
    """Return the least-squares slope dy/dx (NaN with fewer than 3 points or no spread)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 3 or np.ptp(x) == 0.0:
        return float('nan')
    return float(np.polyfit(x, y, 1)[0])


class Monitor:
    """An rclpy node counting /clock, features and reading the diagnostics of the graph."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import PointCloud2

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('soak_monitor', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.clock_ns, self.clocks, self.features = 0, 0, 0
        self.learner, self.servo, self.other = {}, {}, {}
        qos = QoSProfile(depth=20)
        self.node.create_subscription(Clock, '/clock', self._on_clock, qos)
        self.node.create_subscription(PointCloud2, 'features', self._on_features, qos)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      qos)
        self.node.create_subscription(DiagnosticStatus, 'servo/status', self._on_servo, qos)

    def _on_clock(self, message):
        self.clocks += 1
        self.clock_ns = message.clock.sec * 1_000_000_000 + message.clock.nanosec

    def _on_features(self, message):
        self.features += 1

    def _on_diagnostics(self, message):
        for status in message.status:
            values = {kv.key: kv.value for kv in status.values}
            if 'visuomotor learner' in status.name:
                self.learner = values
            else:
                self.other[status.name] = values

    def _on_servo(self, message):
        self.servo = {kv.key: kv.value for kv in message.values}

    def spin_for(self, seconds):
        """Process callbacks for ``seconds`` wall seconds."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def set_parameter(self, node_name, name, value, timeout=30.0):
        """Set one parameter of ``node_name``; return whether it was accepted."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        client = self.node.create_client(SetParameters, '/%s/set_parameters' % node_name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                return False
            request = SetParameters.Request()
            request.parameters = [Parameter(name, value=value).to_parameter_msg()]
            future = client.call_async(request)
            deadline = time.monotonic() + timeout
            while not future.done() and time.monotonic() < deadline:
                self.executor.spin_once(timeout_sec=0.05)
            return bool(future.done() and future.result().results[0].successful)
        finally:
            self.node.destroy_client(client)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.context)


class EvictionCounter:
    """Counts tiles that vanished between successive learner checkpoints (evictions).

    Nothing but eviction removes a tile while the learner runs (no reset is
    called), so a key held in one checkpoint and absent from the next was
    evicted at least once: the sum over successive checkpoints is a lower bound.
    """

    def __init__(self, path):
        self.path = path
        self.mtime = None
        self.keys = None
        self.evicted = 0
        self.snapshots = 0
        self.unique = set()

    def poll(self):
        """Read the checkpoint if it changed; return whether it did."""
        try:
            mtime = os.stat(self.path).st_mtime_ns
        except OSError:
            return False
        if mtime == self.mtime:
            return False
        try:
            with np.load(self.path, allow_pickle=False) as data:
                keys = set(data['keys'].tolist())
        except (OSError, ValueError, KeyError):
            return False  # replaced while reading: the next poll reads it
        self.mtime = mtime
        if self.keys is not None:
            self.evicted += len(self.keys - keys)
        self.keys = keys
        self.unique |= keys
        self.snapshots += 1
        return True


def overrides(args, checkpoint):
    """Return the per-node parameter overrides of the soak (the settings it reports)."""
    params = {
        'bridge': {'width': args.width, 'height': args.height,
                   'left_focal_length': args.focal_length,
                   'right_focal_length': args.focal_length,
                   'camera_rate': args.camera_rate, 'real_time_factor': args.real_time_factor},
        'tracker': {},
        'learner': {'mode': args.mode, 'image_width': args.width, 'image_height': args.height,
                    'tile_widths': [args.tile_width] * 4, 'capacity': args.capacity,
                    'budget': args.budget, 'checkpoint_path': checkpoint,
                    'checkpoint_period': args.checkpoint_period},
        'servo': {'mode': 'explore', 'explore_seed': args.seed},
    }
    if args.mode in ('hybrid', 'rig'):
        for key in ('tile_widths', 'capacity', 'budget'):
            del params['learner'][key]  # the rig modes learn no tiles: the YAML's hold
    return params


def node_value(sample, node, key):
    """Return diagnostics value ``key`` of the node named ``node`` in a sample (None: not yet)."""
    for name, values in sample['other'].items():
        if node in name and key in values:
            return values[key]
    return None


def real_time(samples, learner, wall):
    """Return what the learner kept up with: frames learned against the tracker's pairs.

    ``learned_share`` is the learner's ``frames_learned`` over the tracker's
    ``pairs_processed`` (stereo pairs it published features for), both at the
    last sample; ``bridge_frames_per_wall_s`` the simulated frames over the
    whole wall time (start-up included), ``bridge_frames_per_wall_s_sampled``
    over the sampled span (from the first sample, the graph up, to the last).
    ``features_not_accounted`` are the pairs neither learned nor counted by the
    learner (dropped waiting, unpaired, rejected): lost before its callback.
    ``bridge_frames_behind`` the frames simulated time fell behind the wall
    clock by (ticks the host delayed beyond the bridge's catch-up).
    """
    tracker = {}
    for sample in samples:
        for name, values in sample['other'].items():
            if 'tracker' in name and 'pairs_processed' in values:
                tracker = values
    pairs = tracker.get('pairs_processed')
    learned = learner.get('frames_learned')
    frames = samples[-1]['frames'] if samples else 0
    sampled = None
    if len(samples) >= 2 and samples[-1]['wall'] > samples[0]['wall']:
        sampled = (frames - samples[0]['frames']) / (samples[-1]['wall'] - samples[0]['wall'])
    counted = [learner.get(k) for k in ('frames_learned', 'frames_dropped', 'features_unpaired',
                                        'features_rejected')]
    return {'tracker_pairs_processed': pairs, 'frames_learned': learned,
            'learned_share': (learned / pairs) if pairs and learned is not None else None,
            'frames_dropped_waiting': learner.get('frames_dropped'),
            'features_not_accounted': (pairs - sum(counted)) if pairs is not None and None
            not in counted else None,
            'tracker_frames_dropped': tracker.get('frames_dropped'),
            'bridge_frames_per_wall_s': frames / wall if wall > 0 else None,
            'bridge_frames_per_wall_s_sampled': sampled,
            'bridge_frames_behind': node_value(samples[-1], 'bridge', 'frames_behind')
            if samples else None}


def summarise(args, settings, samples, evictions, problems, codes, completed, wall, log_dir):
    """Return the soak's summary dict from the samples (see the module docstring)."""
    frames = np.array([s['frames'] for s in samples], float)
    wall_t = np.array([s['wall'] for s in samples], float)
    run_frames = int(frames[-1]) if len(frames) else 0
    second = frames >= run_frames / 2.0
    memory = {}
    for name in NODES:
        rss = np.array([s['rss'].get(name, np.nan) for s in samples], float)
        hwm = np.array([s['hwm'].get(name, np.nan) for s in samples], float)
        ok = second & np.isfinite(rss)
        memory[name] = {
            'peak_rss_mb': float(np.nanmax(hwm)) if np.isfinite(hwm).any() else None,
            'first_rss_mb': float(rss[np.isfinite(rss)][0]) if np.isfinite(rss).any() else None,
            'final_rss_mb': float(rss[np.isfinite(rss)][-1]) if np.isfinite(rss).any()
            else None,
            'second_half_slope_mb_per_10k_frames': 1e4 * linear_slope(frames[ok], rss[ok]),
            'second_half_slope_mb_per_hour': 3600.0 * linear_slope(wall_t[ok], rss[ok]),
            'second_half_growth_mb': float(rss[ok][-1] - rss[ok][0]) if ok.sum() >= 2
            else None,
        }
    updates = np.array([s['learner'].get('rank1_updates', np.nan) for s in samples], float)
    learned = np.array([s['learner'].get('frames_learned', np.nan) for s in samples], float)
    dt = np.diff(wall_t)
    timeline = []
    for i in range(1, len(samples)):
        if dt[i - 1] <= 0.0:
            continue
        timeline.append({
            'wall_s': round(wall_t[i], 2), 'frames': int(frames[i]),
            'updates_per_s': round(float((updates[i] - updates[i - 1]) / dt[i - 1]), 1),
            'bridge_frames_per_s': round(float((frames[i] - frames[i - 1]) / dt[i - 1]), 2),
            'learner_frames_per_s': round(float((learned[i] - learned[i - 1]) / dt[i - 1]), 2),
            'rss_mb': {n: round(v, 1) for n, v in samples[i]['rss'].items()},
            'tiles_held': samples[i]['learner'].get('tiles_held'),
            'learner_frames_dropped': samples[i]['learner'].get('frames_dropped'),
            'tracker_frames_dropped': node_value(samples[i], 'tracker', 'frames_dropped'),
            'cpu_s': {n: round(v, 2) for n, v in samples[i].get('cpu', {}).items()},
            'steal_s': round(samples[i]['machine_steal'] - samples[i - 1]['machine_steal'], 2),
        })

    def stats(key, part=None):
        values = np.array([t[key] for t in timeline if part is None or part(t)], float)
        values = values[np.isfinite(values)]
        if not len(values):
            return None
        return {'mean': float(values.mean()), 'median': float(np.median(values)),
                'p10': float(np.percentile(values, 10)),
                'p90': float(np.percentile(values, 90)),
                'cv': float(values.std() / values.mean()) if values.mean() else None}
    half = run_frames / 2.0
    rates = {key: {'whole': stats(key), 'first_half': stats(key, lambda t: t['frames'] < half),
                   'second_half': stats(key, lambda t: t['frames'] >= half)}
             for key in ('updates_per_s', 'bridge_frames_per_s', 'learner_frames_per_s')}
    last = samples[-1]['learner'] if samples else {}
    tiles = np.array([s['learner'].get('tiles_held', np.nan) for s in samples], float)
    diag_evicted = last.get('tiles_evicted')
    buffers = {}
    for sample in samples:
        for source, values in [('learner', sample['learner'])] + sorted(
                sample['other'].items()):
            for key, value in values.items():
                if BUFFER_KEY.search(key):
                    name = '%s/%s' % (source, key)
                    buffers[name] = max(buffers.get(name, value), value)
    kinds = {}
    for name, lines in problems.items():
        for line in lines:
            kind = '%s: %s' % (name, problem_kind(line))
            kinds[kind] = kinds.get(kind, 0) + 1
    warnings = []
    first_half, second_half = rates['updates_per_s']['first_half'], \
        rates['updates_per_s']['second_half']
    if first_half and second_half and second_half['median'] < 0.5 * first_half['median']:
        warnings.append('learner updates/s fell by more than half in the second half')
    for name, m in memory.items():
        if m['second_half_growth_mb'] is not None and m['second_half_growth_mb'] > 50.0:
            warnings.append('%s grew %.1f MB in the second half' % (
                name, m['second_half_growth_mb']))
    if np.nanmax(tiles, initial=0) > args.capacity:
        warnings.append('tiles held exceeded the capacity')
    return {
        # With the most CPU seconds the host took in one sample period (cpu.whole.steal: all).
        'real_time': dict(real_time(samples, last, wall), steal_worst_sample_s=max(
            (t['steal_s'] for t in timeline), default=None)),
        'command': ' '.join(['scripts/soak.py'] + sys.argv[1:]),
        'frames_requested': args.frames, 'frames_run': run_frames, 'completed': completed,
        'wall_seconds': wall, 'simulated_seconds': run_frames / args.camera_rate,
        'settings': settings,
        'memory': memory,
        'rates': rates,
        'cpu': {key: cpu_use(samples, settings['cpus'], 1.0 / args.camera_rate, part)
                for key, part in (('whole', None), ('first_half', (0.0, 0.5)),
                                  ('second_half', (0.5, 1.0)))},
        'learner_final': {k: last.get(k) for k in LEARNER_COUNTERS + ('tiles_evicted',)
                          if k in last},
        'tiles': {'capacity': args.capacity, 'max_held': float(np.nanmax(tiles, initial=0)),
                  'evicted_from_checkpoints_lower_bound': evictions.evicted,
                  'checkpoints_read': evictions.snapshots,
                  'distinct_tiles_seen_in_checkpoints': len(evictions.unique),
                  'evicted_from_diagnostics': diag_evicted},
        'buffer_maxima': buffers,
        'servo_final': samples[-1]['servo'] if samples else {},
        'exit_codes': codes,
        'log_problems': {name: len(lines) for name, lines in problems.items()},
        'log_problem_kinds': kinds,
        'log_problem_examples': {name: lines[:5] for name, lines in problems.items() if lines},
        'warnings': warnings,
        'timeline': timeline,
        'log_dir': log_dir,
    }


def write_json(path, summary):
    """Write the summary, indented, with one line per timeline entry (keeps the file small)."""
    head = dict(summary, timeline=[])
    text = json.dumps(head, indent=1)
    entries = ',\n  '.join(json.dumps(entry, separators=(',', ':'))
                           for entry in summary['timeline'])
    text = text.replace('"timeline": []', '"timeline": [\n  %s\n ]' % entries, 1)
    with open(path, 'w') as stream:
        stream.write(text + '\n')


def plot(path, summary, samples):
    """Write the memory / throughput / tiles figure."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    frames = np.array([s['frames'] for s in samples], float) / 1000.0
    figure, axes = plt.subplots(4, 1, figsize=(8, 11), sharex=True)
    for name in NODES:
        axes[0].plot(frames, [s['rss'].get(name, np.nan) for s in samples], label=name)
    axes[0].set(ylabel='resident memory (MB)', title='Soak: %d frames, %.0f min wall' % (
        summary['frames_run'], summary['wall_seconds'] / 60.0))
    axes[0].legend(loc='center right', fontsize=8)
    timeline = summary['timeline']
    t_frames = np.array([t['frames'] for t in timeline], float) / 1000.0
    axes[1].plot(t_frames, [t['updates_per_s'] for t in timeline], color='C2')
    axes[1].set(ylabel='rank-1 updates / wall s')
    axes[2].plot(t_frames, [t['bridge_frames_per_s'] for t in timeline],
                 label='bridge frames')
    axes[2].plot(t_frames, [t['learner_frames_per_s'] for t in timeline],
                 label='frames learned')
    axes[2].set(ylabel='frames / wall s')
    axes[2].legend(loc='center right', fontsize=8)
    axes[3].plot(frames, [s['learner'].get('tiles_held', np.nan) for s in samples],
                 label='tiles held')
    axes[3].axhline(summary['tiles']['capacity'], color='grey', ls='--', label='capacity')
    boot = [s['learner'].get('tiles_bootstrapped_left', np.nan)
            + s['learner'].get('tiles_bootstrapped_right', np.nan) for s in samples]
    axes[3].plot(frames, boot, label='bootstrapped (L + R)')
    axes[3].plot(frames, [s['evicted'] for s in samples],
                 label='evicted (checkpoints, lower bound)')
    axes[3].set(xlabel='bridge frames (thousands)', ylabel='tiles', yscale='symlog')
    axes[3].legend(loc='center right', fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def _sample_until_done(args, graph, monitor, evictions, samples, started):
    """Sample memory and diagnostics until the frames are done; return whether they are."""
    period_ns = 1e9 / args.camera_rate
    stalled_since, last_frames = None, -1
    from visuomotor_ros.experiments.harness import Progress
    # A bar with an ETA on a terminal; a line per progress period in a log.
    progress = Progress('soak', args.frames, period=args.progress_period, unit='frame')
    max_wall = args.max_minutes * 60.0 if args.max_minutes else None
    try:
        while True:
            monitor.spin_for(args.sample_period)
            now = time.monotonic() - started
            frames = int(round(monitor.clock_ns / period_ns))
            evictions.poll()
            rss, hwm, cpu = {}, {}, {}
            for name, process in graph.processes.items():
                memory, seconds = memory_of(process.pid), cpu_seconds_of(process.pid)
                if memory is not None:
                    rss[name], hwm[name] = memory
                if seconds is not None:
                    cpu[name] = seconds
            times, (busy, steal) = os.times(), machine_cpu_seconds()
            samples.append({'wall': now, 'frames': frames, 'rss': rss, 'hwm': hwm, 'cpu': cpu,
                            'monitor_cpu': times.user + times.system,
                            'machine_cpu': busy, 'machine_steal': steal,
                            'learner': numeric(monitor.learner), 'servo': dict(monitor.servo),
                            'features': monitor.features, 'evicted': evictions.evicted,
                            'other': {k: numeric(v) for k, v in monitor.other.items()}})
            dead = [n for n, p in graph.processes.items() if p.poll() is not None]
            if dead:
                print('soak: %s died; stopping' % dead, flush=True)
                return False
            if frames >= args.frames:
                progress(args.frames)
                return True
            if max_wall is not None and now > max_wall:
                print('soak: --max-minutes reached at %d frames; stopping' % frames,
                      flush=True)
                return False
            if frames != last_frames:
                stalled_since, last_frames = now, frames
            elif now - stalled_since > 60.0:
                print('soak: no frame for 60 s; stopping', flush=True)
                return False
            values = monitor.learner
            progress(min(frames, args.frames), 'updates %s | tiles %s/%d | evicted >= %d | '
                     'RSS MB %s | explore motions %s' % (
                         values.get('rank1_updates', '-'), values.get('tiles_held', '-'),
                         args.capacity, evictions.evicted,
                         ' '.join('%s %.0f' % (n[:2], rss.get(n, float('nan'))) for n in NODES),
                         monitor.servo.get('explore_motions', '-')))
    finally:
        progress.close()


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_soak(args):
    """Run the soak described by ``args``; return (summary, exit status).

    SIGINT or SIGTERM end the run early; the report is still written (incomplete).
    """
    signal.signal(signal.SIGTERM, _interrupt)
    from visuomotor_ros.graph_demo import Graph, log_problems
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', '23')
    os.makedirs(args.results, exist_ok=True)
    log_dir = args.log_dir or tempfile.mkdtemp(prefix='visuomotor-soak-')
    os.makedirs(log_dir, exist_ok=True)
    checkpoint = os.path.join(log_dir, 'learner.npz')
    if os.path.exists(checkpoint):
        os.unlink(checkpoint)  # a soak starts from an empty learner
    params = overrides(args, checkpoint)
    settings = {'nodes': params, 'params_file': 'config/visuomotor.yaml',
                'sample_period_s': args.sample_period,
                'nominal_frames_per_wall_s': args.camera_rate * args.real_time_factor,
                'ros_domain_id': os.environ['ROS_DOMAIN_ID'],
                'nice': os.nice(0), 'cpus': os.cpu_count()}
    graph = Graph(log_dir)
    evictions = EvictionCounter(checkpoint)
    samples, codes, completed = [], {}, False
    started = time.monotonic()
    print('soak: %d frames; logs in %s' % (args.frames, log_dir), flush=True)
    monitor = Monitor()
    try:
        for name in NODES:
            graph.start(name, **params[name])
        deadline = time.monotonic() + 120.0
        while not (monitor.learner and monitor.servo and monitor.features):
            if time.monotonic() > deadline:
                raise RuntimeError('the graph did not come up; logs in %s' % log_dir)
            dead = [n for n, p in graph.processes.items() if p.poll() is not None]
            if dead:
                raise RuntimeError('%s exited at start-up; logs in %s' % (dead, log_dir))
            monitor.spin_for(0.2)
        print('graph up after %.1f s; exploring' % (time.monotonic() - started), flush=True)
        try:
            completed = _sample_until_done(args, graph, monitor, evictions, samples, started)
        except KeyboardInterrupt:
            print('soak: interrupted; stopping and writing the report', flush=True)
    finally:
        monitor.close()
        codes = graph.stop_all()
    wall = time.monotonic() - started
    evictions.poll()  # the checkpoint written on shutdown
    if samples:
        samples[-1]['evicted'] = evictions.evicted
    problems = {name: log_problems(graph.output(name)) for name in graph.processes}
    summary = summarise(args, settings, samples, evictions, problems, codes, completed, wall,
                        log_dir)
    write_json(os.path.join(args.results, args.name + '.json'), summary)
    if samples:
        plot(os.path.join(args.results, args.name + '.png'), summary, samples)
    errors = sum(1 for lines in problems.values() for line in lines
                 if '[WARN]' not in line)
    ok = completed and all(code == 0 for code in codes.values()) and errors == 0
    return summary, 0 if ok else 1


def main(argv=None):
    """Parse the options, run the soak, print the summary's headline figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=100000, help='bridge frames to run')
    parser.add_argument('--results', default='results', help='output folder')
    parser.add_argument('--name', default='soak',
                        help='output file name (default soak: <results>/soak.json and .png)')
    parser.add_argument('--log-dir', default=None, help='node logs (default: a temp folder)')
    parser.add_argument('--width', type=int, default=320)
    parser.add_argument('--height', type=int, default=240)
    parser.add_argument('--focal-length', type=float, default=250.0, help='px, both cameras')
    parser.add_argument('--camera-rate', type=float, default=30.0, help='simulated Hz')
    parser.add_argument('--real-time-factor', type=float, default=0.0,
                        help='simulated over wall time (0: as fast as possible)')
    parser.add_argument('--mode', default='extended',
                        choices=('extended', 'paper', 'hybrid', 'rig'),
                        help="the learner's mode (default: the tiles, whose store the soak "
                             'fills and evicts from)')
    parser.add_argument('--tile-width', type=float, default=64.0, help='px, all 4 coordinates')
    parser.add_argument('--capacity', type=int, default=320, help='tiles the learner holds')
    parser.add_argument('--budget', type=int, default=4000, help='rank-1 updates per frame')
    parser.add_argument('--checkpoint-period', type=float, default=20.0,
                        help='simulated s between the checkpoints that show evictions')
    parser.add_argument('--seed', type=int, default=0, help='seed of the exploration')
    parser.add_argument('--sample-period', type=float, default=5.0, help='wall s')
    parser.add_argument('--progress-period', type=float, default=30.0, help='wall s')
    parser.add_argument('--max-minutes', type=float, default=None,
                        help='stop (incomplete) after this many wall minutes')
    args = parser.parse_args(argv)
    summary, status = run_soak(args)
    print('\nsoak: %d of %d frames in %.0f s wall (%s)' % (
        summary['frames_run'], summary['frames_requested'], summary['wall_seconds'],
        'completed' if summary['completed'] else 'INCOMPLETE'))
    for name, m in summary['memory'].items():
        print('  %-8s peak RSS %6.1f MB, second-half slope %+.2f MB / 10k frames'
              % (name, m['peak_rss_mb'] or float('nan'),
                 m['second_half_slope_mb_per_10k_frames']))
    updates = summary['rates']['updates_per_s']['whole']
    if updates:
        print('  learner rank-1 updates/s: median %.0f (p10 %.0f, p90 %.0f)'
              % (updates['median'], updates['p10'], updates['p90']))
    print('  tiles: max held %d of %d, evicted >= %d' % (
        summary['tiles']['max_held'], summary['tiles']['capacity'],
        summary['tiles']['evicted_from_checkpoints_lower_bound']))
    print('  exit codes %s; log problems %s; warnings %s' % (
        summary['exit_codes'], summary['log_problems'], summary['warnings']))
    share = summary['real_time']['learned_share']
    print("  learned %s of the tracker's %s stereo pairs (%s); bridge %.1f frames per wall s"
          % (summary['real_time']['frames_learned'],
             summary['real_time']['tracker_pairs_processed'],
             'n/a' if share is None else '%.1f %%' % (100 * share),
             summary['real_time']['bridge_frames_per_wall_s'] or float('nan')))
    cpu = summary['cpu']['whole']
    if cpu:
        print('  CPU per frame (ms, of %.1f on %d cores) / share of the cores: %s; others %.1f / '
              '%.0f %%' % (cpu['cpu_ms_per_frame_available'], cpu['cpus'], ', '.join(
                  '%s %.1f / %.0f %%' % (name, v['ms_per_frame'], 100 * v['share_of_cores'])
                  for name, v in cpu['nodes'].items()), cpu['others']['ms_per_frame'],
                  100 * cpu['others']['share_of_cores']))
        print('  CPU the host took (steal): %.1f s in all, at most %.2f s in one sample period'
              % (cpu['steal']['cpu_s'], summary['real_time']['steal_worst_sample_s']))
    print('written %s/%s.json and %s.png' % (args.results, args.name, args.name))
    return status


if __name__ == '__main__':
    sys.exit(main())
