"""Experiments 3 and 4 of Sec. VIII: Euclidean (Fig. 7) and image-space error (Fig. 8, Table I).

The paper's protocol, reproduced on the simulated WAM: four targets are
tracked from the initial hand pose ``E_1`` (their initial stereo states
``s1_i``). The arm then moves (seeded random motions around the initial pose,
every other one back to it) while the learner learns online from the tracked
features and the forward kinematics. At every frame k whose four states are
tracked, and once the learner has parameters for the four *initial* states
in both cameras:

- the visuomotor function estimates the Euclidean transform between the
  initial and the current states: ``H^ = solve_transform(theta(s1_i), s1_i,
  sk_i)`` (Sec. VI; plain least squares on the predicted image error),
  an estimate of ``H = ^{Sk}E_{S1} = inv(E_k) E_1`` from the forward kinematics;
- Fig. 7: translation error ``|t^ - t|`` per component and orientation error
  ``1/2 sum_i r^_i x r_i`` (``geometry.orientation_error``);
- Fig. 8 / Table I: the estimated transform is reprojected through the same
  visuomotor function, ``sk^_i = predict(theta(s1_i), H^, s1_i)``, and the
  predicted variations ``Delta_e = sk^_i - s1_i`` are compared with the
  measured ones ``Delta = sk_i - s1_i``; Table I is the mean absolute
  ``Delta - Delta_e`` per coordinate (Lx, Ly, Rx, Ry). The paper plots one
  target and reports that target's means; we report target 0 and all four.

Beside the paper's figures we measure, on the same frames:

- ``fk_prediction``: the learner's prediction of the current states from
  the *true* motion, ``sk_i - learner.predict(s1_i, H)`` (Eq. 12 with the
  parameters for the tile arms, the rig model's exact prediction through its
  lens model for the rig arms): what the servo relies on. Table I's figure
  can be small while this is not, since H^ is fitted to the very image
  variations it is compared with (16 equations, 6 unknowns); the figure
  ``true_motion_prediction.png`` plots it per arm, beside Table I's figure
  and the oracle's floor, so that Table I does not flatter the model.
- ``oracle``: the exact parameters of the initial states (from the camera
  matrices, ``parameters_from_camera``) with the tracked states: the floor
  set by tracking alone.
- ``truth``: exact parameters with noise-free states (projections of the
  targets' centres): checks the protocol itself (H^ = H, zero error).
- ``tracking``: tracked minus noise-free states. The simulation's default
  pixel noise is ``CameraSpec.noise_std = 0`` grey levels (no added noise);
  what remains is the tracker's error on the rendered images (pixel
  sampling, the ellipse bias of a sphere's image), reported per coordinate.

Estimators, on the same frames of the same seeds: the four arms of
``arms`` (``paper``, ``tiles``, ``rig``, ``hybrid``), the core's defaults,
i.e. the paper's 32 px tiles and 32 tilings (``--tile-width`` /
``--tilings`` change every arm's tiles). The reports also carry ``ours``, a
copy of the default arm's (``hybrid``) figures, under the name the earlier
reports used for the package's learner.

The camera runs at 10 Hz of simulated time (the paper's is 30 Hz): at 30 Hz
the extra frames lie along the same motions (the learner queues states only
12 px apart) and triple the cost per motion. Motions: ``SimulatedRobot``'s
seeded random goals, up to 0.3 rad and 10 cm, that keep the four targets
20 px inside both images.

Statistics: every figure is computed per seed; the report gives the median
over seeds and the spread (min, max). The "settled" window is the second
half of the frames with an estimate (the paper's Fig. 8 drops after ~500
frames; its Table I is the mean over the plot).

Usage::

    python -m visuomotor_ros.experiments.accuracy [--seeds 0 1 2] [--motions 300]
    python -m visuomotor_ros.experiments.accuracy --quick      # small run for tests

Writes ``results/euclidean_error.{json,png}`` and ``results/image_error.{json,png}``.
"""

