"""Servo benchmark: the learned visuomotor servo against calibrated IBVS and Broyden servoing.

One process, the simulated WAM on simulated time (``harness.SimulatedRobot``),
the colour tracker's features, five of the scene's six targets (ids 0-4).

Default: two training seeds (0, 1) with 50 start poses each, 100 starts in all.

1. **Training** (once per seed): the learner explores around the taught
   (ready) pose with seeded random motions of up to 0.3 rad and 12 cm
   (``Settings``; more than the start poses' 15 deg / 10 cm), camera at 5 Hz,
   seeing tracked features and forward kinematics only, no calibration. It is
   then frozen: no learning during the servo runs, so a seed's starts all use
   the same model and do not depend on their order.
2. **Three methods from the same seeded start poses** (uniform in a ball of
   10 cm and rotated up to 15 deg about a random axis from the taught
   pose, all five targets in view), same goal view (the tracked features at
   the taught pose), same step limits (``servoing.limit_motion``: 5 cm,
   0.15 rad, as the servo node), same cap of 10 commands, same
   success criterion (mean absolute image error over the five targets below
   1 px, every target tracked):

   - *ours*: ``servoing.servo_step`` with the parameters of the package's
     default learner, the ``hybrid`` arm (``arms``: the rig model with tiles
     on its residual; the report's ``hybrid`` is the same runs), trained with
     the paper's tiles (32 px, 32 tilings); the other learner arms of
     ``--learners`` (default ``rig``: the rig model alone) servo the same
     starts the same way, each on its own learner trained on the same frames,
     under their arm names; ``ours`` uses the learner's parameters of the
     current states (the servo node's settings: Cauchy loss, 2 px scale,
     confidence >= 0.02);
   - *IBVS*: ``baselines.ibvs_step`` with the ground-truth K, hand-eye
     transforms and each target's true depth at the current pose, the
     current interaction matrix, gain ``--gain`` (default 1: a full Gauss-Newton step);
   - *Broyden*: ``baselines.BroydenEstimator``; its Jacobian starts from 12
     probe motions at the taught pose (+-1 cm along and +-0.02 rad about each
     hand axis, least squares on the tracked feature changes), measured once
     per seed; every start begins from that estimate and updates it after each
     of its motions, gain ``--gain``.

   An *iteration* is the same for all three: one commanded hand motion,
   executed to the end, followed by one tracked stereo frame; the stop rule
   is checked on that frame before the next command. A start that already
   meets it takes 0 iterations. The stop rule is the servo node's own
   (``servoing.convergence``, ``--outlier-threshold``): the inlier targets'
   mean error below the tolerance; on clean starts a run succeeds when it
   stops with the mean error over all five targets below the tolerance.
3. **Robust servoing** (same starts): one of the five targets (seeded) is
   mis-tracked on every current frame, either a *wrong id* (its features are
   those of the sixth target) or a *jump* (its stereo point is 20 px off in
   both images, seeded direction); our servo with plain least squares
   ('linear'), Huber and Cauchy, rating the targets as the learner node does
   (a target the rig model images far from where it is tracked,
   ``core.consistency``, gets confidence 0 and stays out of the solve; a
   tile learner has no such check). These stop on the node's rule applied to
   what the servo sees (the corrupted features) and succeed when the run ends
   ``converged`` with the four correctly tracked targets (their true
   features) within the tolerance: their mean error, as the node's tolerance
   (``each_within_tolerance`` gives the share with each of the four within
   it). Goal: >= 95 % (``GOAL_OUTLIERS``).
4. **Closed loop vs the paper's single step** (same starts): one solve and one
   unlimited motion (Sec. VI/VIII: the paper is limited to a single control
   iteration), against the closed loop of 2.

Usage::

    python -m visuomotor_ros.experiments.servo_benchmark [--starts 50] [--seeds 0 1]
    python -m visuomotor_ros.experiments.servo_benchmark --quick   # a few starts, short training
    python -m visuomotor_ros.experiments.servo_benchmark --arms jump_cauchy wrong_id_cauchy

Writes ``results/servo_benchmark.{json,png}`` (``--results``, ``--name``) and the raw
runs ``results/servo_benchmark_runs.json`` (every run's error per iteration; large, not
committed), from which ``--replot results/servo_benchmark_runs.json`` redraws both.
``--quick`` and a run of some arms only (``--arms``) are smoke runs: they write to a
new temporary folder unless ``--results`` is given (the committed results stay).
"""

import argparse
from dataclasses import asdict, dataclass, replace
import json
import os

import numpy as np

