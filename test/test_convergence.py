"""The servo's robust stop rule (servoing.convergence) as tables of situations -> decision.

One rule decides for the servo node and for the servo benchmark: the inlier
targets' mean error below the tolerance, a target far above the majority's
error (a wrong id, a jump) set aside and reported.
"""

import numpy as np
import pytest

from visuomotor_ros.core.geometry import invert_transform, random_transform, rotation_angle
from visuomotor_ros.servoing import (convergence, converged_detail, format_outliers, median,
                                     moved_away, OUTLIER_FACTOR, servo_step, target_errors)
from test_servo_node import make_scene, table

GOAL = {i: np.array([100.0 + 40 * i, 200.0, 90.0 + 40 * i, 200.0]) for i in range(5)}


def view(errors, goal=GOAL):
    """Return features whose target i is ``errors[i]`` px off its goal on every coordinate.

    ``None`` leaves the target out (not tracked).
    """
    return {i: goal[i] + e * np.array([1.0, -1.0, 1.0, -1.0])
            for i, e in enumerate(errors) if e is not None}


#: (per-target errors px, tolerance, outlier_threshold) -> (converged, outlier ids).
CASES = [
    # At the goal, or nearly.
    ((0.0, 0.0, 0.0, 0.0, 0.0), 1.0, 5.0, True, ()),
    ((0.5, 0.8, 0.3, 0.9, 0.6), 1.0, 5.0, True, ()),
    # One target 20 px off (a jump), or a wrong id (a far point): converged, reported.
    ((0.0, 0.0, 0.0, 0.0, 20.0), 1.0, 5.0, True, (4,)),
    ((0.3, 0.2, 0.4, 0.1, 14.1), 1.0, 5.0, True, (4,)),
    ((0.2, 180.0, 0.3, 0.2, 0.1), 1.0, 5.0, True, (1,)),
    # Two outliers of five: three inliers, still a majority and min_targets.
    ((0.2, 30.0, 0.3, 25.0, 0.1), 1.0, 5.0, True, (1, 3)),
    # Three of five far off: no majority agrees with the goal.
    ((0.2, 30.0, 40.0, 25.0, 0.1), 1.0, 5.0, False, ()),
    # An outlier, but the inliers are not there yet: not converged, outlier reported.
    ((3.0, 3.0, 3.0, 3.0, 20.0), 1.0, 5.0, False, (4,)),
    # A larger error that is not an outlier (within the threshold): it counts.
    ((0.5, 0.5, 0.5, 0.5, 4.0), 1.0, 5.0, False, ()),
    ((0.2, 0.2, 0.2, 0.2, 4.0), 1.0, 5.0, True, ()),
    # Far from the goal: errors alike, none is an outlier.
    ((40.0, 55.0, 60.0, 70.0, 90.0), 1.0, 5.0, False, ()),
    # Below the threshold nothing is an outlier, however far above the median.
    ((0.0, 0.0, 0.0, 0.0, 4.9), 1.0, 5.0, True, ()),
    ((0.0, 0.0, 0.0, 0.0, 4.9), 0.5, 5.0, False, ()),
    # A threshold below the tolerance is taken as the tolerance.
    ((0.0, 0.0, 0.0, 0.0, 0.9), 1.0, 0.1, True, ()),
    # Too few targets: not converged whatever the error.
    ((0.0, 0.0, None, None, None), 1.0, 5.0, False, ()),
    ((0.0, 0.0, 0.0, None, 30.0), 1.0, 5.0, True, (4,)),
    ((0.0, 0.0, 30.0, None, None), 1.0, 5.0, False, (2,)),
]