import argparse
import itertools
import os

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.learner import VisuomotorLearner
from visuomotor_ros.core.solver import solve_transform
from visuomotor_ros.experiments import arms as arms_
from visuomotor_ros.experiments.harness import (Progress, pyplot, results_folder, SimulatedRobot,
                                                write_report)

TARGETS = (0, 1, 2, 3)
COORDINATES = ('Lx', 'Ly', 'Rx', 'Ry')
PAPER_TABLE_I = (0.3579, 0.3745, 0.7356, 0.5094)
#: Goal of issue 10: Table I <= 0.1 px per coordinate (the default arm, four targets).
GOAL_PX = 0.1
LEARNED = arms_.ARMS
#: The name earlier reports gave the package's learner: now the default arm.
OURS = 'ours'
REFERENCES = ('oracle', 'truth')
WINDOW = 50  # frames of the running medians in the Fig. 7 plot


def learner_configs(image_size, tile_width=None, tilings=None):
    """Return the arms' learner configurations, by name (``arms``), with the experiment's tiles.

    ``tile_width`` (px, all 4 coordinates) and ``tilings`` default to the
    core's (the paper's 32 px and 32 tilings).
    """
    options = {'image_size': tuple(image_size), 'capacity': 8192}
    if tile_width is not None:
        options['tile_widths'] = (float(tile_width),) * 4
    if tilings is not None:
        options['tilings'] = int(tilings)
    return {arm: arms_.arm_config(arm, **options) for arm in LEARNED}


def measure(thetas, initial, current, H_true, predicted=None):
    """Return one frame's errors for the parameters ``thetas`` (n, 2, 36) of the initial states.

    ``initial``, ``current`` (n, 4) are the stereo states at ``E_1`` and ``E_k``,
    ``H_true = inv(E_k) E_1``; ``predicted`` (n, 4), optional, the learner's
    own prediction of ``current`` from the true motion (default: Eq. 12 with
    ``thetas``). Returns a dict: ``translation`` |t^ - t| (3,) m,
    ``orientation`` 1/2 sum r^_i x r_i (3,) rad, ``image`` Delta - Delta_e
    (n, 4) px (the reprojected estimate), ``fk_prediction`` (n, 4) px (the
    prediction from the true motion), ``residual`` (the solver's RMS, px);
    or None when the solver refuses the configuration.
    """
    try:
        H, residual = solve_transform(thetas, initial, current)
    except ValueError:
        return None
    return {'translation': np.abs(H[:3, 3] - H_true[:3, 3]),
            'orientation': geometry.orientation_error(H[:3, :3], H_true[:3, :3]),
            'image': current - reproject(thetas, H, initial),
            'fk_prediction': current - (reproject(thetas, H_true, initial)
                                        if predicted is None else predicted),
            'residual': residual}


def reproject(thetas, H, initial):
    """Return the stereo states (n, 4) that the parameters predict after motion ``H``.

    A camera's point is NaN where the parameters put it behind the camera
    (Eq. 12's denominators of opposite signs: an impossible prediction).
    """
    out = np.full(initial.shape, np.nan)
    for i, (theta, s) in enumerate(zip(thetas, initial)):
        for c in range(2):
            try:
                out[i, 2 * c:2 * c + 2] = visuomotor.predict(theta[c], H, s[2 * c:2 * c + 2])
            except ValueError:
                pass
    return out


def exact_parameters(robot, pose):
    """Return exact parameters (n, 2, 36) and noise-free states (n, 4) of TARGETS at ``pose``."""
    return (np.array([robot.true_parameters(t, pose) for t in TARGETS]),
            np.array([robot.true_state(t, pose) for t in TARGETS]))


def motions(robot, count):
    """Yield ``(motion index, frame)``: ``count`` motions, every other one back home."""
    for k in range(count):
        if k % 2 == 0:
            frames = robot.move(robot.home)
        else:
            frames = robot.explore(1, home_every=0, visible=TARGETS)
        for frame in frames:
            yield k, frame