from visuomotor_ros import baselines
from visuomotor_ros.core.consistency import mistracked_targets
from visuomotor_ros.core.geometry import invert_transform, random_transform, rotation_angle
from visuomotor_ros.experiments import arms as arms_
from visuomotor_ros.experiments.harness import (Progress, pyplot, results_folder, SimulatedRobot,
                                                write_report)
from visuomotor_ros.servoing import (convergence, image_error, limit_motion, OUTLIER_FACTOR,
                                     servo_step)

TARGETS = (0, 1, 2, 3, 4)
#: The sixth target: what a tracker with a wrong id reports.
DECOY = 5
METHODS = ('ours', 'ibvs', 'broyden')
ROBUST_LOSSES = ('linear', 'huber', 'cauchy')
CORRUPTIONS = ('wrong_id', 'jump')
#: Goals of issue 5 for our servo.
GOAL_SUCCESS = 0.98
GOAL_MEDIAN_ITERATIONS = 3
#: Goal of issue 14: with one target mis-tracked, the robust servo (Cauchy) ends converged
#: with the four good targets within the tolerance in this share of the starts.
GOAL_OUTLIERS = 0.95
#: Goals of issue 10 for the default learner arm: every start succeeds, and its final pose
#: error (median translation, successful runs) is no worse than calibrated IBVS's.
GOAL_SUCCESS_ALL = 1.0
#: What the paper reports for its servo (Sec. VIII, IX): a single control iteration.
PAPER_ITERATIONS = 1


@dataclass(frozen=True)
class Settings:
    """Everything that defines a benchmark run (written to the report)."""

    starts: int = 50
    seeds: tuple = (0, 1)
    explore_motions: int = 300
    explore_rotation: float = 0.3
    explore_translation: float = 0.12
    camera_rate: float = 5.0
    start_translation: float = 0.10
    start_rotation: float = float(np.radians(15.0))
    iterations: int = 10
    tolerance: float = 1.0
    max_translation: float = 0.05
    max_rotation: float = 0.15
    gain: float = 1.0
    loss: str = 'cauchy'
    robust_scale: float = 2.0
    outlier_threshold: float = 5.0
    confidence_threshold: float = 0.02
    jump_px: float = 20.0
    probe_translation: float = 0.01
    probe_rotation: float = 0.02
    broyden_length: float = 0.1
    tile_width: float = 32.0
    tilings: int = 32
    budget: int = 20000
    learners: tuple = ('rig',)
    ablations: bool = True
    arms: tuple = ()


QUICK = Settings(starts=4, seeds=(0,), explore_motions=120, camera_rate=4.0, budget=2000)


# -- the robot -------------------------------------------------------------------------------

def go_to(robot, pose):
    """Move the hand to ``pose`` (no frames on the way); return the tracked frame or None.

    None when the pose is unreachable (the arm stays where it was).
    """
    status = robot.world.move_to(pose)
    if status.state == 'unreachable':
        return None
    while robot.world.moving:
        robot.world.step(robot.period)
    return robot.frame()


def states_of(features, ids=TARGETS):
    """Return the stereo points (n, 4) of ``ids``, NaN for a target not tracked."""
    return np.array([features.get(i, (np.nan,) * 4) for i in ids], dtype=float)


def pose_error(pose, goal):
    """Return (translation mm, rotation deg) between two hand poses."""
    return (1e3 * float(np.linalg.norm(pose[:3, 3] - goal[:3, 3])),
            float(np.degrees(rotation_angle(goal[:3, :3].T @ pose[:3, :3]))))


def draw_starts(robot, count, rng, settings):
    """Return ``count`` seeded, reachable start poses around home, every target in view."""
    starts = []
    while len(starts) < count:
        pose = robot.home @ random_transform(rng, settings.start_rotation,
                                             settings.start_translation)
        if robot.visible_at(pose, list(TARGETS), margin=20.0) and go_to(robot, pose):
            starts.append(pose)
    return starts


def learner_arms(settings):
    """Return the learner arms a run trains: the default arm first, then ``settings.learners``."""
    others = tuple(a for a in settings.learners if a != arms_.DEFAULT)
    return arms_.check_arms((arms_.DEFAULT,) + others)


