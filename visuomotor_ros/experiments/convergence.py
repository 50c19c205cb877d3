"""Experiment 1 of Sec. VIII (Fig. 4): how fast the visuomotor function of s1 converges.

The simulated WAM explores around its ready pose (random motions of up to
0.3 rad / 10 cm that keep the four targets 0-3 in view, back home every
other motion, camera at 30 Hz); every learner arm (``arms``: ``paper``,
``tiles``, ``rig``, ``hybrid``, the core's defaults, i.e. the paper's 32 px
tiles and 32 tilings) sees the same frames: the stereo points of the four
targets and the forward kinematics, nothing else. Features are the targets'
projections through the simulation's true cameras plus Gaussian noise of
``--noise-px`` (0.1 px) per coordinate (``--features tracked`` renders both
images and runs the colour tracker instead). Four targets, not the paper's
one, because a rig model needs several points to be observable; the tiles of
the followed state only ever see target 0 (the others are far from it).

The followed quantity, after every frame, with the mean absolute error of
its prediction of 40 held-out, noise-free motions from the initial state
``s1`` of target 0 (ground truth of the simulation):

- ``paper``, ``tiles``: the 36 parameters of the tile of ``s1`` (tiling 0),
  the paper's Fig. 4, against the tile's rank-1 updates: every row the tile
  consumed (its bootstrap samples' rows plus its rank-1 updates since,
  ``VisuomotorLearner.tile_rows``);
- ``rig``, ``hybrid``: the learner's prediction at ``s1``
  (``learner.predict(s1, H)``, exact through the rig model's lens model) and
  its parameters of ``s1`` (``learner.parameters``). A rig-model update is
  counted as the rows that involve the followed target: its stereo point in
  a frame gives 2 rows per camera (x and y), as one pair gives a tile 2 rows
  of Eq. 12, so a frame in which target 0 is seen counts 2 updates (per
  camera). The rig model also uses the other targets' rows; those are not
  counted (they are the other targets' updates).

Frames are counted from the first frame (the one that gives ``s1``),
whatever the arm.

The floor: the protocol's ``s1`` is noisy (the first frame's noise), so even
the true cameras cannot predict the noise-free held-out states exactly. The
floor is the error of the true cameras' prediction from the noisy ``s1``
(``s1`` triangulated through the true camera matrices, Eq. 11 of the truth at
that point): what a perfect model would score in this protocol.

Settling (the definition used for every number reported): the smallest
update count ``u`` such that at every later frame (i) the held-out
prediction error is within ``1.25 x e_final + 0.05 px`` and (ii) each
camera's parameters are within 5 % of their final value (relative Euclidean
distance of the 36-vector of depth-ratio parameters ``psi = theta / (1 +
w1)``, which the data identify; theta's overall scale they hardly do), where
final values are the median error and the parameters over the last 10 % of
the run; its frame is the frame of that update. A run that never has an
estimate, or whose last frames are still outside the band, has not settled
(reported as null).

Usage::

    python -m visuomotor_ros.experiments.convergence [--frames 300] [--seeds 0 1 2]
    python -m visuomotor_ros.experiments.convergence --quick

Writes ``results/convergence.{json,png}``.
"""

import argparse
import json
import os

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.kinematics import forward_kinematics
from visuomotor_ros.experiments import arms as arms_
from visuomotor_ros.experiments.harness import (Progress, pyplot, results_folder, SimulatedRobot,
                                                write_report)

PAPER_SETTLE = 500
#: Goals of issue 10 (the default arm): frames, updates, settled error above the floor (px).
GOAL_SETTLE_FRAMES, GOAL_SETTLE_UPDATES, GOAL_ABOVE_FLOOR = 90, 150, 0.02
#: Settling band: error <= SLACK * final + FLOOR (px); parameters within PARAMETER_BAND.
SLACK, FLOOR, PARAMETER_BAND = 1.25, 0.05, 0.05
TARGETS = (0, 1, 2, 3)
FOLLOWED = 0
#: Rows a frame that sees the followed target gives the rig model, per camera.
RIG_ROWS_PER_FRAME = 2


def learner_options(image_size):
    """Return the options every arm gets on top of the core's defaults (the paper's tiles)."""
    return {'image_size': tuple(image_size), 'capacity': 8192}


