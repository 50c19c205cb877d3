"""The rig model's orchestrator: :class:`RigModel` takes frames and answers queries.

It composes the rooms of the package: the window and targets (:mod:`.window`),
the start (:mod:`.start`), the robust window solver (:mod:`.solver`) with the
information prior (:mod:`.prior`), change detection (:mod:`.change`),
observability (:mod:`.observability`), the cameras (:mod:`.camera`) and the
checkpoints (:mod:`.state`).
"""

import math

import numpy as np

from visuomotor_ros.core import visuomotor
from visuomotor_ros.core.geometry import (check_finite, check_transform, check_transforms,
                                          invert_transform)
from visuomotor_ros.core.rig import camera, change, solver, start, state
from visuomotor_ros.core.rig.change import Monitor
from visuomotor_ros.core.rig.config import RigConfig, RigStatus, RigStep
from visuomotor_ros.core.rig.observability import (Excitation, reference_transforms,
                                                   sigma_of, update_status)
from visuomotor_ros.core.rig.prior import InformationPrior
from visuomotor_ros.core.rig.solver import Fit
from visuomotor_ros.core.rig.window import Window


class RigModel:
    """Online estimator of a stereo rig in the hand frame (two cameras with distortion).

    Parameters
    ----------
    config : RigConfig, optional
    **settings
        Fields of :class:`RigConfig`, as a shortcut.
    """

    def __init__(self, config=None, **settings):
        if config is None:
            config = RigConfig(**settings)
        elif settings:
            raise ValueError('pass either a RigConfig or settings, not both')
        if not isinstance(config, RigConfig):
            raise ValueError('config must be a RigConfig')
        self.config = config
        width, height = config.image_size
        self._centre = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
        self._half = max(width, height) / 2.0
        self._references = reference_transforms()
        self.reset()

    def reset(self):
        """Forget everything (cameras, window, targets, counters)."""
        self._cams = (np.zeros((2, 5)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)),
                      np.zeros((2, 4)))
        self._phase = 'collecting'
        self._window = Window()
        self._previous = None  # the cameras before a fresh start: a candidate for it
        self._fit = Fit()
        self._monitor = Monitor()
        self._excitation = Excitation()
        self._prior = InformationPrior(self._cams)
        self._triangulate = camera.LastTriangulation()
        self._pinhole = camera.LastAnswer(camera.pinhole)

    # ------------------------------------------------------------------ observe
    def observe(self, features, pose):
        """Learn from one frame.

        Parameters
        ----------
        features : mapping
            ``{target_id: (Lx, Ly, Rx, Ry)}``, pixels.
        pose : array, shape (4, 4)
            Hand pose ``^B E_S`` from forward kinematics.

        Returns
        -------
        RigStep

        Raises
        ------
        ValueError
            On bad features or a non-rigid pose; the model is then unchanged.
        """
        ids, xy = visuomotor.check_features(features)
        pose = check_transform(pose, 'pose')
        if np.abs(pose[:3, 3]).max() > 1e3 or np.abs(xy).max(initial=0.0) > 1e6:
            raise ValueError('pose translation (m) or features (px) out of range')
        self._window.serial += 1
        if not len(ids):
            return RigStep(False, 0, (), 0.0, False)
        keep, innovation, alarm = change.judge(self, ids, xy, pose)
        rejected = tuple(int(i) for i in ids[~keep])
        self._monitor.rejected += len(rejected)
        ids, xy = ids[keep], xy[keep]
        if not len(ids):
            update_status(self)
            return RigStep(False, 0, rejected, innovation, alarm)
        used = self._add_frame(ids, xy, pose)
        self._solve(alarm)
        update_status(self)
        return RigStep(True, 4 * used, rejected, float(innovation), alarm)

    def _start_again(self, keep_frames=False):
        """Go back to collecting (a wrong model, or cameras that changed): a new start.

        The window's frames are kept for the new start when they are still
        valid (a wrong start), dropped after a change of the cameras.
        """
        if self._phase != 'collecting' and camera.valid(self._cams):
            self._previous = tuple(a.copy() for a in self._cams)
        self._phase = 'collecting'
        self._monitor.untrust()
        self._clear_prior()
        if not keep_frames:
            self._window.clear(points=True)

    def _clear_prior(self):
        self._prior.clear(self._cams)
        self._excitation.clear()

    def _level(self):
        """Return the residual level that normalises innovations (px)."""
        return max(self._fit.scale, self.config.min_scale_px)

    def _forget_target(self, i):
        """Drop target ``i``'s point and its observations from the window and the prior."""
        self._prior.drop(i)
        self._window.forget(i)

    def _add_frame(self, ids, xy, pose):
        """Enter the frame in the window, new targets in the table (LRU beyond the cap)."""
        window = self._window
        ids, xy = window.enter(ids, xy, pose, self.config.max_targets, self._forget_target)
        if len(window.frames) > self.config.window:
            index = window.redundant(self.config.recent, self.config.excitation_length)
            if self._phase != 'collecting':
                self._absorb(window.frames[index])
            del window.frames[index]
        if self._phase != 'collecting':
            window.place_new(self._cams, ids, xy, pose)
        return len(ids)

    def _absorb(self, frame):
        """Fold an evicted frame into the information prior and the excitation."""
        targets = self._window.targets
        ids = np.array(sorted(int(i) for i in frame.ids if targets[int(i)][0] is not None),
                       dtype=np.int64)
        if not len(ids) or not math.isfinite(self._fit.scale):
            return
        self._prior.absorb(frame, ids, self._cams, lambda i: targets[int(i)][0],
                           self._fit.scale, self.config.loss, self.config.prior_decay)
        self._excitation.add(frame)

    def _solve(self, alarm):
        """Start, re-fit the mounting (after an alarm) or refine, by phase."""
        if self._phase == 'collecting':
            start.try_start(self)
        elif self._phase == 'mount':
            solver.solve_mount(self, 10 if alarm else self.config.iterations)
            if self._excited():
                self._phase = 'full'
                self._monitor.refits += 1
                solver.solve_full(self, self.config.init_iterations)
        else:
            solver.solve_full(self, self.config.iterations)

    # ------------------------------------------------------------ observability
    def _excited(self):
        return self._excitation.excited(self._window.frames, self.config)

    @property
    def observable(self):
        """True once the data fix the model (see :class:`RigStatus`)."""
        return self._monitor.observable

    @property
    def initialised(self):
        """True once the model has cameras (observable or not)."""
        return self._phase != 'collecting'

    def status(self):
        """Return the :class:`RigStatus` of the model."""
        m, fit = self._monitor, self._fit
        return RigStatus(
            observable=m.observable, reason=m.reason, frames=len(self._window.frames),
            rows=self._window.rows(),
            reprojection_rms_px=fit.rms if self.initialised else math.inf,
            sigma_px=m.sigma, alarms=m.alarms, refits=m.refits, phase=self._phase,
            targets=len(self._window.targets), scale_px=fit.scale, condition=fit.condition,
            distortion_free=fit.free_distortion, frames_seen=self._window.serial,
            rejected=m.rejected, reinitialised=m.reinitialised, restarts=m.restarts,
            outliers=fit.outliers)

    # ------------------------------------------------------------------ outputs
    def _require(self):
        if not self.initialised:
            raise ValueError('the rig model is not initialised yet (%s)' % self._monitor.reason)

    def cameras(self):
        """Return the pinhole parts ``K [R | t]`` (2, 3, 4): hand frame to undistorted pixels."""
        self._require()
        return camera.pinhole(self._cams)

    def intrinsics(self):
        """Return ``K`` per camera (2, 3, 3)."""
        self._require()
        return camera.intrinsic_matrix(self._cams[0])

    def distortion(self):
        """Return ``(k1, k2, p1, p2)`` per camera (2, 4)."""
        self._require()
        return self._cams[3].copy()

    def camera_poses_inverse(self):
        """Return ``^C E_S`` per camera (2, 4, 4)."""
        self._require()
        return camera.poses_inverse(self._cams)

    def camera_poses(self):
        """Return ``^S E_C`` per camera (2, 4, 4): the cameras' poses in the hand frame."""
        return invert_transform(self.camera_poses_inverse())

    @staticmethod
    def _check_states(states):
        states = check_finite('states', states)
        if states.ndim not in (1, 2) or states.shape[-1] != 4:
            raise ValueError('states must have shape (n, 4) or (4,), got %s' % (states.shape,))
        return np.atleast_2d(states), states.ndim == 1

    def triangulate(self, states):
        """Return the hand-frame points (n, 3) of stereo states (n, 4) (or (3,) of (4,)).

        Optimal two-view triangulation through the distortion
        (:func:`.camera.triangulate`). Raises ``ValueError`` before the start,
        on bad states, or when a state's point falls behind a camera.
        """
        self._require()
        states, single = self._check_states(states)
        P, ok = self._triangulate(self._cams, states)
        if not ok.all():
            raise ValueError('states %s triangulate behind a camera' % np.flatnonzero(~ok))
        return P[0] if single else P

    def parameters(self, states):
        """Return Eq. 11's pixel-unit theta (n, 2, 36) of any stereo states (n, 4).

        ``theta_c = parameters_from_camera(A_c M_c, P)`` at the triangulated
        point P, ``A_c`` the local affine linearisation of the lens
        (:func:`.camera.parameters`; ``A_c = I`` without distortion). Raises
        ``ValueError`` where :func:`parameters_or_nan` gives NaN rows.
        """
        self._require()
        states, single = self._check_states(states)
        theta = camera.parameters(self._cams, self.triangulate(states).reshape(-1, 3))
        return theta[0] if single else theta

    def predict(self, states, H):
        """Return the stereo points (n, 4) of states (n, 4) after hand motion H (4, 4).

        ``H = ^{S2}E_{S1}``: triangulate, move, project through the distortion.
        """
        self._require()
        states, single = self._check_states(states)
        H = check_transform(H, 'H')
        P = self.triangulate(states).reshape(-1, 3)
        out = camera.stereo(self._cams, P @ H[:3, :3].T + H[:3, 3])
        return out[0] if single else out

    def project(self, points):
        """Return the stereo points (n, 4) of hand-frame points (n, 3) through both cameras."""
        self._require()
        return camera.stereo(self._cams, check_finite('points', points, (None, 3)))

    def reproject(self, ids, pose):
        """Return the model's stereo points (n, 4) of targets ``ids`` at hand pose ``pose``.

        ``pose`` is one hand pose (4, 4) for every target, or one per target
        (n, 4, 4) (targets of many frames in one call). Each target's point is
        the model's own estimate (in the base frame); NaN rows for targets the
        model has no point for. The difference to the observed points is what
        the model does not hold (its residual).
        """
        self._require()
        poses = check_transforms(pose, 'pose')
        poses = poses[None].repeat(len(ids), axis=0) if poses.ndim == 2 else poses
        if poses.shape != (len(ids), 4, 4):
            raise ValueError('pose must be (4, 4) or one per target, got %s' % (poses.shape,))
        out = np.full((len(ids), 4), np.nan)
        known = [n for n, i in enumerate(ids)
                 if self._window.targets.get(int(i), [None])[0] is not None]
        if known:
            X = self._window.points([ids[n] for n in known])
            E = poses[known]
            P = np.matmul((X - E[:, :3, 3])[:, None, :], E[:, :3, :3])[:, 0]  # R^T (X - t)
            out[known] = camera.stereo(self._cams, P)
        return out

    def sigma_px(self, states):
        """Return the predicted pixel std (n, 2) of states (n, 4) at the reference motions.

        The camera covariance (the camera block of the inverse normal matrix,
        scaled by the robust residual variance) propagated to the predictions
        of 0.1 rad / 3 cm motions about / along each axis (RMS over them);
        ``inf`` before the start, when ill-conditioned, or where a state does
        not triangulate.
        """
        states, single = self._check_states(states)
        if not self.initialised or self._fit.covariance is None:
            sigma = np.full((len(states), 2), np.inf)
        else:
            P, ok = self._triangulate(self._cams, states)
            sigma = sigma_of(self._cams, self._fit.covariance, self._references, P, ok)
        return sigma[0] if single else sigma

    # ------------------------------------------------------------- checkpoints
    def get_state(self):
        """Return everything as plain arrays ``{name: ndarray}`` (for checkpoints)."""
        return state.get_state(self)

    def set_state(self, arrays):
        """Restore :meth:`get_state`'s arrays; refuse inconsistent ones with ``ValueError``.

        The model is unchanged when they are refused.
        """
        state.set_state(self, arrays)


def parameters_or_nan(model, states):
    """Return :meth:`RigModel.parameters` of states (n, 4), NaN rows for states without.

    A state has none before the model's start, when it triangulates behind a
    camera or has ``c4 = 0``.
    """
    states, single = model._check_states(states)
    if not model.initialised:
        theta = np.full((len(states), 2, visuomotor.N_PARAMETERS), np.nan)
    else:
        P, ok = model._triangulate(model._cams, states)
        theta = camera.parameters(model._cams, P, missing=True, M=model._pinhole(model._cams))
        theta[~ok] = np.nan
    return theta[0] if single else theta