def train(robot, settings, seed):
    """Explore around home; return ``{arm: trained learner}`` (tracked features and FK only).

    Every arm of :func:`learner_arms` learns from the same frames.
    """
    learners = arms_.learners(learner_arms(settings), image_size=robot.world.image_size,
                              tile_widths=(settings.tile_width,) * 4, tilings=settings.tilings,
                              capacity=8192, budget=settings.budget, seed=seed)
    progress = Progress('train seed %d' % seed, settings.explore_motions)
    done = 0
    for k in range(settings.explore_motions):
        goal = robot.home if k % 2 == 0 else robot.random_goal(
            settings.explore_rotation, settings.explore_translation, list(TARGETS))
        for frame in robot.move(goal):
            for learner in learners.values():
                learner.observe(frame.features, frame.pose)
        done += 1
        progress(done, 'motions, ' + ', '.join(
            '%s %d rank-1 updates' % (arm, learner.stats.rank1_updates)
            for arm, learner in learners.items()))
    for learner in learners.values():
        learner.flush()
    return learners


def probe_jacobian(robot, settings):
    """Return the Broyden start: J (20, 6) from +-probe motions at home (tracked features)."""
    home = go_to(robot, robot.home)
    twists, changes = [], []
    for axis in range(6):
        for sign in (1.0, -1.0):
            xi = np.zeros(6)
            xi[axis] = sign * (settings.probe_translation if axis < 3
                               else settings.probe_rotation)
            frame = go_to(robot, robot.home @ baselines.exp_twist(xi))
            executed = invert_transform(home.pose) @ frame.pose
            twists.append(baselines.log_motion(executed))
            changes.append((states_of(frame.features) - states_of(home.features)).ravel())
    go_to(robot, robot.home)
    return baselines.jacobian_from_probes(np.array(twists), np.array(changes))


# -- the methods: one command from a frame -----------------------------------------------------

class Ours:
    """The learned servo (Sec. VI): ``servo_step`` on the frozen learner's parameters."""

    def __init__(self, learner, settings, loss=None, limits=True):
        self.learner, self.settings = learner, settings
        self.loss = settings.loss if loss is None else loss
        self.limits = limits

    def reset(self, frame):
        """Start a run (nothing to reset: the model is frozen)."""

    def command(self, frame, goal):
        """Return (goal pose or None, hold reason); the stop is decided by :func:`servo`."""
        s = self.settings
        ids = [i for i in goal if i in frame.features]
        states = np.array([np.asarray(frame.features[i], float) for i in ids]).reshape(-1, 4)
        # As the learner node rates them: a target the rig model says is mis-tracked
        # gets confidence 0 (core.consistency).
        wrong = mistracked_targets(self.learner, ids, states, frame.pose)
        table = {}
        for i, state, mistracked in zip(ids, states, wrong):
            confidence = 0.0 if mistracked else self.learner.confidence(state).value
            table[i] = (state, confidence, self.learner.parameters(state))
        step = servo_step(frame.pose, table, goal, tolerance=0.0,
                          confidence_threshold=s.confidence_threshold,
                          max_translation=s.max_translation if self.limits else 1e3,
                          max_rotation=s.max_rotation if self.limits else 1e3,
                          loss=self.loss, scale=s.robust_scale,
                          outlier_threshold=s.outlier_threshold)
        return step.goal_pose, step.hold


class IBVS:
    """Calibrated IBVS: true intrinsics, hand-eye and depths, the current interaction matrix."""

    def __init__(self, robot, settings):
        self.robot, self.settings = robot, settings

    def reset(self, frame):
        """Start a run."""

    def command(self, frame, goal):
        """Return (goal pose or None, hold reason)."""
        world = self.robot.world
        ids = [i for i in goal if i in frame.features]
        if len(ids) < 3:
            return None, 'too_few_targets'
        depths = np.stack([world.target_depths(side)[ids] for side in ('left', 'right')], 1)
        D = baselines.ibvs_step(states_of(frame.features, ids), states_of(goal, ids), depths,
                                [world.intrinsics(side) for side in ('left', 'right')],
                                [world.hand_from_camera(side) for side in ('left', 'right')],
                                self.settings.gain)
        D, _ = limit_motion(D, self.settings.max_translation, self.settings.max_rotation)
        return frame.pose @ D, ''


class Broyden:
    """Uncalibrated servo on an image Jacobian estimated online by Broyden updates."""

    def __init__(self, jacobian, settings):
        self.start, self.settings = jacobian, settings
        self.estimator, self.previous = None, None

    def reset(self, frame):
        """Start a run from the probed Jacobian."""
        self.estimator = baselines.BroydenEstimator(self.start, self.settings.broyden_length)
        self.previous = frame

    def command(self, frame, goal):
        """Update J with the last motion, then return (goal pose or None, hold reason)."""
        if self.previous is not frame:
            executed = invert_transform(self.previous.pose) @ frame.pose
            change = (states_of(frame.features) - states_of(self.previous.features)).ravel()
            self.estimator.update(baselines.log_motion(executed), change)
            self.previous = frame
        current = states_of(frame.features)
        if np.sum(np.isfinite(current[:, 0])) < 3:
            return None, 'too_few_targets'
        try:
            D = self.estimator.step(current, states_of(goal), self.settings.gain)
        except ValueError:
            return None, 'degenerate'
        D, _ = limit_motion(D, self.settings.max_translation, self.settings.max_rotation)
        return frame.pose @ D, ''


