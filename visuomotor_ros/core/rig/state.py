"""Checkpoints of the rig model: everything as plain arrays, and back with every check.

:func:`get_state` gives ``{name: ndarray}`` (format ``FORMAT_VERSION``);
:func:`set_state` refuses inconsistent arrays with a ``ValueError`` naming the
problem before it changes anything.
"""

import numpy as np

from visuomotor_ros.core.geometry import check_finite, check_transforms
from visuomotor_ros.core.rig.camera import N_CAMERA
from visuomotor_ros.core.rig.config import PHASES
from visuomotor_ros.core.rig.observability import update_status
from visuomotor_ros.core.rig.window import Frame

FORMAT_VERSION = 1


def get_state(model):
    """Return everything of ``model`` (a :class:`.model.RigModel`) as ``{name: ndarray}``."""
    window, fit, prior, monitor = model._window, model._fit, model._prior, model._monitor
    ids = np.array(sorted(window.targets), dtype=np.int64)
    entries = [window.targets[int(i)] for i in ids]
    frames = window.frames
    sizes = np.array([len(f.ids) for f in frames], dtype=np.int64)
    previous = model._previous
    return {
        'format_version': np.array(FORMAT_VERSION),
        'phase': np.array(PHASES.index(model._phase)),
        'intrinsics': model._cams[0].copy(), 'rotations': model._cams[1].copy(),
        'translations': model._cams[2].copy(), 'distortion': model._cams[3].copy(),
        'target_ids': ids,
        'target_points': np.array([e[0] if e[0] is not None else np.zeros(3)
                                   for e in entries]).reshape(-1, 3),
        'target_has_point': np.array([e[0] is not None for e in entries], dtype=bool),
        'target_last_seen': np.array([e[1] for e in entries], dtype=np.int64),
        'target_jumps': np.array([e[2] for e in entries], dtype=np.int64),
        'frame_serials': np.array([f.serial for f in frames], dtype=np.int64),
        'frame_poses': np.array([f.pose for f in frames]).reshape(-1, 4, 4),
        'frame_sizes': sizes,
        'observation_ids': (np.concatenate([f.ids for f in frames]) if len(sizes)
                            else np.zeros(0, dtype=np.int64)),
        'observation_states': (np.concatenate([f.xy for f in frames]) if len(sizes)
                               else np.zeros((0, 4))),
        'consistency': np.array(monitor.consistency, dtype=np.float64),
        'counters': np.concatenate([[window.serial], monitor.counters()]).astype(np.int64),
        'scalars': np.array([fit.scale, fit.rms, fit.condition, fit.outliers]),
        'distortion_free': np.array(fit.free_distortion),
        'covariance': (fit.covariance.copy() if fit.covariance is not None
                       else np.zeros((0, 2 * N_CAMERA))),
        'prior_ids': prior.ids.copy(), 'prior_H': prior.H.copy(),
        'prior_g': prior.g.copy(), 'prior_intrinsics': prior.cams[0].copy(),
        'prior_rotations': prior.cams[1].copy(),
        'prior_translations': prior.cams[2].copy(),
        'prior_distortion': prior.cams[3].copy(),
        'prior_points': prior.points.copy(), 'excitation': model._excitation.sums.copy(),
        'rotation_reference': (np.zeros((0, 3)) if model._excitation.reference is None
                               else model._excitation.reference.copy()),
        'previous_cameras': (np.zeros((0, 21)) if previous is None else np.concatenate(
            [previous[0], previous[1].reshape(2, 9), previous[2], previous[3]], axis=1)),
    }


def set_state(model, arrays):
    """Restore :func:`get_state`'s arrays into ``model``; refuse inconsistent ones.

    Raises ``ValueError`` naming the first problem; the model is unchanged then.
    """
    try:
        a = {name: np.asarray(value) for name, value in dict(arrays).items()}
    except (TypeError, ValueError) as error:
        raise ValueError('rig state must be a mapping of arrays: %s' % error) from None
    expected = set(get_state(model))
    if set(a) != expected:
        raise ValueError('rig state arrays differ: missing %s, unexpected %s'
                         % (sorted(expected - set(a)), sorted(set(a) - expected)))
    if int(a['format_version']) != FORMAT_VERSION:
        raise ValueError('rig state format %s, expected %d'
                         % (a['format_version'], FORMAT_VERSION))
    checked = _check_cameras(a)
    checked.update(_check_targets(a, model.config.max_targets))
    checked.update(_check_frames(a, checked['ids'], model.config.window))
    checked.update(_check_prior(a, checked['ids'], checked['has']))
    checked.update(_check_rest(a))
    _restore(model, checked)


