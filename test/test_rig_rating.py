"""The rig modes' one-pass rating of a frame (core.rig.rating) against the earlier numpy path.

The reference below is the learner node's path before the compiled pass, call
by call: Eq. 11 state by state through ``visuomotor.parameters_from_camera``
(numpy), the carry through the residual field in numpy, the rig model's
pixel deviation, the reprojection of every target (``RigModel.reproject``)
and the mis-tracking rule with ``np.median``. The published rows must be the
same over many frames, bad ones included (jumps, swapped ids, unknown
targets, states behind the cameras, an unobservable rig, a field that has
learned nothing, a format-2 tile field): NaN and inf where they were, every
other value to 1e-12 relative (the compiled pass forms ``A_c M_c`` itself, in
its own rounding: the issue asks for 1e-10).
"""

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.consistency import mistracked, OUTLIER_FACTOR, tracking_residuals
from visuomotor_ros.core.learner import VisuomotorLearner
from visuomotor_ros.core.residual import parameters_through_field, TileResidual
from visuomotor_ros.core.rig import camera
from visuomotor_ros.interfaces import PARAMETERS
from visuomotor_ros.nodes.learner import parameter_rows


# ------------------------------------------------------------ the numpy reference
def reference_through_field(theta, model, offset, jacobian):
    """Return the carry through the field as numpy computed it (leading axes broadcast)."""
    out = np.array(theta, dtype=np.float64)
    for c in range(2):
        J = jacobian[..., c, :, :]
        x0, y0 = model[..., 2 * c], model[..., 2 * c + 1]
        b0 = offset[..., 2 * c] - (J[..., 0, 0] * x0 + J[..., 0, 1] * y0)
        b1 = offset[..., 2 * c + 1] - (J[..., 1, 0] * x0 + J[..., 1, 1] * y0)
        x, y, z = theta[..., c, :12], theta[..., c, 12:24], theta[..., c, 24:]
        out[..., c, :12] = ((1.0 + J[..., 0, 0, None]) * x + J[..., 0, 1, None] * y
                            + b0[..., None] * z)
        out[..., c, 12:24] = (J[..., 1, 0, None] * x + (1.0 + J[..., 1, 1, None]) * y
                              + b1[..., None] * z)
    return out


def reference_theta(rig, states):
    """Eq. 11 of each state alone (numpy), NaN where the rig model refuses it."""
    out = np.full((len(states), 2, 36), np.nan)
    if not rig.initialised:
        return out
    M = camera.pinhole(rig._cams)
    for n, state in enumerate(states):
        try:
            P = rig.triangulate(state[None])
            A = camera.local_affines(rig._cams, P)
            out[n] = [visuomotor.parameters_from_camera(A[c, 0] @ M[c], P[0]) for c in range(2)]
        except ValueError:
            continue
    return out


def reference_mistracked(residuals, gate_px):
    known = np.isfinite(residuals)
    flagged = np.zeros(len(residuals), dtype=bool)
    if not known.any():
        return flagged
    bound = max(float(gate_px), OUTLIER_FACTOR * float(np.median(residuals[known])))
    flagged[known] = residuals[known] > bound
    if 2 * int(flagged.sum()) >= int(known.sum()):
        flagged[:] = False
    return flagged