class Source:
    """Frames of the simulated robot: tracked features of the targets, or their projections.

    ``features='tracked'`` renders both images and runs the colour tracker
    (the real pipeline); ``'projected'`` projects the targets through the
    simulation's true cameras and adds Gaussian noise of ``noise_px`` (no
    rendering); a projected target outside an image is not seen.
    ``robot_options`` go to :class:`SimulatedRobot`.
    """

    def __init__(self, seed, features='projected', noise_px=0.1, targets=TARGETS,
                 **robot_options):
        if features not in ('tracked', 'projected'):
            raise ValueError('features must be tracked or projected, got %r' % (features,))
        self.robot = SimulatedRobot(seed=seed, **robot_options)
        self.features, self.noise_px = features, noise_px
        self.rng = np.random.default_rng(seed + 1000)
        self.targets = tuple(targets)
        self.target = FOLLOWED
        self.frames = 0

    def close(self):
        """Release the simulation."""
        self.robot.close()

    def frame(self):
        """Return ``(features {target: state}, FK pose)`` of the current frame."""
        self.frames += 1
        robot = self.robot
        if self.features == 'tracked':
            frame = robot.frame()
            return {t: frame.features[t] for t in self.targets if t in frame.features}, frame.pose
        pose = forward_kinematics(robot.world.joint_positions)
        width, height = robot.world.image_size
        out = {}
        for t in self.targets:
            state = robot.true_state(t, pose) + self.rng.normal(0.0, self.noise_px, 4)
            x, y = state[0::2], state[1::2]
            if np.all((x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)):
                out[t] = state
        return out, pose

    def move(self, goal, max_time=6.0):
        """Move the hand to ``goal``; yield every frame on the way."""
        robot = self.robot
        if robot.world.move_to(goal).state == 'unreachable':
            return
        elapsed = 0.0
        while robot.world.moving and elapsed < max_time:
            robot.world.step(robot.period)
            elapsed += robot.period
            yield self.frame()

    def explore(self, home):
        """Yield the frames of endless exploration around ``home`` (home every other motion)."""
        k = 0
        while True:
            if k % 2 == 0:
                goal = home
            else:
                self.robot.home = home
                goal = self.robot.random_goal(0.3, 0.10, list(self.targets))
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


def triangulate(cameras, state):
    """Return the point (3,) that the cameras (2 of (3, 4)) see at ``state`` (4,): linear DLT."""
    rows = []
    for M, (x, y) in zip(cameras, np.reshape(state, (2, 2))):
        rows.extend([x * M[2] - M[0], y * M[2] - M[1]])
    X = np.linalg.svd(np.array(rows))[2][-1]
    return X[:3] / X[3]


def floor_error(robot, target, state, tests):
    """Return the protocol's floor (px): the true cameras' prediction of ``tests`` from ``state``.

    ``state`` (4,) is the noisy s1 of ``target`` at the robot's current pose;
    it is triangulated through the true camera matrices and Eq. 11 of the
    truth at that point predicts the held-out motions (pinhole world).
    """
    cameras = [robot.world.camera_matrix(side) for side in ('left', 'right')]
    P = triangulate(cameras, state)
    theta = np.stack([visuomotor.parameters_from_camera(M, P) for M in cameras])
    return tile_error(theta, state, tests)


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


def summarise(updates, errors, thetas, frames, origin=0, reference=None, frame_origin=0):
    """Return the settling figures of one arm's records.

    Updates are counted from ``origin``, frames from ``frame_origin``.

    The error band is around the run's final error, or around ``reference``
    (px) when given (experiment 2: the accuracy before the change).
    """
    updates = np.asarray(updates) - origin
    frames = np.asarray(frames) - frame_origin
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
    return {'final_error_px': final if np.isfinite(final) else None,
            'error_band_px': band if np.isfinite(band) else None,
            'settle_updates': settle,
            'settle_frames': frame,
            'settle_prediction_updates': by_error,
            'settle_parameters_updates': by_parameters,
            'first_estimate_updates': int(updates[started[0]]) if len(started) else None,
            'first_estimate_frames': int(frames[started[0]]) if len(started) else None,
            'updates_recorded': int(updates[-1])}


