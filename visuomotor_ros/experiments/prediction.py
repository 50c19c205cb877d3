"""True-motion prediction at held-out random states, in three lens worlds (issue 10).

What the servo relies on is the learned function's prediction of a *true*
hand motion at the state the arm is in, and the arm is seldom at a state it
explored from. Protocol, per seed and world:

- the simulated WAM explores as in ``convergence`` (random motions of up to
  0.3 rad / 10 cm around the ready pose that keep targets 0-3 in view, home
  every other motion, camera at 30 Hz); every arm (``arms``: ``paper``,
  ``tiles``, ``rig``, ``hybrid``, the core's defaults, i.e. the paper's 32 px
  tiles and 32 tilings) sees the same frames: the four targets' projections
  through the world's true cameras (and lens) plus Gaussian noise of
  ``--noise-px`` (0.1 px) per coordinate, and the forward kinematics;
- held-out states (``--states``, 160): random hand poses drawn like the
  exploration's goals (never the ready pose the exploration starts from),
  one visible target each (20 px inside both images), its noise-free stereo
  state ``s``, and a random motion ``H`` from there (up to 0.2 rad / 6 cm,
  the target still in view) with the noise-free state ``s'`` after it;
- after 50, 100, 300 and 1 000 frames each arm predicts every held-out
  motion, ``learner.predict(s, H)``; the error of a state is the mean
  absolute ``s' - predict`` over its 4 coordinates. ``mae_px`` is the mean
  over the states the arm has a prediction for, ``coverage`` the share of
  states it has one for (tile arms need bootstrapped tiles at ``s``).

Worlds (the simulation's lens options, ``harness.SimulatedRobot``):
``pinhole``; ``model_family``: the rig model's own distortion family,
k1 = -0.25, k2 = 0.05, p1 = p2 = 0.001 in both cameras; ``unmodeled``: the
same plus k3 and a ~1 px image warp that the rig model cannot hold (only the
hybrid's tiles can learn it).

Usage::

    python -m visuomotor_ros.experiments.prediction [--seeds 0 1 2] [--worlds pinhole ...]
    python -m visuomotor_ros.experiments.prediction --quick
    python -m visuomotor_ros.experiments.prediction --merge a/prediction.json b/prediction.json

Writes ``results/prediction.{json,png}``.
"""

import argparse
import json
import os
import time

import numpy as np

from visuomotor_ros.core import geometry
from visuomotor_ros.experiments import arms as arms_
from visuomotor_ros.experiments import convergence as cv
from visuomotor_ros.experiments.harness import Progress, pyplot, results_folder, write_report

WORLDS = ('pinhole', 'model_family', 'unmodeled')
CHECKPOINTS = (50, 100, 300, 1000)
#: Goals of issue 10 at 300 frames: the default arm's MAE in the two modelled worlds, and
#: in ``unmodeled`` the hybrid's MAE at most this share of the rig model's alone.
GOAL_FRAMES, GOAL_MAE_PX, GOAL_UNMODELED_RATIO = 300, 0.05, 0.5
TEST_ROTATION, TEST_TRANSLATION = 0.2, 0.06


def world_options(world):
    """Return the :class:`SimulatedRobot` options of a lens world."""
    if world not in WORLDS:
        raise ValueError('world must be one of %s, got %r' % (', '.join(WORLDS), world))
    return {'distortion': world}


def held_out_states(robot, count, rng, targets=cv.TARGETS):
    """Return ``count`` held-out tests (state (4,), H (4, 4), state after (4,)), noise-free.

    Each at a random hand pose drawn like the exploration's goals but never
    the ready pose, one random visible target, one random motion from there.
    """
    tests = []
    while len(tests) < count:
        E = robot.home @ geometry.random_transform(rng, 0.3, 0.10)
        seen = [t for t in targets if robot.visible_at(E, [t])]
        if not seen:
            continue
        target = int(rng.choice(seen))
        E2 = E @ geometry.random_transform(rng, TEST_ROTATION, TEST_TRANSLATION)
        if not robot.visible_at(E2, [target]):
            continue
        tests.append((robot.true_state(target, E), geometry.invert_transform(E2) @ E,
                      robot.true_state(target, E2)))
    return tests


