"""The servo node's logic without rclpy: exploration motions, step limits, hold reasons.

Poses are 4x4 rigid transforms ``^B E_S`` (hand in base), motions are in the
hand frame (``E_goal = E_S @ D``). The servo's control step follows Sec. VI:
:func:`visuomotor_ros.core.solver.solve_transform` gives ``H = ^{S2}E_{S1}``
(S1 current, S2 goal), the hand's goal is ``^B E_S1 @ inv(H)``, limited by
:func:`limit_motion` to a maximum translation and rotation per step.
"""

from dataclasses import dataclass, field
import math

import numpy as np

from visuomotor_ros.core.geometry import (check_transform, invert_transform, random_transform,
                                          rotation_angle, rotation_from_rotvec,
                                          rotvec_from_rotation, transform_from)
from visuomotor_ros.core.solver import solve_transform

#: Why the servo sends nothing (the ``hold`` value of its status); '' when it moves.
HOLD_REASONS = {
    'idle': 'mode is idle',
    'no_goal': 'no goal features: call ~/capture_goal or publish goal_features',
    'no_features': 'no stereo features received yet',
    'stale_features': 'the newest features are older than the feature timeout',
    'no_parameters': 'no learned parameters for the current features yet',
    'too_few_targets': 'fewer targets than needed are seen in both the goal and the image',
    'low_confidence': 'the model is not confident enough for the current states',
    'degenerate': 'the solve is degenerate',
    'converged': 'the inlier targets are within the tolerance of their goal',
    'moving': 'waiting for the motion to complete',
    'settling': 'waiting for features taken after the motion',
    'no_pose': 'no hand pose near the stamp of the parameters',
    'pose_wait': 'waiting for the hand pose at the stamp of the parameters',
    'backoff': 'the robot refused the last goals: waiting before the next one',
    'workspace': 'the goal lies outside the workspace box and no step towards it is left',
}

#: Default workspace box of the hand frame's origin in the base frame (m), for the WAM
#: scene: the ready pose puts the flange at (0.60, 0, 0.51); the box keeps it in front of
#: the arm, above the table (z = 0 is the table top) and within reach.
WORKSPACE_MIN = (0.25, -0.6, 0.15)
WORKSPACE_MAX = (1.0, 0.6, 1.0)


def limit_motion(D, max_translation, max_rotation, check=True):
    """Return the motion ``D`` (4, 4) scaled down to the step limits, and the scale used.

    The rotation vector and the translation are scaled by one factor
    ``s = min(1, max_translation / |t|, max_rotation / angle)``, so the step
    keeps the direction of the full motion.

    Parameters
    ----------
    D : array, shape (4, 4)
        Motion of the hand in its own frame (``E_goal = E @ D``).
    max_translation : float
        Metres, > 0.
    max_rotation : float
        Radians, > 0.
    check : bool
        Check that ``D`` is a rigid transform (False: the caller made it one).
    """
    D = check_transform(D, 'motion') if check else D
    if max_translation <= 0.0 or max_rotation <= 0.0:
        raise ValueError('step limits must be positive, got %r m, %r rad'
                         % (max_translation, max_rotation))
    rotvec = rotvec_from_rotation(D[:3, :3])
    t = D[:3, 3]
    scale = 1.0
    distance, angle = math.sqrt(t @ t), math.sqrt(rotvec @ rotvec)   # np.linalg.norm's bits
    if distance > max_translation:
        scale = min(scale, max_translation / distance)
    if angle > max_rotation:
        scale = min(scale, max_rotation / angle)
    if scale == 1.0:
        return D, 1.0
    return transform_from(rotation_from_rotvec(scale * rotvec), scale * t), scale


def check_box(low, high):
    """Return '' if ``low``, ``high`` are 3 finite values each with ``low < high``, else why."""
    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    if low.shape != (3,) or high.shape != (3,):
        return 'a box corner needs 3 values (x, y, z), got %d and %d' % (low.size, high.size)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        return 'box corners must be finite'
    if np.any(low >= high):
        return 'the lower corner %s must be below the upper %s on every axis' % (
            low.tolist(), high.tolist())
    return ''


def in_box(position, low, high):
    """Return whether ``position`` (3,) lies in the box ``[low, high]`` (inclusive)."""
    position = np.asarray(position, dtype=float)
    return bool(np.all(position >= np.asarray(low)) and np.all(position <= np.asarray(high)))