def reference_rows(learner, features, pose):
    """Return the ids, PARAMETERS rows, mis-tracked ids and residuals of the numpy path."""
    ids = sorted(features)
    states = np.array([features[i] for i in ids], dtype=float).reshape(len(ids), 4)
    if not ids:
        return [], np.empty((0, len(PARAMETERS) - 1)), [], np.empty(0)
    rig, field = learner.rig, learner.rig_learner.field
    fitted = field is not None and field.observations
    seen = field.correct(states) if fitted else states
    if field is None:
        theta = reference_theta(rig, states)
    else:
        model = field.correct(states)
        theta = reference_through_field(reference_theta(rig, model), model,
                                        field.offset(model), field.jacobian(model))
    sigma = rig.sigma_px(states)
    coverage = learner.rig_learner.coverage
    finite = np.isfinite(theta).reshape(len(ids), -1).all(axis=1)
    sigma_px = np.where(finite[:, None], sigma, np.inf)
    value = np.min(coverage / (1.0 + sigma_px ** 2), axis=1)
    residuals = np.full(len(ids), np.nan)
    if pose is not None and rig.observable:
        model_image = rig.reproject(ids, pose)
        known = np.all(np.isfinite(model_image), axis=1)
        residuals[known] = np.abs(seen[known] - model_image[known]).max(axis=1)
    wrong = reference_mistracked(residuals, learner.config.residual_gate_px)
    rows = np.empty((len(ids), len(PARAMETERS) - 1))
    rows[:, :4] = states
    rows[:, 4] = np.where(wrong, 0.0, value)
    rows[:, 5:7] = 0.0
    rows[:, 7:9] = sigma_px
    rows[:, 9:] = theta.reshape(len(ids), -1)
    return ids, rows, [i for i, w in zip(ids, wrong) if w], residuals


# ------------------------------------------------------------------- the frames
def bad_frame(rng, features, k):
    """Return the features with the k-th kind of trouble (or none) in them."""
    features = {i: np.array(s, dtype=float) for i, s in features.items()}
    ids = sorted(features)
    kind = k % 6
    if kind == 1 and ids:                      # a jump: the tracker took a neighbour
        features[ids[k % len(ids)]] += rng.normal(0.0, 40.0, 4)
    elif kind == 2 and len(ids) > 1:           # two ids swapped
        a, b = ids[0], ids[1]
        features[a], features[b] = features[b], features[a]
    elif kind == 3:                            # a target the rig model has no point for
        features[90 + k] = rng.uniform(20.0, 460.0, 4)
    elif kind == 4 and ids:                    # left and right swapped: behind the cameras
        s = features[ids[0]]
        features[ids[0]] = np.array([s[2], s[3], s[0], s[1]]) + [60.0, 0.0, -60.0, 0.0]
    elif kind == 5 and ids:                    # one target only
        features = {ids[0]: features[ids[0]]}
    return {i: tuple(s) for i, s in features.items()}


def compare(learner, features, pose, tally):
    ids, rows, mistracked = parameter_rows(learner, features, pose)
    want_ids, want_rows, want_mistracked, residuals = reference_rows(learner, features, pose)
    assert ids == want_ids and mistracked == want_mistracked
    # NaN and inf where they were (equal_nan; an inf equals only itself), the rest to 1e-12
    np.testing.assert_allclose(rows, want_rows, rtol=1e-12, atol=0.0)
    if pose is not None and ids:
        got = tracking_residuals(learner, ids, rows[:, :4], pose)
        np.testing.assert_allclose(got, residuals, rtol=1e-12, atol=1e-12)
    tally['frames'] += 1
    tally['rated'] += bool(np.isfinite(rows[:, 9:]).any())
    tally['mistracked'] += bool(mistracked)
    tally['unrated'] += bool(not np.isfinite(rows[:, 9:]).all())


def run_frames(learner, seed, frames=90, checks_every=3, field=None):
    """Learn ``frames`` frames; every ``checks_every`` compare the rows of four frames.

    ``field(learner)``: arrays the residual field restores half-way (a format-2 field).
    """
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=0.25)
    home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, home, rig, n=5)
    tally = dict.fromkeys(('frames', 'rated', 'mistracked', 'unrated'), 0)
    for k, E in enumerate(synthetic.explore_poses(rng, home, frames, 0.2, 0.06)):
        if k % checks_every == 0:
            for j in range(4):
                P = home @ geometry.random_transform(rng, np.radians(8.0), 0.04)
                features = bad_frame(rng, rig.observe(P, targets, rng), k + j)
                compare(learner, features, P if j % 3 else None, tally)
                compare(learner, features, P, tally)
            compare(learner, {}, P, tally)
        learner.observe(rig.observe(E, targets, rng), E)
        if field is not None and k == frames // 2:
            learner.rig_learner.field.restore(field(learner))
    return tally