def _check_cameras(a):
    """Return the checked phase and cameras ``(k, R, t, d)`` of state arrays ``a``."""
    phase = int(a['phase'])
    if not 0 <= phase < len(PHASES):
        raise ValueError('rig state phase %d unknown' % phase)
    k = check_finite('intrinsics', a['intrinsics'], (2, 5))
    R = check_finite('rotations', a['rotations'], (2, 3, 3))
    t = check_finite('translations', a['translations'], (2, 3))
    d = check_finite('distortion', a['distortion'], (2, 4))
    if phase and (np.any(k[:, :2] <= 0.0)
                  or np.abs(np.einsum('cji,cjk->cik', R, R) - np.eye(3)).max() > 1e-6
                  or np.linalg.det(R).min() < 0.0):
        raise ValueError('rig state cameras are invalid (focal lengths > 0, rotations)')
    return {'phase': phase, 'cams': (k, R, t, d)}


def _check_targets(a, max_targets):
    """Return the checked target table's arrays of state arrays ``a``."""
    ids = np.asarray(a['target_ids'])
    n = len(ids) if ids.ndim == 1 else -1
    if n < 0 or ids.dtype.kind not in 'iu' or len(np.unique(ids)) != n:
        raise ValueError('rig state target_ids must be unique integers')
    if n > max_targets:
        raise ValueError('rig state holds %d targets > max_targets %d' % (n, max_targets))
    points = check_finite('target_points', a['target_points'], (n, 3))
    has = a['target_has_point']
    if has.dtype != bool:
        raise ValueError('rig state target_has_point must be boolean')
    last = a['target_last_seen']
    jumps = a['target_jumps']
    for name, value in (('target_has_point', has), ('target_last_seen', last),
                        ('target_jumps', jumps)):
        if value.shape != (n,):
            raise ValueError('rig state %s must have shape (%d,)' % (name, n))
    return {'ids': ids, 'points': points, 'has': has, 'last': last, 'jumps': jumps}


def _check_frames(a, ids, window):
    """Return the checked window's arrays of state arrays ``a`` (at most ``window`` frames)."""
    serials = a['frame_serials']
    f = len(serials) if serials.ndim == 1 else -1
    if f < 0 or f > window:
        raise ValueError('rig state frames must be a list of at most %d' % window)
    poses = check_transforms(a['frame_poses'], 'frame_poses') if f else np.zeros((0, 4, 4))
    sizes = a['frame_sizes']
    if poses.shape != (f, 4, 4) or sizes.shape != (f,) or np.any(sizes < 1):
        raise ValueError('rig state frame arrays are inconsistent')
    obs_ids = a['observation_ids']
    states = check_finite('observation_states', a['observation_states'])
    total = int(sizes.sum())
    if obs_ids.shape != (total,) or states.shape != (total, 4):
        raise ValueError('rig state observations do not match frame_sizes')
    if total and not np.isin(obs_ids, ids).all():
        raise ValueError('rig state observations name unknown targets')
    return {'serials': serials, 'poses': poses, 'sizes': sizes, 'obs_ids': obs_ids,
            'states': states}


