"""Experiment 2 of Sec. VIII (Fig. 6): re-convergence after a change of grasp.

As in experiment 1 (``convergence``: the same arms, frames, features and
followed quantity at the initial state ``s1`` of target 0), the simulated WAM
explores for ``--frames`` frames; then the grasp of the hand on the rig
changes (the rig pans and tilts by 3 degrees and shifts by 1 cm, as in Fig.
5), the arm brings the target back to the same state ``s1`` (the ground
truth does the positioning, as the paper's operator did; the learners see
the frames on the way) and exploration goes on around that pose for
``--after`` frames. Held-out motions are redrawn from the new pose.

The arms are the core's defaults (``arms``): the tile arms have no change
detection (``change_threshold = 0``); the rig arms' rig model has its own
(``core.rig``), which in ``hybrid`` also forgets the tiles' residuals and
the queue.

Re-convergence is the settling point of ``convergence`` on the records after
the change, counted in frames and updates from the change, with one
difference: the error band is around the arm's error just before the change
(its final error there), not around its final error after, since an arm
that stays wrong also "settles" on its wrong value. The floor after the
change is measured as in ``convergence``, with the new cameras.

Usage::

    python -m visuomotor_ros.experiments.adaptation [--frames 300] [--after 100]
    python -m visuomotor_ros.experiments.adaptation --quick

Writes ``results/adaptation.{json,png}``.
"""

import argparse
import os

import numpy as np

from visuomotor_ros.experiments import arms as arms_
from visuomotor_ros.experiments import convergence as cv
from visuomotor_ros.experiments import harness
from visuomotor_ros.experiments.harness import pyplot, results_folder, write_report

PAPER_RESETTLE = 500
#: Goals of issue 10 (the default arm).
GOAL_RESETTLE_FRAMES, GOAL_RESETTLE_UPDATES = 30, 150
#: Frames from the change at which the held-out error is reported.
CHECKPOINTS = (10, 30, 100)
GRASP_CHANGE = {'pan': np.radians(3.0), 'tilt': np.radians(3.0), 'offset': (0.01, 0.0, 0.0)}


def run_seed(seed, before_frames, after_frames, arms, features='projected', tests=40,
             noise_px=0.1):
    """Experiment 2 for one seed; return the per-arm report, followers, truths, change marks."""
    source, state, rng, before, followers = cv.start_run(seed, features, arms, tests, noise_px)
    robot = source.robot
    try:
        floor_before = cv.floor_error(robot, source.target, state, before)
        cv.run_frames(source, followers, robot.home, before, before_frames - 1,
                      'adaptation seed %d, before' % seed)
        truth_before = robot.true_parameters(source.target, robot.home)
        s1 = robot.true_state(source.target, robot.home)
        home = robot.home
        robot.world.set_grasp(**GRASP_CHANGE)
        new_home = harness.pose_for_state(lambda E: robot.true_state(source.target, E), s1, home)
        after_tests = cv.held_out(robot, source.target, new_home, tests, rng)
        marks = [(len(f.records), f.updates(), source.frames) for f in followers]
        moved = False
        for features_, pose in source.move(new_home):
            moved = True
            for f in followers:
                f.observe(features_, pose, source.frames, robot.world.time, after_tests)
        if not moved:
            raise RuntimeError('the pose that brings the target back is out of reach')
        floor_after = cv.floor_error(robot, source.target, state, after_tests)
        cv.run_frames(source, followers, new_home, after_tests, after_frames,
                      'adaptation seed %d, after' % seed)
        truth_after = robot.true_parameters(source.target, new_home)
        report = {}
        for f, (index, origin, frame) in zip(followers, marks):
            part = {'before': cv.summarise(*f.columns(0, index))}
            part['before']['floor_px'] = floor_before
            settled = cv.summarise(*f.columns(index), origin=origin, frame_origin=frame,
                                   reference=part['before']['final_error_px'])
            part['resettle_frames'] = settled.pop('settle_frames')
            part['resettle_updates'] = settled.pop('settle_updates')
            part.update(settled)
            part['floor_px'] = floor_after
            part['change_at_updates'] = origin
            part['change_at_frame'] = frame
            records = f.records[index:]
            errors = [r['error_px'] for r in records]
            finite = [e for e in errors if np.isfinite(e)]
            part['peak_error_after_change_px'] = float(max(finite)) if finite else None
            since = np.array([r['frame'] for r in records]) - frame
            for n in CHECKPOINTS:
                # The first record at or past n frames from the change.
                at = int(np.searchsorted(since, n))
                value = errors[at] if at < len(errors) else np.nan
                part['error_at_%d_frames_px' % n] = float(value) if np.isfinite(value) else None
            part['truth_relative_error'] = (cv.relative_to_truth(records[-1]['theta'],
                                                                 truth_after)
                                            if records else None)
            part['change_alarms'] = f.learner.stats.change_alarms
            part['queue_clears'] = f.learner.stats.queue_clears
            part['rig_status'] = arms_.rig_status(f.learner)
            report[f.name] = part
        return report, followers, (truth_before, truth_after), marks
    finally:
        source.close()