@pytest.mark.parametrize('mode', ['hybrid', 'rig'])
def test_rows_equal_the_numpy_path_over_learning_and_bad_frames(mode):
    tally = run_frames(VisuomotorLearner(mode=mode), 70 if mode == 'hybrid' else 71)
    print('\n%s: %s' % (mode, tally))
    # Most frames reach the parameters (the rig is observable from about frame 40 on); some
    # are rated before, some have mis-tracked or unrated targets: each kind is compared.
    assert tally['rated'] >= 0.5 * tally['frames']
    assert tally['mistracked'] > 0 and tally['unrated'] > 0


def test_rows_equal_the_numpy_path_with_a_format_2_tile_field():
    """A format-2 checkpoint's tile field answers through the field's methods (not the fit)."""
    def tile_field(learner):
        rng = np.random.default_rng(73)
        tiles = TileResidual(learner.config.image_size, *learner.rig_learner.field.legacy)
        points = rng.uniform(0.0, 480.0, (400, 4))
        tiles.update(points, rng.normal(0.0, 0.5, (400, 4)))
        return tiles.state()
    tally = run_frames(VisuomotorLearner(mode='hybrid'), 72, field=tile_field)
    print('\nformat-2 field: %s' % tally)
    assert tally['rated'] >= 0.5 * tally['frames']


def test_compiled_carry_through_the_field_is_the_numpy_one_bit_for_bit():
    rng = np.random.default_rng(74)
    for shape in ((), (1,), (7,), (3, 2)):
        theta = rng.normal(size=shape + (2, 36)) * 10.0 ** rng.uniform(-3, 3, shape + (2, 1))
        theta[(0,) * len(shape) + (1,)] = np.nan if shape else theta[1]   # NaN passes through
        model = rng.uniform(0.0, 640.0, shape + (4,))
        offset = rng.normal(size=shape + (4,))
        jacobian = rng.normal(0.0, 0.05, shape + (2, 2, 2))
        got = parameters_through_field(theta, model, offset, jacobian)
        np.testing.assert_array_equal(got, reference_through_field(theta, model, offset,
                                                                   jacobian))


def test_eq11_refuses_a_point_in_the_principal_plane_or_gives_it_nan():
    rng = np.random.default_rng(75)
    cams = (np.array([[500.0, 500.0, 0.0, 320.0, 240.0]] * 2), np.tile(np.eye(3), (2, 1, 1)),
            np.array([[0.05, 0.0, 0.6], [-0.05, 0.0, 0.0]]), np.zeros((2, 4)))  # t_z = 0: c4 = 0
    P = rng.uniform(-0.1, 0.1, (3, 3)) + [0.0, 0.0, 0.5]
    with pytest.raises(ValueError, match='c4'):
        camera.parameters(cams, P)
    assert np.isnan(camera.parameters(cams, P, missing=True)).all()
    cams[2][1, 2] = 0.6
    M = camera.pinhole(cams)
    A = camera.local_affines(cams, P)
    theta = camera.parameters(cams, P)
    for n in range(3):
        for c in range(2):
            want = visuomotor.parameters_from_camera(A[c, n] @ M[c], P[n])
            assert np.array_equal(theta[n, c], want)


def test_compiled_mistracking_rule_is_the_numpy_one():
    rng = np.random.default_rng(76)
    flagged = 0
    for k in range(2000):
        n = int(rng.integers(0, 9))
        residuals = np.abs(rng.standard_cauchy(n)) * 4.0
        residuals[rng.random(n) < 0.2] = np.nan              # targets without a point
        if k % 5 == 0 and n > 1:
            residuals[1] = residuals[0]                        # ties
        gate = float(rng.choice([0.5, 3.0, 10.0]))
        got = mistracked(residuals, gate)
        assert np.array_equal(got, reference_mistracked(residuals, gate))
        flagged += bool(got.any())
    print('\n%d of 2000 residual sets had a mis-tracked target' % flagged)
    assert flagged >= 200
    with pytest.raises(ValueError, match='gate_px'):
        mistracked(np.ones(3), 0.0)
