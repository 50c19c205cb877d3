"""Experiment 2 of Sec. VIII (Fig. 6): adaptation of one tile after a change of grasp.

As in experiment 1 (``convergence``), the simulated WAM explores and the
tile of the initial state ``s1`` is followed. Once every learner variant has
``--updates`` updates on the tile (paper: 2 500), the grasp of the hand on
the rig changes (the rig pans and tilts by 3 degrees and shifts by 1 cm, as
in Fig. 5), the arm brings the target back to the same state ``s1`` (the
ground truth does the positioning, as the paper's operator did) and
exploration goes on around that pose until every variant has ``--after``
more updates (paper: 1 000). Held-out motions are redrawn from the new pose.

Variants, on the same frames (every one with the excitation-aware pairing,
without which the tile is not even bootstrapped after 2 500 updates, see
``convergence``):

- ``no adaptation``: the RLS as the paper's, no forgetting;
- ``forgetting``: exponential forgetting, lambda = 0.995 per rank-1 update
  (no wind-up guard: with the core's ``max_trace`` = 1e4 these tiles'
  covariances are above it from the bootstrap on and forgetting never acts);
- ``detection``: change detection (fast vs slow innovation average, ratio
  10) with a covariance reset (Sigma x 100) and, when most updated tiles
  alarm at once, a cleared queue (``LearnerConfig.change_threshold``);
  ``detection x1e4``: the same with Sigma x 1e4 (a harder reset);
- ``detection, excited x1e4``: the same alarm and queue clearing, but the
  covariance reset acts only in the well-excited subspace
  (``LearnerConfig.change_reset='excited'``: Sigma's eigenvalues raised to at
  least 1e4 times the smallest one, the poorly excited directions left as
  they were), the ablation of ``detection x1e4``'s uniform reset.

Re-convergence is the settling point of ``convergence`` on the records after
the change, counted in updates from the change, with one difference: the
error band is around the tile's error just before the change (its final
error there), not around its final error after, since a tile that stays
wrong also "settles" on its wrong value.

Usage::

    python -m visuomotor_ros.experiments.adaptation [--updates 2500] [--after 1000]
    python -m visuomotor_ros.experiments.adaptation --quick

Writes ``results/adaptation.{json,png}``.
"""

import argparse
import os

import numpy as np

from visuomotor_ros.experiments import convergence as cv
from visuomotor_ros.experiments import harness
from visuomotor_ros.experiments.harness import pyplot, results_folder, write_report

PAPER_RESETTLE = 500
GOAL_RESETTLE = 150
#: Updates from the change at which the tile's held-out error is reported.
CHECKPOINTS = (150, 500, 1000)
GRASP_CHANGE = {'pan': np.radians(3.0), 'tilt': np.radians(3.0), 'offset': (0.01, 0.0, 0.0)}
NOVEL = {'pairing': 'novel'}
VARIANTS = {
    'no adaptation': dict(NOVEL),
    'forgetting': dict(NOVEL, forgetting=0.995, max_trace=1e300),
    'detection x1e4': dict(NOVEL, change_threshold=10.0, change_gain=1e4, change_cooldown=64),
    'detection': dict(NOVEL, change_threshold=10.0, change_gain=100.0, change_cooldown=64),
    'detection, excited x1e4': dict(NOVEL, change_threshold=10.0, change_gain=1e4,
                                    change_cooldown=64, change_reset='excited'),
}
COLOURS = {'no adaptation': 'tab:blue', 'forgetting': 'tab:green', 'detection x1e4': 'tab:purple',
           'detection': 'tab:red', 'detection, excited x1e4': 'tab:orange'}


def run_seed(seed, updates, after, variants, features='projected', tile_width=32.0, tilings=1,
             tests=40, max_frames=20000):
    """Experiment 2 for one seed; return the per-variant report, followers, truths, change."""
    source, state, rng, before, followers = cv.start_run(seed, features, variants, tile_width,
                                                         tilings, tests)
    robot = source.robot
    try:
        cv.run_until(source, followers, robot.home, before, updates,
                     'adaptation seed %d, before' % seed, max_frames)
        truth_before = robot.true_parameters(source.target, robot.home)
        s1 = robot.true_state(source.target, robot.home)
        home = robot.home
        robot.world.set_grasp(**GRASP_CHANGE)
        new_home = harness.pose_for_state(lambda E: robot.true_state(source.target, E), s1, home)
        if robot.world.move_to(new_home).state == 'unreachable':
            raise RuntimeError('the pose that brings the target back is out of reach')
        after_tests = cv.held_out(robot, source.target, new_home, tests, rng)
        marks = [(len(f.records), f.updates()) for f in followers]
        for features_, pose in source.move(new_home):
            for f in followers:
                f.observe(features_, pose, source.frames, robot.world.time, after_tests)
        cv.run_until(source, followers, new_home, after_tests, after,
                     'adaptation seed %d, after' % seed, max_frames,
                     start=[m[1] for m in marks])
        truth_after = robot.true_parameters(source.target, new_home)
        report = {}
        for f, (index, origin) in zip(followers, marks):
            before = cv.summarise(*f.columns(0, index))
            part = cv.summarise(*f.columns(index), origin=origin,
                                reference=before['final_error_px'])
            part['before'] = before
            part['change_at_updates'] = origin
            errors = [r['error_px'] for r in f.records[index:]]
            part['peak_error_after_change_px'] = float(np.nanmax(errors)) if errors else None
            since = np.array([r['updates'] for r in f.records[index:]]) - origin
            for n in CHECKPOINTS:
                # The first record at or past n updates from the change.
                at = int(np.searchsorted(since, n))
                part['error_at_%d_px' % n] = float(errors[at]) if at < len(errors) else None
            part['truth_relative_error'] = cv.relative_to_truth(f.records[-1]['theta'],
                                                                truth_after)
            part['change_alarms'] = f.learner.stats.change_alarms
            part['queue_clears'] = f.learner.stats.queue_clears
            report[f.name] = part
        return report, followers, (truth_before, truth_after), marks
    finally:
        source.close()