def clamp_to_workspace(pose, goal, low, high, max_translation, max_rotation, check=True):
    """Return the goal with its position clamped into the workspace box, and whether it was.

    The goal's position (the hand frame's origin in the base frame) is projected
    on the box ``[low, high]``, its orientation kept; the motion from ``pose`` to
    the clamped goal is then limited again by :func:`limit_motion`. The box is
    convex: from a pose inside it every step stays inside; from a pose outside it
    the step heads into it.

    Parameters
    ----------
    pose, goal : array, shape (4, 4)
        The current hand pose and the goal, both ``^B E_S``.
    low, high : array, shape (3,)
        Box corners (m, base frame).
    max_translation, max_rotation : float
        Step limits (m, rad), as for :func:`limit_motion`.
    check : bool
        Check that ``pose`` and ``goal`` are rigid transforms (False: the caller
        checked them or made them).

    Returns
    -------
    goal : array, shape (4, 4)
    clamped : bool
    """
    if check:
        pose, goal = check_transform(pose, 'pose'), check_transform(goal, 'goal')
    if len(low) == len(high) == 3 and all(
            a <= v <= b for a, v, b in zip(low, goal[:3, 3].tolist(), high)):
        return goal, False      # inside the box: np.clip below would return it as it is
    clamped = goal.copy()
    clamped[:3, 3] = np.clip(goal[:3, 3], low, high)
    D, _ = limit_motion(invert_transform(pose) @ clamped, max_translation, max_rotation)
    return pose @ D, True


def backoff_delay(failures, base, cap):
    """Return the wait (s) before the next goal after ``failures`` refused goals in a row.

    ``base * 2 ** (failures - 1)``, at most ``cap``; 0 without failures.
    """
    if failures <= 0 or base <= 0.0:
        return 0.0
    return float(min(cap, base * 2.0 ** min(failures - 1, 60)))


def image_error(current, goal):
    """Return the mean absolute image error (px) over the targets both hold, and their ids.

    Parameters
    ----------
    current, goal : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}``.

    Returns
    -------
    error : float
        Mean of ``|current - goal|`` over all coordinates; NaN without common targets.
    ids : list of int
        Sorted common target ids.
    """
    ids = sorted(set(current) & set(goal))
    if not ids:
        return float('nan'), ids
    diff = np.array([np.asarray(current[i], float) - np.asarray(goal[i], float) for i in ids])
    return float(np.abs(diff).mean()), ids


#: A target is an outlier when its error exceeds this many times the median error over
#: the targets (and the ``outlier_threshold``): the median is the error of the majority.
OUTLIER_FACTOR = 3.0


def target_errors(current, goal):
    """Return each common target's mean absolute image error (px): ``{target_id: error}``.

    Parameters
    ----------
    current, goal : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}``.
    """
    ids, errors = _target_errors(current, goal)
    return dict(zip(ids, errors.tolist()))


def _target_errors(current, goal):
    """Return the sorted common ids and their errors (n,) of :func:`target_errors`."""
    ids = sorted(set(current) & set(goal))
    if not ids:
        return ids, np.empty(0)
    return ids, np.abs(np.array([current[i] for i in ids], dtype=float)
                       - np.array([goal[i] for i in ids], dtype=float)).mean(axis=1)


@dataclass(frozen=True)
class Convergence:
    """The robust stop rule's verdict on one frame (:func:`convergence`).

    Attributes
    ----------
    converged : bool
        The inliers' mean error is below the tolerance.
    error : float
        Mean absolute error (px) over the inliers; NaN without any.
    inliers : tuple of int
        Targets that agree with the majority.
    outliers : dict
        ``{target_id: error px}`` of the targets far from the majority.
    """

    converged: bool
    error: float
    inliers: tuple
    outliers: dict


def median(values):
    """Return the median of a non-empty list of floats, bit for bit as ``np.median``.

    The middle value in order, or the mean ``(a + b) / 2`` of the two middle
    ones (NaN if any value is NaN), without numpy's overhead for the few
    targets of a frame.
    """
    if any(v != v for v in values):
        return float('nan')
    ordered = sorted(values)
    k = len(ordered) // 2
    return float(ordered[k] if len(ordered) % 2 else (ordered[k - 1] + ordered[k]) / 2.0)


