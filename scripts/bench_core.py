#!/usr/bin/env python3
"""Benchmark the core's hot path: the cost of one rank-1 update, on one core.

Prints a table and writes ``results/bench_core.json``. Figures:

- kernel: ``RLSBank.update`` on blocks shaped as the learner makes them
  (128 tiles x 16 rows, and plain rank-1 calls of 256 tiles x 1 row), on a
  bank of the learner's default size: the median of KERNEL_TRIALS timings
  of KERNEL_CALLS calls each (all in ``kernel_trials``);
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

- the cost of each stage of ``observe()`` (pairing, tile keys and lookup,
  bootstrap, rank-1 updates, deferral, the rest) per frame and per update;
- the compiled kernels' first-call cost: importing ``kernels`` with an empty
  numba cache (compilation) and with the cache filled (a node's start-up);
- the servo's ``solve_transform`` with 6 targets, per loss (ms per solve).

The budget sweep runs each budget ``--repeats`` times (>= 3) on copies of the
warmed-up learner; the *sustained* figure is the largest budget for which that
budget and every smaller one had no frame over 33.3 ms in every repetition.

Every run is kept: the latest in ``bench_core.json`` and one line per run
appended to ``bench_core_history.jsonl`` beside it, in ``--results`` (default
``results/``; ``--quick`` writes to a temporary folder unless ``--results`` is
given).

Usage: ``python scripts/bench_core.py [--quick] [--results DIR] [--frames N] [--warmup N]
[--sweep-frames N] [--repeats N]``.
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # one core, before numpy loads
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from visuomotor_ros import synthetic  # noqa: E402
from visuomotor_ros.core import geometry, rls, solver, tiles  # noqa: E402
from visuomotor_ros.core.learner import VisuomotorLearner  # noqa: E402

PAPER_US = 10.0
FRAME_S = 1.0 / 30.0
PAPER_BUDGET = 3000
#: Timings of the RLS kernel, each of KERNEL_CALLS calls; the report takes their median.
KERNEL_TRIALS = 5
KERNEL_CALLS = 200
BUDGET_GOAL = 30000
BUDGETS = (3000, 6000, 12000, 18000, 24000, 30000, 36000, 48000)
#: observe()'s stages of the tiles: (name, dotted attribute path of the object, method)
#: timed by wrapping (the pairing stage does not include the sample building).
STAGES = (('pairing', 'tile_learner.visited', 'pair'), ('keys', 'coder', 'keys'),
          ('lookup', 'store', 'acquire'),
          ('bootstrap', 'tile_learner', '_collect_bootstrap_samples'),
          ('updates', 'tile_learner', '_rank1_update'),
          ('flush', 'tile_learner', '_apply_due_updates'))


def bench_kernel(capacity, tiles, rows, repeats, rng, trials=KERNEL_TRIALS):
    """Return microseconds per rank-1 row of RLSBank.update for blocks (tiles, rows).

    ``trials`` timings of ``repeats`` calls each, every call on ``tiles``
    random slots of the bank: returns the median trial, all of them (a
    single short timing on this shared machine moves by 10-30 % between runs)
    and the rank-1 updates a trial made.
    """
    bank = rls.RLSBank(capacity)
    slots = np.arange(capacity)
    bank.start(slots, np.zeros((capacity, 36)), np.broadcast_to(np.eye(36), (capacity, 36, 36)))
    A = rng.normal(size=(tiles, rows, 36)) * 0.1
    e = rng.normal(size=(tiles, rows)) * 1e-3
    times = []
    for _ in range(trials):
        chosen = [rng.choice(capacity, tiles, replace=False) for _ in range(repeats)]
        start = time.perf_counter()
        count = 0
        for picked in chosen:
            count += bank.update(picked, A, e)
        times.append((time.perf_counter() - start) / count * 1e6)
    return float(np.median(times)), times, count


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


class StageTimer:
    """Wraps a learner's stage methods (instance attributes) to add up their wall time."""

    def __init__(self, learner):
        self.seconds = {name: 0.0 for name, _, _ in STAGES}
        self.cpu = {name: 0.0 for name, _, _ in STAGES}
        for name, owner, method in STAGES:
            target = functools.reduce(getattr, owner.split('.'), learner)
            setattr(target, method, self._timed(name, getattr(target, method)))

    def _timed(self, name, function):
        def timed(*args, **kwargs):
            start, cpu = time.perf_counter(), time.process_time()
            try:
                return function(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self.cpu[name] += time.process_time() - cpu
        return timed


def stage_costs(learner, stream):
    """Return each stage's ms per frame and us per rank-1 update (wall and CPU time)."""
    trial = copy.deepcopy(learner)
    timer = StageTimer(trial)
    cpu = time.process_time()
    updates, times = timed_frames(trial, stream)
    cpu = time.process_time() - cpu
    result = {}
    for clock, total in ((timer.seconds, float(np.sum(times))), (timer.cpu, cpu)):
        s = dict(clock)
        s['flush'] -= s['updates']  # _apply_due_updates calls _rank1_update: its own share only
        s['other'] = total - sum(s.values())
        for name, value in s.items():
            row = result.setdefault(name, {})
            prefix = '' if clock is timer.seconds else 'cpu_'
            row[prefix + 'ms_per_frame'] = 1e3 * value / len(stream)
            row[prefix + 'us_per_update'] = 1e6 * value / max(updates, 1)
    return result


def averaging_us(repeats=2000, tilings=32, seed=0):
    """Microseconds of Eq. 18 (``tiles.tile_average``) over one state's N tiles."""
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(tilings, 36))
    active = rng.uniform(size=tilings) < 0.9
    weights = rng.uniform(0.5, 2.0, size=tilings)
    start = time.perf_counter()
    for _ in range(repeats):
        tiles.tile_average(values, active, weights)
    return (time.perf_counter() - start) / repeats * 1e6