# -- mis-tracking ------------------------------------------------------------------------------

def corruptor(kind, target, direction, jump_px):
    """Return a function mis-tracking ``target`` in a features dict (None: no corruption)."""
    if kind is None:
        return None
    offset = None if direction is None else jump_px * np.r_[direction, direction]

    def corrupt(features):
        out = dict(features)
        if kind == 'wrong_id':
            if DECOY in features:
                out[target] = features[DECOY]
            else:
                out.pop(target, None)
        elif target in features:
            out[target] = np.asarray(features[target], float) + offset
        return out
    return corrupt


def target_errors(features, goal):
    """Return each common target's mean absolute error (px), as a dict."""
    return {i: float(np.abs(np.asarray(features[i], float) - goal[i]).mean())
            for i in goal if i in features}


def servo(robot, method, start, goal, home, settings, corrupt=None, outlier=None, cap=None):
    """Servo from ``start`` towards the goal view; return the run's record.

    Every run stops on the servo node's rule (:func:`servoing.convergence` on
    the features the servo sees, corrupted or not), or at the cap. Without
    ``corrupt`` a run succeeds when it stopped converged with every target
    tracked and the mean error over all of them below the tolerance; with it,
    when it stopped converged with the correctly tracked targets (all but
    ``outlier``, true features) within the tolerance on average
    (``worst_good_px``: the largest of their errors). ``errors_px`` is the
    judged error per iteration (the mean over all targets, or over the good
    ones). ``cap`` overrides the iteration cap.
    """
    cap = settings.iterations if cap is None else cap
    frame = go_to(robot, start)
    errors, reason, verdict = [], '', None
    method.reset(frame)
    for iteration in range(cap + 1):
        seen = corrupt(frame.features) if corrupt else frame.features
        verdict = convergence(seen, goal, settings.tolerance, settings.outlier_threshold)
        if corrupt:
            good = {i: e for i, e in target_errors(frame.features, goal).items()
                    if i != outlier}
            complete = len(good) == len(goal) - 1
            error = float(np.mean(list(good.values()))) if complete else np.inf
            worst = float(max(good.values())) if complete else np.inf
        else:
            complete = len(target_errors(seen, goal)) == len(goal)
            error = image_error(seen, goal)[0] if complete else np.inf
            worst = error
        errors.append(error)
        if verdict.converged:
            break
        if iteration == cap:
            reason = 'cap'
            break
        pose, hold = method.command(robot_frame(frame, seen), goal)
        if pose is None:
            reason = hold
            break
        next_frame = go_to(robot, pose)
        if next_frame is None:
            reason = 'unreachable'
            break
        frame = next_frame
    converged = bool(verdict.converged)
    success = bool(converged and errors[-1] < settings.tolerance)
    translation, rotation = pose_error(frame.pose, home)
    return {'success': success, 'each_within_tolerance': bool(success
                                                              and worst < settings.tolerance),
            'iterations': len(errors) - 1, 'errors_px': errors,
            'final_error_px': errors[-1], 'worst_good_px': worst,
            'translation_mm': translation, 'rotation_deg': rotation,
            'outliers_reported': sorted(verdict.outliers),
            'stopped': 'converged' if converged else reason or 'stop'}


def robot_frame(frame, features):
    """Return ``frame`` with ``features`` in place of the tracked ones (same object if equal)."""
    if features is frame.features:
        return frame
    return type(frame)(frame.time, features, frame.pose)


# -- summaries -------------------------------------------------------------------------------

def summarise(runs):
    """Return success rate, iteration and pose-error statistics of a list of runs."""
    success = np.array([r['success'] for r in runs])
    iterations = np.array([r['iterations'] for r in runs], dtype=float)
    good = [r for r in runs if r['success']]
    each = np.array([r.get('each_within_tolerance', r['success']) for r in runs])
    out = {'runs': len(runs), 'success_rate': float(success.mean()) if runs else np.nan,
           'each_within_tolerance_rate': float(each.mean()) if runs else np.nan,
           'iterations_median': float(np.median(iterations[success])) if good else None,
           'iterations_p90': float(np.percentile(iterations[success], 90)) if good else None,
           'stopped': {k: int(sum(r['stopped'] == k for r in runs))
                       for k in sorted({r['stopped'] for r in runs})}}
    for key in ('translation_mm', 'rotation_deg', 'final_error_px'):
        values = np.array([r[key] for r in good])
        out[key + '_median'] = float(np.median(values)) if good else None
        out[key + '_p90'] = float(np.percentile(values, 90)) if good else None
    return out


