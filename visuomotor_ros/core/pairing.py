"""The list of visited states and the samples of its pairs (Sec. VII, Fig. 3).

The learner keeps a queue of visited states (:class:`VisitedQueue`), each a
frame of tracked stereo points with its hand pose ``^B E_S``. A new frame is
paired with the queued ones in both directions (the *pairing* stage,
:meth:`VisitedQueue.pair`): the pair (i, j) teaches the tiles of state
``s_i`` the motion ``H = ^{Sj}E_{Si} = (^B E_Sj)^-1 ^B E_Si`` and the image
change ``s_j - s_i``, the paper's Sec. V update of the tiles of ``s_1`` from
``s_2`` and back. :func:`build_samples` (the *sample building* stage) turns
the pairs into samples, the rows of ``(phi, p1, p2)`` from which Eq. 12's
rows (Eq. 14 and Eq. 15's ``A_k``) are built, in normalised image
coordinates (:class:`ImageNormalisation`).
"""

from dataclasses import dataclass, field

import numpy as np

from visuomotor_ros.core import visuomotor
from visuomotor_ros.core.bootstrap import SAMPLE_WIDTH
from visuomotor_ros.core.geometry import invert_transform, rotation_angle


@dataclass
class QueuedFrame:
    """A visited state of the queue: one frame of tracked targets and its hand pose.

    Attributes
    ----------
    pose : array, shape (4, 4)
        Hand pose ``^B E_S``.
    ids : array of int, shape (n,)
        Target ids, sorted.
    states : array, shape (n, 4)
        Their stereo states ``(Lx, Ly, Rx, Ry)`` (px).
    serial : int
        The frame's number (the learner's tick); negative for a frame restored
        from a checkpoint.
    paired : set of int
        Serials of the frames it was paired with (``pairing='novel'``).
    """

    pose: np.ndarray
    ids: np.ndarray
    states: np.ndarray
    serial: int = -1
    paired: set = field(default_factory=set)


@dataclass(frozen=True)
class PairedTargets:
    """The targets of one camera that moved between a queued frame and the new one.

    Each gives two samples: from the new state to the queued one, and back.

    Attributes
    ----------
    camera : int
        0 (left) or 1 (right).
    starts : array, shape (k, 2, 4)
        The stereo states the two samples of each target start from (their tiles).
    phi : array, shape (2, 12)
        Motion features of the two directions (``visuomotor.motion_features``).
    before, after : array, shape (k, 2, 2)
        The camera's image points (px) before and after each sample's motion.
    """

    camera: int
    starts: np.ndarray
    phi: np.ndarray
    before: np.ndarray
    after: np.ndarray


@dataclass(frozen=True)
class Samples:
    """The samples of a frame's pairs, one row each.

    Attributes
    ----------
    cams : array of int64, shape (m,)
        The camera of each sample.
    states : array, shape (m, 4)
        The stereo state each sample starts from: its tiles learn it.
    data : array, shape (m, 16)
        ``phi`` (12), ``p1`` (2), ``p2`` (2), image points normalised.
    """

    cams: np.ndarray
    states: np.ndarray
    data: np.ndarray


