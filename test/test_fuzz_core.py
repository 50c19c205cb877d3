"""Property-based fuzzing of the core's public functions: bad input is a ValueError, never a crash.

Every function either returns finite results of the documented shape or raises
``ValueError``; no other exception escapes. Seeded (hypothesis' derandomised
profile), so runs are repeatable.
"""

import numpy as np
from hypothesis import given, HealthCheck, settings, strategies as st
from hypothesis.extra import numpy as hnp

from visuomotor_ros import interfaces, synthetic
from visuomotor_ros.core import geometry, solver, tiles, visuomotor
from visuomotor_ros.core.learner import VisuomotorLearner

FUZZ = settings(max_examples=400, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
wild = st.one_of(
    hnp.arrays(np.float64, hnp.array_shapes(min_dims=0, max_dims=3, max_side=5), elements=floats),
    st.lists(floats, max_size=6), st.none(), st.text(max_size=3), st.integers())


def rigid(rng_seed):
    rng = np.random.default_rng(rng_seed)
    return geometry.random_transform(rng, 0.3, 0.1)


@FUZZ
@given(H=wild, p1=wild, p2=wild)
def test_regressor_and_predict(H, p1, p2):
    theta = synthetic.SyntheticRig().true_parameters(synthetic.home_pose(),
                                                     np.array([0.0, 0.0, 0.0]))[0]
    for call in (lambda: visuomotor.regressor(H, p1, p2),
                 lambda: visuomotor.predict(theta, H, p1)):
        try:
            out = call()
        except ValueError:
            continue
        assert np.all(np.isfinite(out))


@FUZZ
@given(M=wild, P=wild)
def test_parameters_from_camera(M, P):
    try:
        theta = visuomotor.parameters_from_camera(M, P)
    except ValueError:
        return
    assert theta.shape == (36,) and np.all(np.isfinite(theta))


@FUZZ
@given(E=wild, q=wild)
def test_geometry_checks(E, q):
    for call in (lambda: geometry.check_transform(E),
                 lambda: geometry.rotation_from_quaternion(q)):
        try:
            call()
        except ValueError:
            pass


@FUZZ
@given(states=wild)
def test_tile_keys(states):
    coder = tiles.TileCoder(tilings=4)
    try:
        keys = coder.keys(states)
    except ValueError:
        return
    assert keys.shape == (len(states), 4)


@FUZZ
@given(thetas=wild, current=wild, goal=wild)
def test_solve_transform(thetas, current, goal):
    try:
        H, residual = solver.solve_transform(thetas, current, goal)
    except ValueError:
        return
    geometry.check_transform(H)
    assert np.isfinite(residual)


@FUZZ
@given(noise=hnp.arrays(np.float64, (4, 4), elements=st.floats(-50, 50)),
       scale=st.sampled_from([0.0, 1.0, 1e3, 1e9]), seed=st.integers(0, 50))
def test_solve_transform_with_garbage_parameters(noise, scale, seed):
    rng = np.random.default_rng(seed)
    thetas = rng.normal(size=(4, 2, 36)) * scale
    current = rng.uniform(0, 640, size=(4, 4))
    try:
        H, residual = solver.solve_transform(thetas, current, current + noise)
    except ValueError:
        return
    geometry.check_transform(H)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(features=st.dictionaries(st.one_of(st.integers(-3, 3), st.text(max_size=2), st.floats()),
                                wild, max_size=3),
       pose=st.one_of(wild, st.integers(0, 20).map(rigid)))
def test_learner_observe(features, pose):
    learner = VisuomotorLearner(queue_length=4, tilings=4, capacity=64)
    try:
        learner.observe(features, pose)
    except ValueError:
        return
    assert learner.stats.frames == 1


@settings(max_examples=300, deadline=None, derandomize=True)
@given(data=st.binary(max_size=80), width=st.integers(0, 4), step=st.integers(0, 40),
       names=st.lists(st.sampled_from(interfaces.STEREO_FEATURES + ('junk',)), max_size=6))
def test_features_message_parsing(data, width, step, names):
    message = interfaces.features_message({1: (1.0, 2.0, 3.0, 4.0)})
    message.data = data
    message.width = width
    message.point_step = step
    if names:
        message.fields = [f for f in message.fields if f.name in names]
    try:
        interfaces.features_from_message(message, 640, 480)
    except ValueError:
        pass