def run(updates=2500, after=1000, seeds=(0, 1, 2), features='projected', tile_width=32.0,
        tilings=1, results='results', max_frames=20000, variants=None):
    """Run experiment 2 for every seed; write results/adaptation.{json,png}; return the report."""
    variants = VARIANTS if variants is None else variants
    per_seed, runs = [], []
    for seed in seeds:
        report, followers, truths, marks = run_seed(seed, updates, after, variants, features,
                                                    tile_width, tilings, max_frames=max_frames)
        per_seed.append(report)
        runs.append((seed, followers, truths, marks))
    names = list(variants)
    summary = cv.aggregate(per_seed, names, ('settle_updates', 'settle_frame', 'final_error_px',
                                             'peak_error_after_change_px')
                           + tuple('error_at_%d_px' % n for n in CHECKPOINTS))
    best = summary[names[-1]]['settle_updates']
    out = {
        'experiment': 'Fig. 6: re-convergence of the tile of s1 after a change of grasp',
        'settle_definition': cv.__doc__.split('Settling (')[1].split('\n\n')[0],
        'grasp_change': {'pan_deg': 3.0, 'tilt_deg': 3.0, 'offset_m': [0.01, 0.0, 0.0]},
        'paper_resettle_updates': PAPER_RESETTLE, 'goal_resettle_updates': GOAL_RESETTLE,
        'goal_met': bool(best['not_settled'] == 0 and best['median'] is not None
                         and best['median'] <= GOAL_RESETTLE),
        'config': {'tile_width_px': tile_width, 'tilings': tilings, 'features': features,
                   'updates_before': updates, 'updates_after': after, 'seeds': list(seeds),
                   'variants': variants},
        'summary': summary, 'per_seed': per_seed,
        'records': {str(seed): {f.name: cv.thinned(f.records, 120) for f in followers}
                    for seed, followers, _, _ in runs},
    }
    os.makedirs(results, exist_ok=True)
    plot(runs, os.path.join(results, 'adaptation.png'))
    write_report(results, 'adaptation', out)
    return out


def plot(runs, path):
    """Fig. 6: seed 0's parameters per variant, every seed's error, vs updates from the change."""
    plt = pyplot()
    seed, followers, (truth_before, truth_after), marks = runs[0]
    figure, axes = plt.subplots(len(followers) + 1, 1, figsize=(8, 2.6 * (len(followers) + 1)),
                                sharex=True)
    for axis, f, (index, origin) in zip(axes, followers, marks):
        records = f.records
        updates = np.array([r['updates'] for r in records]) - origin
        psi = cv.identified(np.array([r['theta'] for r in records]))
        truth = cv.identified(truth_after)
        for i in cv.largest(truth):
            axis.plot(updates, psi[:, 0, i] / truth[0, i], linewidth=0.8)
        axis.axhline(1.0, color='k', linestyle=':', linewidth=0.8)
        axis.axvline(0, color='r', linestyle='--', linewidth=1)
        axis.set_ylim(0.0, 2.0)
        axis.set_ylabel('psi / true after')
        axis.set_title('%s, seed %d: the 10 largest left-camera parameters psi / true value '
                       'after the change' % (f.name, seed), fontsize=9)
    bottom = axes[-1]
    for seed, followers, _, marks in runs:
        for f, (index, origin) in zip(followers, marks):
            bottom.semilogy([r['updates'] - origin for r in f.records],
                            [r['error_px'] for r in f.records], color=COLOURS.get(f.name),
                            linewidth=0.8, label=f.name if seed == runs[0][0] else None)
    bottom.axvline(0, color='r', linestyle='--', linewidth=1)
    bottom.axvline(PAPER_RESETTLE, color='grey', linestyle=':', linewidth=1)
    bottom.set_xlabel('rank-1 updates of the tile, from the grasp change')
    bottom.set_ylabel('tile prediction MAE (px)')
    bottom.set_title('held-out prediction error (dotted: paper ~%d updates to re-converge)'
                     % PAPER_RESETTLE, fontsize=9)
    bottom.legend(fontsize=8)
    bottom.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=66)
    plt.close(figure)


def main(argv=None):
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cv.add_common_arguments(parser, 2500)
    parser.add_argument('--after', type=int, default=1000,
                        help='tile updates after the grasp change (default %(default)s)')
    args = parser.parse_args(argv)
    args.results = results_folder(args.results, args.quick, 'adaptation')
    if args.quick:
        args.updates, args.after, args.seeds = 400, 300, [0, 1]
    out = run(args.updates, args.after, args.seeds, args.features, args.tile_width,
              args.tilings, args.results, args.max_frames)
    print('re-convergence after the grasp change (tile updates; paper ~%d, goal <= %d):'
          % (PAPER_RESETTLE, GOAL_RESETTLE))
    for name, stats in out['summary'].items():
        print('  ' + cv.describe(name, stats['settle_updates'])
              + '; final error median %.3f px' % (stats['final_error_px']['median'] or np.nan))
    print('goal met: %s; wrote %s/adaptation.{json,png}' % (out['goal_met'], args.results))


if __name__ == '__main__':
    main()