def run_seed(seed, n_motions, rate=10.0, noise_std=0.0, progress=True, tile_width=None,
             tilings=None, arms=LEARNED):
    """Run the protocol on one seed; return the per-frame records of every estimator.

    ``arms`` (default all of :data:`LEARNED`) are the learner arms run.
    """
    robot = SimulatedRobot(seed=seed, noise_std=noise_std, rate=rate)
    try:
        first = robot.frame()
        missing = [t for t in TARGETS if t not in first.features]
        if missing:
            raise RuntimeError('targets %s not tracked at the initial pose' % missing)
        E1 = first.pose
        initial = np.array([first.features[t] for t in TARGETS], dtype=float)
        exact, initial_true = exact_parameters(robot, E1)
        learners = {name: VisuomotorLearner(config)
                    for name, config in learner_configs(robot.world.image_size, tile_width,
                                                        tilings).items()
                    if name in arms_.check_arms(arms)}
        records = []
        last = None
        report = Progress('accuracy seed %d' % seed, n_motions) if progress else None
        for k, frame in itertools.chain([(0, first)], motions(robot, n_motions)):
            tracked = {t: frame.features[t] for t in TARGETS if t in frame.features}
            for learner in learners.values():
                learner.observe(tracked, frame.pose)
            record = {'frame': len(records), 'time': frame.time, 'tracked': len(tracked)}
            records.append(record)
            if len(tracked) < len(TARGETS):
                continue
            current = np.array([tracked[t] for t in TARGETS], dtype=float)
            H_true = geometry.invert_transform(frame.pose) @ E1
            current_true = np.array([robot.true_state(t) for t in TARGETS])
            record['motion'] = {'translation': float(np.linalg.norm(H_true[:3, 3])),
                                'rotation': float(geometry.rotation_angle(H_true[:3, :3])),
                                'image': float(np.abs(current - initial).mean())}
            record['tracking'] = current - current_true
            record['oracle'] = measure(exact, initial, current, H_true)
            record['truth'] = measure(exact, initial_true, current_true, H_true)
            for name, learner in learners.items():
                thetas = np.array([arms_.parameters(learner, s) for s in initial])
                if not np.isnan(thetas).any():
                    predicted = np.array([arms_.predict(learner, s, H_true) for s in initial])
                    record[name] = measure(thetas, initial, current, H_true, predicted)
            if report is not None and k != last:
                last = k
                report(k + 1, 'frame %d, %s' % (len(records), _status(record)))
        return {'seed': seed, 'tile_width': tile_width, 'tilings': tilings,
                'initial_states': initial, 'initial_true': initial_true,
                'records': records,
                'rank1_updates': {n: int(lr.stats.rank1_updates) for n, lr in learners.items()}}
    finally:
        robot.close()


def _status(record):
    parts = []
    for name in LEARNED:
        m = record.get(name)
        error = 'n/a' if m is None else '%.3f px' % np.abs(m['image']).mean()
        parts.append('%s %s' % (name, error))
    return ', '.join(parts)