def compile_seconds():
    """Seconds to import the kernels with an empty numba cache, then with it filled."""
    code = ('import time; t = time.perf_counter(); import visuomotor_ros.core.kernels; '
            'print(time.perf_counter() - t)')
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        run = [float(subprocess.run([sys.executable, '-c', code], env=env, check=True,
                                    capture_output=True, text=True).stdout)
               for _ in range(2)]
    return {'cold_import_s': run[0], 'cached_import_s': run[1]}


def solve_ms(repeats=20, seed=0):
    """Milliseconds per ``solve_transform`` with 6 targets (exact parameters, noisy goals)."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig()
    E = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E, rig, n=6)
    current, _ = rig.project(E, targets)
    thetas = np.stack([rig.true_parameters(E, t) for t in targets])
    goals = []
    for _ in range(repeats):
        goal, _ = rig.project(E @ geometry.random_transform(rng, 0.1, 0.03), targets)
        goals.append(goal + rng.normal(scale=0.3, size=goal.shape))
    result = {}
    for loss in solver.LOSSES:
        start = time.perf_counter()
        for goal in goals:
            solver.solve_transform(thetas, current, goal, loss=loss, scale=2.0)
        result[loss] = (time.perf_counter() - start) / repeats * 1e3
    return result


def sweep_budgets(warm, tail, repeats):
    """Run every budget ``repeats`` times on copies of ``warm``; return rows and the sustained."""
    sweep = []
    for budget in BUDGETS:
        runs = []
        for _ in range(repeats):
            trial = copy.deepcopy(warm)
            trial.config = dataclasses.replace(trial.config, budget=budget)
            counts, times, cpu = [], [], []
            for features, pose in tail:
                start, cpu_start = time.perf_counter(), time.process_time()
                counts.append(trial.observe(features, pose))
                times.append(time.perf_counter() - start)
                cpu.append(time.process_time() - cpu_start)
            runs.append((np.array(counts), np.array(times), np.array(cpu)))
        counts = np.concatenate([run[0] for run in runs])
        times = np.concatenate([run[1] for run in runs])
        cpu = np.concatenate([run[2] for run in runs])
        row = {'budget': budget, 'repetitions': repeats,
               'updates_per_frame': float(counts.mean()),
               'updates_per_frame_max': int(counts.max()),
               'seconds_per_frame_mean': float(times.mean()),
               'seconds_per_frame_max': float(times.max()),
               'frames_over_period': int(np.sum(times > FRAME_S)),
               'frames_over_period_per_repetition': [int(np.sum(run[1] > FRAME_S))
                                                     for run in runs],
               'cpu_seconds_per_frame_max': float(cpu.max()),
               'frames_over_period_cpu': int(np.sum(cpu > FRAME_S)),
               'cap_held': bool(counts.max() <= budget)}
        sweep.append(row)
        print('  budget %6d: %.0f updates/frame (max %d), %.1f ms mean, %.1f ms max, %d of %d '
              'frames over 33.3 ms' % (budget, row['updates_per_frame'],
                                       row['updates_per_frame_max'],
                                       1e3 * row['seconds_per_frame_mean'],
                                       1e3 * row['seconds_per_frame_max'],
                                       row['frames_over_period'], len(times)), flush=True)
    sustained = sustained_cpu = None
    for row in sweep:
        if row['frames_over_period']:
            break
        sustained = row
    for row in sweep:
        if row['frames_over_period_cpu']:
            break
        sustained_cpu = row
    return sweep, sustained, sustained_cpu


def bench_learner(frames, warmup, seed, sweep_frames, repeats):
    """Return steady-state figures of observe() on the synthetic rig, and the budget sweep."""
    stream = synthetic_stream(warmup + frames + sweep_frames, seed)
    # The tiles of Sec. VII (the hybrid default learns no tiles: it would time nothing).
    learner = VisuomotorLearner(mode='extended', capacity=16384)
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
    cpu = time.process_time()
    updates, times = timed_frames(learner, stream[warmup:warmup + frames])
    hot_cpu = (time.process_time() - cpu) / max(updates, 1) * 1e6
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
    hot['cpu_us_per_update'] = hot_cpu
    tail = stream[warmup + frames:]
    hot['stages'] = stage_costs(warm, stream[warmup:warmup + frames])
    sweep, sustained, sustained_cpu = sweep_budgets(warm, tail, repeats)
    hot['sustained_budget_cpu_time'] = sustained_cpu['budget'] if sustained_cpu else 0
    return hot, sweep, sustained, memory


def git_commit():
    """Return the commit the benchmark ran on ('' outside a git work tree)."""
    try:
        return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ''


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--frames', type=int, default=60)
    parser.add_argument('--warmup', type=int, default=300)
    parser.add_argument('--sweep-frames', type=int, default=30)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--seed', type=int, default=7)
    parser.add_argument('--quick', action='store_true',
                        help='a smoke run (few frames), into a temporary folder')
    parser.add_argument('--results', default=None,
                        help='folder of bench_core.json and its history (default results/, '
                             'a temporary folder with --quick)')
    args = parser.parse_args()
    if args.quick:
        args.frames, args.warmup, args.sweep_frames, args.repeats = 10, 120, 8, 1
    folder = args.results or (tempfile.mkdtemp(prefix='bench_core_') if args.quick
                              else 'results')
    rng = np.random.default_rng(args.seed)
    print('kernels: compilation (empty numba cache) and cached import ...', flush=True)
    compiled = compile_seconds()
    print('kernel: RLSBank.update on a 16384-tile bank ...', flush=True)
    block, block_trials, block_updates = bench_kernel(16384, 128, 16, KERNEL_CALLS, rng)
    single, single_trials, _ = bench_kernel(16384, 256, 1, KERNEL_CALLS, rng)
    print('solve_transform, 6 targets ...', flush=True)
    solve = solve_ms()
    print('hot path: VisuomotorLearner.observe, steady state ...', flush=True)
    hot, sweep, sustained, memory = bench_learner(args.frames, args.warmup, args.seed,
                                                  args.sweep_frames, args.repeats)
    hot['averaging_us_per_state'] = averaging_us()
    result = {
        'time': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()),
        'commit': git_commit(),
        'quick': bool(args.quick),
        'kernel_block_us_per_update': block,
        'kernel_rank1_us_per_update': single,
        'kernel_trials': {'blocks': block_trials, 'single_rows': single_trials,
                          'updates_per_trial_blocks': block_updates},
        'kernel_learner_us_per_update': hot['stages']['updates']['us_per_update'],
        'compile': compiled,
        'solve_ms_6_targets': solve,
        'hot_path': hot,
        'paper_us_per_update': PAPER_US,
        'speed_up_vs_paper_hot_path': PAPER_US / hot['us_per_update'],
        'speed_up_vs_paper_kernel': PAPER_US / block,
        'updates_per_30hz_frame_hot_path': FRAME_S / (hot['us_per_update'] * 1e-6),
        'updates_per_30hz_frame_kernel': FRAME_S / (block * 1e-6),
        'budget_sweep': sweep,
        # The definition: the largest budget that, with every smaller one, had
        # no frame over 33.3 ms in every repetition (0 if the smallest already failed).
        'updates_per_30hz_frame_sustained': sustained['budget'] if sustained else 0,
        'sustained_updates_per_frame_mean': sustained['updates_per_frame'] if sustained else 0,
        'sustained_updates_per_frame_max': sustained['updates_per_frame_max'] if sustained else 0,
        'paper_updates_per_frame': PAPER_BUDGET,
        'goal_updates_per_frame': BUDGET_GOAL,
        'memory_after_100k_updates': memory,
        'threads': os.environ.get('OPENBLAS_NUM_THREADS'),
    }
    rows = [
        ('kernels: compile (empty cache) / cached import', '%.1f / %.1f s' % (
            compiled['cold_import_s'], compiled['cached_import_s']), ''),
        ('rank-1 update, kernel, blocks of 16 rows', '%.2f us' % block,
         '%.1fx (goal 0.3 us)' % (PAPER_US / block)),
        ('rank-1 update, kernel, single rows', '%.2f us' % single, '%.1fx' % (PAPER_US / single)),
        ('rank-1 update, learner kernel (in observe)',
         '%.2f us' % result['kernel_learner_us_per_update'], ''),
        ('rank-1 update, whole observe() hot path', '%.2f us' % hot['us_per_update'],
         '%.1fx (goal 1 us)' % result['speed_up_vs_paper_hot_path']),
        ('updates per 30 Hz frame (hot path)', '%.0f' % result['updates_per_30hz_frame_hot_path'],
         '%.1fx' % (result['updates_per_30hz_frame_hot_path'] / 3000.0)),
        ('observe() per frame, mean / p90', '%.1f / %.1f ms' % (
            1e3 * hot['seconds_per_frame_mean'], 1e3 * hot['seconds_per_frame_p90']), ''),
        ('budget sustained (no frame over 33.3 ms, %d reps)' % args.repeats,
         '%d (%.0f updates/frame)' % (result['updates_per_30hz_frame_sustained'],
                                      result['sustained_updates_per_frame_mean']),
         '%.1fx (goal %d)' % (result['updates_per_30hz_frame_sustained'] / PAPER_BUDGET,
                              BUDGET_GOAL)),
        ('budget sustained by CPU time (load-free)', '%d' % hot['sustained_budget_cpu_time'], ''),
        ('tile store', '%d tiles, %.0f MB' % (hot['tiles_held'], hot['tile_store_bytes'] / 1e6),
         ''),
        ('Eq. 18 average over 32 tiles', '%.1f us' % hot['averaging_us_per_state'], ''),
        ('confidence + parameters per target', '%.2f ms'
         % hot['confidence_ms_per_target'], ''),
    ]
    rows += [('solve_transform, 6 targets, %s' % loss, '%.2f ms' % ms, '')
             for loss, ms in solve.items()]
    rows += [('  stage %s (wall; CPU)' % name, '%.2f ms/frame, %.3f; %.3f us/update' % (
        cost['ms_per_frame'], cost['us_per_update'], cost['cpu_us_per_update']), '')
        for name, cost in hot['stages'].items()]
    if memory:
        rows.append(('tile store after %d updates' % memory['after_updates'],
                     '%d tiles, %.1f MB (RSS +%.1f MB)' % (
                         memory['tiles_held'], memory['tile_store_bytes'] / 1e6,
                         memory['resident_growth_bytes'] / 1e6), ''))
    print('\n%-50s %-34s %s' % ('figure', 'measured', 'vs paper (10 us, 3000/frame)'))
    for name, value, ratio in rows:
        print('%-50s %-34s %s' % (name, value, ratio))
    os.makedirs(folder, exist_ok=True)
    output = os.path.join(folder, 'bench_core.json')
    with open(output, 'w') as stream:
        json.dump(result, stream, indent=2)
    history = os.path.join(folder, 'bench_core_history.jsonl')
    with open(history, 'a') as stream:
        stream.write(json.dumps({key: result[key] for key in (
            'time', 'commit', 'quick', 'kernel_block_us_per_update',
            'kernel_learner_us_per_update', 'updates_per_30hz_frame_sustained',
            'sustained_updates_per_frame_mean', 'solve_ms_6_targets', 'compile')}
            | {'hot_path_us_per_update': hot['us_per_update'],
               'stages_us_per_update': {k: v['us_per_update']
                                        for k, v in hot['stages'].items()}}) + '\n')
    print('\nwrote %s (history: %s)' % (output, history))


if __name__ == '__main__':
    main()