def _number(value, digits):
    """Return ``value`` rounded, None if it is not finite (JSON has no NaN or Infinity)."""
    value = float(value)
    return round(value, digits) if np.isfinite(value) else None


def run_seed(settings, seed, progress_name='servo'):
    """Train on seed ``seed`` and run every experiment on its starts; return the raw runs."""
    robot = SimulatedRobot(seed=seed, rate=settings.camera_rate)
    try:
        learners = train(robot, settings, seed)
        learner = learners[arms_.DEFAULT]
        home_frame = go_to(robot, robot.home)
        goal = {i: np.asarray(home_frame.features[i], float) for i in TARGETS}
        jacobian = probe_jacobian(robot, settings)
        rng = np.random.default_rng([seed, 1])
        starts = draw_starts(robot, settings.starts, rng, settings)
        methods = {'ours': Ours(learner, settings), 'ibvs': IBVS(robot, settings),
                   'broyden': Broyden(jacobian, settings)}
        others = [arm for arm in learners if arm != arms_.DEFAULT]
        kinds = list(METHODS) + others + ['single_step']
        if settings.ablations:
            kinds += ['%s_%s' % (kind, loss) for kind in CORRUPTIONS for loss in ROBUST_LOSSES]
        if settings.arms:
            kinds = [k for k in kinds if k in settings.arms]
        runs = {name: [] for name in kinds}
        progress = Progress('%s seed %d' % (progress_name, seed), len(starts))
        for k, start in enumerate(starts):
            for name in METHODS:
                if name in runs:
                    runs[name].append(servo(robot, methods[name], start, goal, robot.home,
                                            settings))
            for arm in others:
                if arm in runs:
                    runs[arm].append(servo(robot, Ours(learners[arm], settings), start, goal,
                                           robot.home, settings))
            if 'single_step' in runs:
                runs['single_step'].append(servo(robot, Ours(learner, settings, limits=False),
                                                 start, goal, robot.home, settings, cap=1))
            if settings.ablations:
                # Drawn for every start (whatever arms run), so an arm's starts do not
                # depend on which others are run.
                target = int(rng.choice(TARGETS))
                angle = rng.uniform(0.0, 2.0 * np.pi)
                direction = np.array([np.cos(angle), np.sin(angle)])
                for kind in CORRUPTIONS:
                    corrupt = corruptor(kind, target, direction, settings.jump_px)
                    for loss in ROBUST_LOSSES:
                        name = '%s_%s' % (kind, loss)
                        if name in runs:
                            runs[name].append(
                                servo(robot, Ours(learner, settings, loss=loss), start, goal,
                                      robot.home, settings, corrupt=corrupt, outlier=target))
            progress(k + 1, ' '.join('%s %d/%d' % (name, sum(r['success'] for r in runs[name]),
                                                   k + 1) for name in runs))
        return runs, {'tiles_bootstrapped': learner.tile_counts()[1].tolist(),
                      'rank1_updates': learner.stats.rank1_updates,
                      'explore_sim_time_s': robot.world.time,
                      'goal_view': goal,
                      'arms': {arm: {'mode': arms_.MODES[arm],
                                     'tiles_bootstrapped': lr.tile_counts()[1].tolist(),
                                     'rank1_updates': lr.stats.rank1_updates,
                                     'rig_status': arms_.rig_status(lr)}
                               for arm, lr in learners.items()}}
    finally:
        robot.close()


def run(settings=Settings(), results='results', name='servo_benchmark'):
    """Run the benchmark over ``settings.seeds``; write raw runs, JSON and PNG; return the report.

    The raw runs (every run's error per iteration) go to ``<name>_runs.json``
    (large, not committed); :func:`build_report` makes the report from them.
    """
    all_runs, training = {}, {}
    for seed in settings.seeds:
        runs, training[str(seed)] = run_seed(settings, seed)
        for key, value in runs.items():
            all_runs.setdefault(key, []).extend(dict(r, seed=seed) for r in value)
    raw = {'settings': asdict(settings), 'training': training, 'runs': all_runs}
    write_report(results, name + '_runs', raw)
    return publish(raw, results, name)