def summarise(records, name):
    """Return one estimator's figures over its frames (all, and the settled second half)."""
    frames = [r for r in records if r.get(name) is not None]
    if not frames:
        return {'frames': 0}
    out = {'frames': len(frames), 'first_frame': int(frames[0]['frame'])}
    for window, part in (('all', frames), ('settled', frames[len(frames) // 2:])):
        image = np.abs(np.array([r[name]['image'] for r in part]))           # (f, n, 4)
        fk = np.abs(np.array([r[name]['fk_prediction'] for r in part]))
        impossible = float(np.mean(np.isnan(fk).any(axis=(1, 2))))
        translation = np.array([r[name]['translation'] for r in part])       # (f, 3)
        orientation = np.abs(np.array([r[name]['orientation'] for r in part]))
        motion = np.array([r['motion']['translation'] for r in part])
        rotation = np.array([r['motion']['rotation'] for r in part])
        moving = motion >= 0.01
        relative = (np.linalg.norm(translation[moving], axis=1) / motion[moving]
                    if moving.any() else np.array([np.nan]))
        out[window] = {
            'frames': len(part),
            'table_I_target0_px': np.nanmean(image[:, 0], axis=0),
            'table_I_all_targets_px': np.nanmean(image, axis=(0, 1)),
            'fk_prediction_mae_px': np.nanmean(fk, axis=(0, 1)),
            'fk_prediction_impossible_frames': impossible,
            'translation_mae_mm': 1e3 * translation.mean(axis=0),
            'translation_error_norm_median_mm': 1e3 * float(np.median(
                np.linalg.norm(translation, axis=1))),
            'translation_error_over_motion_median': float(np.median(relative)),
            'orientation_mae_deg': np.degrees(orientation.mean(axis=0)),
            'orientation_error_norm_median_deg': float(np.degrees(np.median(
                np.linalg.norm(orientation, axis=1)))),
            'motion_translation_median_mm': 1e3 * float(np.median(motion)),
            'motion_rotation_median_deg': float(np.degrees(np.median(rotation))),
            'solver_residual_median_px': float(np.median([r[name]['residual'] for r in part])),
        }
    return out


def tracking_summary(records):
    """Return the tracker's mean absolute and largest error per coordinate (px)."""
    errors = np.abs(np.array([r['tracking'] for r in records if 'tracking' in r]))
    return {'mae_px': errors.mean(axis=(0, 1)), 'max_px': errors.max(axis=(0, 1))}


def across_seeds(values):
    """Return the median and spread (min, max) over seeds of per-seed figures (same shapes)."""
    values = np.array(values, dtype=float)
    return {'median': np.median(values, axis=0), 'min': values.min(axis=0),
            'max': values.max(axis=0)}


def aggregate(runs, names):
    """Return, per estimator and window, every figure's median and spread over the seeds."""
    out = {}
    for name in names:
        per_seed = [summarise(run['records'], name) for run in runs]
        if any(s['frames'] == 0 for s in per_seed):
            out[name] = {'frames': [s['frames'] for s in per_seed], 'complete': False}
            continue
        entry = {'complete': True, 'frames': [s['frames'] for s in per_seed],
                 'first_frame': across_seeds([s['first_frame'] for s in per_seed])}
        for window in ('all', 'settled'):
            entry[window] = {key: across_seeds([s[window][key] for s in per_seed])
                             for key in per_seed[0][window]}
        out[name] = entry
    return out


def goal_check(summary, window='all', arm=arms_.DEFAULT):
    """Return whether Table I (all four targets, median over seeds) is <= GOAL_PX everywhere."""
    entry = summary.get(arm, {})
    if not entry.get('complete'):
        return False
    return bool(np.all(entry[window]['table_I_all_targets_px']['median'] <= GOAL_PX))


def _series(records, name, key):
    frames = [r for r in records if r.get(name) is not None]
    return (np.array([r['frame'] for r in frames]),
            np.array([r[name][key] for r in frames]))


def rolling_median(values, window=None):
    """Return the median of each value and the ``window - 1`` before it (fewer at the start)."""
    window = WINDOW if window is None else window
    values = np.asarray(values, dtype=float)
    return np.array([np.median(values[max(0, k - window + 1):k + 1])
                     for k in range(len(values))])


def plot_euclidean(run, path):
    """Fig. 7: |t^ - t| and 1/2 sum r^ x r over frames (one seed), with the paper's estimator."""
    plt = pyplot()
    figure, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    arm = arms_.DEFAULT
    frame, translation = _series(run['records'], arm, 'translation')
    _, orientation = _series(run['records'], arm, 'orientation')
    for i, axis_name in enumerate('xyz'):
        axes[0].plot(frame, 1e3 * translation[:, i], linewidth=0.8, label='t' + axis_name)
        axes[1].plot(frame, np.degrees(orientation[:, i]), linewidth=0.8,
                     label='w' + axis_name)
    axes[0].set_ylabel('|t^ - t| (mm)')
    axes[1].set_ylabel('1/2 sum r^ x r (deg)')
    moved = [r for r in run['records'] if 'motion' in r]
    axes[2].semilogy([r['frame'] for r in moved],
                     rolling_median([1e3 * r['motion']['translation'] for r in moved]),
                     color='0.6', linewidth=1, label='|t| of the motion')
    for name, style in (('hybrid', '-'), ('rig', '-.'), ('tiles', '--'), ('paper', '--'),
                        ('oracle', ':')):
        f, t = _series(run['records'], name, 'translation')
        if len(f):
            axes[2].semilogy(f, rolling_median(1e3 * np.linalg.norm(t, axis=1)), style,
                             linewidth=1, label='|t^ - t| %s' % name)
    axes[2].set_ylabel('median over %d frames (mm)' % WINDOW)
    axes[2].set_ylim(0.1, 300.0)
    axes[2].set_xlabel('frame')
    axes[0].set_title('Euclidean error, visuomotor function vs forward kinematics '
                      '(Fig. 7; seed %d, %s)' % (run['seed'], arm))
    for axis in axes:
        axis.grid(True, alpha=0.3)
        axis.legend(fontsize=7, loc='upper right')
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def plot_image(run, summary, path):
    """Fig. 8 (target 0, one seed) and Table I (median over seeds) beside the paper's values."""
    plt = pyplot()
    figure, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=False,
                                gridspec_kw={'height_ratios': [1, 1, 1, 1, 1.1]})
    frame, image = _series(run['records'], arms_.DEFAULT, 'image')
    for i, coordinate in enumerate(COORDINATES):
        axes[i].plot(frame, image[:, 0, i], linewidth=0.7)
        axes[i].set_ylabel('D%s - D%s_e (px)' % (coordinate, coordinate), fontsize=8)
        axes[i].grid(True, alpha=0.3)
    axes[0].set_title('Reprojected transform vs measured variation, target 0 '
                      '(Fig. 8; seed %d, %s)' % (run['seed'], arms_.DEFAULT))
    axes[3].set_xlabel('frame')
    rows, labels = [['%.4f' % v for v in PAPER_TABLE_I]], ['paper (one target)']
    for name in LEARNED + ('oracle',):
        entry = summary.get(name, {})
        if not entry.get('complete'):
            continue
        for key, label in (('table_I_target0_px', 'target 0'),
                           ('table_I_all_targets_px', '4 targets')):
            stats = entry['all'][key]
            spread = zip(stats['median'], stats['min'], stats['max'])
            rows.append(['%.3f [%.3f, %.3f]' % v for v in spread])
            labels.append('%s, %s' % (name, label))
    axes[4].axis('off')
    table = axes[4].table(cellText=rows, rowLabels=labels, loc='center',
                          colLabels=['|DLx-DLx_e|', '|DLy-DLy_e|', '|DRx-DRx_e|',
                                     '|DRy-DRy_e|'])
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    axes[4].set_title('Table I: mean absolute error (px), median [min, max] over seeds',
                      fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def plot_true_motion(runs, summary, path):
    """Plot the learner's prediction of the true motion per arm (seed 0) beside Table I's figure.

    Top: seed 0's running median over frames of the mean absolute
    ``fk_prediction`` (4 targets, 4 coordinates) per arm, solid, and of
    Table I's reprojection error, dashed, with the oracle's (exact parameters,
    tracked states) true-motion error as the floor. Bottom: each arm's
    median over seeds of both, over all frames with an estimate.
    """
    plt = pyplot()
    figure, axes = plt.subplots(2, 1, figsize=(9, 8), gridspec_kw={'height_ratios': [2, 1]})
    run = runs[0]
    for name in LEARNED + ('oracle',):
        colour = arms_.COLOURS.get(name, 'k')
        frame, fk = _series(run['records'], name, 'fk_prediction')
        if not len(frame):
            continue
        axes[0].semilogy(frame, rolling_median(np.nanmean(np.abs(fk), axis=(1, 2))),
                         color=colour, linestyle=':' if name == 'oracle' else '-',
                         linewidth=1, label='%s: true-motion prediction' % name)
        if name != 'oracle':
            _, image = _series(run['records'], name, 'image')
            axes[0].semilogy(frame, rolling_median(np.abs(image).mean(axis=(1, 2))),
                             color=colour, linestyle='--', linewidth=0.8,
                             label='%s: Table I reprojection' % name)
    axes[0].axhline(GOAL_PX, color='grey', linestyle=':', linewidth=1)
    axes[0].set_ylim(bottom=1e-3)   # the first frames hardly move: no error to show
    axes[0].set_xlabel('frame')
    axes[0].set_ylabel('MAE, 4 targets (px), median over %d frames' % WINDOW)
    axes[0].set_title('Prediction of the true (FK) motion vs the reprojection of Table I '
                      '(seed %d)' % run['seed'], fontsize=10)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].grid(True, alpha=0.3)
    names = [n for n in LEARNED + ('oracle',) if summary.get(n, {}).get('complete')]
    x = np.arange(len(names))
    for offset, key, label in ((-0.2, 'fk_prediction_mae_px', 'true-motion prediction'),
                               (0.2, 'table_I_all_targets_px', 'Table I reprojection')):
        values = [float(np.mean(summary[n]['all'][key]['median'])) for n in names]
        axes[1].bar(x + offset, values, width=0.4, label=label)
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(names)
    axes[1].set_yscale('log')
    axes[1].set_ylabel('MAE (px), median over seeds')
    axes[1].legend(fontsize=8)
    axes[1].grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def compact(run, name=arms_.DEFAULT, points=500):
    """Return about ``points`` frames of one run's series for the JSON (rounded, one estimator)."""
    frames = [r for r in run['records'] if r.get(name) is not None]
    out = []
    for r in frames[::max(1, len(frames) // points)]:
        m = r[name]
        out.append({'frame': r['frame'],
                    'translation_mm': np.round(1e3 * m['translation'], 3),
                    'orientation_deg': np.round(np.degrees(m['orientation']), 3),
                    'image_target0_px': np.round(m['image'][0], 3),
                    'motion_mm': round(1e3 * r['motion']['translation'], 2)})
    return out


def run(seeds=(0, 1, 2), n_motions=300, rate=10.0, noise_std=0.0, results='results',
        progress=True, tile_width=None, tilings=None, arms=LEARNED):
    """Run both experiments on every seed; write the JSON and PNG files; return both reports."""
    runs = [run_seed(seed, n_motions, rate, noise_std, progress, tile_width, tilings, arms)
            for seed in seeds]
    return finish(runs, n_motions, rate, noise_std, results)


def finish(runs, n_motions, rate, noise_std, results):
    """Summarise the runs of :func:`run_seed`; write JSON and PNG files; return both reports."""
    seeds = [r['seed'] for r in runs]
    summary = aggregate(runs, LEARNED + REFERENCES)
    setup = {'seeds': list(seeds), 'motions': n_motions, 'rate_hz': rate,
             'noise_std_grey_levels': noise_std, 'targets': list(TARGETS),
             'learners': {name: arms_.describe_config(config) for name, config in
                          learner_configs((640, 480), runs[0].get('tile_width'),
                                          runs[0].get('tilings')).items()},
             'aliases': {OURS: arms_.DEFAULT},
             'tracking_error_per_seed': [tracking_summary(r['records']) for r in runs],
             'rank1_updates_per_seed': [r['rank1_updates'] for r in runs]}
    keys_euclid = ('translation_mae_mm', 'translation_error_norm_median_mm',
                   'translation_error_over_motion_median', 'orientation_mae_deg',
                   'orientation_error_norm_median_deg', 'motion_translation_median_mm',
                   'motion_rotation_median_deg', 'solver_residual_median_px')
    keys_image = ('table_I_target0_px', 'table_I_all_targets_px', 'fk_prediction_mae_px',
                  'fk_prediction_impossible_frames')

    def part(keys):
        out = {}
        for name, entry in summary.items():
            if not entry.get('complete'):
                out[name] = entry
                continue
            out[name] = {'frames': entry['frames'], 'first_frame': entry['first_frame']}
            for window in ('all', 'settled'):
                out[name][window] = {k: entry[window][k] for k in keys}
        out[OURS] = out[arms_.DEFAULT]
        return out

    euclidean = dict(setup, experiment='Fig. 7: Euclidean error', summary=part(keys_euclid),
                     paper='Fig. 7 (plots only, no numbers in the text)',
                     series_seed0_every_few_frames=compact(runs[0]))
    image = dict(setup, experiment='Fig. 8 / Table I: image-space error',
                 summary=part(keys_image), paper_table_I_px=PAPER_TABLE_I, goal_px=GOAL_PX,
                 goal_met_all=goal_check(summary, 'all'),
                 goal_met_settled=goal_check(summary, 'settled'))
    os.makedirs(results, exist_ok=True)
    if summary[arms_.DEFAULT].get('complete'):
        plot_euclidean(runs[0], os.path.join(results, 'euclidean_error.png'))
        plot_image(runs[0], summary, os.path.join(results, 'image_error.png'))
    plot_true_motion(runs, summary, os.path.join(results, 'true_motion_prediction.png'))
    write_report(results, 'euclidean_error', euclidean)
    write_report(results, 'image_error', image)
    return euclidean, image


def _fmt(stats):
    return ', '.join('%.3f [%.3f, %.3f]' % v for v in zip(
        np.atleast_1d(stats['median']), np.atleast_1d(stats['min']), np.atleast_1d(stats['max'])))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    parser.add_argument('--motions', type=int, default=300)
    parser.add_argument('--rate', type=float, default=10.0, help='camera rate (Hz)')
    parser.add_argument('--noise-std', type=float, default=0.0,
                        help='pixel noise of the rendered images (grey levels)')
    parser.add_argument('--results', help='output folder (default results/; --quick: a new '
                        'temporary folder)')
    parser.add_argument('--tile-width', type=float,
                        help="px, all 4 coordinates (default: the core's, 32)")
    parser.add_argument('--tilings', type=int, help="default: the core's, 32")
    parser.add_argument('--arms', nargs='+', default=list(LEARNED), choices=LEARNED,
                        help='learner arms to run (default all; the others are reported '
                        'as not run)')
    parser.add_argument('--quick', action='store_true',
                        help='one seed, 40 motions: a smoke run (tests)')
    args = parser.parse_args(argv)
    seeds, count = (args.seeds[:1], 40) if args.quick else (args.seeds, args.motions)
    args.results = results_folder(args.results, args.quick, 'accuracy')
    euclidean, image = run(seeds, count, args.rate, args.noise_std, args.results,
                           tile_width=args.tile_width, tilings=args.tilings, arms=args.arms)
    print_summary(euclidean, image, seeds)


def print_summary(euclidean, image, seeds):
    """Print Table I and the Fig. 7 figures, paper beside ours."""
    print('Table I (mean |D - D_e| px, Lx Ly Rx Ry; median [min, max] over seeds %s)' % seeds)
    print('  paper (one target): %s' % ', '.join('%.4f' % v for v in PAPER_TABLE_I))
    for name, entry in image['summary'].items():
        if not entry.get('frames') or 'all' not in entry:
            print('  %s: no estimate on some seed (frames %s)' % (name, entry.get('frames')))
            continue
        for window in ('all', 'settled'):
            for key, label in (('table_I_target0_px', 'target 0'),
                               ('table_I_all_targets_px', '4 targets'),
                               ('fk_prediction_mae_px', 'FK prediction')):
                print('  %-6s %-7s %-13s %s' % (name, window, label, _fmt(entry[window][key])))
    for name, entry in euclidean['summary'].items():
        if 'all' not in entry:
            continue
        e = entry['all']
        print('Fig. 7 %-6s |t^-t| %s mm, |w| %s deg, |t^-t|/|t| %s' % (
            name, _fmt(e['translation_mae_mm']), _fmt(e['orientation_mae_deg']),
            _fmt(e['translation_error_over_motion_median'])))
    for seed, tracking in zip(seeds, image['tracking_error_per_seed']):
        print('tracking error seed %d (noise_std %g grey levels): MAE %s px, max %s px' % (
            seed, image['noise_std_grey_levels'],
            ', '.join('%.3f' % v for v in tracking['mae_px']),
            ', '.join('%.3f' % v for v in tracking['max_px'])))
    print('goal (Table I <= %.2f px on every coordinate, 4 targets): all frames %s, settled %s'
          % (GOAL_PX, image['goal_met_all'], image['goal_met_settled']))


if __name__ == '__main__':
    main()