@pytest.mark.parametrize('errors, tolerance, threshold, converged, outliers', CASES)
def test_the_stop_rule_on_a_table_of_situations(errors, tolerance, threshold, converged,
                                                outliers):
    verdict = convergence(view(errors), GOAL, tolerance, threshold, min_targets=3)
    assert verdict.converged is converged
    assert tuple(sorted(verdict.outliers)) == outliers
    assert set(verdict.inliers) | set(verdict.outliers) == {
        i for i, e in enumerate(errors) if e is not None}
    for i in outliers:
        assert verdict.outliers[i] == pytest.approx(abs(errors[i]))


def test_the_rule_reports_the_inliers_error_and_handles_no_common_target():
    verdict = convergence(view((0.2, 0.4, 0.0, 0.2, 20.0)), GOAL, 1.0, 5.0)
    assert verdict.error == pytest.approx(0.2)
    assert verdict.inliers == (0, 1, 2, 3)
    assert format_outliers(verdict.outliers) == '4:20.00'
    assert 'outliers (id:px) 4:20.00' in converged_detail(verdict, 1.0)
    empty = convergence({7: GOAL[0]}, GOAL, 1.0, 5.0)
    assert not empty.converged and np.isnan(empty.error) and empty.outliers == {}
    assert target_errors(view((1.5, None)), GOAL) == {0: 1.5}
    # The bound is OUTLIER_FACTOR times the median: just above it is an outlier.
    median = 2.0
    errors = (median, median, median, median, OUTLIER_FACTOR * median + 0.01)
    assert tuple(convergence(view(errors), GOAL, 1.0, 0.5).outliers) == (4,)


#: (change of each inlier px, missing inlier) -> moved away, at tolerance 1 px.
MOVES = [
    ((0.0, 0.0, 0.0, 0.0), False, False),
    ((0.9, 0.9, 0.9, 0.9), False, False),
    ((0.0, 0.0, 0.0, 3.9), False, False),   # the mean change: 0.975 px
    ((0.0, 0.0, 0.0, 4.1), False, True),
    ((1.1, 1.1, 1.1, 1.1), False, True),
    ((0.0, 0.0, 0.0, 0.0), True, True),     # an inlier lost: the converged view is gone
]


@pytest.mark.parametrize('change, missing, moved', MOVES)
def test_converged_is_left_when_the_inliers_move_away_by_more_than_the_tolerance(
        change, missing, moved):
    reference = view((0.1, 0.2, 0.1, 0.0))
    current = {i: reference[i] + c for i, c in enumerate(change)}
    current[4] = GOAL[4] + 50.0          # the outlier moves as it likes: ignored
    if missing:
        del current[3]
    assert moved_away(current, reference, (0, 1, 2, 3), 1.0) is moved
    assert moved_away(current, reference, (), 1.0) is True


@pytest.fixture(scope='module')
def scene():
    return make_scene()


def exact_goal(scene, outlier_px=None, wrong_id=False):
    """Return (rig, home, targets, goal view), target 4 mis-tracked in the goal if asked."""
    _, rig, home, targets = scene
    states, _ = rig.project(home, targets)
    goal = {i: s.copy() for i, s in enumerate(states)}
    if outlier_px is not None:
        goal[4] = goal[4] + outlier_px * np.array([1.0, 0.0, 1.0, 0.0])
    if wrong_id:
        goal[4] = goal[4] + np.array([150.0, -60.0, 150.0, -60.0])
    return rig, home, targets, goal


@pytest.mark.parametrize('loss', ['linear', 'huber', 'cauchy'])
@pytest.mark.parametrize('corruption', ['jump', 'wrong_id'])
def test_no_loss_steps_away_from_a_reached_goal_with_an_outlier(scene, loss, corruption):
    # Exact parameters, at the goal, target 4's goal 20 px off (or another point).
    rig, home, targets, goal = exact_goal(scene, 20.0 if corruption == 'jump' else None,
                                          corruption == 'wrong_id')
    step = servo_step(home, table(rig, home, targets), goal, 1.0, 0.02, 0.05, 0.15,
                      loss=loss, scale=2.0)
    assert step.hold == 'converged' and step.goal_pose is None
    assert tuple(step.outliers) == (4,) and step.inliers == (0, 1, 2, 3)
    assert step.error < 1e-9


