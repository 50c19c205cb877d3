"""The rig model's window of frames and its table of targets.

A bounded window of frames (the most recent ones plus keyframes kept for
their diversity of hand poses) and a bounded set of targets (least recently
seen evicted first). Each target's entry is ``[point (3,) in the base frame
or None, last seen (frame serial), consecutive jumps]``.
"""

import numpy as np

from visuomotor_ros.core.geometry import rotation_angle
from visuomotor_ros.core.rig.camera import triangulate
from visuomotor_ros.core.rig.solver import Problem


class Frame:
    """One frame of the window: its serial number, hand pose, target ids and points."""

    __slots__ = ('serial', 'pose', 'ids', 'xy')

    def __init__(self, serial, pose, ids, xy):
        self.serial, self.pose, self.ids, self.xy = serial, pose, ids, xy


class Window:
    """The frames (list of :class:`Frame`), the targets (``{id: entry}``) and the frame serial."""

    def __init__(self):
        self.frames = []
        self.targets = {}  # id -> [point (3,) or None, last_seen, jumps]
        self.serial = 0

    def rows(self):
        """Return the residual rows of the window (4 per observation)."""
        return 4 * sum(len(f.ids) for f in self.frames)

    def counts(self):
        """Return ``{id: observations in the window}``."""
        counts = {}
        for frame in self.frames:
            for i in frame.ids:
                counts[int(i)] = counts.get(int(i), 0) + 1
        return counts

    def known(self, ids):
        """Whether each of targets ``ids`` (n,) has a point: (n,) bool."""
        return np.array([self.targets.get(int(i), [None])[0] is not None for i in ids])

    def points(self, ids):
        """Return the base-frame points, (n, 3), of targets ``ids`` that have one."""
        return np.array([self.targets[int(i)][0] for i in ids])

    def forget(self, i):
        """Drop target ``i``'s point and its observations from the window."""
        self.targets[i][0] = None
        self.targets[i][2] = 0
        for frame in self.frames:
            mask = frame.ids != i
            if not mask.all():
                frame.ids, frame.xy = frame.ids[mask], frame.xy[mask]
        self.frames = [f for f in self.frames if len(f.ids)]

    def clear(self, points):
        """Drop the frames and reset the targets' jump counts; with ``points`` their points too."""
        self.frames = []
        for entry in self.targets.values():
            if points:
                entry[0] = None
            entry[2] = 0

    def enter(self, ids, xy, pose, max_targets, forget):
        """Enter a frame (serial ``self.serial``); return its ids and points (those held).

        New targets join the table; beyond ``max_targets`` the least recently
        seen target not in this frame is evicted (``forget(id)`` first, then
        its entry), and a new target finds no room if none can be.
        """
        present = set(int(i) for i in ids)
        for i in ids:
            i = int(i)
            if i not in self.targets:
                candidates = [(e[1], t) for t, e in self.targets.items() if t not in present]
                if len(self.targets) >= max_targets:
                    if not candidates:
                        continue
                    oldest = min(candidates)[1]
                    forget(oldest)
                    del self.targets[oldest]
                self.targets[i] = [None, self.serial, 0]
            self.targets[i][1] = self.serial
        held = np.array([int(i) in self.targets for i in ids], dtype=bool)
        ids, xy = ids[held], xy[held]
        self.frames.append(Frame(self.serial, pose, ids, xy))
        return ids, xy

    def place_new(self, cams, ids, xy, pose):
        """Give this frame's targets without a point one, triangulated from it."""
        new = [n for n, i in enumerate(ids) if self.targets[int(i)][0] is None]
        if new:
            P, ok = triangulate(cams, xy[new])
            for n, p, good in zip(new, P, ok):
                if good:
                    self.targets[int(ids[n])][0] = pose[:3, :3] @ p + pose[:3, 3]

    def redundant(self, recent, excitation_length):
        """Return the index of the keyframe whose hand pose is nearest another frame's.

        The last ``recent`` frames are always kept; the distance is the
        rotation angle (rad) plus the translation over ``excitation_length`` (m).
        """
        old = self.frames[:len(self.frames) - recent]
        poses = np.array([f.pose for f in self.frames])
        R = poses[:, :3, :3]
        relative = np.einsum('aji,bjk->abik', R[:len(old)], R)
        angle = rotation_angle(relative)
        shift = np.linalg.norm(poses[:len(old), None, :3, 3] - poses[None, :, :3, 3], axis=-1)
        distance = angle + shift / excitation_length
        distance[np.arange(len(old)), np.arange(len(old))] = np.inf
        return int(np.argmin(distance.min(axis=1)))

    def problem(self, prior_ids):
        """Return the window's observations of targets with points (:class:`.solver.Problem`).

        Targets neither seen in the window nor held by the prior (``prior_ids``) are left out.
        """
        ids = np.array(sorted(i for i, e in self.targets.items() if e[0] is not None),
                       dtype=np.int64)
        points = np.array([self.targets[int(i)][0] for i in ids]).reshape(-1, 3)
        problem = Problem(self.frames, ids, points)
        seen = (problem.onehot.sum(axis=1) > 0) | np.isin(ids, prior_ids)
        if not seen.all():
            problem = Problem(self.frames, ids[seen], points[seen])
        return problem

    def triangulate_missing(self, cams):
        """Give every window target without a point one, from its latest observation."""
        for frame in reversed(self.frames):
            for i, value in zip(frame.ids, frame.xy):
                entry = self.targets[int(i)]
                if entry[0] is None:
                    P, ok = triangulate(cams, value[None])
                    if ok[0]:
                        entry[0] = frame.pose[:3, :3] @ P[0] + frame.pose[:3, 3]

    def latest_points(self, prior_ids):
        """Return the hand-frame points (n, 3) of the window's targets at their latest frame.

        These are the model's estimates of the targets' latest states: the
        reference states of the status' ``sigma_px``. Only targets seen in at
        least three frames of the window (or held by the prior, ``prior_ids``)
        count when there are any: a target seen once (a new id, perhaps a
        mis-track) has a poorly known point and says nothing about the cameras.
        """
        held = set(int(i) for i in prior_ids)
        established = {i for i, c in self.counts().items() if c >= 3 or i in held}
        seen, points = set(), []
        for frame in reversed(self.frames):
            for i in frame.ids:
                i = int(i)
                X = self.targets[i][0]
                if i not in seen and X is not None and (i in established or not established):
                    seen.add(i)
                    points.append((X - frame.pose[:3, 3]) @ frame.pose[:3, :3])
        return np.array(points).reshape(-1, 3)
