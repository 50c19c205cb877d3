"""Experiment 1 of Sec. VIII (Fig. 4): convergence of the 36 parameters of one tile.

The simulated WAM explores around its ready pose (random motions of up to
0.3 rad / 10 cm, back home every other motion); the learner sees the tracked
stereo point of one target (the paper's trackers follow one target) and the
forward kinematics, nothing else. After every frame, the 36 parameters of the
tile of the initial state ``s1`` (tiling 0) are recorded against the tile's
rank-1 updates, with the mean absolute error of that tile's prediction of 40
held-out, noise-free motions from ``s1`` (ground truth of the simulation).

Several learner variants watch the same frames of the same seeded run (an
ablation on identical data): ``baseline`` is the core's defaults,
``novel pairs`` adds the excitation-aware pairing (``pairing='novel'``: no
pair twice, only frames that enter the queue), ``improved`` also skips pairs
whose motion scores below 0.3 instead of 0.15 (``min_excitation``). The
paper's 32 x 32 x 32 x 32 px tiles are used. One tiling is learned by
default: the followed tile (tiling 0, never offset) has its own estimator,
and with one target the update budget never binds, so the other 31 tilings
would not change it (``--tilings 32`` checks that, 30x slower).

Updates are counted as the paper's x axis: every row the tile consumed,
i.e. the rows of the samples it collected before its batch bootstrap plus
its rank-1 updates since (``VisuomotorLearner.tile_rows``).

Settling (the definition used for every number reported): the smallest
update count ``u`` such that at every later frame (i) the tile's held-out
prediction error is within ``1.25 x e_final + 0.05 px`` and (ii) each
camera's parameters are within 5 % of their final value (relative Euclidean
distance of the 36-vector of depth-ratio parameters ``psi = theta / (1 +
w1)``, which the data identify; theta's overall scale they hardly do), where
final values are the median error and the
parameters over the last 10 % of the run. A run that has not bootstrapped
the tile, or whose last frames are still outside the band, has not settled
(reported as null).

Usage::

    python -m visuomotor_ros.experiments.convergence [--updates 1500] [--seeds 0 1 2]
    python -m visuomotor_ros.experiments.convergence --quick

Writes ``results/convergence.{json,png}``.
"""

import argparse
import os

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.kinematics import forward_kinematics
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.experiments.harness import (Progress, pyplot, results_folder, SimulatedRobot,
                                                write_report)

PAPER_SETTLE = 500
GOAL_SETTLE = 150
#: Settling band: error <= SLACK * final + FLOOR (px); parameters within PARAMETER_BAND.
SLACK, FLOOR, PARAMETER_BAND = 1.25, 0.05, 0.05
VARIANTS = {
    'baseline': {},
    'novel pairs': {'pairing': 'novel'},
    'improved': {'pairing': 'novel', 'min_excitation': 0.3},
}


def learner_config(image_size, tile_width=32.0, tilings=1, **options):
    """Return the experiment's learner configuration with ``options`` on top."""
    return LearnerConfig(image_size=image_size, tilings=tilings, tile_widths=(tile_width,) * 4,
                         capacity=4096, **options)


