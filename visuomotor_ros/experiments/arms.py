"""The learner arms every experiment compares, on identical frames.

- ``paper``: the paper's tiles with Eq. 12's algebraic RLS (``mode='paper'``);
- ``tiles``: tiles only, the prediction-error RLS (``mode='extended'``);
- ``rig``: the global stereo-rig model alone (``mode='rig'``, ``core.rig``);
- ``hybrid``: the rig model with an image residual field (``mode='hybrid'``,
  the core's default).

Every arm is the core's ``LearnerConfig`` defaults (the paper's configuration:
32 px tiles, 32 tilings) with only ``mode`` set, unless an experiment says
otherwise; an experiment's own options (image size, capacity) go on top.
"""

from dataclasses import asdict

import numpy as np

from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner

#: Arm name -> ``LearnerConfig.mode``.
MODES = {'paper': 'paper', 'tiles': 'extended', 'rig': 'rig', 'hybrid': 'hybrid'}
ARMS = tuple(MODES)
#: Arms whose learner holds a rig model (their followed quantity is the learner's prediction).
RIG_ARMS = ('rig', 'hybrid')
#: The arm that stands for the package's default learner (the reports' ``ours``).
DEFAULT = 'hybrid'
COLOURS = {'paper': 'tab:blue', 'tiles': 'tab:orange', 'rig': 'tab:green',
           'hybrid': 'tab:red'}


def check_arms(arms):
    """Return ``arms`` as a tuple; raise ``ValueError`` for an unknown name."""
    arms = tuple(arms)
    unknown = [a for a in arms if a not in MODES]
    if unknown or not arms:
        raise ValueError('arms must be among %s, got %s' % (', '.join(ARMS), arms))
    return arms


def arm_config(arm, **options):
    """Return the ``LearnerConfig`` of ``arm`` with ``options`` on top of the core's defaults."""
    check_arms([arm])
    return LearnerConfig(mode=MODES[arm], **options)


def describe_config(config):
    """Return a ``LearnerConfig`` as a plain dict for a report (its rig settings nested)."""
    return asdict(config)


def learners(arms, **options):
    """Return ``{arm: VisuomotorLearner}`` for ``arms``, each with ``options``."""
    return {arm: VisuomotorLearner(arm_config(arm, **options)) for arm in check_arms(arms)}


def parameters(learner, state):
    """Return what the learner holds for ``state`` (Eq. 18), shape (2, 36); NaN where none."""
    try:
        return np.asarray(learner.parameters(state), dtype=float)
    except ValueError:
        return np.full((2, 36), np.nan)


def predict(learner, state, H):
    """Return the learner's prediction (4,) of ``state`` after ``H``; NaN where it has none."""
    try:
        out = np.asarray(learner.predict(state, H), dtype=float)
    except ValueError:
        return np.full(4, np.nan)
    return out if np.all(np.isfinite(out)) else np.full(4, np.nan)


def prediction_errors(learner, tests):
    """Return the absolute errors (m, 4) of ``tests`` [(state (4,), H, truth (4,))], NaN rows.

    A row is NaN where the learner has no prediction (no parameters for the
    state in a camera, or a point behind a camera).
    """
    return np.array([np.abs(predict(learner, s, H) - truth) for s, H, truth in tests])


def rig_status(learner):
    """Return the rig model's status as a plain dict (None for the tile arms)."""
    if learner.rig is None:
        return None
    status = learner.rig.status()
    fields = getattr(status, '__dataclass_fields__', None)
    if fields is None:
        return {'status': str(status)}
    return {name: getattr(status, name) for name in fields}