def goals(summary, arm=arms_.DEFAULT):
    """Return issue 10's Fig. 6 goals for ``arm``: each with its value and whether it is met."""
    entry = summary.get(arm)
    if entry is None:
        return None
    out = {}
    for key, limit in (('resettle_frames', GOAL_RESETTLE_FRAMES),
                       ('resettle_updates', GOAL_RESETTLE_UPDATES)):
        value = entry[key]['median']
        out[key] = {'median': value, 'limit': limit,
                    'met': bool(value is not None and entry[key]['not_settled'] == 0
                                and value <= limit)}
    return out


KEYS = (('resettle_frames', 'resettle_updates', 'final_error_px', 'floor_px',
         'peak_error_after_change_px', 'change_alarms')
        + tuple('error_at_%d_frames_px' % n for n in CHECKPOINTS))


def after_change(records, origin, frame, most=150):
    """Return the thinned records after the change, updates and frames counted from it."""
    return [dict(r, updates=r['updates'] - origin, frame=r['frame'] - frame)
            for r in cv.thinned(records, most)]


def run(before=300, after=100, seeds=(0, 1, 2), features='projected', results='results',
        arms=arms_.ARMS, noise_px=0.1):
    """Run experiment 2 for every seed; write results/adaptation.{json,png}; return the report."""
    arms = arms_.check_arms(arms)
    per_seed, records, panels = {}, {}, {}
    for seed in seeds:
        report, followers, (_, truth_after), marks = run_seed(seed, before, after, arms,
                                                              features, noise_px=noise_px)
        per_seed[str(seed)] = report
        records[str(seed)] = {f.name: after_change(f.records[index:], origin, frame)
                              for f, (index, origin, frame) in zip(followers, marks)}
        if seed == seeds[0]:
            panels = {f.name: cv.parameter_ratios(f.records[index:], truth_after, origin=frame)
                      for f, (index, origin, frame) in zip(followers, marks)}
    config = {'frames_before': before, 'features': features, 'noise_px': noise_px,
              'seeds': list(seeds), 'arms': list(arms), 'frames': {arm: after for arm in arms},
              'panel_seed': seeds[0]}
    return publish(per_seed, records, panels, config, results)


def merge(paths, results):
    """Merge the arms of several ``adaptation.json`` (``convergence.merge_reports``)."""
    return publish(*cv.merge_reports(paths), results)


