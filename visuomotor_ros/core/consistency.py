"""Which tracked targets the learned rig model says are mis-tracked.

The rig modes of the learner (``core.learner``: ``hybrid``, ``rig``) hold
every target's point in the base frame and the two cameras in the hand
frame, so at a hand pose they image each known target where it must be
(:meth:`RigModel.reproject`, through the image residual field in
``hybrid``). A target whose observed stereo point is far from there is not
where the tracker says: a jump (the tracker locked onto a neighbouring
blob), or a wrong id (another target's point under its id). Its parameters
(Eq. 11 at the observed state) describe the motion of a point that is not
there, and a servo that uses them can settle on a pose that matches the
mis-tracked point and misses a good one (``docs/experiments.md``, servo
benchmark).

The rule: with ``r_i`` the largest absolute coordinate of target i's
residual (px) and ``m`` the median over the targets the model knows, target
i is *mis-tracked* when ``r_i > max(gate_px, OUTLIER_FACTOR * m)``, and only
while fewer than half of them are: when most targets are off, the model is
what changed (a grasp change; the rig model's change alarm handles it), not
the tracking.
"""

import numpy as np
from numba import njit

from visuomotor_ros.core.geometry import check_finite, check_transform

#: A target is mis-tracked only if its residual is also this many times the median one.
OUTLIER_FACTOR = 3.0


def tracking_residuals(learner, ids, states, pose):
    """Return each target's largest absolute residual to the rig model's image (n,) (px).

    Parameters
    ----------
    learner : VisuomotorLearner
        Rig modes only; others (and a rig model that is not observable) give NaN.
    ids : sequence of int
        Target ids, n.
    states : array, shape (n, 4)
        Observed stereo points ``(Lx, Ly, Rx, Ry)`` (px).
    pose : array, shape (4, 4)
        The hand pose ``^B E_S`` at the time of the states.

    Returns
    -------
    array, shape (n,)
        NaN for targets the model has no point for.
    """
    states = check_finite('states', states, (len(ids), 4))
    pose = check_transform(pose, 'pose')
    out = np.full(len(ids), np.nan)
    rig_learner = learner.rig_learner
    if rig_learner is None or not rig_learner.rig.observable or not len(ids):
        return out
    return rig_learner.rate(states, ids, pose, rating=False)[3]


def mistracked(residuals, gate_px):
    """Return which targets are mis-tracked (n,) bool, by the module's rule.

    Parameters
    ----------
    residuals : array, shape (n,)
        From :func:`tracking_residuals` (px); NaN: not judged (never mis-tracked).
    gate_px : float
        Px, > 0: a residual within it is never a mis-track.
    """
    residuals = np.ascontiguousarray(residuals, dtype=np.float64).reshape(-1)
    if not gate_px > 0.0:
        raise ValueError('gate_px must be positive, got %r' % (gate_px,))
    return _mistracked(residuals, float(gate_px))


@njit('boolean[::1](float64[::1], float64)', cache=True)
def _mistracked(residuals, gate_px):
    """Compiled :func:`mistracked` (the median as ``np.median`` takes it)."""
    judged = np.sort(residuals[np.isfinite(residuals)])   # NaN: not judged
    flagged = np.zeros(len(residuals), dtype=np.bool_)
    if not len(judged):
        return flagged
    half = len(judged) // 2
    median = judged[half] if len(judged) % 2 else (judged[half - 1] + judged[half]) / 2.0
    bound = max(gate_px, OUTLIER_FACTOR * median)
    count = 0
    for i in range(len(residuals)):
        flagged[i] = residuals[i] > bound
        count += flagged[i]
    if 2 * count >= len(judged):
        flagged[:] = False
    return flagged


def mistracked_targets(learner, ids, states, pose):
    """Return which of the targets ``ids`` the learner's rig model says are mis-tracked (n,).

    :func:`mistracked` of :func:`tracking_residuals` with the learner's
    ``residual_gate_px`` as the gate (the same bound above which the residual
    field does not learn a residual). All False for tile modes and before the
    rig model is observable. The learner node and the servo benchmark rate a
    mis-tracked target's parameters with confidence 0, so the servo leaves it
    out of its solve.
    """
    residuals = tracking_residuals(learner, ids, states, pose)
    return mistracked(residuals, learner.config.residual_gate_px)
