"""Experiments 1 and 2 of Sec. VIII: convergence of one tile (Fig. 4) and adaptation (Fig. 6).

The simulated WAM explores around its ready pose; the learner sees tracked
features and forward kinematics only. After every frame the 36 parameters of
one tile of the initial state ``s1`` (target 0 at the start, tiling 0) are
recorded against that tile's rank-1 updates, with the error of the tile's
prediction of held-out motions from ``s1`` (against the noise-free truth).

With ``--adapt``, after ``--updates`` updates of the tile the grasp on the
rig changes (the rig pans and tilts and shifts, Fig. 5), the arm brings the
target back to the same state ``s1`` (ground truth does the positioning, as
the paper's operator did), and exploration goes on around the new pose for
``--after`` more updates (paper: 2 500 then 1 000).

Settling: the first update count after which the tile's prediction error
stays below ``1.2 x final + 0.05 px`` (and, for the parameters, after which
``|theta - theta_final| / |theta_final|`` stays below 5 %).

Usage::

    python -m visuomotor_ros.experiments.convergence [--updates 2500] [--seed 0]
    python -m visuomotor_ros.experiments.convergence --adapt [--after 1000]

Writes ``results/convergence.{json,png}`` or ``results/adaptation.{json,png}``.
"""

import argparse
import os

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.experiments.harness import Progress, pyplot, SimulatedRobot, write_report

PAPER_SETTLE = 500
GRASP_CHANGE = {'pan': np.radians(3.0), 'tilt': np.radians(3.0), 'offset': (0.01, 0.0, 0.0)}


def held_out(robot, target, pose, count, rng):
    """Return noise-free test motions from ``pose``: (H, state before, state after)."""
    tests = []
    before = robot.true_state(target, pose)
    while len(tests) < count:
        E = pose @ geometry.random_transform(rng, 0.3, 0.10)
        if robot.visible_at(E, [target]):
            tests.append((geometry.invert_transform(E) @ pose, before,
                          robot.true_state(target, E)))
    return tests


def tile_error(theta, state, tests):
    """Mean absolute error (px) of predictions with one tile's parameters (2, 36)."""
    if np.isnan(theta).any():
        return np.nan
    errors = []
    for H, _, after in tests:
        for c in range(2):
            p2, D = visuomotor._predict(theta[c], visuomotor.motion_features(H),
                                        state[2 * c:2 * c + 2])
            errors.append(np.abs(p2 - after[2 * c:2 * c + 2]))
    return float(np.mean(errors))


def settle_point(updates, values, final, slack=1.2, floor=0.05):
    """First update count after which ``values`` stay below ``slack * final + floor``."""
    limit = slack * final + floor
    above = np.flatnonzero(~(np.asarray(values) <= limit))
    if not len(above):
        return int(updates[0])
    if above[-1] + 1 >= len(updates):
        return None
    return int(updates[above[-1] + 1])


def parameter_settle(updates, thetas):
    """First update count after which every camera's theta is within 5 % of its final value."""
    thetas = np.asarray(thetas)
    final = thetas[-1]
    relative = (np.linalg.norm(thetas - final, axis=2)
                / np.linalg.norm(final, axis=1)).max(axis=1)
    return settle_point(updates, relative, 0.0, slack=1.0, floor=0.05)


def follow(robot, learner, target, state, tests, goal_updates, name, record, home=None):
    """Explore until the tile of ``state`` has ``goal_updates`` more updates; record each frame."""
    progress = Progress(name, goal_updates)
    start = None
    home = robot.home if home is None else home
    while True:
        for frame in robot.explore(2, home_every=2):
            learner.observe(frame.features, frame.pose)
            theta, updates = learner.tile_parameters(state)
            count = int(updates.min())
            if start is None:
                start = count
            if count > 0:
                record.append({'updates': count, 'time': frame.time,
                               'theta': theta, 'error_px': tile_error(theta, state, tests)})
            progress(count - start, 'tile updates, error %.3f px'
                     % (record[-1]['error_px'] if record else np.nan))
            if count - start >= goal_updates:
                return
        robot.home = home