@dataclass(frozen=True)
class ImageNormalisation:
    """Image coordinates inside the estimators: ``u = (x - centre) / scale``.

    The image centre and half the larger image side improve the conditioning
    of Eq. 15 by orders of magnitude.

    Attributes
    ----------
    centre : array, shape (2,)
    scale : float
    to_pixels : array, shape (36, 36)
        Maps normalised parameters to pixel-unit ones
        (``visuomotor.normalisation_matrix`` inverted).
    """

    centre: np.ndarray
    scale: float
    to_pixels: np.ndarray

    @classmethod
    def of_image(cls, image_size, normalise=True):
        """Return the normalisation of an image (width, height); none if not ``normalise``."""
        width, height = image_size
        if normalise:
            centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
            scale = max(width, height) / 2.0
        else:
            centre, scale = np.zeros(2), 1.0
        return cls(centre, scale, np.linalg.inv(visuomotor.normalisation_matrix(centre, scale)))

    def points(self, xy):
        """Return ``xy`` (..., 2k) normalised: k pixel points ``(x, y)`` per row."""
        return (xy - np.tile(self.centre, xy.shape[-1] // 2)) / self.scale


@dataclass
class QueueUndo:
    """What :meth:`VisitedQueue.pair` and :meth:`VisitedQueue.plan` change, to undo it."""

    anonymous: int
    paired: list  # (QueuedFrame, its partner serials)


def excitation(H, length):
    """Return how much motions excite the 36 parameters: angle (rad) + translation / length.

    Parameters
    ----------
    H : array, shape (n, 4, 4)
    length : float
        Length (m) that weighs translation against rotation.

    Returns
    -------
    array, shape (n,)
    """
    return rotation_angle(H[:, :3, :3]) + np.linalg.norm(H[:, :3, 3], axis=1) / length


class VisitedQueue:
    """The list of visited states of Sec. VII (Fig. 3), kept diverse, and its pairing.

    Its methods read the learner's settings from the ``config``
    (``LearnerConfig``) they are given: ``queue_length``,
    ``min_pixel_change``, ``queue_spacing``, ``pairing``, ``budget``,
    ``tilings``, ``excitation_length`` and ``min_excitation``.

    Attributes
    ----------
    frames : list of QueuedFrame
        The queue, oldest first.
    anonymous : int
        The last serial given to a frame restored from a checkpoint.
    """

    def __init__(self):
        self.frames = []
        self.anonymous = -1

    def moved(self, frame, config):
        """Return True unless the last queued frame shows the same state (< min change)."""
        if not self.frames:
            return True
        last = self.frames[-1]
        if not np.array_equal(last.ids, frame.ids):
            return True
        change = np.abs(last.states - frame.states).max()
        return bool(change >= config.min_pixel_change)

    def snapshot(self):
        """Return a :class:`QueueUndo` of the serials and partner sets :meth:`restore` resets."""
        return QueueUndo(self.anonymous, [(f, set(f.paired)) for f in self.frames])

    def restore(self, undo):
        """Undo :meth:`plan` and :meth:`pair` back to the :meth:`snapshot` ``undo``."""
        self.anonymous = undo.anonymous
        for queued, partners in undo.paired:
            queued.paired = partners

    def plan(self, frame, config):
        """Decide whether the frame enters the queue (Sec. VII's list, kept diverse).

        A queued frame of the same state (within ``min_pixel_change``) is
        replaced by the new one (which inherits the partners it was paired
        with); otherwise the frame is queued only if every queued state
        differs from it by at least ``queue_spacing`` px, so that the
        consecutive frames of one motion do not fill the queue. The oldest
        frame leaves a full queue (:meth:`settle`).

        Returns
        -------
        kept : list of QueuedFrame
            The queued frames that stay.
        admitted : bool
            Whether ``frame`` enters the queue.
        """
        kept = []
        nearest = np.inf
        for old in self.frames:
            if old.serial < 0:   # a frame restored from a checkpoint: give it its own serial
                self.anonymous -= 1
                old.serial = self.anonymous
        live = {old.serial for old in self.frames}
        for old in self.frames:
            old.paired &= live
            distance = (np.abs(old.states - frame.states).max()
                        if np.array_equal(old.ids, frame.ids) else np.inf)
            if distance >= config.min_pixel_change:
                kept.append(old)
                nearest = min(nearest, distance)
            else:
                frame.paired |= old.paired
        return kept, bool(len(kept) < len(self.frames) or nearest >= config.queue_spacing)

    def settle(self, kept, frame, admitted, config):
        """Make the queue ``kept`` plus ``frame`` if ``admitted``, the newest ``queue_length``."""
        if admitted:
            kept.append(frame)
        self.frames = kept[-config.queue_length:]

    def pair(self, frame, config):
        """Pair ``frame`` with the queued frames, most excited motion first, within the budget.

        The pairing stage of Sec. VII (Fig. 3). Motions scoring below
        ``min_excitation`` (:func:`excitation`) and targets whose image change
        in a camera is below ``min_pixel_change`` are skipped; with
        ``pairing='novel'`` a partner already paired is skipped and the pair
        is recorded. New samples are limited to ``budget`` rows: a target seen
        in both frames of a pair gives, per camera where it moved, two samples
        (one per direction) of 2 rows in each of its N tiles.

        Returns
        -------
        pairs : list of PairedTargets
        skipped : int
            Target pairs skipped (too little motion or image change).
        """
        novel = config.pairing == 'novel'
        partners = [old for old in self.frames if not (novel and old.serial in frame.paired)]
        budget = config.budget
        cost = 4 * config.tilings  # two samples of 2 rows in each of N tiles
        skipped = 0
        pairs = []
        if not partners:
            return pairs, skipped
        H_forward = np.matmul(invert_transform(np.stack([old.pose for old in partners])),
                              frame.pose)  # ^{S_old} E_{S_new}
        score = excitation(H_forward, config.excitation_length)
        phi = np.stack([visuomotor.motion_features(H_forward),
                        visuomotor.motion_features(invert_transform(H_forward))], axis=1)
        common, starts, moved, ends = _partner_targets(frame, partners, config)
        for p in np.argsort(-score, kind='stable').tolist():
            old = partners[p]
            if score[p] < config.min_excitation:
                skipped += len(old.ids)
                continue
            if budget < cost:
                break
            if not common[p]:
                continue
            if novel:
                frame.paired.add(old.serial)
                old.paired.add(frame.serial)
            for c in range(2):
                rows = moved[c][ends[c][p]:ends[c][p + 1]]
                skipped += int(common[p]) - len(rows)
                rows = rows[:max(budget // cost, 0)]
                budget -= cost * len(rows)
                if len(rows):
                    pairs.append(_paired_targets(c, starts[rows], phi[p]))
        return pairs, skipped


def _partner_targets(frame, partners, config):
    """Return every partner's targets that the frame sees too, and where they moved.

    The queued frames' targets are stacked (ids sorted and unique in a
    frame). Returns ``common`` (partners,): how many targets each shares with
    ``frame``; ``starts`` (rows, 2, 4): the new and queued stereo states of
    each stacked target; per camera the stacked rows that moved by at least
    ``min_pixel_change`` (``moved``) and where each partner's begin in them
    (``ends`` (partners + 1,)).
    """
    sizes = np.array([len(old.ids) for old in partners])
    bounds = np.concatenate([[0], np.cumsum(sizes)])
    ids = np.concatenate([old.ids for old in partners])
    s_old = np.concatenate([old.states for old in partners]).reshape(-1, 4)
    at = np.minimum(np.searchsorted(frame.ids, ids), len(frame.ids) - 1)
    seen = frame.ids[at] == ids
    s_new = frame.states[at]
    change = np.hypot(s_new[:, 0::2] - s_old[:, 0::2], s_new[:, 1::2] - s_old[:, 1::2])
    seen_before = np.concatenate([[0], np.cumsum(seen)])
    moved = [np.flatnonzero(seen & (change[:, c] >= config.min_pixel_change)) for c in range(2)]
    return (seen_before[bounds[1:]] - seen_before[bounds[:-1]], np.stack([s_new, s_old], axis=1),
            moved, [np.searchsorted(rows, bounds) for rows in moved])


def _paired_targets(camera, starts, phi):
    """Return the :class:`PairedTargets` of stereo states ``starts`` (k, 2, 4): new, queued."""
    cam = starts[:, :, 2 * camera:2 * camera + 2]
    return PairedTargets(camera, starts, phi, cam, cam[:, ::-1])


def build_samples(pairs, normalisation):
    """Return the :class:`Samples` of ``pairs``: the sample building stage.

    Each target of a :class:`PairedTargets` gives two rows ``(phi, p1, p2)``,
    from which Eq. 12's rows are built (Eqs. 14-15's ``A_k``, ``b_k``): the
    forward one from the new state (``phi`` of ``^{S_old}E_{S_new}``, ``p1``
    new, ``p2`` queued) and the backward one from the queued state.

    Parameters
    ----------
    pairs : list of PairedTargets
    normalisation : ImageNormalisation
        Applied to ``p1`` and ``p2``.
    """
    if not pairs:
        return Samples(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), np.zeros((0, SAMPLE_WIDTH)))
    targets = np.array([len(pair.starts) for pair in pairs])
    m = 2 * int(targets.sum())
    data = np.empty((m, SAMPLE_WIDTH))
    of_pair = np.repeat(np.arange(len(pairs)), targets)   # each target's pair
    data[:, :12] = np.stack([pair.phi for pair in pairs])[of_pair].reshape(m, 12)
    data[:, 12:14] = np.concatenate([pair.before for pair in pairs]).reshape(m, 2)
    data[:, 14:16] = np.concatenate([pair.after for pair in pairs]).reshape(m, 2)
    cams = np.repeat(np.array([pair.camera for pair in pairs], dtype=np.int64), 2 * targets)
    states = np.concatenate([pair.starts for pair in pairs]).reshape(m, 4)
    data[:, 12:16] = normalisation.points(data[:, 12:16])
    return Samples(cams, states, data)
