"""Change detection of the rig model: what the innovations of a new frame say.

Change detection works on the innovations of all targets, normalised by the
window's own robust residual level (so a model biased by an effect it does not
hold raises no false alarms): when most targets jump and a trial fit of a
mounting change G shared by both cameras (``^S E_C <- G ^S E_C``, K,
distortion and the points fixed in B) explains the frame, an alarm drops the
frames before the change, fits G (the prior carried through it), then
everything; when it does not (a wrong-id swap among few targets) the frame's
jumping targets are gated, and if that persists (a change of the cameras
themselves) the model starts again. One target jumping alone is gated, and
re-initialised if it keeps jumping (it moved). A model that keeps
mispredicting new frames starts again (:meth:`Monitor.record`).
"""

import numpy as np

from visuomotor_ros.core.rig.camera import stereo
from visuomotor_ros.core.rig.solver import fit_mount, Problem
from visuomotor_ros.core.rig.window import Frame

#: The counters of :class:`Monitor`, in the order of the checkpoints' ``counters``.
COUNTERS = ('alarms', 'refits', 'rejected', 'reinitialised', 'restarts', 'inconsistent',
            'trusted', 'observable', 'unexplained', 'explained')


class Monitor:
    """The model's verdicts and counters.

    Attributes
    ----------
    alarms, refits, rejected, reinitialised, restarts : int
        Change alarms, full solves from a fresh start, gated observations,
        re-initialised targets, starts abandoned (see :class:`.config.RigStatus`).
    inconsistent : int
        Consecutive frames predicted beyond the consistency gate.
    unexplained, explained : int
        Consecutive frames in which most targets jumped, not / as a mounting change would.
    trusted : bool
        The model has been observable since its start (its innovations judge new frames).
    observable : bool
    reason : str
        Why not observable.
    sigma : float
        Predicted pixel std at the reference motions, worst target and camera (px).
    consistency : list of float
        The last frames' innovation ratios (to the residual level).
    """

    def __init__(self):
        for name in COUNTERS:
            setattr(self, name, 0)
        self.trusted = self.observable = False
        self.reason = 'collecting: no frames yet'
        self.sigma = float('inf')
        self.consistency = []

    def counters(self):
        """Return the counters as (10,) int64, in the order of ``COUNTERS``."""
        return np.array([getattr(self, name) for name in COUNTERS], dtype=np.int64)

    def set_counters(self, values):
        """Restore :meth:`counters`."""
        for name, value in zip(COUNTERS, values):
            setattr(self, name, bool(value) if name in ('trusted', 'observable') else int(value))

    def untrust(self):
        """Forget the verdicts (a fresh start): nothing is trusted or consistent yet."""
        self.consistency = []
        self.inconsistent = 0
        self.unexplained = self.explained = 0
        self.trusted = False
        self.observable = False

    def record(self, ratio, config):
        """Record a frame's innovation ratio; True if the model must start again.

        A model that mispredicts new frames (beyond the consistency gate) for
        ``consistency_frames`` frames in a row before it was ever observable (4x
        as many once it was) without a change alarm is wrong: a bad start or a
        drift.
        """
        self.consistency.append(ratio)
        del self.consistency[:-config.consistency_frames]
        self.inconsistent = self.inconsistent + 1 if ratio > config.consistency_gate else 0
        limit = config.consistency_frames * (4 if self.trusted else 1)
        if self.inconsistent >= limit:
            self.restarts += 1
            return True
        return False


def innovations(cams, window, ids, xy, pose, limit):
    """Return (RMS innovation (px), jumped (n,) bool, known (n,) bool) of a new frame.

    Targets with a point are known; a known target whose innovation RMS (px)
    exceeds ``limit`` jumped. The RMS is over the targets that did not jump
    (over all known ones if all did).
    """
    known = window.known(ids)
    jumped = np.zeros(len(ids), dtype=bool)
    if not known.any():
        return 0.0, jumped, known
    X = window.points(ids[known])
    P = (X - pose[:3, 3]) @ pose[:3, :3]
    predicted = stereo(cams, P)
    error = predicted - xy[known]
    per_target = np.sqrt(np.mean(error ** 2, axis=1))
    jumped[known] = per_target > limit
    ok = ~jumped[known]
    innovation = float(np.sqrt(np.mean(per_target[ok] ** 2))) if ok.any() else float(
        np.sqrt(np.mean(per_target ** 2)))
    return innovation, jumped, known


