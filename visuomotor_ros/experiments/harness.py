"""In-process experiment harness: the simulated WAM, the tracker and the learner, no ROS.

The experiments of Sec. VIII need thousands of frames; running them through
DDS would measure the transport, not the method. This harness drives the same
pieces the nodes use (``simulation.WamWorld``, ``tracking.ColourDetector``,
``core.learner.VisuomotorLearner``) in one process, on simulated time: the
learner sees only tracked features and the forward kinematics of the joint
positions, exactly as the learner node does.
"""

from dataclasses import dataclass
import json
import os
import tempfile
import time

import numpy as np

from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.kinematics import forward_kinematics
from visuomotor_ros.simulation import (CameraSpec, DISTORTION_WORLDS, NO_DISTORTION, SIDES,
                                       WamWorld, WorldConfig)
from visuomotor_ros.tracking import ColourDetector


@dataclass
class Frame:
    """One camera frame: simulated time, tracked features, the FK hand pose."""

    time: float
    features: dict
    pose: np.ndarray


def lens_options(distortion=None):
    """Return the :class:`WorldConfig` lens options of a world's distortion.

    Parameters
    ----------
    distortion : None, str or dict
        None: pinhole cameras. A name of
        :data:`~visuomotor_ros.simulation.DISTORTION_WORLDS`: 'pinhole',
        'model_family' (k1 = -0.25, k2 = 0.05, p1 = p2 = 0.001 in both cameras,
        what the rig model holds) or 'unmodeled' (the same plus k3 = 0.01 and
        the 1 px warp, which it does not). A dict with any of 'left', 'right'
        (plumb_bob ``(k1, k2, p1, p2, k3)``, zeros by default) and 'warp_px'
        (px, 0 by default).

    Returns
    -------
    dict
        ``left_distortion``, ``right_distortion`` and ``warp_px``.
    """
    if distortion is None:
        distortion = {}
    elif isinstance(distortion, str):
        if distortion not in DISTORTION_WORLDS:
            raise ValueError('unknown distortion world %r; known: %s'
                             % (distortion, ', '.join(DISTORTION_WORLDS)))
        distortion = DISTORTION_WORLDS[distortion]
    unknown = set(distortion) - {'left', 'right', 'warp_px'}
    if unknown:
        raise ValueError("distortion keys must be 'left', 'right', 'warp_px', got %s"
                         % sorted(unknown))
    return {'left_distortion': tuple(distortion.get('left', NO_DISTORTION)),
            'right_distortion': tuple(distortion.get('right', NO_DISTORTION)),
            'warp_px': float(distortion.get('warp_px', 0.0))}


class SimulatedRobot:
    """The simulated WAM with its stereo rig, seen through the colour tracker.

    Parameters
    ----------
    seed : int
        Seeds the world (pixel noise) and the exploration.
    noise_std : float
        Gaussian pixel noise of the rendered images (grey levels).
    rate : float
        Camera rate (Hz): simulated time between frames.
    width, height : int
        Image size.
    distortion : None, str or dict
        The cameras' lens distortion (see :func:`lens_options`): None (pinhole),
        'pinhole', 'model_family', 'unmodeled', or
        ``{'left': (k1, k2, p1, p2, k3), 'right': ..., 'warp_px': ...}``. The
        tracker sees the distorted images; the ground truth
        (:meth:`true_state`, :meth:`visible_at`) goes through the same lens.
    """

    def __init__(self, seed=0, noise_std=0.0, rate=30.0, width=640, height=480,
                 distortion=None):
        camera = CameraSpec(width=width, height=height, noise_std=noise_std)
        self.world = WamWorld(WorldConfig(camera=camera, seed=seed,
                                          **lens_options(distortion)))
        self.detector = ColourDetector()
        self.rng = np.random.default_rng(seed)
        self.period = 1.0 / rate
        self.home = self.world.hand_pose()

    def close(self):
        """Release the simulation."""
        self.world.close()

    def frame(self):
        """Render, track and return the current :class:`Frame`."""
        left, right = self.world.render_stereo()
        return Frame(self.world.time, self.detector.track(left, right),
                     forward_kinematics(self.world.joint_positions))

    def move(self, goal, max_time=6.0):
        """Move the hand to ``goal`` (^B E_S); yield a :class:`Frame` every camera period.

        Returns silently (no frames) when the goal is unreachable.
        """
        status = self.world.move_to(goal)
        if status.state == 'unreachable':
            return
        elapsed = 0.0
        while self.world.moving and elapsed < max_time:
            self.world.step(self.period)
            elapsed += self.period
            yield self.frame()

    def explore(self, motions, max_angle=0.3, max_translation=0.10, home_every=2,
                visible=None):
        """Yield frames of ``motions`` random motions around home, returning home regularly.

        A motion is drawn again when its goal would take a target of ``visible``
        (ids; default all) out of view, judged from the ground truth.
        """
        ids = sorted(visible) if visible is not None else None
        for k in range(motions):
            if home_every and k % home_every == 0:
                goal = self.home
            else:
                goal = self.random_goal(max_angle, max_translation, ids)
            yield from self.move(goal)

    def random_goal(self, max_angle, max_translation, ids=None, margin=20.0):
        """Draw a goal around home whose targets (``ids``) stay inside both images."""
        for _ in range(100):
            goal = self.home @ geometry.random_transform(self.rng, max_angle, max_translation)
            if self.visible_at(goal, ids, margin):
                return goal
        return self.home

    def targets_in_hand(self, pose):
        """Return the targets' homogeneous hand-frame coordinates (4, N) at hand ``pose``."""
        P = self.world.target_positions()
        return geometry.invert_transform(pose) @ np.c_[P, np.ones(len(P))].T

    def visible_at(self, pose, ids=None, margin=20.0):
        """Return True if the targets (``ids``) project inside both images at hand ``pose``."""
        P_S = self.targets_in_hand(pose)
        width, height = self.world.image_size
        for side in SIDES:
            if np.any((self.world.camera_matrix(side) @ P_S)[2] <= 0.0):
                return False
            u, v = self.world.pixels_from_hand_points(side, P_S[:3].T).T
            chosen = slice(None) if ids is None else list(ids)
            if (np.any(u[chosen] < margin) or np.any(u[chosen] > width - 1 - margin)
                    or np.any(v[chosen] < margin) or np.any(v[chosen] > height - 1 - margin)):
                return False
        return True

    def true_parameters(self, target, pose=None):
        """Return the exact pixel-unit parameters (2, 36) of a target at a hand pose.

        Eq. 11 of the pinhole cameras ``M``: exact without lens distortion; with
        it, the parameters of the pinhole part only (the observed motion is
        :meth:`true_state`'s).
        """
        pose = self.world.hand_pose() if pose is None else pose
        P_S = self.targets_in_hand(pose)[:3, target]
        return np.stack([visuomotor.parameters_from_camera(self.world.camera_matrix(side), P_S)
                         for side in ('left', 'right')])

    def true_state(self, target, pose=None):
        """Return the noise-free stereo point (Lx, Ly, Rx, Ry) of targets at a hand pose.

        The ground truth through both cameras' whole lens (pinhole, plumb_bob
        distortion, unmodelled warp), at any hand pose ``^B E_S`` (4, 4; the
        current one by default), visited or not.

        Parameters
        ----------
        target : int or sequence of int
            A target's index, or several.

        Returns
        -------
        array, shape (4,) for one target, (n, 4) for a sequence of n
        """
        pose = self.world.hand_pose() if pose is None else pose
        P_S = self.targets_in_hand(pose)[:3, np.atleast_1d(target)].T
        state = np.hstack([self.world.pixels_from_hand_points(side, P_S) for side in SIDES])
        return state if np.ndim(target) else state[0]

    def pose_for_state(self, target, state, start=None):
        """Return a hand pose near ``start`` that puts ``target`` at ``state`` (ground truth).

        Used to bring a target back to its initial state after a grasp change,
        as the paper's experiment 2 does (see :func:`pose_for_state`).
        """
        start = self.world.hand_pose() if start is None else start
        return pose_for_state(lambda E: self.true_state(target, E), state, start)


