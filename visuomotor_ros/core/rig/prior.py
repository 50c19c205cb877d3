"""The information prior of the frames that left the rig model's window.

A frame leaving the window is not lost: its observations, linearised at the
current estimate, join an information prior on the cameras and points (the
recursive information form of the window), decayed by ``prior_decay`` per
eviction, so accuracy keeps growing with the data at a bounded cost per frame.
Every residual involves one target, so the prior's point blocks stay block
diagonal and it fits the Schur complement as the window's data do.
"""

import numpy as np

from visuomotor_ros.core.geometry import rotvec_from_rotation, skew
from visuomotor_ros.core.rig.camera import N_CAMERA
from visuomotor_ros.core.rig.solver import normal_equations, Problem


class InformationPrior:
    """Quadratic ``g . delta + delta^T H delta / 2`` in the cameras (30) and held points (3 m).

    Attributes
    ----------
    ids : array, shape (m,)
        The targets whose points it holds (sorted).
    H : array, shape (30 + 3 m, 30 + 3 m)
    g : array, shape (30 + 3 m,)
    cams : tuple
        The linearisation point's cameras ``(k, R, t, d)``.
    points : array, shape (m, 3)
        The linearisation point's base-frame points.
    """

    def __init__(self, cams):
        self.clear(cams)

    def clear(self, cams):
        """Forget the information of evicted frames; linearise at ``cams`` from now on."""
        self.ids = np.zeros(0, dtype=np.int64)
        self.H = np.zeros((2 * N_CAMERA, 2 * N_CAMERA))
        self.g = np.zeros(2 * N_CAMERA)
        self.cams = tuple(a.copy() for a in cams)
        self.points = np.zeros((0, 3))

    def delta(self, cams, points_by_id):
        """Tangent step (30 + 3 m,) from the prior's linearisation point."""
        k0, R0, t0, d0 = self.cams
        k, R, t, d = cams
        delta = np.empty(2 * N_CAMERA + 3 * len(self.ids))
        for c in range(2):
            o = c * N_CAMERA
            delta[o:o + 5] = k[c] - k0[c]
            delta[o + 5:o + 8] = rotvec_from_rotation(R[c] @ R0[c].T)
            delta[o + 8:o + 11] = t[c] - t0[c]
            delta[o + 11:o + 15] = d[c] - d0[c]
        delta[2 * N_CAMERA:] = (points_by_id - self.points).ravel()
        return delta

    def slots(self, problem):
        """Return the problem's target slots, (m,), of the prior's targets."""
        return np.searchsorted(problem.ids, self.ids)

    def cost(self, problem, cams, points):
        """Return the prior's cost ``g . delta + delta^T H delta / 2`` at an estimate."""
        if not self.H.any():
            return 0.0
        delta = self.delta(cams, points[self.slots(problem)])
        return float(self.g @ delta + 0.5 * delta @ self.H @ delta)

    def add_to(self, problem, cams, points, U, V, W, b_c, b_X):
        """Add the prior's terms to the full normal equations in place; return its cost."""
        if not self.H.any():
            return 0.0
        slots = self.slots(problem)
        delta = self.delta(cams, points[slots])
        H = self.H
        gradient = self.g + H @ delta
        c = 2 * N_CAMERA
        U += H[:c, :c]
        b_c -= gradient[:c]
        for n, j in enumerate(slots):
            block = slice(c + 3 * n, c + 3 * n + 3)
            V[j] += H[block, block]
            W[j] += H[:c, block]
            b_X[j] -= gradient[block]
        return float(self.g @ delta + 0.5 * delta @ H @ delta)

    def absorb(self, frame, ids, cams, point_of, scale, loss, decay):
        """Fold an evicted frame's linearised observations in (then decay the prior).

        ``ids`` (sorted) are the frame's targets with points, ``point_of(i)``
        gives target i's current base-frame point. The frame's factors are
        linearised at ``cams`` with the current robust weights (residual level
        ``scale``); the old prior is moved to the same linearisation point first
        (its gradient re-evaluated there).
        """
        points = np.array([point_of(i) for i in ids])
        problem = Problem([frame], ids, points)
        _, U, V, W, b_c, b_X, _ = normal_equations(
            problem, cams, points, scale, np.ones(2 * N_CAMERA, dtype=bool), loss)
        union = np.union1d(self.ids, ids)
        c = 2 * N_CAMERA
        size = c + 3 * len(union)
        H, g = np.zeros((size, size)), np.zeros(size)
        old = np.searchsorted(union, self.ids)
        index = np.concatenate([np.arange(c)]
                               + [c + 3 * j + np.arange(3) for j in old]).astype(int)
        if self.H.any():
            current = np.array([point_of(i) for i in self.ids]).reshape(-1, 3)
            delta = self.delta(cams, current)
            H[np.ix_(index, index)] = self.H
            g[index] = self.g + self.H @ delta
        H[:c, :c] += U
        g[:c] -= b_c
        for n, j in enumerate(np.searchsorted(union, ids)):
            block = slice(c + 3 * j, c + 3 * j + 3)
            H[block, block] += V[n]
            H[:c, block] += W[n]
            H[block, :c] += W[n].T
            g[block] -= b_X[n]
        self.H, self.g, self.ids = decay * H, decay * g, union
        self.cams = tuple(a.copy() for a in cams)
        self.points = np.array([point_of(i) for i in union])

    def move(self, D_R, t_D):
        """Carry the prior through a mounting change ``^C E_S <- ^C E_S D`` of both cameras.

        Its factors constrained the old poses; with ``R_old = R D_R^T`` and
        ``t_old = t - R D_R^T t_D`` they constrain the new ones, and with the
        linearisation point moved the same way the tangent map is the identity
        but for ``dt_old = dt + [R0 t_D]x dw`` (first order). K, the distortion
        and the base-frame points are untouched by the change.
        """
        k0, R0, t0, d0 = self.cams
        T = np.eye(len(self.g))
        for c in range(2):
            o = c * N_CAMERA
            T[o + 8:o + 11, o + 5:o + 8] = skew(R0[c] @ t_D)
        self.cams = (k0, R0 @ D_R, t0 + R0 @ t_D, d0)
        self.H = T.T @ self.H @ T
        self.g = T.T @ self.g

    def drop(self, i):
        """Marginalise target ``i``'s point out of the prior (Schur complement)."""
        where = np.flatnonzero(self.ids == i)
        if not len(where):
            return
        c = 2 * N_CAMERA
        drop = c + 3 * int(where[0]) + np.arange(3)
        keep = np.setdiff1d(np.arange(len(self.g)), drop)
        H, g = self.H, self.g
        Hbb = H[np.ix_(drop, drop)]
        inverse = np.linalg.pinv(Hbb)
        Hab = H[np.ix_(keep, drop)]
        self.H = H[np.ix_(keep, keep)] - Hab @ inverse @ Hab.T
        self.g = g[keep] - Hab @ inverse @ g[drop]
        self.ids = np.delete(self.ids, where[0])
        self.points = np.delete(self.points, where[0], axis=0)