class Source:
    """Frames of the simulated robot: tracked features of one target, or its projection.

    ``features='tracked'`` renders both images and runs the colour tracker
    (the real pipeline); ``'projected'`` projects the target through the
    simulation's true cameras and adds Gaussian noise of ``noise_px`` (for
    fast tests: no rendering).
    """

    def __init__(self, seed, features='tracked', noise_px=0.1):
        if features not in ('tracked', 'projected'):
            raise ValueError('features must be tracked or projected, got %r' % (features,))
        self.robot = SimulatedRobot(seed=seed)
        self.features, self.noise_px = features, noise_px
        self.rng = np.random.default_rng(seed + 1000)
        self.target = 0
        self.frames = 0

    def close(self):
        """Release the simulation."""
        self.robot.close()

    def frame(self):
        """Return ``(features {target: state}, FK pose)`` of the current frame, or None."""
        self.frames += 1
        robot = self.robot
        if self.features == 'tracked':
            frame = robot.frame()
            if self.target not in frame.features:
                return None
            return {self.target: frame.features[self.target]}, frame.pose
        pose = forward_kinematics(robot.world.joint_positions)
        state = robot.true_state(self.target, pose) + self.rng.normal(0.0, self.noise_px, 4)
        return {self.target: state}, pose

    def move(self, goal, max_time=6.0):
        """Move the hand to ``goal``; yield every frame on the way."""
        robot = self.robot
        if robot.world.move_to(goal).state == 'unreachable':
            return
        elapsed = 0.0
        while robot.world.moving and elapsed < max_time:
            robot.world.step(robot.period)
            elapsed += robot.period
            frame = self.frame()
            if frame is not None:
                yield frame

    def explore(self, home):
        """Yield the frames of endless exploration around ``home`` (home every other motion)."""
        k = 0
        while True:
            if k % 2 == 0:
                goal = home
            else:
                self.robot.home = home
                goal = self.robot.random_goal(0.3, 0.10, [self.target])
            yield from self.move(goal)
            k += 1


def held_out(robot, target, pose, count, rng):
    """Return noise-free test motions from ``pose``: list of (H, state after)."""
    tests = []
    while len(tests) < count:
        E = pose @ geometry.random_transform(rng, 0.3, 0.10)
        if robot.visible_at(E, [target]):
            tests.append((geometry.invert_transform(E) @ pose, robot.true_state(target, E)))
    return tests


def tile_error(theta, state, tests):
    """Mean absolute error (px) of predictions of ``tests`` from ``state`` with theta (2, 36)."""
    if np.isnan(theta).any():
        return np.nan
    phi = visuomotor.motion_features(np.stack([H for H, _ in tests]))
    after = np.stack([a for _, a in tests])
    errors = [np.abs(visuomotor._predict(theta[c], phi, state[2 * c:2 * c + 2])[0]
                     - after[:, 2 * c:2 * c + 2]) for c in range(2)]
    return float(np.mean(errors))


def identified(theta):
    """Return the depth-ratio parameters psi = theta / (1 + w1) (pixel units), shape (2, 36).

    Eq. 12 hardly changes when theta is scaled (exactly invariant as
    ``|w1| -> inf``, and here ``|w1| >> 1``), so the data identify psi, not
    theta's overall scale: psi is what is compared with its final and true values.
    """
    return visuomotor.ratio_parameters_from_theta(np.asarray(theta, dtype=float))


def settle_point(updates, values, limit):
    """First update count after which every ``values`` is <= ``limit``; None if never."""
    above = np.flatnonzero(~(np.asarray(values, dtype=float) <= limit))
    if not len(above):
        return int(updates[0])
    if above[-1] + 1 >= len(updates):
        return None
    return int(updates[above[-1] + 1])