def score(learner, tests):
    """Return the figures of one arm on the held-out tests (mean, median, p90, coverage)."""
    errors = arms_.prediction_errors(learner, tests).mean(axis=1)
    covered = errors[np.isfinite(errors)]
    out = {'coverage': float(len(covered) / len(errors)), 'states': len(errors)}
    for key, value in (('mae_px', np.mean), ('median_px', np.median),
                       ('p90_px', lambda e: np.percentile(e, 90))):
        out[key] = float(value(covered)) if len(covered) else None
    return out


def run_world(seed, world, arms, frames=CHECKPOINTS, states=160, noise_px=0.1):
    """Run one seed in one world; return ``{arm: {frames_N: figures}}`` and the rig status."""
    frames = sorted(frames)
    source = cv.Source(seed, 'projected', noise_px, **world_options(world))
    try:
        tests = held_out_states(source.robot, states, np.random.default_rng([seed, 7]))
        learners = arms_.learners(arms, **cv.learner_options(source.robot.world.image_size))
        spent = {arm: 0.0 for arm in learners}
        report = {arm: {} for arm in learners}
        progress = Progress('prediction seed %d %s' % (seed, world), frames[-1])
        frame = source.frame()
        explore = source.explore(source.robot.home)
        for k in range(1, frames[-1] + 1):
            for arm, learner in learners.items():
                start = time.perf_counter()
                learner.observe(*frame)
                spent[arm] += time.perf_counter() - start
            if k in frames:
                for arm, learner in learners.items():
                    report[arm]['frames_%d' % k] = score(learner, tests)
                progress(k, ' '.join('%s %s' % (arm, _px(report[arm]['frames_%d' % k]['mae_px']))
                                     for arm in learners))
            else:
                progress(k)
            if k < frames[-1]:
                frame = next(explore)
        for arm, learner in learners.items():
            report[arm]['ms_per_frame'] = 1e3 * spent[arm] / frames[-1]
            report[arm]['rig_status'] = arms_.rig_status(learner)
            report[arm]['rank1_updates'] = learner.stats.rank1_updates
            report[arm]['change_alarms'] = learner.stats.change_alarms
        return report
    finally:
        source.close()


def _px(value):
    return 'n/a' if value is None else '%.3f px' % value


def summarise(per_seed, arms, worlds, frames):
    """Return ``summary[arm][world][frames_N][key]`` spreads over the seeds that ran the arm.

    ``per_seed`` is ``{seed: {world: {arm: figures}}}``; ``seeds`` in an
    entry lists the seeds it is made of.
    """
    out = {}
    for arm in arms:
        out[arm] = {}
        for world in worlds:
            runs = {seed: run[world][arm] for seed, run in sorted(per_seed.items())
                    if arm in run.get(world, {})}
            if not runs:
                continue
            entry = {'seeds': [int(seed) for seed in runs]}
            for n in frames:
                name = 'frames_%d' % n
                ran = [r[name] for r in runs.values() if name in r]
                if ran:   # an arm merged from a shorter run has no later checkpoints
                    entry[name] = {key: cv.spread([r[key] for r in ran])
                                   for key in ('mae_px', 'median_px', 'p90_px', 'coverage')}
            entry['ms_per_frame'] = cv.spread([r['ms_per_frame'] for r in runs.values()])
            out[arm][world] = entry
    return out