def pose_for_state(project, state, start, iterations=200, max_step=0.02):
    """Return a hand pose near ``start`` whose ``project(pose)`` (4,) is ``state``.

    Gauss-Newton on a hand motion's 6 DOF with minimal-norm steps, clipped to
    ``max_step`` (rad / m). A stereo point has 3 DOF (the epipolar
    constraint), so the 4 x 6 Jacobian has rank 3: its 4th singular value
    (~1e-9 of the largest) is cut by ``rcond``, or it would give huge steps.
    Raises ``RuntimeError`` if the state is not reached to 1e-3 px.
    """
    E = start.copy()
    for _ in range(iterations):
        base = project(E)
        r = state - base
        if np.abs(r).max() < 1e-6:
            break
        J = np.stack([project(E @ geometry.transform_from_twist(1e-6 * axis)) - base
                      for axis in np.eye(6)], axis=1) / 1e-6
        step = np.linalg.lstsq(J, r, rcond=1e-6)[0]
        norm = np.linalg.norm(step)
        if norm > max_step:
            step *= max_step / norm
        E = E @ geometry.transform_from_twist(step)
    miss = np.abs(state - project(E)).max()
    if miss > 1e-3:
        raise RuntimeError('could not bring the target back to its state (%.3g px off)' % miss)
    return E


class Progress:
    """Prints a progress line at most every ``period`` seconds of wall time."""

    def __init__(self, name, total, period=5.0):
        self.name, self.total, self.period = name, total, period
        self.start = self.last = time.time()

    def __call__(self, done, text=''):
        """Report ``done`` out of ``total`` (always on the last one)."""
        now = time.time()
        if now - self.last >= self.period or done >= self.total:
            self.last = now
            print('[%s] %d/%d %s (%.0f s)'
                  % (self.name, done, self.total, text, now - self.start), flush=True)


#: Where full runs write their JSON and figures (committed).
RESULTS = 'results'


def results_folder(results, smoke, name):
    """Return the output folder of a run: ``results`` if given, else a default.

    A smoke run (``--quick``, a subset) must never replace the committed
    full-run results: without an explicit folder it writes to a new temporary
    folder (``<tmp>/<name>-XXXX``); a full run writes to :data:`RESULTS`.

    Parameters
    ----------
    results : str or None
        The ``--results`` option.
    smoke : bool
        Whether this is a smoke run.
    name : str
        Prefix of the temporary folder.
    """
    if results:
        return results
    if smoke:
        return tempfile.mkdtemp(prefix=name + '-')
    return RESULTS


def write_report(folder, name, report):
    """Write ``report`` as ``folder/name.json``; return the path."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, name + '.json')
    with open(path, 'w') as stream:
        json.dump(report, stream, indent=2, default=_plain)
    return path


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError('cannot write %r to JSON' % (value,))


def pyplot():
    """Return matplotlib.pyplot with the headless Agg backend."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt
