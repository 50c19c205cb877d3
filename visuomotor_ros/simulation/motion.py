"""The WAM's motion: inverse kinematics, quintic joint-space trajectories, simulated time.

Pure numpy on ``core.kinematics`` (no pybullet): :func:`solve_ik` finds joint
positions within the limits for a hand pose, :class:`Arm` executes the motion
to it over simulated time and reports its :class:`MotionStatus`. The world
(:class:`~visuomotor_ros.simulation.world.WamWorld`) pushes the joint positions
to pybullet for rendering.
"""

from dataclasses import dataclass

import numpy as np

from visuomotor_ros.core.geometry import check_transform, rotation_angle, rotvec_from_rotation
from visuomotor_ros.core.kinematics import link_transforms, WAM_DH, WAM_READY
from visuomotor_ros.simulation.config import check_positive

#: Joint-space time scaling: quintic s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, peak ds/dtau.
PEAK_SPEED = 1.875
#: Goals are executed to this accuracy (m, rad) or reported unreachable.
IK_POSITION_TOLERANCE = 1e-6
IK_ANGLE_TOLERANCE = 1e-6
#: The clearance the arm and the rig keep above the table top (m).
TABLE_CLEARANCE = 0.03


@dataclass(frozen=True)
class IKResult:
    """The outcome of :func:`solve_ik`.

    Attributes
    ----------
    q : array, shape (n,)
        The best joint positions found (within the limits).
    success : bool
        True if ``q`` reaches the goal within the tolerances.
    position_error, angle_error : float
        Residual of ``q`` (m, rad).
    reason : str
        Why it failed ('' on success).
    """

    q: np.ndarray
    success: bool
    position_error: float
    angle_error: float
    reason: str = ''


def frames_with_base(q, dh=WAM_DH):
    """Return DH frames 0..n (n + 1, 4, 4): frame 0 is the first joint's frame in B."""
    frames = np.empty((dh.dof + 1, 4, 4))
    frames[0] = np.eye(4)
    frames[0, 2, 3] = dh.base_height
    frames[1:] = link_transforms(q, dh)
    return frames


def geometric_jacobian(frames):
    """Return the hand's geometric Jacobian (6, n) ``[v; w]`` in B from DH frames 0..n."""
    z = frames[:-1, :3, 2]
    p = frames[:-1, :3, 3]
    return np.vstack([np.cross(z, frames[-1, :3, 3] - p).T, z.T])


def pose_error(goal, E):
    """Return the position and rotation-vector errors (6,) taking pose ``E`` to ``goal``."""
    rotation = rotvec_from_rotation(goal[:3, :3] @ E[:3, :3].T)
    return np.concatenate([goal[:3, 3] - E[:3, 3], rotation])


def _refine(goal, q, dh, lower, upper, iterations):
    """Damped least squares from ``q``, clamped to the joint limits; return (q, error (6,))."""
    for _ in range(iterations):
        frames = frames_with_base(q, dh)
        error = pose_error(goal, frames[-1])
        if (np.linalg.norm(error[:3]) < IK_POSITION_TOLERANCE * 1e-2
                and np.linalg.norm(error[3:]) < IK_ANGLE_TOLERANCE * 1e-2):
            break
        J = geometric_jacobian(frames)
        damping = 1e-2 * min(1.0, np.linalg.norm(error)) + 1e-6
        dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), error)
        # Joints at a limit that would be pushed outward are frozen for this step.
        blocked = ((q <= lower) & (dq < 0.0)) | ((q >= upper) & (dq > 0.0))
        if np.any(blocked):
            J[:, blocked] = 0.0
            dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), error)
        largest = np.abs(dq).max()
        if largest > 0.3:
            dq *= 0.3 / largest
        q = np.clip(q + dq, lower, upper)
    return q, pose_error(goal, frames_with_base(q, dh)[-1])


def solve_ik(goal, q_start, dh=WAM_DH, seed=0, restarts=24, iterations=120, accept=None):
    """Return joint positions within the limits reaching the hand pose ``goal``.

    Damped least squares on the DH kinematics, started from ``q_start``, then
    from the ready pose, then from ``restarts`` seeded random configurations;
    the first start that converges wins (so the arm prefers nearby solutions).

    Parameters
    ----------
    goal : array, shape (4, 4)
        ``^B E_S`` to reach.
    q_start : array, shape (n,)
        The current joint positions.
    dh : DHTable
        The arm.
    seed : int
        Seeds the random restarts (the same call gives the same answer).
    restarts, iterations : int
        Random restarts and DLS iterations per start.
    accept : callable, optional
        ``accept(q) -> str``: '' if a converged solution is acceptable, else a
        reason (e.g. a collision); rejected solutions do not stop the search.

    Returns
    -------
    IKResult
    """
    goal = check_transform(goal, 'goal pose')
    lower, upper = np.asarray(dh.lower), np.asarray(dh.upper)
    rng = np.random.default_rng(seed)
    ready = WAM_READY if dh.dof == len(WAM_READY) else q_start
    starts = [np.clip(np.asarray(q, dtype=float), lower, upper) for q in (q_start, ready)]
    starts += list(rng.uniform(lower, upper, size=(restarts, dh.dof)))
    best, rejection = None, ''
    for q0 in starts:
        q, error = _refine(goal, q0, dh, lower, upper, iterations)
        p_err, a_err = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
        if p_err < IK_POSITION_TOLERANCE and a_err < IK_ANGLE_TOLERANCE:
            reason = accept(q) if accept is not None else ''
            if not reason:
                return IKResult(q, True, p_err, a_err)
            rejection = reason
        if best is None or p_err + 0.1 * a_err < best[1] + 0.1 * best[2]:
            best = (q, p_err, a_err)
    if rejection:
        return IKResult(best[0], False, best[1], best[2], rejection)
    return IKResult(best[0], False, best[1], best[2],
                    'no solution within the joint limits (best residual %.1f mm, %.2f deg)'
                    % (best[1] * 1e3, np.degrees(best[2])))


@dataclass(frozen=True)
class MotionStatus:
    """The state of the arm's motion towards the last goal.

    Attributes
    ----------
    state : str
        'idle' (no goal yet), 'moving', 'reached' or 'unreachable'.
    goal_id : object
        The caller's token of the goal (e.g. its stamp), echoed back.
    reason : str
        Why the goal is unreachable ('' otherwise).
    position_error, angle_error : float
        Final error of a reached goal (m, rad); NaN otherwise.
    duration : float
        Duration of the planned joint motion (s of simulated time).
    """

    state: str = 'idle'
    goal_id: object = None
    reason: str = ''
    position_error: float = float('nan')
    angle_error: float = float('nan')
    duration: float = 0.0


@dataclass(frozen=True)
class _Trajectory:
    """A joint-space motion with quintic time scaling, starting at ``start_ns``."""

    q0: np.ndarray
    q1: np.ndarray
    start_ns: int
    duration_ns: int
    goal: np.ndarray
    goal_id: object

    def at(self, time_ns):
        """Return the positions (n,), velocities (n,) and whether the motion is over."""
        tau = min(1.0, max(0.0, (time_ns - self.start_ns) / self.duration_ns))
        s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)
        ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 / (self.duration_ns * 1e-9)
        delta = self.q1 - self.q0
        if tau >= 1.0:
            return self.q1.copy(), np.zeros_like(delta), True
        return self.q0 + s * delta, ds * delta, False


def clearance_reason(q, hand_from_cameras, table_height, dh=WAM_DH):
    """Return '' if configuration ``q`` keeps the arm and the rig above the table, else why.

    Checks the joint origins from the elbow on, the flange and the cameras
    (``hand_from_cameras``: each ``^S E_C`` (4, 4)) against the table top plus
    :data:`TABLE_CLEARANCE` (a coarse collision check).
    """
    frames = link_transforms(q, dh)
    points = [frames[i, :3, 3] for i in range(2, dh.dof)]
    for hand_from_camera in hand_from_cameras:
        points.append((frames[-1] @ hand_from_camera)[:3, 3])
    lowest = min(p[2] for p in points)
    if lowest < table_height + TABLE_CLEARANCE:
        return ('the arm or the rig would hit the table (a point %.3f m above its top)'
                % (lowest - table_height))
    return ''