def mount_explains(cams, window, ids, xy, pose, config, level):
    """Return whether a mounting change alone explains a frame whose targets jumped.

    The trial fit (on this frame's known targets) must bring every target
    back within half the change threshold (times the residual level
    ``level``); a wrong-id swap among few targets, or a change of the cameras
    themselves, does not pass. Nothing of the model changes.
    """
    known = window.known(ids)
    order = np.argsort(ids[known])
    ids_k, xy_k = ids[known][order], xy[known][order]
    points = window.points(ids_k)
    problem = Problem([Frame(0, pose, ids_k, xy_k)], ids_k, points)
    R, t, _ = fit_mount(problem, cams, config.loss, config.min_scale_px, 10)
    error = stereo((cams[0], R, t, cams[3]), problem.hand_points(points)) - xy_k
    per_target = np.sqrt(np.mean(error ** 2, axis=1))
    return bool(per_target.max() <= 0.5 * config.change_threshold * level)


def judge(model, ids, xy, pose):
    """Return (keep (n,) bool, innovation px, alarm) of a new frame of ``model`` (a RigModel).

    Called before the frame enters the window; raises the alarms, gates and
    re-initialises targets, and starts the model again as this module describes.
    """
    keep = np.ones(len(ids), dtype=bool)
    if model._phase == 'collecting':
        return keep, 0.0, False
    limit = model.config.change_threshold * model._level()
    innovation, jumped, known = innovations(model._cams, model._window, ids, xy, pose, limit)
    n_known, n_jumped = int(known.sum()), int(jumped.sum())
    alarm = False
    if not model._monitor.trusted:
        jumped[:] = False  # no model to judge by yet: the robust solve decides
    elif n_jumped >= 2 and 2 * n_jumped > n_known:
        alarm = _most_jumped(model, ids, xy, pose, jumped)
    if n_jumped < 2 or 2 * n_jumped <= n_known:
        model._monitor.unexplained = model._monitor.explained = 0
    if not alarm:
        keep = _gate(model, ids, jumped, known, n_known, innovation)
    return keep, innovation, alarm


def _most_jumped(model, ids, xy, pose, jumped):
    """Most targets jumped: return whether that is (now) a change alarm."""
    m = model._monitor
    if mount_explains(model._cams, model._window, ids, xy, pose, model.config, model._level()):
        # A mounting change, or one bad hand pose (which moves every target as a
        # mounting change would): an alarm once it persists.
        m.explained += 1
        if m.explained >= model.config.confirm_frames:
            _alarm(model)
            return True
        return False
    # Not a mounting change: a wrong-id swap among few targets (gated) or, if it
    # persists, a change of the cameras themselves.
    m.unexplained += 1
    if m.unexplained >= model.config.persist_frames:
        m.alarms += 1
        model._start_again()
        jumped[:] = False
        return True
    return False


def _gate(model, ids, jumped, known, n_known, innovation):
    """Count the known targets' jumps; return which observations to keep (n,) bool.

    A target jumping for ``persist_frames`` frames has moved: re-initialised
    (and kept). The innovation of the others is checked for consistency.
    """
    targets = model._window.targets
    for i, j, k in zip(ids, jumped, known):
        if k:
            entry = targets[int(i)]
            entry[2] = entry[2] + 1 if j else 0
    keep = ~jumped
    moved = [int(i) for i in ids[jumped] if targets[int(i)][2] >= model.config.persist_frames]
    for i in moved:
        model._forget_target(i)
        model._monitor.reinitialised += 1
    keep |= np.isin(ids, moved)
    if n_known - int(jumped.sum()) > 0:
        if model._monitor.record(innovation / model._level(), model.config):
            model._start_again(keep_frames=True)
    return keep


def _alarm(model):
    """Raise a change alarm: drop the frames before it, re-estimate the mounting first."""
    m = model._monitor
    m.alarms += 1
    model._window.clear(points=False)
    m.consistency, m.inconsistent, m.explained = [], 0, 0
    model._phase = 'mount'