def test_the_old_mean_rule_would_have_stepped_away(scene):
    # What the robust rule prevents: at tolerance 0 (no stop) least squares commands a
    # step of centimetres away from the goal with one target 20 px off.
    rig, home, targets, goal = exact_goal(scene, 20.0)
    step = servo_step(home, table(rig, home, targets), goal, 0.0, 0.02, 1.0, 1.0,
                      loss='linear')
    D = invert_transform(home) @ step.goal_pose
    moved = np.linalg.norm(D[:3, 3])
    print('\nleast squares at the goal, one target 20 px off: a step of %.1f mm, %.3f deg'
          % (1e3 * moved, np.degrees(rotation_angle(D[:3, :3]))))
    assert step.hold == '' and moved > 1e-3


def test_away_from_the_goal_the_step_goes_on_and_reports_the_outlier(scene):
    rng, rig, home, targets = scene
    _, _, _, goal = exact_goal(scene, 20.0)
    pose = home @ random_transform(np.random.default_rng(4), 0.1, 0.03)
    step = servo_step(pose, table(rig, pose, targets), goal, 1.0, 0.02, 1.0, 1.0,
                      loss='cauchy', scale=2.0)
    assert step.hold == '' and step.goal_pose is not None
    D = invert_transform(home) @ step.goal_pose
    assert np.linalg.norm(D[:3, 3]) < 1e-3, 'Cauchy lands near the true goal'


def test_median_is_numpy_s_bit_for_bit():
    rng = np.random.default_rng(31)
    for k in range(500):
        values = list(rng.exponential(rng.uniform(0.01, 50.0), size=1 + k % 13))
        if k % 5 == 0:
            values[0] = values[-1]                        # ties
        assert median(values) == float(np.median(values))
        assert type(median(values)) is float
    assert np.isnan(median([1.0, float('nan'), 2.0]))


def reference_convergence(current, goal, tolerance, outlier_threshold, min_targets=3):
    """Return the stop rule as it was written with numpy's median and mean of lists."""
    errors = target_errors(current, goal)
    if not errors:
        return (False, float('nan'), (), {})
    bound = max(outlier_threshold, tolerance, OUTLIER_FACTOR * float(np.median(
        list(errors.values()))))
    inliers = tuple(i for i, e in errors.items() if e <= bound)
    outliers = {i: e for i, e in errors.items() if e > bound}
    error = float(np.mean([errors[i] for i in inliers])) if inliers else float('nan')
    enough = len(inliers) >= min_targets and 2 * len(inliers) > len(errors)
    return (bool(enough and error < tolerance), error, inliers, outliers)


def test_convergence_equals_the_numpy_reference_bit_for_bit():
    rng = np.random.default_rng(32)
    kinds = set()
    for k in range(400):
        n = 1 + k % 40
        goal = {i: rng.uniform(0.0, 640.0, 4) for i in range(n)}
        scale = rng.choice([0.01, 0.3, 3.0, 30.0])
        current = {i: g + rng.normal(0.0, scale, 4) for i, g in goal.items() if rng.random() < 0.9}
        for i in list(current)[:k % 3]:
            current[i] = current[i] + 40.0                      # outliers
        verdict = convergence(current, goal, 0.5, 5.0, 3)
        want = reference_convergence(current, goal, 0.5, 5.0, 3)
        got = (verdict.converged, verdict.error, verdict.inliers, verdict.outliers)
        assert got[0] == want[0] and got[2:] == want[2:]
        assert got[1] == want[1] or (np.isnan(got[1]) and np.isnan(want[1]))
        kinds.add((verdict.converged, bool(verdict.outliers)))
    assert kinds == {(False, False), (False, True), (True, False), (True, True)}
