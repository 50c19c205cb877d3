"""The learner's rig modes: the rig model, in ``hybrid`` with the image residual field.

``mode='rig'``: the global rig model of ``core.rig`` (both cameras and their
lens distortion in the hand frame), from which Eq. 11 gives any state's
parameters. ``mode='hybrid'``: the rig model learns the images as the image
residual field of ``core.residual`` explains them, and the field learns the
residuals of the frames to the rig model's points (what the model does not
hold). :class:`RigLearner` holds both and answers for states (n, 4).
"""

import numpy as np

from visuomotor_ros.core.residual import ImageResidual, parameters_through_field
from visuomotor_ros.core.rig import parameters_or_nan, RigModel
from visuomotor_ros.core.rig.rating import rate as rating_rate


#: The image residual field: knot spacing (px), bending penalty, ridge, frames sampled
#: (a uniform sample of the frames since the last change), and how often (frames) it is
#: fitted afresh to their residuals to the current rig model. 64 px knots hold a smooth
#: warp of 256 px period to ~2 % (cubic B-spline, four knots a period).
FIELD_SPACING, FIELD_SMOOTHING, FIELD_RIDGE, FIELD_FRAMES, FIELD_REFIT = 64.0, 0.01, 1e-3, 300, 10


class RigLearner:
    """The rig model (modes ``hybrid`` and ``rig``) and, in ``hybrid``, its residual field.

    Parameters
    ----------
    config : LearnerConfig
        Its ``rig`` settings and, in ``hybrid``, the ``residual_*`` ones.

    Attributes
    ----------
    rig : rig.RigModel
    field : residual.ImageResidual or None
        None in mode ``rig``.
    """

    def __init__(self, config):
        self.rig = RigModel(config.rig)
        self.field = None
        if config.mode == 'hybrid':
            self.field = ImageResidual(
                config.image_size, FIELD_SPACING, FIELD_SMOOTHING, FIELD_RIDGE,
                config.residual_forgetting,
                (config.residual_width, config.residual_tilings, config.residual_weight))
        self.frames = []      # the field's frames (ids, states, pose), a uniform sample
        self.seen = 0         # frames offered to that sample since the last change
        self._rng = np.random.default_rng(config.seed)

    @property
    def coverage(self):
        """Return the confidence's coverage, shape (2,): 1 once the rig is observable, else 0."""
        return np.full(2, self._coverage())

    def _coverage(self):
        """Return the coverage of both cameras as one float."""
        return 1.0 if self.rig.observable else 0.0

    def observe(self, ids, states, pose, gate_px):
        """Feed the rig model one frame, then the residual field its residuals (``hybrid``).

        Parameters
        ----------
        ids : array of int, shape (n,)
        states : array, shape (n, 4)
            Checked target ids and stereo states (px).
        pose : array, shape (4, 4)
            Hand pose ``^B E_S``.
        gate_px : float
            Residuals above this (px, any coordinate) are not learned by the field.

        Returns
        -------
        bool
            The rig model's change alarm (a grasp or camera change): the field
            is then down-weighted and learns nothing from this frame.
        """
        # The rig model learns the images as the field explains them.
        seen = self.in_model_image(states)
        step = self.rig.observe(dict(zip(ids.tolist(), seen)), pose)
        if step.alarm:
            # The residual field describes the cameras' images, which a grasp
            # change leaves as they were: down-weighted (to 10 %), it re-learns
            # quickly should the cameras themselves have changed.
            if self.field is not None:
                self.field.downweight(0.1)
                self.frames, self.seen = [], 0
        elif self.field is not None and self.rig.observable and len(ids):
            self._keep_frame(ids, states, pose)
            if self.seen % FIELD_REFIT == 1:
                self._refit_field(gate_px)
        return bool(step.alarm)

    def _keep_frame(self, ids, states, pose):
        """Keep the frame in the field's sample of frames (reservoir sampling, bounded)."""
        self.seen += 1
        frame = (np.array(ids), np.array(states, dtype=np.float64), np.array(pose))
        if len(self.frames) < FIELD_FRAMES:
            self.frames.append(frame)
            return
        index = int(self._rng.integers(self.seen))
        if index < FIELD_FRAMES:
            self.frames[index] = frame

    def _refit_field(self, gate_px):
        """Fit the field afresh to the sampled frames' residuals to the current rig model.

        A field that kept the residuals to the rig model's earlier estimates
        would hold what the rig model has learned since (stale residuals).
        """
        ids = np.concatenate([f[0] for f in self.frames])
        states = np.vstack([f[1] for f in self.frames])
        poses = np.concatenate([np.repeat(f[2][None], len(f[0]), axis=0) for f in self.frames])
        model = self.rig.reproject(ids, poses)  # every sampled frame's targets in one call
        residual = states - model
        keep = np.all(np.isfinite(model), axis=1) & (np.abs(residual).max(axis=1) <= gate_px)
        self.field.reset()
        self.field.update(model[keep], residual[keep])
        self.field.prepare()

    def in_model_image(self, states):
        """Return observed states (n, 4) in the rig model's image: corrected by the field.

        The field's correction (``x_m + delta(x_m) = state``) once it has learned
        anything; the states themselves in ``rig`` mode and before.
        """
        if self.field is None or not self.field.observations or not len(states):
            return states
        return self.field.correct(states)

    @staticmethod
    def rows(method, shape, states, *args):
        """Call a rig-model method on states (n, 4); NaN rows for the states it cannot take.

        The rig model refuses a whole call (ValueError) before its first
        estimate, or when one state triangulates behind a camera; then each
        state is tried alone. ``shape`` is the method's output shape per state.
        """
        try:
            return np.asarray(method(states, *args), dtype=np.float64).reshape(
                (len(states),) + shape)
        except ValueError:
            out = np.full((len(states),) + shape, np.nan)
        for n in range(len(states)):
            try:
                out[n] = np.asarray(method(states[n:n + 1], *args), dtype=np.float64)[0]
            except ValueError:
                continue
        return out

    def parameters(self, states):
        """Return the pixel-unit theta of states (n, 4), shape (n, 2, 36); NaN where none.

        Eq. 11 of the rig model's cameras at the triangulated point. With the
        image residual field, each state is first corrected to the rig model's
        image (``x_m + delta(x_m) = state``) and the parameters are carried
        through the field's local affine map.
        """
        if self.field is None:
            return parameters_or_nan(self.rig, states)
        model = self.field.correct(states)
        theta = parameters_or_nan(self.rig, model)
        return parameters_through_field(theta, model, self.field.offset(model),
                                        self.field.jacobian(model))

    def sigma_px(self, states):
        """Return the rig model's predicted pixel deviation (n, 2) of states (n, 4); NaN: none."""
        return self.rows(self.rig.sigma_px, (2,), states)

    def rate(self, states, ids=None, pose=None, rating=True):
        """Return theta, sigma_px, the confidence's value and tracking residuals of states.

        For finite states (n, 4): :meth:`parameters` (n, 2, 36), :meth:`sigma_px`
        (n, 2) (inf where theta is not finite), ``min_c coverage / (1 +
        sigma_px^2)`` (n,) and, with the targets' ``ids`` and the checked hand
        ``pose``, each target's residual to the rig model's image (n,)
        (``core.consistency``), all in one compiled pass
        (:func:`.rig.rating.rate`; ``rating=False``: the residuals alone):
        what the learner rates every target of a frame with.
        """
        return rating_rate(self.rig, states, self.field, ids, pose, rating, self._coverage())

    def predict(self, state, H):
        """Return the stereo point (4,) of ``state`` (4,) after hand motion ``H`` (4, 4).

        The rig model's exact prediction through its lens model; in ``hybrid``
        from the state corrected by the image residual field, the prediction
        moved back by the field where it lands.
        """
        if self.field is None:
            return self.rig.predict(state[None], H)[0]
        model = self.rig.predict(self.field.correct(state[None]), H)
        return (model + self.field.offset(model))[0]
