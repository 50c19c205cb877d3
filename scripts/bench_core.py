#!/usr/bin/env python3
"""Benchmark the core's hot path: the cost of one rank-1 update, on one core.

Prints a table and writes ``results/bench_core.json``. Figures:

- kernel: ``RLSBank.update`` on blocks shaped as the learner makes them
  (128 tiles x 16 rows, and plain rank-1 calls of 256 tiles x 1 row), on a
  bank of the learner's default size;
- hot path: ``VisuomotorLearner.observe`` in steady state on the synthetic rig
  (32 tilings x 2 cameras, 36 parameters, 4 targets), all its work (pairing,
  tile lookup, bootstrap of new tiles, rank-1 updates) divided by the rank-1
  updates it made;
- the ratio to the paper's 10 us per update, and the updates one core
  sustains per 30 Hz frame;
- a budget sweep: the same warmed-up learner (copied) with per-frame budgets
  of rank-1 updates from 3 000 to 48 000; the largest budget whose every
  timed frame fits in a 30 Hz period (33.3 ms) is the budget sustained with
  no dropped feature frame (the learner node keeps only the newest frame
  waiting, so a slower frame drops the next one);
- the cost of one target's ``confidence()`` with its parameters (one row of
  the learner node's PARAMETERS message);
- memory: the tile store (RLS banks and tile keys) after the first 100 000
  rank-1 updates of a fresh learner, as bytes actually used (tiles held x
  bytes per tile) and as the process's resident-memory growth (the banks are
  allocated lazily by the OS, so untouched capacity costs nothing).

Usage: ``python scripts/bench_core.py [--frames N] [--warmup N] [--sweep-frames N]``.
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # one core, before numpy loads
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from visuomotor_ros import synthetic  # noqa: E402
from visuomotor_ros.core import rls  # noqa: E402
from visuomotor_ros.core.learner import VisuomotorLearner  # noqa: E402

PAPER_US = 10.0
FRAME_S = 1.0 / 30.0
PAPER_BUDGET = 3000
BUDGET_GOAL = 30000
BUDGETS = (3000, 6000, 12000, 24000, 48000)


def bench_kernel(capacity, tiles, rows, repeats, rng):
    """Return microseconds per rank-1 row of RLSBank.update for blocks (tiles, rows)."""
    bank = rls.RLSBank(capacity)
    slots = np.arange(capacity)
    bank.start(slots, np.zeros((capacity, 36)), np.broadcast_to(np.eye(36), (capacity, 36, 36)))
    A = rng.normal(size=(tiles, rows, 36)) * 0.1
    e = rng.normal(size=(tiles, rows)) * 1e-3
    chosen = [rng.choice(capacity, tiles, replace=False) for _ in range(repeats)]
    start = time.perf_counter()
    count = 0
    for picked in chosen:
        count += bank.update(picked, A, e)
    return (time.perf_counter() - start) / count * 1e6


def synthetic_stream(count, seed):
    """Return ``count`` (observation, pose) frames of the synthetic rig exploring (seeded)."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    poses = list(synthetic.explore_poses(rng, E_home, count))
    return [(rig.observe(E, targets, rng), E) for E in poses]


def store_bytes(learner):
    """Bytes used by the learner's tile store: the held tiles' RLS state and their keys."""
    per_tile = sum(a[0].nbytes for a in (learner.banks[0].theta, learner.banks[0].sigma,
                                         learner.banks[0].active, learner.banks[0].updates,
                                         learner.banks[0].noise))
    return len(learner.store) * (per_tile * len(learner.banks) + 8 * 5)


def resident_bytes():
    """Resident memory of this process (bytes), from /proc (0 where there is none)."""
    try:
        with open('/proc/self/status') as stream:
            for line in stream:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def timed_frames(learner, stream):
    """Feed ``stream`` to ``learner``; return (rank-1 updates, seconds per frame)."""
    updates = 0
    times = []
    for features, pose in stream:
        start = time.perf_counter()
        updates += learner.observe(features, pose)
        times.append(time.perf_counter() - start)
    return updates, np.array(times)


def confidence_ms(learner, features, repeats=50):
    """Milliseconds per target of ``confidence()`` (with its parameters): a PARAMETERS row."""
    states = [np.asarray(state, dtype=float) for state in features.values()]
    start = time.perf_counter()
    for _ in range(repeats):
        for state in states:
            learner.confidence(state)
    return (time.perf_counter() - start) / (repeats * len(states)) * 1e3