def publish(per_seed, records, panels, config, results):
    """Summarise, write results/adaptation.{json,png}; return the report."""
    arms = config['arms']
    summary = cv.aggregate(per_seed, arms, KEYS)
    for arm in arms:
        summary[arm]['before_final_error_px'] = cv.spread(
            [run[arm]['before']['final_error_px'] for run in per_seed.values() if arm in run])
    out = {
        'experiment': 'Fig. 6: re-convergence at s1 after a change of grasp',
        'settle_definition': cv.__doc__.split('Settling (')[1].split('\n\n')[0],
        'resettle_definition': __doc__.split('Re-convergence is ')[1].split('\n\n')[0],
        'update_counting': cv.__doc__.split('The followed quantity')[1].split('\n\n')[0],
        'grasp_change': {'pan_deg': 3.0, 'tilt_deg': 3.0, 'offset_m': [0.01, 0.0, 0.0]},
        'paper_resettle_updates': PAPER_RESETTLE,
        'goals': {'resettle_frames': GOAL_RESETTLE_FRAMES,
                  'resettle_updates': GOAL_RESETTLE_UPDATES},
        'goals_met': {arm: goals(summary, arm) for arm in arms if arm in arms_.RIG_ARMS},
        'config': dict(config, targets=list(cv.TARGETS), followed_target=cv.FOLLOWED,
                       modes={a: arms_.MODES[a] for a in arms},
                       frames_after=config['frames']),
        'summary': summary, 'per_seed': per_seed,
        'records_after_change': records, 'records': records, 'parameter_panels': panels,
    }
    os.makedirs(results, exist_ok=True)
    plot(out, os.path.join(results, 'adaptation.png'))
    write_report(results, 'adaptation', out)
    return out


def plot(report, path):
    """Fig. 6: the first seed's parameters per arm and every seed's error, from the change."""
    plt = pyplot()
    arms = [a for a in report['config']['arms'] if a in report['parameter_panels']]
    seed = report['config']['panel_seed']
    figure, axes = plt.subplots(len(arms) + 1, 1, figsize=(8, 2.4 * (len(arms) + 1)),
                                sharex=True)
    for axis, arm in zip(axes, arms):
        cv.plot_parameters(axis, report['parameter_panels'][arm], key='frame',
                           label='%s, seed %d: the 10 largest left-camera parameters psi / '
                           'true value after the change' % (arm, seed))
        axis.axvline(0, color='r', linestyle='--', linewidth=1)
    bottom = axes[-1]
    first = report['config']['seeds'][0]
    for seed, by_arm in sorted(report['records'].items()):
        for arm, part in by_arm.items():
            shown = [r for r in part if r['error_px'] is not None and r['error_px'] > 0]
            bottom.semilogy([r['frame'] for r in shown], [r['error_px'] for r in shown],
                            color=arms_.COLOURS[arm], linewidth=0.8,
                            label=arm if int(seed) == first else None)
    bottom.axvline(0, color='r', linestyle='--', linewidth=1)
    bottom.axvline(GOAL_RESETTLE_FRAMES, color='grey', linestyle=':', linewidth=1)
    bottom.set_xlabel('frames from the grasp change')
    bottom.set_ylabel('prediction MAE at s1 (px)')
    bottom.set_title('held-out prediction error (dotted: the goal, %d frames)'
                     % GOAL_RESETTLE_FRAMES, fontsize=9)
    bottom.legend(fontsize=8)
    bottom.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=66)
    plt.close(figure)


def main(argv=None):
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cv.add_common_arguments(parser, 300)
    parser.add_argument('--after', type=int, default=100,
                        help='frames after the grasp change (default %(default)s)')
    args = parser.parse_args(argv)
    args.results = results_folder(args.results, args.quick, 'adaptation')
    if args.quick:
        args.frames, args.after, args.seeds = 150, 60, [0, 1]
    if args.merge:
        out = merge(args.merge, args.results)
    else:
        out = run(args.frames, args.after, args.seeds, args.features, args.results, args.arms,
                  args.noise_px)
    print('re-convergence after the grasp change (frames / updates from the change; goal <= '
          '%d frames, <= %d updates):' % (GOAL_RESETTLE_FRAMES, GOAL_RESETTLE_UPDATES))
    for name, stats in out['summary'].items():
        print('  %s; %s; final error median %s px (before the change %s px)' % (
            cv.describe(name + ' frames', stats['resettle_frames']),
            cv.describe('updates', stats['resettle_updates']),
            cv._px(stats['final_error_px']['median']),
            cv._px(stats['before_final_error_px']['median'])))
    print('goals: %s; wrote %s/adaptation.{json,png}' % (out['goals_met'], args.results))


if __name__ == '__main__':
    main()