def convergence(current, goal, tolerance, outlier_threshold, min_targets=3):
    """Decide whether the servo is at its goal, ignoring targets that disagree with the majority.

    A mis-tracked target (a wrong id, a jump of tens of px) keeps the mean
    error over all targets above any small tolerance, and a robust solve
    (Cauchy) then keeps commanding tiny steps, least squares a step away
    from the goal. The rule: with ``e_i`` each common target's mean absolute
    error (px) and ``m`` their median, target i is an *outlier* when
    ``e_i > max(outlier_threshold, OUTLIER_FACTOR * m)``; the others are the
    *inliers*. Converged when the inliers are at least ``min_targets`` and
    more than half the common targets, and their mean error is below
    ``tolerance``. Far from the goal all errors are large and alike, the
    median is large and no target is an outlier.

    Parameters
    ----------
    current, goal : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}`` (px).
    tolerance : float
        Px, > 0.
    outlier_threshold : float
        Px: a target within it is never an outlier (taken at least ``tolerance``).
    min_targets : int

    Returns
    -------
    Convergence
    """
    ids, errors = _target_errors(current, goal)
    if not ids:
        return Convergence(False, float('nan'), (), {})
    values = errors.tolist()
    bound = max(outlier_threshold, tolerance, OUTLIER_FACTOR * median(values))
    inside = errors <= bound
    inliers = tuple(i for i, e in zip(ids, values) if e <= bound)
    outliers = {i: e for i, e in zip(ids, values) if e > bound}
    # The inliers' errors in their order: the mean numpy takes of their list, bit for bit.
    error = float(errors[inside].mean()) if inliers else float('nan')
    enough = len(inliers) >= min_targets and 2 * len(inliers) > len(ids)
    return Convergence(bool(enough and error < tolerance), error, inliers, outliers)


def moved_away(current, reference, ids, tolerance):
    """Return whether the targets ``ids`` moved by more than ``tolerance`` from ``reference``.

    The mean absolute change (px) over ``ids``; a target of ``ids`` missing
    from ``current`` counts as moved (the converged view is lost).

    Parameters
    ----------
    current, reference : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}``: the features now and when the servo converged.
    ids : iterable of int
        The inliers at convergence.
    tolerance : float
        Px.
    """
    ids = list(ids)
    if not ids or any(i not in current for i in ids):
        return True
    change = target_errors({i: current[i] for i in ids}, reference)
    return float(np.mean(list(change.values()))) > tolerance


def format_outliers(outliers):
    """Return ``{id: error}`` as ``'id:error'`` pairs (``servo/status`` value); '' for none."""
    return ' '.join('%d:%.2f' % (i, e) for i, e in sorted(outliers.items()))


@dataclass(frozen=True)
class ServoStep:
    """The outcome of one control step.

    Attributes
    ----------
    hold : str
        Key of :data:`HOLD_REASONS`, '' if ``goal_pose`` is to be sent.
    detail : str
        Human-readable detail of the hold (e.g. the solver's message).
    error : float
        Mean absolute image error (px) over the common targets.
    goal_pose : array, shape (4, 4) or None
        The hand's Cartesian goal ``^B E_S @ D`` (step-limited).
    residual : float
        RMS residual of the solve (px).
    scale : float
        Step scale applied by :func:`limit_motion`.
    targets : int
        Targets used by the solve.
    outliers : dict
        ``{target_id: error px}`` of the targets :func:`convergence` set aside.
    inliers : tuple of int
        The other common targets.
    """

    hold: str
    detail: str = ''
    error: float = float('nan')
    goal_pose: object = None
    residual: float = float('nan')
    scale: float = 1.0
    targets: int = 0
    outliers: dict = field(default_factory=dict)
    inliers: tuple = ()