class Follower:
    """One learner arm and the record of its followed quantity at ``state``.

    Tile arms follow the tile of ``state`` (tiling 0) and record when its
    update count changes; rig arms follow the learner's prediction and
    parameters at ``state`` and record every frame that sees the followed
    target (:data:`RIG_ROWS_PER_FRAME` updates each).
    """

    def __init__(self, name, learner, state, target=FOLLOWED):
        self.name, self.learner, self.state, self.target = name, learner, state, target
        self.follows_rig = name in arms_.RIG_ARMS
        self.rig_rows = 0
        self.records = []

    def observe(self, features, pose, frame, time, tests):
        """Learn from one frame and record the followed quantity (if its update count changed)."""
        self.learner.observe(features, pose)
        if self.follows_rig:
            if self.target not in features:
                return
            self.rig_rows += RIG_ROWS_PER_FRAME
            rows = self.rig_rows
            theta = arms_.parameters(self.learner, self.state)
            errors = arms_.prediction_errors(self.learner, [(self.state, H, a) for H, a in tests])
            error = float(errors.mean()) if np.all(np.isfinite(errors)) else np.nan
        else:
            rows = int(self.learner.tile_rows(self.state).min())
            if self.records and rows == self.records[-1]['updates']:
                return
            theta, _ = self.learner.tile_parameters(self.state)
            error = tile_error(theta, self.state, tests)
        self.records.append({'updates': rows, 'frame': frame, 'time': time, 'theta': theta,
                             'error_px': error})

    def updates(self):
        """Return the followed quantity's update count so far."""
        return self.records[-1]['updates'] if self.records else 0

    def columns(self, first=0, last=None):
        """Return updates, errors, thetas, frames of the records ``first:last``."""
        part = self.records[first:last]
        return ([r['updates'] for r in part], [r['error_px'] for r in part],
                [r['theta'] for r in part], [r['frame'] for r in part])


def run_frames(source, followers, home, tests, frames, name):
    """Feed ``frames`` exploration frames around ``home`` to every follower."""
    progress = Progress(name, frames)
    for k, (features, pose) in enumerate(source.explore(home)):
        for f in followers:
            f.observe(features, pose, source.frames, source.robot.world.time, tests)
        progress(k + 1, ' '.join(
            '%s %d upd %.3g px' % (f.name, f.updates(),
                                   f.records[-1]['error_px'] if f.records else np.nan)
            for f in followers))
        if k + 1 >= frames:
            return


def start_run(seed, features, arms, tests, noise_px=0.1, **robot_options):
    """Build the source, the followed state s1, held-out tests and the followers (per arm)."""
    source = Source(seed, features, noise_px, **robot_options)
    first = source.frame()
    if source.target not in first[0]:
        source.close()
        raise RuntimeError('the followed target is not seen at the initial pose')
    state = np.asarray(first[0][source.target], dtype=float)
    rng = np.random.default_rng(seed + 1)
    before = held_out(source.robot, source.target, source.robot.home, tests, rng)
    learners = arms_.learners(arms, **learner_options(source.robot.world.image_size))
    followers = [Follower(name, learner, state) for name, learner in learners.items()]
    for f in followers:
        f.observe(*first, source.frames, source.robot.world.time, before)
    return source, state, rng, before, followers


def run_seed(seed, frames, arms, features='projected', tests=40, noise_px=0.1):
    """Experiment 1 for one seed; return a per-arm report, the followers and the truth."""
    source, state, _, before, followers = start_run(seed, features, arms, tests, noise_px)
    try:
        floor = floor_error(source.robot, source.target, state, before)
        run_frames(source, followers, source.robot.home, before, frames - 1,
                   'convergence seed %d' % seed)
        truth = source.robot.true_parameters(source.target, source.robot.home)
        report = {}
        for f in followers:
            part = summarise(*f.columns())
            part['floor_px'] = floor
            part['above_floor_px'] = (None if part['final_error_px'] is None
                                      else part['final_error_px'] - floor)
            part['truth_relative_error'] = relative_to_truth(f.records[-1]['theta'], truth)
            part['frames'] = source.frames
            part['rig_status'] = arms_.rig_status(f.learner)
            part['rank1_updates'] = f.learner.stats.rank1_updates
            report[f.name] = part
        return report, followers, truth
    finally:
        source.close()