def publish(raw, results, name):
    """Write ``<name>.json`` and ``<name>.png`` from the raw runs; return the report."""
    report = build_report(raw)
    os.makedirs(results, exist_ok=True)
    if all(k in raw['runs'] for k in list(METHODS) + ['single_step']):
        plot(report, raw['runs'], os.path.join(results, name + '.png'))
    write_report(results, name, report)
    return report


def per_start(runs):
    """Return a run kind's per-start figures as compact, rounded lists."""
    return {'seed': [r['seed'] for r in runs], 'success': [r['success'] for r in runs],
            'iterations': [r['iterations'] for r in runs],
            'stopped': [r['stopped'] for r in runs],
            'start_error_px': [_number(r['errors_px'][0], 3) for r in runs],
            'final_error_px': [_number(r['final_error_px'], 3) for r in runs],
            'translation_mm': [_number(r['translation_mm'], 2) for r in runs],
            'rotation_deg': [_number(r['rotation_deg'], 3) for r in runs]}


def build_report(raw):
    """Return the report (summaries per kind, all seeds and per seed) of the raw runs."""
    settings = raw['settings']
    seeds = list(settings['seeds'])
    runs = {}
    for key, value in raw['runs'].items():
        # Runs without a seed come from seeds in order, ``starts`` each.
        runs[key] = [dict(r, seed=r.get('seed', seeds[k // settings['starts']]))
                     for k, r in enumerate(value)]
    report = {
        'settings': settings,
        'iteration': 'one commanded hand motion executed to the end, then one tracked stereo '
                     'frame on which the image error is checked (same for every method)',
        'goals': {'success_rate': GOAL_SUCCESS, 'iterations_median': GOAL_MEDIAN_ITERATIONS},
        'paper': {'iterations': PAPER_ITERATIONS, 'note': 'Sec. VIII/IX: a single control '
                  'iteration; no success rate or error is reported for the servo'},
        'training': raw['training'],
        'summary': {key: summarise(value) for key, value in runs.items()},
        'summary_per_seed': {str(seed): {key: summarise([r for r in value if r['seed'] == seed])
                                         for key, value in runs.items()} for seed in seeds},
        'per_start': {key: per_start(value) for key, value in runs.items()},
    }
    report['goals']['outliers_success_rate'] = GOAL_OUTLIERS
    report['goals']['issue_10'] = {'success_rate': GOAL_SUCCESS_ALL,
                                   'translation_mm_median': 'no worse than ibvs'}
    if 'ours' in report['summary']:
        # The default learner arm under its arm name (the same runs).
        report['summary'][arms_.DEFAULT] = report['summary']['ours']
        report['aliases'] = {'ours': arms_.DEFAULT}
    report['stop_rule'] = ('servoing.convergence, as the servo node: inlier targets (error '
                           'within outlier_threshold or %g x the median) mean error below '
                           'the tolerance' % OUTLIER_FACTOR)
    met = {}
    ours = report['summary'].get('ours')
    if ours is not None:
        met['success_rate'] = ours['success_rate'] >= GOAL_SUCCESS
        met['iterations_median'] = (ours['iterations_median'] is not None
                                    and ours['iterations_median'] <= GOAL_MEDIAN_ITERATIONS)
    ibvs = report['summary'].get('ibvs')
    for arm in arms_.ARMS:
        entry = report['summary'].get(arm)
        if entry is None or ibvs is None:
            continue
        ours_mm, ibvs_mm = entry['translation_mm_median'], ibvs['translation_mm_median']
        met['%s_success_all' % arm] = entry['success_rate'] >= GOAL_SUCCESS_ALL
        met['%s_pose_error_vs_ibvs' % arm] = bool(ours_mm is not None and ibvs_mm is not None
                                                  and ours_mm <= ibvs_mm)
    for kind in CORRUPTIONS:
        robust = report['summary'].get('%s_cauchy' % kind)
        if robust is not None:
            met['%s_cauchy' % kind] = robust['success_rate'] >= GOAL_OUTLIERS
    report['goals_met'] = met
    return report


#: The methods' names in the figure.
LABELS = {'ours': 'ours (learned)', 'ibvs': 'IBVS (calibrated)',
          'broyden': 'Broyden (uncalibrated)'}


def plot(report, runs, path):
    """Draw the figure: error per iteration, iterations, robust ablation, single step."""
    plt = pyplot()
    figure, axes = plt.subplots(2, 2, figsize=(12, 9))
    _plot_errors(axes[0, 0], report, runs)
    _plot_iterations(axes[0, 1], report, runs)
    _plot_ablation(axes[1, 0], report['summary'])
    _plot_single_step(axes[1, 1], report, runs)
    for axis in axes.ravel():
        axis.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def _plot_errors(axis, report, runs):
    """Draw each method's median image error per iteration, with its 10-90 % band."""
    cap = report['settings']['iterations']
    for name in METHODS:
        table = np.full((len(runs[name]), cap + 1), np.nan)
        for k, r in enumerate(runs[name]):
            e = np.minimum(np.asarray(r['errors_px'], float), 1e4)
            table[k, :len(e)] = e
            table[k, len(e):] = e[-1] if r['success'] else np.nan
        median = np.nanmedian(table, axis=0)
        axis.semilogy(np.arange(cap + 1), median, marker='o', label=LABELS[name])
        axis.fill_between(np.arange(cap + 1), np.nanpercentile(table, 10, axis=0),
                          np.nanpercentile(table, 90, axis=0), alpha=0.15)
    axis.axhline(report['settings']['tolerance'], color='k', linestyle=':', linewidth=1)
    axis.set_xlabel('iteration (commanded motions)')
    axis.set_ylabel('mean image error (px): median, 10-90 %')
    axis.legend()
    axis.set_title('Servo from %d starts' % report['summary']['ours']['runs'])


def _plot_iterations(axis, report, runs):
    """Draw the histograms of the iterations of each method's successful runs."""
    cap = report['settings']['iterations']
    bins = np.arange(-0.5, cap + 1.5)
    for k, name in enumerate(METHODS):
        counts = [r['iterations'] for r in runs[name] if r['success']]
        axis.hist(np.asarray(counts) + 0.25 * (k - 1), bins=bins + 0.25 * (k - 1), width=0.25,
                  label='%s: %.0f %% success' % (LABELS[name],
                                                 100 * report['summary'][name]['success_rate']))
    axis.set_xlabel('iterations to < %.1f px (successful runs)'
                    % report['settings']['tolerance'])
    axis.set_ylabel('starts')
    axis.legend()


def _plot_ablation(axis, summary):
    """Draw the success rates of the corrupted runs: least squares (red) vs robust (green)."""
    names = [k for k in summary if k.startswith(CORRUPTIONS)]
    if names:
        rates = [100 * summary[k]['success_rate'] for k in names]
        axis.bar(range(len(names)), rates,
                 color=['C3' if 'linear' in k else 'C2' for k in names])
        for k, rate in enumerate(rates):
            axis.text(k, rate + 1.0, '%.0f %%' % rate, ha='center')
        axis.set_xticks(range(len(names)))
        axis.set_xticklabels([k.replace('_', '\n', 1).replace('_', ' ') for k in names])
        axis.set_ylabel('success (%)')
        axis.set_ylim(0, 105)
    axis.set_title('One of 5 targets mis-tracked: least squares vs robust')


def _plot_single_step(axis, report, runs):
    """Draw the distributions of the final errors: the paper's single step vs the closed loop."""
    single = np.array([r['final_error_px'] for r in runs['single_step']], float)
    closed = np.array([r['final_error_px'] for r in runs['ours']], float)
    first = np.array([r['errors_px'][1] if len(r['errors_px']) > 1 else r['errors_px'][0]
                      for r in runs['ours']], float)
    for values, label in ((single, 'single step, no limit (paper)'),
                          (first, 'closed loop, after 1 step (limited)'),
                          (closed, 'closed loop, final')):
        values = np.sort(np.minimum(values, 1e4))
        axis.semilogx(values, np.arange(1, len(values) + 1) / len(values), label=label)
    axis.axvline(report['settings']['tolerance'], color='k', linestyle=':', linewidth=1)
    axis.set_xlabel('mean image error (px)')
    axis.set_ylabel('fraction of starts')
    axis.legend()
    axis.set_title("Closed loop vs the paper's single step")


def table(report):
    """Return the summary as markdown table lines."""
    lines = ['| method | success % | iterations median / p90 | final translation / rotation '
             'error (median, successful runs) |', '|---|---|---|---|']

    def text(value, form):
        return '-' if value is None else form % value
    for key, s in report['summary'].items():
        lines.append('| %s | %.0f | %s / %s | %s mm / %s deg |'
                     % (key, 100 * s['success_rate'], text(s['iterations_median'], '%g'),
                        text(s['iterations_p90'], '%g'), text(s['translation_mm_median'], '%.2f'),
                        text(s['rotation_deg_median'], '%.3f')))
    return lines


def main(argv=None):
    """Run the benchmark (or rebuild its report with ``--replot``); print the table and goals."""
    args = _parser().parse_args(argv)
    results = results_folder(args.results, args.quick or bool(args.arms), 'servo_benchmark')
    if args.replot:
        with open(args.replot) as stream:
            report = publish(json.load(stream), results, args.name)
        print('\n'.join(table(report)))
        return
    settings = settings_from(args)
    report = run(settings, results, args.name)
    print('\n'.join(table(report)))
    print('written to %s' % results)
    for line in goal_lines(report, settings):
        print(line)


def _parser():
    """Return the command line's parser."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--starts', type=int, help='start poses per seed (default 50)')
    parser.add_argument('--seeds', type=int, nargs='+', help='training seeds (default 0 1)')
    parser.add_argument('--explore', type=int, help='exploration motions per seed')
    parser.add_argument('--quick', action='store_true',
                        help='a few starts after a short training (for tests, smoke runs)')
    parser.add_argument('--no-ablations', action='store_true')
    parser.add_argument('--learners', nargs='*', choices=arms_.ARMS,
                        help='learner arms beside the default (hybrid, as ours); default rig')
    parser.add_argument('--gain', type=float)
    parser.add_argument('--loss', choices=('linear', 'huber', 'cauchy'),
                        help="our servo's loss on clean starts (default cauchy, the node's)")
    parser.add_argument('--outlier-threshold', type=float,
                        help="the stop rule's outlier threshold (px, default 5, the node's)")
    parser.add_argument('--arms', nargs='+', metavar='ARM',
                        help='run only these arms (e.g. jump_cauchy wrong_id_cauchy; a smoke '
                        'run: no figure, a temporary folder unless --results)')
    parser.add_argument('--results', help='output folder (default results/; a new temporary '
                        'folder for --quick and --arms)')
    parser.add_argument('--name', default='servo_benchmark')
    parser.add_argument('--replot', metavar='RUNS_JSON',
                        help='no runs: rebuild the report and figure from a raw runs file')
    return parser


def settings_from(args):
    """Return the :class:`Settings` of the parsed command line (QUICK's with ``--quick``)."""
    settings = QUICK if args.quick else Settings()
    changes = {'starts': args.starts, 'explore_motions': args.explore, 'gain': args.gain,
               'loss': args.loss, 'seeds': tuple(args.seeds) if args.seeds else None,
               'outlier_threshold': args.outlier_threshold,
               'arms': tuple(args.arms) if args.arms else None,
               'learners': tuple(args.learners) if args.learners is not None else None}
    settings = replace(settings, **{k: v for k, v in changes.items() if v is not None})
    if args.no_ablations:
        settings = replace(settings, ablations=False)
    return settings


def goal_lines(report, settings):
    """Return the lines that say which goals the report met (issues 5, 14 and 10)."""
    lines = []
    ours = report['summary'].get('ours')
    if ours is not None:
        lines.append('goal: >= %.0f %% success (ours %.0f %%: %s), median <= %d iterations '
                     '(ours %s: %s); paper: a single step' % (
                         100 * GOAL_SUCCESS, 100 * ours['success_rate'],
                         'met' if report['goals_met']['success_rate'] else 'NOT met',
                         GOAL_MEDIAN_ITERATIONS, ours['iterations_median'],
                         'met' if report['goals_met']['iterations_median'] else 'NOT met'))
    for kind in CORRUPTIONS:
        robust = report['summary'].get('%s_cauchy' % kind)
        if robust is not None:
            lines.append('goal: %s_cauchy ends converged with the good targets < %g px in >= '
                         '%.0f %% (%.0f %% of %d starts: %s; each of the four < %g px: %.0f %%)'
                         % (kind, settings.tolerance, 100 * GOAL_OUTLIERS,
                            100 * robust['success_rate'], robust['runs'],
                            'met' if report['goals_met']['%s_cauchy' % kind] else 'NOT met',
                            settings.tolerance, 100 * robust['each_within_tolerance_rate']))
    met = report['goals_met']
    for arm in learner_arms(settings):
        if '%s_success_all' % arm in met:
            entry = report['summary'][arm]
            lines.append('goal (issue 10): %s 100 %% success (%.0f %%: %s), final translation '
                         'median no worse than IBVS (%s mm vs %s mm: %s)' % (
                             arm, 100 * entry['success_rate'],
                             'met' if met['%s_success_all' % arm] else 'NOT met',
                             entry['translation_mm_median'],
                             report['summary']['ibvs']['translation_mm_median'],
                             'met' if met['%s_pose_error_vs_ibvs' % arm] else 'NOT met'))
    return lines


if __name__ == '__main__':
    main()