def servo_step(pose, parameters, goal, tolerance, confidence_threshold, max_translation,
               max_rotation, min_targets=3, loss='cauchy', scale=1.0, outlier_threshold=5.0,
               verdict=None):
    """Decide one servo step from the learner's parameters of the current states (Sec. VI).

    Parameters
    ----------
    pose : array, shape (4, 4)
        The hand pose ``^B E_S1`` at the time of the parameters' features.
    parameters : mapping
        ``{target_id: (state (4,), confidence float, theta (2, 36))}``: the
        PARAMETERS table of the current frame.
    goal : mapping
        ``{target_id: (Lx, Ly, Rx, Ry)}`` goal features.
    tolerance : float
        Image error (px) below which the servo holds as converged: the mean
        over the inliers of :func:`convergence` (checked before the solve, so
        that no loss, not even least squares, steps away from a reached goal).
    confidence_threshold : float
        Targets whose confidence is below it are not used.
    max_translation, max_rotation, min_targets : float, float, int
        Step limits (m, rad); targets needed (>= 3).
    loss, scale, outlier_threshold
        Passed to :func:`solve_transform` (loss, scale) and :func:`convergence` (px).
    verdict : Convergence, optional
        :func:`convergence` of the states under this rule, if the caller has
        it (the servo's, of the features whose states the parameters carry).

    Returns
    -------
    ServoStep
    """
    current = {i: entry[0] for i, entry in parameters.items()}
    ids = sorted(set(current) & set(goal))
    if verdict is None:
        verdict = convergence(current, goal, tolerance, outlier_threshold, min_targets)
    error, seen = verdict.error, dict(outliers=verdict.outliers, inliers=verdict.inliers)
    if len(ids) < min_targets:
        return ServoStep('too_few_targets', '%d common targets, %d needed'
                         % (len(ids), min_targets), error, **seen)
    if verdict.converged:
        return ServoStep('converged', converged_detail(verdict, tolerance), error, **seen)
    # One array of the common targets' parameters, one finiteness test for all of them.
    every = np.array([parameters[i][2] for i in ids], dtype=float).reshape(len(ids), 2, 36)
    kept = [k for k, (i, ok) in enumerate(zip(ids, np.isfinite(every).all(axis=(1, 2))))
            if ok and parameters[i][1] >= confidence_threshold]
    used = [ids[k] for k in kept]
    if len(used) < min_targets:
        return ServoStep('low_confidence', '%d of %d targets reach confidence %.3g (lowest '
                         '%.3g)' % (len(used), len(ids), confidence_threshold,
                                    min(parameters[i][1] for i in ids)), error, **seen)
    states, goals = (np.array([at[i] for i in used], dtype=float) for at in (current, goal))
    try:
        H, residual = solve_transform(every[kept], states, goals, loss=loss, scale=scale)
    except ValueError as exc:
        return ServoStep('degenerate', str(exc), error, **seen)
    # H is rigid (solve_transform's rotation is projected): D needs no check.
    D, step_scale = limit_motion(invert_transform(H), max_translation, max_rotation, False)
    return ServoStep('', '', error, check_transform(pose, 'pose') @ D, residual, step_scale,
                     len(used), **seen)


def converged_detail(verdict, tolerance):
    """Return the ``converged`` hold's detail: the inliers' error and the outliers set aside."""
    text = '%.3f px < %.3f px over %d targets' % (verdict.error, tolerance, len(verdict.inliers))
    if verdict.outliers:
        text += '; outliers (id:px) %s' % format_outliers(verdict.outliers)
    return text


class Explorer:
    """Excitation motions around a home pose (Sec. VII: the learner needs rich data).

    Goals alternate between the home pose and ``home @ D`` with a seeded random
    motion D within ``max_rotation`` and ``max_translation`` (hand frame), as
    the learner benefits from revisiting the home state. A motion after which
    a target left the image is *rejected* (:meth:`report`): the motion size
    shrinks, and grows back after motions that kept every target in view.

    Parameters
    ----------
    home : array, shape (4, 4)
    max_rotation : float
        Radians.
    max_translation : float
        Metres.
    seed : int
    home_every : int
        Every ``home_every``-th goal is the home pose (0: never).
    """

    def __init__(self, home, max_rotation, max_translation, seed=0, home_every=2):
        self.home = check_transform(home, 'home pose')
        self.max_rotation, self.max_translation = float(max_rotation), float(max_translation)
        self.home_every = int(home_every)
        self.rng = np.random.default_rng(seed)
        self.size = 1.0
        self.count = 0
        self.rejected = 0
        self.last_was_home = True

    def next_goal(self):
        """Return the next goal pose (4, 4)."""
        k = self.count
        self.count += 1
        if self.home_every and k % self.home_every == 0:
            self.last_was_home = True
            return self.home.copy()
        self.last_was_home = False
        D = random_transform(self.rng, self.size * self.max_rotation,
                             self.size * self.max_translation)
        return self.home @ D

    def report(self, all_in_view):
        """Record whether the last motion kept every target in view; adapt the motion size."""
        if self.last_was_home:
            return
        if all_in_view:
            self.size = min(1.0, self.size * 1.05)
        else:
            self.rejected += 1
            self.size = max(0.25, self.size * 0.8)


def motion_size(D):
    """Return (translation m, rotation rad) of a motion (4, 4)."""
    D = check_transform(D, 'motion')
    return float(np.linalg.norm(D[:3, 3])), rotation_angle(D[:3, :3])