def goals(summary, worlds):
    """Return issue 10's prediction goals at 300 frames with their values, where measurable."""
    name = 'frames_%d' % GOAL_FRAMES
    out = {}

    def median(arm, world):
        try:
            return summary[arm][world][name]['mae_px']['median']
        except KeyError:
            return None
    for world in ('pinhole', 'model_family'):
        if world not in worlds:
            continue
        for arm in arms_.RIG_ARMS:
            value = median(arm, world)
            out['%s_%s' % (arm, world)] = {'mae_px_median': value, 'limit_px': GOAL_MAE_PX,
                                           'met': bool(value is not None
                                                       and value <= GOAL_MAE_PX)}
    if 'unmodeled' in worlds:
        hybrid, rig = median('hybrid', 'unmodeled'), median('rig', 'unmodeled')
        ratio = None if hybrid is None or not rig else hybrid / rig
        out['hybrid_over_rig_unmodeled'] = {'hybrid_px': hybrid, 'rig_px': rig, 'ratio': ratio,
                                            'limit': GOAL_UNMODELED_RATIO,
                                            'met': bool(ratio is not None
                                                        and ratio <= GOAL_UNMODELED_RATIO)}
    return out


def run(seeds=(0, 1, 2), worlds=WORLDS, arms=arms_.ARMS, frames=CHECKPOINTS, states=160,
        noise_px=0.1, results='results'):
    """Run every seed and world; write results/prediction.{json,png}; return the report."""
    arms = arms_.check_arms(arms)
    worlds = tuple(worlds)
    for world in worlds:
        world_options(world)
    per_seed = {str(seed): {world: run_world(seed, world, arms, frames, states, noise_px)
                            for world in worlds} for seed in seeds}
    config = {'seeds': list(seeds), 'worlds': list(worlds), 'frames': sorted(frames),
              'states': states, 'noise_px': noise_px, 'arms': list(arms)}
    return publish(per_seed, config, results)


def merge(paths, results):
    """Merge the runs of several ``prediction.json`` (same protocol); publish; return the report.

    The runs of one seed are identical frames whichever process ran them
    (seeded, projected features), so arms run apart (e.g. the slow tile arms
    in a process of their own) are compared on the same frames, and a later
    file's runs of a (seed, world, arm) replace an earlier one's; an arm may
    have run to fewer checkpoints than another. Refuses files of different
    protocols (held-out states, noise).
    """
    per_seed, config = {}, None
    for path in paths:
        with open(path) as stream:
            report = json.load(stream)
        mine = {k: report['config'][k] for k in ('states', 'noise_px')}
        if config is None:
            config = dict(mine, seeds=[], worlds=[], arms=[], frames=[])
        elif any(config[k] != v for k, v in mine.items()):
            raise ValueError('%s has another protocol: %s vs %s' % (path, mine, config))
        config['frames'] = sorted(set(config['frames']) | set(report['config']['frames']))
        runs = report['per_seed']
        if isinstance(runs, list):  # the first format: a list in the order of the seeds
            runs = {str(seed): run for seed, run in zip(report['config']['seeds'], runs)}
        for seed, worlds in runs.items():
            for world, entries in worlds.items():
                per_seed.setdefault(seed, {}).setdefault(world, {}).update(entries)
        for key in ('seeds', 'worlds', 'arms'):
            config[key] += [v for v in report['config'][key] if v not in config[key]]
    config['arms'] = [a for a in arms_.ARMS if a in config['arms']]
    config['worlds'] = [w for w in WORLDS if w in config['worlds']]
    config['merged_from'] = list(paths)
    return publish(per_seed, config, results)


def publish(per_seed, config, results):
    """Summarise ``per_seed`` ({seed: {world: {arm: figures}}}); write JSON and PNG."""
    arms, worlds, frames = config['arms'], config['worlds'], config['frames']
    summary = summarise(per_seed, arms, worlds, frames)
    out = {
        'experiment': 'true-motion prediction at held-out random states',
        'protocol': __doc__.split('Protocol, per seed and world:')[1].split('\n\n')[1],
        'worlds': __doc__.split('Worlds (')[1].split('\n\n')[0],
        'goals': {'frames': GOAL_FRAMES, 'mae_px': GOAL_MAE_PX,
                  'unmodeled_hybrid_over_rig': GOAL_UNMODELED_RATIO},
        'goals_met': goals(summary, worlds),
        'config': dict(config, targets=list(cv.TARGETS),
                       test_motion={'rotation_rad': TEST_ROTATION,
                                    'translation_m': TEST_TRANSLATION},
                       modes={a: arms_.MODES[a] for a in arms},
                       learner=arms_.describe_config(arms_.arm_config(
                           arms[0], **cv.learner_options((640, 480))))),
        'summary': summary, 'per_seed': per_seed,
    }
    os.makedirs(results, exist_ok=True)
    plot(summary, arms, worlds, frames, os.path.join(results, 'prediction.png'))
    write_report(results, 'prediction', out)
    return out