def thinned(records, most=250):
    """Return at most ``most`` (updates, frame, error) records, evenly spread (for the JSON)."""
    if not records:
        return []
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
    median = float(np.median([np.inf if v is None or not np.isfinite(v) else v
                              for v in values]))
    return {'median': median if np.isfinite(median) else None,
            'min': float(min(finite)) if finite else None,
            'max': float(max(finite)) if finite else None,
            'not_settled': len(values) - len(finite), 'values': values}


def aggregate(per_seed, arms, keys):
    """Median and spread over the seeds that ran each arm of ``keys`` ({seed: {arm: part}})."""
    return {name: {key: spread([run[name][key] for run in per_seed.values() if name in run])
                   for key in keys}
            for name in arms}


def goals(summary, arm=arms_.DEFAULT):
    """Return issue 10's Fig. 4 goals for ``arm``: each with its value and whether it is met."""
    entry = summary.get(arm)
    if entry is None:
        return None

    def check(key, limit):
        value = entry[key]['median']
        return {'median': value, 'limit': limit,
                'met': bool(value is not None and value <= limit)}
    return {'settle_frames': check('settle_frames', GOAL_SETTLE_FRAMES),
            'settle_updates': check('settle_updates', GOAL_SETTLE_UPDATES),
            'above_floor_px': check('above_floor_px', GOAL_ABOVE_FLOOR)}


def largest(truth, count=10):
    """Return the indices of the ``count`` left-camera psi components of largest magnitude.

    Ratios to the truth are only readable for components that are not near zero.
    """
    return np.argsort(-np.abs(truth[0]))[:count]


def parameter_ratios(records, truth, most=250, origin=0):
    """Return the data of a parameter panel: psi / truth of the 10 largest left-camera psi.

    ``records`` are one follower's, ``truth`` (2, 36) the true parameters;
    thinned to ``most`` records; frames counted from ``origin``.
    """
    if not records:
        return {'updates': [], 'frame': [], 'ratios': []}
    keep = np.unique(np.linspace(0, len(records) - 1, min(most, len(records))).astype(int))
    psi = identified(np.array([records[i]['theta'] for i in keep]))
    true = identified(truth)
    chosen = largest(true)
    with np.errstate(invalid='ignore', divide='ignore'):
        ratios = psi[:, 0, chosen] / true[0, chosen]
    return {'updates': [records[i]['updates'] for i in keep],
            'frame': [records[i]['frame'] - origin for i in keep],
            'ratios': np.where(np.isfinite(ratios), ratios, np.nan).round(4)}


def plot_parameters(axis, panel, label='', key='updates'):
    """Plot a :func:`parameter_ratios` panel against ``key`` ('updates' or 'frame')."""
    ratios = np.array(panel['ratios'], dtype=float)
    if len(ratios) and np.isfinite(ratios).any():
        axis.plot(panel[key], ratios, linewidth=0.8)
    else:
        axis.text(0.5, 0.5, 'no estimate in this run', ha='center', va='center',
                  transform=axis.transAxes)
    axis.axhline(1.0, color='k', linestyle=':', linewidth=0.8)
    axis.set_ylim(0.0, 2.0)
    axis.set_ylabel('psi / true value')
    axis.set_title(label, fontsize=9)


def plot_errors(axis, records, key, floors=None):
    """Plot the held-out prediction error vs ``key`` ('updates' or 'frame'), every seed, arm.

    ``records`` is ``{seed: {arm: thinned records}}``.
    """
    plotted = False
    first = sorted(records)[0] if records else None
    for seed, by_arm in sorted(records.items()):
        for name, part in by_arm.items():
            shown = [r for r in part if r[key] > 0 and r['error_px'] is not None
                     and r['error_px'] > 0]
            plotted = plotted or bool(shown)
            axis.plot([r[key] for r in shown], [r['error_px'] for r in shown],
                      color=arms_.COLOURS[name], linewidth=0.8, alpha=0.8,
                      label=name if seed == first else None)
    for floor in floors or ():
        axis.axhline(floor, color='k', linestyle=':', linewidth=0.8)
    if plotted:
        axis.set_xscale('log')
        axis.set_yscale('log')
        axis.legend(fontsize=8)
    axis.set_ylabel('prediction MAE at s1 (px)')
    axis.grid(True, alpha=0.3)


