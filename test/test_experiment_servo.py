"""The servo benchmark on the simulated WAM: our servo converges; robust beats least squares.

One short exploration trains the default (hybrid) learner (tracked features and forward
kinematics only, as in ``servo_benchmark``); it is frozen and then servos from
a few seeded start poses drawn like the benchmark's (up to 10 cm and 15 deg
from the taught pose). The starts' seed differs from the benchmark's, and the
assertions leave margins measured over other seeds, so they do not hold for
one lucky draw only.
"""

from dataclasses import replace

import numpy as np
import pytest

from visuomotor_ros.experiments import arms
from visuomotor_ros.experiments import servo_benchmark as bench
from visuomotor_ros.experiments.harness import SimulatedRobot
from visuomotor_ros.nodes.servo import ServoParams
from visuomotor_ros.servoing import convergence

SETTINGS = replace(bench.QUICK, explore_motions=150, learners=())
STARTS = 3


@pytest.fixture(scope='module')
def trained():
    """Yield the robot at home, the frozen learner, the goal view and seeded start poses."""
    robot = SimulatedRobot(seed=3, rate=SETTINGS.camera_rate)
    try:
        learners = bench.train(robot, SETTINGS, seed=3)
        assert sorted(learners) == sorted(bench.learner_arms(SETTINGS))
        learner = learners[arms.DEFAULT]
        home = bench.go_to(robot, robot.home)
        goal = {i: np.asarray(home.features[i], float) for i in bench.TARGETS}
        starts = bench.draw_starts(robot, STARTS, np.random.default_rng(2024), SETTINGS)
        yield robot, learner, goal, starts
    finally:
        robot.close()


def test_our_servo_converges_from_every_start(trained):
    robot, learner, goal, starts = trained
    for start in starts:
        run = bench.servo(robot, bench.Ours(learner, SETTINGS), start, goal, robot.home,
                          SETTINGS)
        errors = run['errors_px']
        assert errors[0] > 5.0, 'the start must be away from the goal view'
        assert run['success'], run
        assert run['final_error_px'] < SETTINGS.tolerance
        assert run['iterations'] <= 5, run
        # The image match is the taught pose, up to the depth a < 1 px error leaves
        # open (~5 mm of depth per pixel of disparity at 0.5 m; 0.6 px gave 11 mm).
        assert run['translation_mm'] < 30.0 and run['rotation_deg'] < 2.0, run


def jumped(starts, seed=7):
    """Yield (start, target, corrupt): each start with one seeded target jumping 20 px."""
    rng = np.random.default_rng(seed)
    for start in starts:
        target = int(rng.choice(bench.TARGETS))
        angle = rng.uniform(0.0, 2.0 * np.pi)
        yield start, target, bench.corruptor('jump', target,
                                             np.array([np.cos(angle), np.sin(angle)]),
                                             SETTINGS.jump_px)


def test_robust_solve_beats_least_squares_with_a_20px_outlier(trained, monkeypatch):
    """With the outlier in the solve, Cauchy converges on the four good targets; LS does not.

    With five targets a 20 px jump of one of them is largely explained by a
    hand motion, so Huber's bounded influence still leaves ~2 px on the good
    targets (the benchmark reports it); the redescending loss rejects it. The
    learner's mis-track check (``core.consistency``) is switched off here, so
    that the loss alone has to reject the jump.
    """
    robot, learner, goal, starts = trained
    monkeypatch.setattr(bench, 'mistracked_targets',
                        lambda learner, ids, states, pose: np.zeros(len(ids), dtype=bool))
    for start, target, corrupt in jumped(starts):
        runs = {loss: bench.servo(robot, bench.Ours(learner, SETTINGS, loss=loss), start, goal,
                                  robot.home, SETTINGS, corrupt=corrupt, outlier=target)
                for loss in ('linear', 'cauchy')}
        # The four correctly tracked targets reach the goal view, and the node's stop rule
        # (servoing.convergence) says so, the mis-tracked target reported as the outlier.
        assert runs['cauchy']['success'], runs['cauchy']
        assert runs['cauchy']['stopped'] == 'converged'
        assert runs['cauchy']['outliers_reported'] == [target], runs['cauchy']
        # Least squares spreads the 20 px over all targets and stays off (1.6-2.8 px measured).
        assert not runs['linear']['success'], runs['linear']
        assert runs['linear']['final_error_px'] > runs['cauchy']['final_error_px'] + 0.5


def test_a_mistracked_target_is_left_out_as_the_node_does(trained):
    """As the learner node rates it (confidence 0), the jumped target is out of every solve."""
    robot, learner, goal, starts = trained
    for start, target, corrupt in jumped(starts):
        for loss in ('linear', 'cauchy'):
            run = bench.servo(robot, bench.Ours(learner, SETTINGS, loss=loss), start, goal,
                              robot.home, SETTINGS, corrupt=corrupt, outlier=target)
            assert run['success'] and run['stopped'] == 'converged', (loss, run)
            assert run['outliers_reported'] == [target], (loss, run)


def test_every_run_stops_on_the_servo_nodes_rule(trained, monkeypatch):
    # The benchmark's stop is servoing.convergence (the node's), with the node's threshold.
    robot, learner, goal, starts = trained
    calls = []

    def spy(current, goal_view, tolerance, outlier_threshold, *args):
        calls.append((tolerance, outlier_threshold))
        return convergence(current, goal_view, tolerance, outlier_threshold, *args)
    monkeypatch.setattr(bench, 'convergence', spy)
    run = bench.servo(robot, bench.Ours(learner, SETTINGS), starts[0], goal, robot.home,
                      SETTINGS)
    assert len(calls) == run['iterations'] + 1
    assert set(calls) == {(SETTINGS.tolerance, ServoParams.outlier_threshold)}
    assert SETTINGS.outlier_threshold == ServoParams.outlier_threshold


def test_corruptor_mis_tracks_one_target_only():
    features = {i: np.arange(4.0) + 10 * i for i in range(6)}
    jump = bench.corruptor('jump', 2, np.array([0.6, 0.8]), 20.0)(features)
    np.testing.assert_allclose(jump[2] - features[2], [12.0, 16.0, 12.0, 16.0])
    wrong = bench.corruptor('wrong_id', 1, None, 20.0)(features)
    np.testing.assert_array_equal(wrong[1], features[bench.DECOY])
    for i in (0, 3, 4):
        assert jump[i] is features[i] and wrong[i] is features[i]
    assert 1 not in bench.corruptor('wrong_id', 1, None, 20.0)(
        {i: v for i, v in features.items() if i != bench.DECOY})