def summarise(updates, errors, thetas, frames, origin=0, reference=None):
    """Settling figures of one tile's records (updates counted from ``origin``).

    The error band is around the run's final error, or around ``reference``
    (px) when given (experiment 2: the accuracy before the change).
    """
    updates = np.asarray(updates) - origin
    errors = np.asarray(errors, dtype=float)
    thetas = identified(thetas)
    tail = max(3, len(errors) // 10)
    final = float(np.median(errors[-tail:]))
    final_theta = np.median(thetas[-tail:], axis=0)
    relative = (np.linalg.norm(thetas - final_theta, axis=2)
                / np.linalg.norm(final_theta, axis=1)).max(axis=1)
    band = SLACK * (final if reference is None else reference) + FLOOR
    by_error = settle_point(updates, errors, band)
    by_parameters = settle_point(updates, relative, PARAMETER_BAND)
    settle = None if by_error is None or by_parameters is None else max(by_error, by_parameters)
    started = np.flatnonzero(np.isfinite(errors))
    frame = None if settle is None else int(frames[int(np.searchsorted(updates, settle))])
    return {'final_error_px': final,
            'error_band_px': band,
            'settle_updates': settle,
            'settle_frame': frame,
            'settle_prediction_updates': by_error,
            'settle_parameters_updates': by_parameters,
            'bootstrap_updates': int(updates[started[0]]) if len(started) else None,
            'updates_recorded': int(updates[-1])}


class Follower:
    """One learner variant and the record of the followed tile."""

    def __init__(self, name, config, state):
        self.name = name
        self.learner = VisuomotorLearner(config)
        self.state = state
        self.records = []

    def observe(self, features, pose, frame, time, tests):
        """Learn from one frame and record the tile (if its update count changed)."""
        self.learner.observe(features, pose)
        rows = int(self.learner.tile_rows(self.state).min())
        if self.records and rows == self.records[-1]['updates']:
            return
        theta, _ = self.learner.tile_parameters(self.state)
        self.records.append({'updates': rows, 'frame': frame, 'time': time, 'theta': theta,
                             'error_px': tile_error(theta, self.state, tests)})

    def updates(self):
        """Return the tile's update count so far."""
        return self.records[-1]['updates'] if self.records else 0

    def columns(self, first=0, last=None):
        """Return updates, errors, thetas, frames of the records ``first:last``."""
        part = self.records[first:last]
        return ([r['updates'] for r in part], [r['error_px'] for r in part],
                [r['theta'] for r in part], [r['frame'] for r in part])


def run_until(source, followers, home, tests, goal, name, max_frames, start=None):
    """Feed frames to every follower until each has ``goal`` more tile updates (or a cap)."""
    start = [f.updates() for f in followers] if start is None else start
    progress = Progress(name, goal)
    frames = 0
    for features, pose in source.explore(home):
        for f in followers:
            f.observe(features, pose, source.frames, source.robot.world.time, tests)
        frames += 1
        done = min(f.updates() - s for f, s in zip(followers, start))
        progress(min(done, goal), ' '.join(
            '%s %d upd %.3g px' % (f.name, f.updates(),
                                   f.records[-1]['error_px'] if f.records else np.nan)
            for f in followers))
        if done >= goal or frames >= max_frames:
            return frames


def start_run(seed, features, variants, tile_width, tilings, tests):
    """Build the source, the followed state s1, held-out tests and the followers.

    ``variants`` maps a name to its ``LearnerConfig`` options.
    """
    source = Source(seed, features)
    first = None
    while first is None:
        first = source.frame()
    state = np.asarray(first[0][source.target], dtype=float)
    rng = np.random.default_rng(seed + 1)
    before = held_out(source.robot, source.target, source.robot.home, tests, rng)
    image_size = source.robot.world.image_size
    followers = [Follower(name, learner_config(image_size, tile_width, tilings, **options), state)
                 for name, options in variants.items()]
    for f in followers:
        f.learner.observe(*first)
    return source, state, rng, before, followers


def run_seed(seed, updates, variants, features='tracked', tile_width=32.0, tilings=1,
             tests=40, max_frames=20000):
    """Experiment 1 for one seed; return a per-variant report and the followers."""
    source, state, _, before, followers = start_run(seed, features,
                                                    {v: VARIANTS[v] for v in variants},
                                                    tile_width, tilings, tests)
    try:
        frames = run_until(source, followers, source.robot.home, before, updates,
                           'convergence seed %d' % seed, max_frames)
        truth = source.robot.true_parameters(source.target, source.robot.home)
        report = {}
        for f in followers:
            report[f.name] = summarise(*f.columns())
            report[f.name]['truth_relative_error'] = relative_to_truth(f.records[-1]['theta'],
                                                                       truth)
            report[f.name]['frames'] = frames
        return report, followers, truth
    finally:
        source.close()


def thinned(records, most=250):
    """Return at most ``most`` (updates, frame, error) records, evenly spread (for the JSON)."""
    keep = np.unique(np.linspace(0, len(records) - 1, min(most, len(records))).astype(int))
    return [{'updates': records[i]['updates'], 'frame': records[i]['frame'],
             'error_px': records[i]['error_px']} for i in keep.tolist()]


def relative_to_truth(theta, truth):
    """Per camera ``|theta - truth| / |truth|`` (NaN-safe list)."""
    theta, truth = identified(theta), identified(truth)
    return (np.linalg.norm(theta - truth, axis=1) / np.linalg.norm(truth, axis=1)).tolist()


def spread(values):
    """Median (None counted as infinite), min, max of the finite values, how many were None."""
    finite = [v for v in values if v is not None and np.isfinite(v)]
    median = float(np.median([np.inf if v is None else v for v in values]))
    return {'median': median if np.isfinite(median) else None,
            'min': float(min(finite)) if finite else None,
            'max': float(max(finite)) if finite else None,
            'not_settled': len(values) - len(finite), 'values': values}


def aggregate(per_seed, variants, keys):
    """Median and spread over seeds of ``keys`` for each variant."""
    return {name: {key: spread([run[name][key] for run in per_seed]) for key in keys}
            for name in variants}


def largest(truth, count=10):
    """Return the indices of the ``count`` left-camera psi components of largest magnitude.

    Ratios to the truth are only readable for components that are not near zero.
    """
    return np.argsort(-np.abs(truth[0]))[:count]


def plot_parameters(axis, follower, truth, change=None, label=''):
    """Plot the left camera's 10 largest parameters psi / truth vs updates."""
    updates = np.array([r['updates'] for r in follower.records])
    thetas = identified(np.array([r['theta'] for r in follower.records]))
    truth = identified(truth)
    for i in largest(truth):
        axis.plot(updates, thetas[:, 0, i] / truth[0, i], linewidth=0.8)
    axis.axhline(1.0, color='k', linestyle=':', linewidth=0.8)
    axis.set_ylim(0.0, 2.0)
    axis.set_ylabel('psi / true value')
    axis.set_title(label, fontsize=9)
    if change is not None:
        axis.axvline(change, color='r', linestyle='--', linewidth=1)


def plot_errors(axis, runs, colours, change=None):
    """Plot the tile prediction error vs updates, every seed, every variant."""
    for seed, followers in runs:
        for f in followers:
            axis.semilogy([r['updates'] for r in f.records], [r['error_px'] for r in f.records],
                          color=colours[f.name], linewidth=0.8, alpha=0.8,
                          label='%s' % f.name if seed == runs[0][0] else None)
    axis.axvline(PAPER_SETTLE, color='grey', linestyle=':', linewidth=1)
    if change is not None:
        axis.axvline(change, color='r', linestyle='--', linewidth=1)
    axis.set_xscale('log')
    axis.set_ylabel('tile prediction MAE (px)')
    axis.set_xlabel('rank-1 updates of the tile (log)')
    axis.legend(fontsize=8)
    axis.grid(True, alpha=0.3)


COLOURS = {'baseline': 'tab:blue', 'novel pairs': 'tab:purple', 'improved': 'tab:orange'}


def run(updates=1500, seeds=(0, 1, 2), features='projected', tile_width=32.0, tilings=1,
        results='results', max_frames=20000, variants=tuple(VARIANTS)):
    """Run experiment 1 for every seed; write results/convergence.{json,png}; return the report."""
    per_seed, runs = [], []
    for seed in seeds:
        report, followers, truth = run_seed(seed, updates, variants, features, tile_width,
                                            tilings, max_frames=max_frames)
        per_seed.append(report)
        runs.append((seed, followers, truth))
    keys = ('settle_updates', 'settle_frame', 'final_error_px', 'bootstrap_updates')
    summary = aggregate(per_seed, variants, keys)
    improved = summary[variants[-1]]['settle_updates']
    out = {
        'experiment': 'Fig. 4: convergence of the tile of the initial state',
        'settle_definition': __doc__.split('Settling (')[1].split('\n\n')[0],
        'paper_settle_updates': PAPER_SETTLE, 'goal_settle_updates': GOAL_SETTLE,
        'goal_met': bool(improved['not_settled'] == 0 and improved['max'] is not None
                         and improved['median'] <= GOAL_SETTLE),
        'config': {'tile_width_px': tile_width, 'tilings': tilings, 'features': features,
                   'updates': updates, 'seeds': list(seeds),
                   'variants': {v: VARIANTS[v] for v in variants}},
        'summary': summary, 'per_seed': per_seed,
        'records': {str(seed): {f.name: thinned(f.records) for f in followers}
                    for seed, followers, _ in runs},
    }
    os.makedirs(results, exist_ok=True)
    plt = pyplot()
    figure, axes = plt.subplots(len(variants) + 1, 1, figsize=(8, 2.6 * (len(variants) + 1)))
    seed, followers, truth = runs[0]
    for axis, f in zip(axes, followers):
        plot_parameters(axis, f, truth, label='%s, seed %d: the 10 largest left-camera '
                        'parameters psi / true value' % (f.name, seed))
    plot_errors(axes[-1], [(s, fs) for s, fs, _ in runs], COLOURS)
    axes[-1].set_title('held-out prediction error of the tile (dotted: paper ~%d)'
                       % PAPER_SETTLE, fontsize=9)
    figure.tight_layout()
    figure.savefig(os.path.join(results, 'convergence.png'), dpi=90)
    plt.close(figure)
    write_report(results, 'convergence', out)
    return out


def describe(name, stats):
    """One line: median (min-max) of a spread, with the unsettled count."""
    if stats['median'] is None:
        return '%s: median not settled (%d of %d seeds not settled)' % (
            name, stats['not_settled'], len(stats['values']))
    text = '%s: median %.0f (%.0f-%.0f)' % (name, stats['median'], stats['min'], stats['max'])
    if stats['not_settled']:
        text += ', not settled in %d seed(s)' % stats['not_settled']
    return text


def add_common_arguments(parser, updates):
    """Arguments shared by the convergence and adaptation commands."""
    parser.add_argument('--updates', type=int, default=updates,
                        help='tile updates to run (default %(default)s)')
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    parser.add_argument('--features', choices=('tracked', 'projected'), default='projected')
    parser.add_argument('--tile-width', type=float, default=32.0)
    parser.add_argument('--tilings', type=int, default=1)
    parser.add_argument('--max-frames', type=int, default=20000)
    parser.add_argument('--results', help='output folder (default results/; --quick: a new '
                        'temporary folder)')
    parser.add_argument('--quick', action='store_true',
                        help='a short check: projected features, few updates, seeds 0 1')


def main(argv=None):
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(parser, 1500)
    args = parser.parse_args(argv)
    args.results = results_folder(args.results, args.quick, 'convergence')
    if args.quick:
        args.features, args.updates, args.seeds = 'projected', 400, [0, 1]
    out = run(args.updates, args.seeds, args.features, args.tile_width, args.tilings,
              args.results, args.max_frames)
    print('settling (tile updates; paper ~%d, goal <= %d):' % (PAPER_SETTLE, GOAL_SETTLE))
    for name, stats in out['summary'].items():
        print('  ' + describe(name, stats['settle_updates'])
              + '; final error median %.3f px' % (stats['final_error_px']['median'] or np.nan))
    print('goal met: %s; wrote %s/convergence.{json,png}' % (out['goal_met'], args.results))


if __name__ == '__main__':
    main()