KEYS = ('settle_updates', 'settle_frames', 'final_error_px', 'floor_px', 'above_floor_px',
        'first_estimate_updates', 'first_estimate_frames')


def run(frames=300, seeds=(0, 1, 2), features='projected', results='results',
        arms=arms_.ARMS, noise_px=0.1):
    """Run experiment 1 for every seed; write results/convergence.{json,png}; return the report."""
    arms = arms_.check_arms(arms)
    per_seed, records, panels = {}, {}, {}
    for seed in seeds:
        report, followers, truth = run_seed(seed, frames, arms, features, noise_px=noise_px)
        per_seed[str(seed)] = report
        records[str(seed)] = {f.name: thinned(f.records) for f in followers}
        if seed == seeds[0]:
            panels = {f.name: parameter_ratios(f.records, truth) for f in followers}
    config = {'features': features, 'noise_px': noise_px, 'seeds': list(seeds),
              'arms': list(arms), 'frames': {arm: frames for arm in arms},
              'panel_seed': seeds[0]}
    return publish(per_seed, records, panels, config, results)


def merge_reports(paths):
    """Return ``(per_seed, records, panels, config)`` of several reports of the same protocol.

    A seed's frames are identical whichever process ran them (seeded,
    projected features), so arms run apart (the slow tile arms in a process
    of their own) are compared on the same frames; an arm may have run for
    more frames than another (a longer run of the same frames). The
    parameter panels are those of the first report's seed. Raises
    ``ValueError`` for reports of another protocol (features, noise, frames
    before a change).
    """
    per_seed, records, panels, config = {}, {}, {}, None
    for path in paths:
        with open(path) as stream:
            report = json.load(stream)
        mine = report['config']
        fixed = {k: v for k, v in mine.items() if k in MERGE_FIXED}
        if config is None:
            config = dict(fixed, seeds=[], arms=[], frames={}, panel_seed=mine['panel_seed'])
        elif any(config.get(k) != v for k, v in fixed.items()):
            raise ValueError('%s has another protocol: %s' % (path, fixed))
        for seed, part in report['per_seed'].items():
            per_seed.setdefault(seed, {}).update(part)
            records.setdefault(seed, {}).update(report['records'][seed])
        if mine['panel_seed'] == config['panel_seed']:
            panels.update(report['parameter_panels'])
        config['seeds'] += [v for v in mine['seeds'] if v not in config['seeds']]
        config['arms'] += [a for a in mine['arms'] if a not in config['arms']]
        config['frames'].update(mine['frames'])
    config['arms'] = [a for a in arms_.ARMS if a in config['arms']]
    config['merged_from'] = list(paths)
    return per_seed, records, panels, config


#: What reports must share to be merged.
MERGE_FIXED = ('features', 'noise_px', 'frames_before')


def merge(paths, results):
    """Merge the arms of several ``convergence.json`` (:func:`merge_reports`); publish them."""
    return publish(*merge_reports(paths), results)


def publish(per_seed, records, panels, config, results):
    """Summarise, write results/convergence.{json,png}; return the report."""
    arms = config['arms']
    summary = aggregate(per_seed, arms, KEYS)
    out = {
        'experiment': 'Fig. 4: convergence of the visuomotor function of the initial state',
        'settle_definition': __doc__.split('Settling (')[1].split('\n\n')[0],
        'update_counting': __doc__.split('The followed quantity')[1].split('\n\n')[0],
        'floor_definition': __doc__.split('The floor: ')[1].split('\n\n')[0],
        'paper_settle_updates': PAPER_SETTLE,
        'goals': {'settle_frames': GOAL_SETTLE_FRAMES, 'settle_updates': GOAL_SETTLE_UPDATES,
                  'above_floor_px': GOAL_ABOVE_FLOOR},
        'goals_met': {arm: goals(summary, arm) for arm in arms if arm in arms_.RIG_ARMS},
        'config': dict(config, targets=list(TARGETS), followed_target=FOLLOWED,
                       modes={a: arms_.MODES[a] for a in arms},
                       learner=arms_.describe_config(arms_.arm_config(
                           arms[0], **learner_options((640, 480))))),
        'summary': summary, 'per_seed': per_seed, 'records': records,
        'parameter_panels': panels,
    }
    os.makedirs(results, exist_ok=True)
    plot(out, os.path.join(results, 'convergence.png'))
    write_report(results, 'convergence', out)
    return out