def bench_learner(frames, warmup, seed, sweep_frames):
    """Return steady-state figures of observe() on the synthetic rig, and the budget sweep."""
    stream = synthetic_stream(warmup + frames + sweep_frames, seed)
    learner = VisuomotorLearner(capacity=16384)
    before = resident_bytes()
    memory = None
    total_updates = 0
    for k in range(warmup):
        total_updates += learner.observe(*stream[k])
        if memory is None and total_updates >= 100000:
            memory = {'after_updates': int(total_updates), 'tiles_held': len(learner.store),
                      'tile_store_bytes': int(store_bytes(learner)),
                      'resident_growth_bytes': int(resident_bytes() - before)}
        if (k + 1) % 100 == 0:
            print('  warm-up %d/%d frames' % (k + 1, warmup), flush=True)
    warm = copy.deepcopy(learner)
    updates, times = timed_frames(learner, stream[warmup:warmup + frames])
    total = float(np.sum(times))
    hot = {
        'frames': frames,
        'rank1_updates': int(updates),
        'updates_per_frame': updates / frames,
        'seconds_per_frame_mean': total / frames,
        'seconds_per_frame_p90': float(np.percentile(times, 90)),
        'us_per_update': total / max(updates, 1) * 1e6,
        'tiles_held': len(learner.store),
        'tile_store_bytes': int(store_bytes(learner)),
        'confidence_ms_per_target': confidence_ms(learner, stream[warmup + frames - 1][0]),
    }
    sweep = []
    tail = stream[warmup + frames:]
    for budget in BUDGETS:
        trial = copy.deepcopy(warm)
        trial.config = dataclasses.replace(trial.config, budget=budget)
        done, times = timed_frames(trial, tail)
        sweep.append({'budget': budget, 'updates_per_frame': done / len(tail),
                      'seconds_per_frame_mean': float(times.mean()),
                      'seconds_per_frame_max': float(times.max()),
                      'frames_over_period': int(np.sum(times > FRAME_S))})
        print('  budget %6d: %.0f updates/frame, %.1f ms mean, %.1f ms max'
              % (budget, done / len(tail), 1e3 * times.mean(), 1e3 * times.max()), flush=True)
    return hot, sweep, memory


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=60)
    parser.add_argument('--warmup', type=int, default=300)
    parser.add_argument('--sweep-frames', type=int, default=30)
    parser.add_argument('--seed', type=int, default=7)
    parser.add_argument('--output', default=os.path.join('results', 'bench_core.json'))
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    print('kernel: RLSBank.update on a 16384-tile bank ...', flush=True)
    block = bench_kernel(16384, 128, 16, 40, rng)
    single = bench_kernel(16384, 256, 1, 200, rng)
    print('hot path: VisuomotorLearner.observe, steady state ...', flush=True)
    hot, sweep, memory = bench_learner(args.frames, args.warmup, args.seed, args.sweep_frames)
    fitting = [row for row in sweep if row['frames_over_period'] == 0]
    sustained = max((row['updates_per_frame'] for row in fitting), default=0.0)
    result = {
        'kernel_block_us_per_update': block,
        'kernel_rank1_us_per_update': single,
        'hot_path': hot,
        'paper_us_per_update': PAPER_US,
        'speed_up_vs_paper_hot_path': PAPER_US / hot['us_per_update'],
        'speed_up_vs_paper_kernel': PAPER_US / block,
        'updates_per_30hz_frame_hot_path': FRAME_S / (hot['us_per_update'] * 1e-6),
        'updates_per_30hz_frame_kernel': FRAME_S / (block * 1e-6),
        'budget_sweep': sweep,
        'updates_per_30hz_frame_sustained': sustained,
        'paper_updates_per_frame': PAPER_BUDGET,
        'goal_updates_per_frame': BUDGET_GOAL,
        'memory_after_100k_updates': memory,
        'threads': os.environ.get('OPENBLAS_NUM_THREADS'),
    }
    rows = [
        ('rank-1 update, kernel, blocks of 16 rows', '%.2f us' % block,
         '%.1fx' % (PAPER_US / block)),
        ('rank-1 update, kernel, single rows', '%.2f us' % single, '%.1fx' % (PAPER_US / single)),
        ('rank-1 update, whole observe() hot path', '%.2f us' % hot['us_per_update'],
         '%.1fx' % result['speed_up_vs_paper_hot_path']),
        ('updates per 30 Hz frame (hot path)', '%.0f' % result['updates_per_30hz_frame_hot_path'],
         '%.1fx' % (result['updates_per_30hz_frame_hot_path'] / 3000.0)),
        ('observe() per frame, mean / p90', '%.1f / %.1f ms' % (
            1e3 * hot['seconds_per_frame_mean'], 1e3 * hot['seconds_per_frame_p90']), ''),
        ('updates per 30 Hz frame, no frame dropped', '%.0f' % sustained,
         '%.1fx (goal %d)' % (sustained / PAPER_BUDGET, BUDGET_GOAL)),
        ('tile store', '%d tiles, %.0f MB' % (hot['tiles_held'], hot['tile_store_bytes'] / 1e6),
         ''),
    ]
    rows.append(('confidence + parameters per target', '%.2f ms'
                 % hot['confidence_ms_per_target'], ''))
    if memory:
        rows.append(('tile store after %d updates' % memory['after_updates'],
                     '%d tiles, %.1f MB (RSS +%.1f MB)' % (
                         memory['tiles_held'], memory['tile_store_bytes'] / 1e6,
                         memory['resident_growth_bytes'] / 1e6), ''))
    print('\n%-44s %-20s %s' % ('figure', 'measured', 'vs paper (10 us, 3000/frame)'))
    for name, value, ratio in rows:
        print('%-44s %-20s %s' % (name, value, ratio))
    os.makedirs(os.path.dirname(args.output) or '.', exist_ok=True)
    with open(args.output, 'w') as stream:
        json.dump(result, stream, indent=2)
    print('\nwrote %s' % args.output)


if __name__ == '__main__':
    main()
