"""Standard-DH forward kinematics, with the 7-DOF Barrett WAM as the default arm.

``A_i = Rz(theta_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; the hand frame S
of the paper is the frame of the last link (the flange). The base frame B is
the robot's mounting plane, ``base_height`` below the J1/J2 axes.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core.geometry import check_finite


@dataclass(frozen=True)
class DHTable:
    """A serial arm in standard DH form, with joint limits.

    Attributes
    ----------
    a, alpha, d, offset : tuple of float, length n
        DH parameters (metres, radians).
    lower, upper : tuple of float, length n
        Joint limits (rad).
    base_height : float
        Height of the first joint frame above the base frame B (m).
    names : tuple of str, length n
        Joint names, as in ``sensor_msgs/JointState``.
    """

    a: tuple
    alpha: tuple
    d: tuple
    offset: tuple
    lower: tuple
    upper: tuple
    base_height: float = 0.0
    names: tuple = ()

    def __post_init__(self):
        """Check that all columns have one entry per joint and the limits are ordered."""
        n = len(self.a)
        for field in ('alpha', 'd', 'offset', 'lower', 'upper'):
            if len(getattr(self, field)) != n:
                raise ValueError('DH table column %s has %d entries, expected %d'
                                 % (field, len(getattr(self, field)), n))
        if self.names and len(self.names) != n:
            raise ValueError('DH table has %d joint names for %d joints' % (len(self.names), n))
        values = np.array([self.a, self.alpha, self.d, self.offset, self.lower, self.upper],
                          dtype=float)
        if not np.all(np.isfinite(values)) or not np.isfinite(self.base_height):
            raise ValueError('DH table contains NaN or Inf')
        if np.any(np.asarray(self.lower) > np.asarray(self.upper)):
            raise ValueError('DH table has a lower joint limit above its upper limit')

    @property
    def dof(self):
        """Number of joints."""
        return len(self.a)


WAM_JOINT_NAMES = tuple('wam_joint_%d' % i for i in range(1, 8))

#: The Barrett WAM 7-DOF (manual D1001 / libbarrett), standard DH, metres and radians.
WAM_DH = DHTable(
    a=(0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0),
    alpha=(-np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, 0.0),
    d=(0.0, 0.0, 0.55, 0.0, 0.30, 0.0, 0.06),
    offset=(0.0,) * 7,
    lower=(-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0),
    upper=(2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0),
    base_height=0.346,
    names=WAM_JOINT_NAMES,
)

#: A forward/down ready pose: the flange ~0.60 m forward, ~0.51 m above the mount.
WAM_READY = (0.0, 0.6, 0.0, 1.9, 0.0, 0.0, 0.0)


def dh_transform(theta, d, a, alpha):
    """Return the standard-DH link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, shape (4, 4)."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def link_transforms(q, dh=WAM_DH):
    """Return ``^B E_i`` of every link frame i = 1..n, shape (n, 4, 4).

    Parameters
    ----------
    q : array, shape (n,)
        Joint positions (rad).
    dh : DHTable
        The arm; the WAM by default.
    """
    q = check_finite('joint positions', q, (dh.dof,))
    E = np.eye(4)
    E[2, 3] = dh.base_height
    frames = np.empty((dh.dof, 4, 4))
    for i in range(dh.dof):
        E = E @ dh_transform(q[i] + dh.offset[i], dh.d[i], dh.a[i], dh.alpha[i])
        frames[i] = E
    return frames


def forward_kinematics(q, dh=WAM_DH):
    """Return the hand pose ``^B E_S`` (4, 4) for joint positions ``q`` (n,)."""
    return link_transforms(q, dh)[-1]


def within_limits(q, dh=WAM_DH, margin=0.0):
    """Return True if every joint of ``q`` lies within the DH table's limits (+ ``margin``)."""
    q = np.asarray(q, dtype=np.float64)
    return bool(np.all(q >= np.asarray(dh.lower) - margin)
                and np.all(q <= np.asarray(dh.upper) + margin))