def floors_of(per_seed):
    """Return each seed's floor (px) of a report's ``per_seed``."""
    return [next(iter(run.values()))['floor_px'] for run in per_seed.values() if run]


def plot(report, path):
    """Fig. 4: the first seed's parameters per arm; every seed's error vs updates and frames."""
    plt = pyplot()
    arms = [a for a in report['config']['arms'] if a in report['parameter_panels']]
    seed = report['config']['panel_seed']
    figure, axes = plt.subplots(len(arms) + 2, 1, figsize=(8, 2.4 * (len(arms) + 2)))
    for axis, arm in zip(axes, arms):
        plot_parameters(axis, report['parameter_panels'][arm],
                        label='%s, seed %d: the 10 largest left-camera parameters psi / '
                        'true value' % (arm, seed))
    floors = floors_of(report['per_seed'])
    plot_errors(axes[-2], report['records'], 'updates', floors)
    axes[-2].axvline(PAPER_SETTLE, color='grey', linestyle=':', linewidth=1)
    axes[-2].set_xlabel('updates of the followed quantity (log; rig arms: 2 per frame)')
    axes[-2].set_title('held-out prediction error at s1 (dotted: the floors; grey: paper ~%d '
                       'updates)' % PAPER_SETTLE, fontsize=9)
    plot_errors(axes[-1], report['records'], 'frame', floors)
    axes[-1].set_xlabel('frames (log)')
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def describe(name, stats):
    """One line: median (min-max) of a spread, with the unsettled count."""
    if stats['median'] is None:
        return '%s: median not settled (%d of %d seeds not settled)' % (
            name, stats['not_settled'], len(stats['values']))
    text = '%s: median %.0f (%.0f-%.0f)' % (name, stats['median'], stats['min'], stats['max'])
    if stats['not_settled']:
        text += ', not settled in %d seed(s)' % stats['not_settled']
    return text


def add_common_arguments(parser, frames):
    """Arguments shared by the convergence and adaptation commands."""
    parser.add_argument('--frames', type=int, default=frames,
                        help='frames to run (default %(default)s)')
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    parser.add_argument('--features', choices=('tracked', 'projected'), default='projected')
    parser.add_argument('--noise-px', type=float, default=0.1,
                        help='noise of the projected features (px, default %(default)s)')
    parser.add_argument('--arms', nargs='+', default=list(arms_.ARMS), choices=arms_.ARMS)
    parser.add_argument('--results', help='output folder (default results/; --quick: a new '
                        'temporary folder)')
    parser.add_argument('--quick', action='store_true',
                        help='a short check: projected features, few frames, seeds 0 1')
    parser.add_argument('--merge', nargs='+', metavar='JSON',
                        help='no runs: merge the arms of these reports (same protocol)')


def main(argv=None):
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(parser, 300)
    args = parser.parse_args(argv)
    args.results = results_folder(args.results, args.quick, 'convergence')
    if args.quick:
        args.features, args.frames, args.seeds = 'projected', 150, [0, 1]
    if args.merge:
        out = merge(args.merge, args.results)
    else:
        out = run(args.frames, args.seeds, args.features, args.results, args.arms,
                  args.noise_px)
    print('settling (frames / updates; paper ~%d updates; goal <= %d frames, <= %d updates, '
          '<= %.2f px above the floor):' % (PAPER_SETTLE, GOAL_SETTLE_FRAMES,
                                            GOAL_SETTLE_UPDATES, GOAL_ABOVE_FLOOR))
    for name, stats in out['summary'].items():
        print('  %s; %s; final error median %s px, floor %.3f px' % (
            describe(name + ' frames', stats['settle_frames']),
            describe('updates', stats['settle_updates']),
            _px(stats['final_error_px']['median']), stats['floor_px']['median']))
    print('goals: %s; wrote %s/convergence.{json,png}' % (out['goals_met'], args.results))


def _px(value):
    return 'n/a' if value is None else '%.3f' % value


if __name__ == '__main__':
    main()