def _check_prior(a, ids, has):
    """Return the checked information prior and excitation of state arrays ``a``."""
    prior_ids = a['prior_ids']
    m = len(prior_ids) if prior_ids.ndim == 1 else -1
    if (m < 0 or (m and prior_ids.dtype.kind not in 'iu')
            or not np.isin(prior_ids, ids[has]).all()
            or np.any(np.diff(prior_ids) <= 0)):
        raise ValueError('rig state prior_ids must be sorted targets with points')
    size = 2 * N_CAMERA + 3 * m
    prior = [check_finite('prior_H', a['prior_H'], (size, size)),
             check_finite('prior_g', a['prior_g'], (size,)),
             check_finite('prior_intrinsics', a['prior_intrinsics'], (2, 5)),
             check_finite('prior_rotations', a['prior_rotations'], (2, 3, 3)),
             check_finite('prior_translations', a['prior_translations'], (2, 3)),
             check_finite('prior_distortion', a['prior_distortion'], (2, 4)),
             check_finite('prior_points', a['prior_points'], (m, 3)),
             check_finite('excitation', a['excitation'], (13,)),
             check_finite('rotation_reference', a['rotation_reference'], (None, 3))]
    asymmetry = np.abs(prior[0] - prior[0].T).max(initial=0.0)
    if len(prior[-1]) not in (0, 3) or asymmetry > 1e-6 * (
            1.0 + np.abs(prior[0]).max(initial=0.0)):
        raise ValueError('rig state prior is inconsistent (H symmetric, reference 3x3)')
    return {'prior_ids': prior_ids, 'prior': prior}


def _check_rest(a):
    """Return the checked previous cameras, covariance, counters and scalars of arrays ``a``."""
    counters = a['counters']
    scalars = a['scalars']
    previous = check_finite('previous_cameras', a['previous_cameras'], (None, 21))
    if len(previous) not in (0, 2):
        raise ValueError('rig state previous_cameras must be (0, 21) or (2, 21)')
    covariance = check_finite('covariance', a['covariance'], (None, 2 * N_CAMERA))
    if len(covariance) not in (0, 2 * N_CAMERA):
        raise ValueError('rig state covariance must be (0, 30) or (30, 30)')
    if counters.shape != (11,) or scalars.shape != (4,) or a['consistency'].ndim != 1:
        raise ValueError('rig state counters/scalars have the wrong shape')
    if np.any(np.isnan(scalars)) or np.any(np.isnan(a['consistency'])):
        raise ValueError('rig state scalars contain NaN')
    return {'previous': previous, 'covariance': covariance, 'counters': counters,
            'scalars': scalars, 'consistency': a['consistency'],
            'distortion_free': a['distortion_free']}


def _restore(model, c):
    """Apply checked arrays ``c`` to ``model`` (after a reset)."""
    model.reset()
    model._phase = PHASES[c['phase']]
    model._cams = tuple(v.copy() for v in c['cams'])
    window = model._window
    for i, p, h, s, j in zip(c['ids'], c['points'], c['has'], c['last'], c['jumps']):
        window.targets[int(i)] = [p.copy() if h else None, int(s), int(j)]
    start = 0
    for serial, pose, size in zip(c['serials'], c['poses'], c['sizes']):
        window.frames.append(Frame(int(serial), pose.copy(),
                                   c['obs_ids'][start:start + size].astype(np.int64),
                                   c['states'][start:start + size].copy()))
        start += size
    monitor, fit, prior = model._monitor, model._fit, model._prior
    monitor.consistency = [float(v) for v in c['consistency']]
    window.serial = int(c['counters'][0])
    monitor.set_counters(c['counters'][1:])
    fit.scale, fit.rms, fit.condition = (float(v) for v in c['scalars'][:3])
    fit.outliers = int(c['scalars'][3])
    fit.free_distortion = bool(c['distortion_free'])
    fit.covariance = c['covariance'].copy() if len(c['covariance']) else None
    values = c['prior']
    prior.ids = c['prior_ids'].astype(np.int64)
    prior.H, prior.g = values[0].copy(), values[1].copy()
    prior.cams = tuple(v.copy() for v in values[2:6])
    prior.points, model._excitation.sums = values[6].copy(), values[7].copy()
    model._excitation.reference = values[8].copy() if len(values[8]) else None
    previous = c['previous']
    model._previous = ((previous[:, :5].copy(), previous[:, 5:14].reshape(2, 3, 3).copy(),
                        previous[:, 14:17].copy(), previous[:, 17:].copy())
                       if len(previous) else None)
    if model._phase == 'collecting':
        model._monitor.reason = 'collecting: restored'
    else:
        update_status(model)