def reach_reason(goal, dh=WAM_DH):
    """Return why the hand pose ``goal`` (4, 4) is out of the arm's reach ('' if it may not be).

    The wrist centre must lie within the upper and lower arm's length of the shoulder.
    """
    wrist = goal[:3, 3] - dh.d[-1] * goal[:3, 2]
    shoulder = np.array([0.0, 0.0, dh.base_height])
    reach = np.hypot(dh.d[2], dh.a[2]) + np.hypot(dh.d[4], dh.a[3])
    distance = float(np.linalg.norm(wrist - shoulder))
    if distance > reach:
        return ('out of reach: the wrist centre would be %.3f m from the shoulder, '
                'the arm reaches %.3f m' % (distance, reach))
    return ''


class Arm:
    """The arm's joint state on simulated time, moved along joint-space trajectories.

    Time advances only through :meth:`step`; the arm moves only along the
    trajectory :meth:`move_to` planned (it never jumps).

    Parameters
    ----------
    config : WorldConfig
        Its ``start``, ``velocity_limits`` and ``seed`` (of the IK restarts).
    dh : DHTable
        The arm.

    Attributes
    ----------
    q, qd : array, shape (n,)
        Joint positions (rad) and velocities (rad/s); not to be written.
    time_ns : int
        Simulated time since the start (ns).
    status : MotionStatus
        The state of the motion towards the last goal.
    """

    def __init__(self, config, dh=WAM_DH):
        self.dh = dh
        self.seed = config.seed
        self.velocity_limits = config.velocity_limits
        self.time_ns = 0
        self.q = np.array(config.start)
        self.qd = np.zeros(dh.dof)
        self.status = MotionStatus()
        self._trajectory = None

    @property
    def moving(self):
        """True while a motion is being executed."""
        return self._trajectory is not None

    def hand_pose(self):
        """Return the hand pose ``^B E_S`` (4, 4) from the DH forward kinematics."""
        return link_transforms(self.q, self.dh)[-1]

    def move_to(self, goal, goal_id=None, accept=None):
        """Plan and start a motion of the hand to ``goal`` = ``^B E_S`` (4, 4).

        Solves the IK within the joint limits (``accept(q) -> str`` may refuse a
        solution, see :func:`solve_ik`), then moves in joint space with the
        quintic time scaling, as fast as the per-joint velocity limits allow.
        An unreachable goal leaves the current motion (or rest) untouched.

        Returns
        -------
        MotionStatus
            'moving', or 'unreachable' with the reason.

        Raises
        ------
        ValueError
            If ``goal`` is not a rigid transform (NaN, non-orthonormal, ...).
        """
        goal = check_transform(goal, 'goal pose')
        reason = reach_reason(goal, self.dh)
        result = None
        if not reason:
            result = solve_ik(goal, self.q, self.dh, seed=self.seed, accept=accept)
            reason = result.reason
        if reason:
            self.status = MotionStatus('unreachable', goal_id, reason)
            return self.status
        delta = np.abs(result.q - self.q)
        duration = max(1e-3, PEAK_SPEED * float(np.max(delta / self.velocity_limits)))
        self._trajectory = _Trajectory(self.q.copy(), result.q, self.time_ns,
                                       int(round(duration * 1e9)), goal, goal_id)
        self.status = MotionStatus('moving', goal_id, duration=duration)
        return self.status

    def step(self, dt):
        """Advance simulated time by ``dt`` seconds (> 0); return True if the arm moved."""
        dt_ns = int(round(check_positive('time step', dt) * 1e9))
        self.time_ns += max(1, dt_ns)
        if self._trajectory is None:
            return False
        self.q, self.qd, done = self._trajectory.at(self.time_ns)
        if done:
            goal, goal_id = self._trajectory.goal, self._trajectory.goal_id
            E = self.hand_pose()
            self.status = MotionStatus(
                'reached', goal_id, '', float(np.linalg.norm(goal[:3, 3] - E[:3, 3])),
                float(rotation_angle(goal[:3, :3] @ E[:3, :3].T)),
                self._trajectory.duration_ns * 1e-9)
            self._trajectory = None
        return True

    def stop(self):
        """Abandon the current motion: the arm stays where it is (velocities drop to 0)."""
        self._trajectory = None
        self.qd = np.zeros(self.dh.dof)
