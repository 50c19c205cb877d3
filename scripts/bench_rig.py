#!/usr/bin/env python3
"""Benchmark the rig model (``core.rig.RigModel.observe``): milliseconds per frame, one core.

A seeded synthetic rig (0.1 px noise, the model's own distortion family,
6 targets) explores around the home pose. Reported:

- first-call cost: the first ``observe`` of a fresh model (imports excluded);
- start: the frame at which the linear start succeeded and its cost, and the
  frame at which the model became observable;
- steady state: median and 90th percentile of ``observe`` over the frames
  after the model became observable, wall clock and the thread's CPU time
  (less sensitive to a loaded machine; the load average is recorded), and
  ``status()``;
- outputs: per steady frame, ``parameters`` and ``sigma_px`` of the frame's
  targets (what the learner node computes to rate every target), timed
  after ``observe``.

Writes ``results/bench_rig.json``; with ``--quick`` (fewer frames) it writes
to a temporary directory unless ``--results`` names the output file.

Usage: ``python scripts/bench_rig.py [--frames N] [--seed S] [--quick] [--results PATH]``.
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # one core, before numpy loads
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from visuomotor_ros import synthetic  # noqa: E402
from visuomotor_ros.core.rig import RigModel  # noqa: E402

GOAL_MS = 5.0


def time_outputs(model, states):
    """Return the milliseconds of ``parameters``, ``sigma_px`` and both, of states (n, 4)."""
    t0 = time.perf_counter()
    model.parameters(states)
    t1 = time.perf_counter()
    model.sigma_px(states)
    t2 = time.perf_counter()
    return 1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t2 - t0)


def summary(samples):
    """Return median and 90th percentile of each column (parameters, sigma_px, both)."""
    return {name: {'median': float(np.median(samples[:, n])) if len(samples) else None,
                   'p90': float(np.percentile(samples[:, n], 90)) if len(samples) else None}
            for n, name in enumerate(('parameters', 'sigma_px', 'both'))}


def run(frames, seed, targets=6):
    """Return the benchmark's figures (a dict) for one seeded run."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=0.1,
                                 distortion=np.array([[-0.25, 0.05, 0.001, 0.001, 0.0]] * 2))
    E_home = synthetic.home_pose()
    points = synthetic.scene_targets(rng, E_home, rig, n=targets)
    model = RigModel()
    times, cpu, started, observable, start_ms = [], [], None, None, None
    outputs = []
    for n, E in enumerate(synthetic.explore_poses(rng, E_home, frames)):
        features = rig.observe(E, points, rng)
        was = model.initialised
        t0, c0 = time.perf_counter(), time.thread_time()
        model.observe(features, E)
        elapsed = 1e3 * (time.perf_counter() - t0)
        times.append(elapsed)
        cpu.append(1e3 * (time.thread_time() - c0))
        if started is None and model.initialised and not was:
            started, start_ms = n + 1, elapsed
        if observable is None and model.observable:
            observable = n + 1
        if observable is not None:
            outputs.append(time_outputs(model, np.array(list(features.values()))))
    steady = np.array(times[observable:] if observable else times)
    steady_cpu = np.array(cpu[observable:] if observable else cpu)
    status = model.status()
    return {
        'targets': targets, 'frames': frames, 'seed': seed,
        'first_call_ms': times[0], 'start_frame': started, 'start_ms': start_ms,
        'observable_frame': observable,
        'steady_ms': {'median': float(np.median(steady)),
                      'p90': float(np.percentile(steady, 90)),
                      'max': float(steady.max()), 'frames': int(len(steady))},
        'steady_cpu_ms': {'median': float(np.median(steady_cpu)),
                          'p90': float(np.percentile(steady_cpu, 90))},
        'outputs_ms': summary(np.array(outputs).reshape(-1, 3)),
        'load_average': os.getloadavg()[0],
        'goal_ms': GOAL_MS,
        'status': {k: (v if not isinstance(v, float) or np.isfinite(v) else str(v))
                   for k, v in status.__dict__.items()},
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=400)
    parser.add_argument('--seed', type=int, default=7)
    parser.add_argument('--quick', action='store_true', help='80 frames, temporary output')
    parser.add_argument('--results', default=None, help='output JSON path')
    args = parser.parse_args()
    frames = 80 if args.quick else args.frames
    if args.results:
        output = args.results
    elif args.quick:
        output = os.path.join(tempfile.mkdtemp(prefix='bench_rig_'), 'bench_rig.json')
    else:
        output = os.path.join('results', 'bench_rig.json')
    result = run(frames, args.seed)
    steady = result['steady_ms']
    print('rig model, %d targets, %d frames (seed %d), one core' % (
        result['targets'], frames, args.seed))
    print('  first call        %8.2f ms' % result['first_call_ms'])
    print('  linear start      frame %s, %s ms' % (
        result['start_frame'], '%.1f' % result['start_ms'] if result['start_ms'] else '-'))
    print('  observable        frame %s' % result['observable_frame'])
    print('  steady state      median %.2f ms, p90 %.2f ms, max %.2f ms over %d frames '
          '(goal %.1f ms)' % (steady['median'], steady['p90'], steady['max'], steady['frames'],
                              GOAL_MS))
    os.makedirs(os.path.dirname(os.path.abspath(output)), exist_ok=True)
    with open(output, 'w') as stream:
        json.dump(result, stream, indent=2)
    print('  steady state CPU  median %.2f ms, p90 %.2f ms (thread CPU time; load average '
          '%.1f)' % (result['steady_cpu_ms']['median'], result['steady_cpu_ms']['p90'],
                     result['load_average']))
    for name, value in result['outputs_ms'].items():
        if value['median'] is not None:
            print('  %-17s median %.3f ms, p90 %.3f ms (%d targets, after observe)'
                  % (name, value['median'], value['p90'], result['targets']))
    print('wrote %s' % output)


if __name__ == '__main__':
    main()