def plot(summary, arms, worlds, frames, path):
    """One panel per world: each arm's MAE (median over seeds, min-max) vs frames."""
    plt = pyplot()
    figure, axes = plt.subplots(1, len(worlds), figsize=(4.2 * len(worlds), 4), squeeze=False)
    for axis, world in zip(axes[0], worlds):
        for arm in arms:
            if world not in summary[arm]:
                continue
            stats = [summary[arm][world].get('frames_%d' % n, {}).get('mae_px') for n in frames]
            shown = [(n, s) for n, s in zip(frames, stats)
                     if s is not None and s['median'] is not None]
            if not shown:
                continue
            x = [n for n, _ in shown]
            median = np.array([s['median'] for _, s in shown])
            axis.plot(x, median, marker='o', color=arms_.COLOURS[arm], label=arm)
            axis.fill_between(x, [s['min'] for _, s in shown], [s['max'] for _, s in shown],
                              color=arms_.COLOURS[arm], alpha=0.15)
        axis.axhline(GOAL_MAE_PX, color='k', linestyle=':', linewidth=1)
        axis.set_xscale('log')
        axis.set_yscale('log')
        axis.set_xlabel('frames learned')
        axis.set_title(world, fontsize=10)
        axis.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel('true-motion prediction MAE (px), held-out states')
    axes[0, 0].legend(fontsize=8)
    figure.suptitle('Prediction of true motions at held-out states (dotted: goal %.2f px at '
                    '%d frames)' % (GOAL_MAE_PX, GOAL_FRAMES), fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def main(argv=None):
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    parser.add_argument('--worlds', nargs='+', default=list(WORLDS), choices=WORLDS)
    parser.add_argument('--arms', nargs='+', default=list(arms_.ARMS), choices=arms_.ARMS)
    parser.add_argument('--frames', type=int, nargs='+', default=list(CHECKPOINTS),
                        help='frame counts at which to predict (default %(default)s)')
    parser.add_argument('--states', type=int, default=160, help='held-out states')
    parser.add_argument('--noise-px', type=float, default=0.1)
    parser.add_argument('--results', help='output folder (default results/; --quick: a new '
                        'temporary folder)')
    parser.add_argument('--quick', action='store_true',
                        help='a short check: seed 0, 50 and 150 frames, 40 states')
    parser.add_argument('--merge', nargs='+', metavar='JSON',
                        help='no runs: merge the runs of these prediction.json files')
    args = parser.parse_args(argv)
    args.results = results_folder(args.results, args.quick, 'prediction')
    if args.quick:
        args.seeds, args.frames, args.states = [0], [50, 150], 40
    if args.merge:
        out = merge(args.merge, args.results)
    else:
        out = run(args.seeds, args.worlds, args.arms, args.frames, args.states,
                  args.noise_px, args.results)
    for arm, worlds in out['summary'].items():
        for world, entry in worlds.items():
            print('%-7s %-13s %s' % (arm, world, ', '.join(
                '%s: %s (coverage %.2f)' % (name, _px(v['mae_px']['median']),
                                            v['coverage']['median'] or 0.0)
                for name, v in entry.items() if name.startswith('frames_'))))
    print('goals: %s; wrote %s/prediction.{json,png}' % (out['goals_met'], args.results))


if __name__ == '__main__':
    main()
