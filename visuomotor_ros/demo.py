"""Core-only demo: learn the visuomotor function of a synthetic stereo rig, then servo.

Runs without ROS or pybullet: a projective stereo rig on the WAM's hand
(``visuomotor_ros.synthetic``) explores around a home pose with 0.25 px pixel
noise, the learner (default settings) learns online, and every ``--every``
frames the demo prints the learning curve: held-out prediction error from the
home state and the error of the Euclidean transform recovered by Sec. VI. It
ends by servoing from a displaced pose back to the home view (closed loop).

Writes ``results/core_demo.json`` and ``results/core_demo_learning_curve.png``.
Usage: ``python -m visuomotor_ros.demo [--frames N] [--every N] [--seed S]``.
"""

import argparse
import json
import os
import time

import numpy as np

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, solver
from visuomotor_ros.core.learner import VisuomotorLearner


def servo(learner, rig, E_home, targets, rng, iterations=10, tolerance=1.0):
    """Servo from a displaced pose back to the home view by repeated Sec. VI solves.

    The displaced pose (up to 10 deg and 7 cm away) is drawn until every target
    has learned parameters there: the learner knows only the states it has
    seen. Each iteration moves the hand by ``E inv(H)`` and measures again.
    """
    goal = {i: s for i, s in enumerate(rig.project(E_home, targets)[0])}
    for _ in range(200):
        E = E_home @ geometry.random_transform(rng, np.radians(10.0), 0.07)
        current = rig.observe(E, targets, rng)
        if len(current) == len(targets) and all(
                np.isfinite(learner.parameters(current[i])).all() for i in current):
            break
    else:
        return {'error': 'no displaced pose with learned parameters for every target'}
    start = E.copy()
    history = []
    for _ in range(iterations):
        ids = sorted(set(current) & set(goal))
        error_px = float(np.mean([np.abs(current[i] - goal[i]).mean() for i in ids]))
        history.append(error_px)
        if error_px < tolerance:
            break
        thetas = np.stack([learner.parameters(current[i]) for i in ids])
        if len(ids) < 3 or not np.isfinite(thetas).all():
            break
        H, _ = solver.solve_transform(thetas, np.stack([current[i] for i in ids]),
                                      np.stack([goal[i] for i in ids]))
        E = E @ geometry.invert_transform(H)
        current = rig.observe(E, targets, rng)
    error = geometry.invert_transform(E_home) @ E
    return {'start_translation_m': float(np.linalg.norm(
                (geometry.invert_transform(E_home) @ start)[:3, 3])),
            'image_error_px_per_iteration': history,
            'translation_error_m': float(np.linalg.norm(error[:3, 3])),
            'rotation_error_deg': float(np.degrees(geometry.rotation_angle(error[:3, :3])))}


def plot(curve, path):
    """Write the learning curve as a PNG."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    updates = [row['rank1_updates'] for row in curve]
    error = np.array([row['prediction_mae_px'] for row in curve])
    figure, axis = plt.subplots(figsize=(7, 4))
    for k, name in enumerate(('Lx', 'Ly', 'Rx', 'Ry')):
        axis.plot(updates, error[:, k], marker='o', label=name)
    axis.set_yscale('log')
    axis.set_xlabel('rank-1 updates')
    axis.set_ylabel('held-out prediction MAE (px)')
    axis.set_title('Learning the visuomotor function (synthetic rig, 0.25 px noise)')
    axis.grid(True, which='both', alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description='Core-only visuomotor demo (synthetic rig).')
    parser.add_argument('--frames', type=int, default=400)
    parser.add_argument('--every', type=int, default=50)
    parser.add_argument('--seed', type=int, default=3)
    parser.add_argument('--results', default='results')
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    home, _ = rig.project(E_home, targets)
    tests = synthetic.held_out_motions(np.random.default_rng(args.seed + 1), rig, E_home,
                                       targets, 50)
    learner = VisuomotorLearner(capacity=16384)
    curve, updates, start = [], 0, time.time()
    print('frames  rank-1 updates  tiles  prediction MAE Lx/Ly/Rx/Ry (px)')
    for k, E in enumerate(synthetic.explore_poses(rng, E_home, args.frames)):
        updates += learner.observe(rig.observe(E, targets, rng), E)
        if (k + 1) % args.every == 0 or k + 1 == args.frames:
            error, _ = synthetic.prediction_error(learner, home, tests)
            curve.append({'frames': k + 1, 'rank1_updates': int(updates),
                          'tiles': len(learner.store),
                          'prediction_mae_px': [float(e) for e in error]})
            print('%6d  %14d  %5d  %s' % (k + 1, updates, len(learner.store),
                                          ' '.join('%.3f' % e for e in error)), flush=True)
    result = servo(learner, rig, E_home, targets, rng)
    if 'error' in result:
        print('servo: %s' % result['error'])
    else:
        print('servo from %.1f cm away: image error per iteration %s px; final pose error '
              '%.2f mm / %.3f deg' % (100 * result['start_translation_m'],
                                      ' '.join('%.2f' % e for e in
                                               result['image_error_px_per_iteration']),
                                      1e3 * result['translation_error_m'],
                                      result['rotation_error_deg']))
    os.makedirs(args.results, exist_ok=True)
    report = {'frames': args.frames, 'seed': args.seed, 'noise_px': 0.25,
              'seconds': time.time() - start, 'curve': curve, 'servo': result,
              'config': learner.config.__dict__}
    with open(os.path.join(args.results, 'core_demo.json'), 'w') as stream:
        json.dump(report, stream, indent=2, default=list)
    plot(curve, os.path.join(args.results, 'core_demo_learning_curve.png'))
    print('wrote %s/core_demo.json and core_demo_learning_curve.png' % args.results)


if __name__ == '__main__':
    main()