def summarise(record, first=0):
    """Return the settling figures of the records after index ``first``."""
    part = record[first:]
    updates = np.array([r['updates'] for r in part])
    errors = np.array([r['error_px'] for r in part])
    final = float(np.median(errors[-max(3, len(errors) // 10):]))
    return {'final_error_px': final,
            'settle_prediction_updates': settle_point(updates, errors, final),
            'settle_parameters_updates': parameter_settle(updates, [r['theta'] for r in part]),
            'start_updates': int(updates[0])}


def plot(record, truths, change_at, path, title):
    """Fig. 4 / Fig. 6: parameters of the tile and its prediction error per update."""
    plt = pyplot()
    updates = np.array([r['updates'] for r in record])
    thetas = np.array([r['theta'] for r in record])
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    scale = np.abs(thetas[-1, 0]) + 1e-12
    for i in range(0, 36, 3):
        top.plot(updates, thetas[:, 0, i] / scale[i], linewidth=1)
    for truth, start, end in truths:
        top.hlines(truth[0, 0:36:3] / scale[0:36:3], start, end, colors='k', linestyles=':',
                   linewidth=0.6)
    top.set_ylabel('left-camera parameters / final value')
    top.set_title(title)
    bottom.semilogy(updates, [r['error_px'] for r in record])
    bottom.set_ylabel('tile prediction MAE (px)')
    bottom.set_xlabel('rank-1 updates of the tile')
    for axis in (top, bottom):
        axis.grid(True, alpha=0.3)
        if change_at is not None:
            axis.axvline(change_at, color='r', linestyle='--', linewidth=1)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def run(updates=2500, adapt=False, after=1000, seed=0, results='results', tests=40,
        tile_width=32.0, tilings=32):
    """Run experiment 1 (and 2 with ``adapt``); return the report."""
    robot = SimulatedRobot(seed=seed)
    try:
        learner = VisuomotorLearner(LearnerConfig(image_size=robot.world.image_size,
                                                  capacity=16384, tilings=tilings,
                                                  tile_widths=(tile_width,) * 4))
        first = robot.frame()
        target = min(first.features)
        state = np.asarray(first.features[target], dtype=float)
        rng = np.random.default_rng(seed + 1)
        before_tests = held_out(robot, target, robot.home, tests, rng)
        record = []
        follow(robot, learner, target, state, before_tests, updates, 'convergence', record)
        report = {'target': int(target), 'state': state, 'seed': seed,
                  'config': {'tile_width': tile_width, 'tilings': tilings},
                  'paper_settle_updates': PAPER_SETTLE,
                  'before': summarise(record),
                  'true_parameters_before': robot.true_parameters(target, robot.home)}
        truths = [(report['true_parameters_before'], record[0]['updates'],
                   record[-1]['updates'])]
        change_at = None
        if adapt:
            change_index = len(record)
            change_at = record[-1]['updates']
            robot.world.set_grasp(**GRASP_CHANGE)
            new_home = robot.pose_for_state(target, robot.true_state(target, robot.home),
                                            start=robot.home)
            for frame in robot.move(new_home):
                learner.observe(frame.features, frame.pose)
            after_tests = held_out(robot, target, new_home, tests, rng)
            follow(robot, learner, target, state, after_tests, after, 'adaptation', record,
                   home=new_home)
            report['grasp_change'] = {'pan_deg': 3.0, 'tilt_deg': 3.0, 'offset_m': [0.01, 0, 0]}
            report['after'] = summarise(record, change_index)
            report['true_parameters_after'] = robot.true_parameters(target, new_home)
            truths.append((report['true_parameters_after'], change_at, record[-1]['updates']))
        report['records'] = [{'updates': r['updates'], 'time': r['time'],
                              'error_px': r['error_px']} for r in record]
        name = 'adaptation' if adapt else 'convergence'
        os.makedirs(results, exist_ok=True)
        plot(record, truths, change_at, '%s/%s.png' % (results, name),
             'Tile of the initial state (Fig. %s)' % ('6' if adapt else '4'))
        write_report(results, name, report)
        return report
    finally:
        robot.close()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--updates', type=int, default=2500)
    parser.add_argument('--adapt', action='store_true')
    parser.add_argument('--after', type=int, default=1000)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--results', default='results')
    parser.add_argument('--tile-width', type=float, default=32.0)
    parser.add_argument('--tilings', type=int, default=32)
    args = parser.parse_args(argv)
    report = run(args.updates, args.adapt, args.after, args.seed, args.results,
                 tile_width=args.tile_width, tilings=args.tilings)
    before = report['before']
    print('convergence: tile prediction error settles after %s updates (parameters: %s), '
          'final %.3f px; paper: ~%d' % (before['settle_prediction_updates'],
                                         before['settle_parameters_updates'],
                                         before['final_error_px'], PAPER_SETTLE))
    if 'after' in report:
        after = report['after']
        print('adaptation: re-settles %s updates after the grasp change (parameters: %s), '
              'final %.3f px; paper: ~%d'
              % (None if after['settle_prediction_updates'] is None
                 else after['settle_prediction_updates'] - after['start_updates'],
                 None if after['settle_parameters_updates'] is None
                 else after['settle_parameters_updates'] - after['start_updates'],
                 after['final_error_px'], PAPER_SETTLE))


if __name__ == '__main__':
    main()
