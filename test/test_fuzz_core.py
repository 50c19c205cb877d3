"""Property-based fuzzing of the core's public functions: bad input is a ValueError, never a crash.

Every function either returns finite results of the documented shape or raises
``ValueError``; no other exception escapes. Seeded (hypothesis' derandomised
profile), so runs are repeatable.
"""

import numpy as np
from hypothesis import given, HealthCheck, settings, strategies as st
from hypothesis.extra import numpy as hnp

from visuomotor_ros import interfaces, synthetic
from visuomotor_ros.core import geometry, kernels, rls, solver, tiles, visuomotor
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


def unchanged_outside(before, after, slots):
    """Return True if every array of ``after`` equals ``before`` outside the rows ``slots``."""
    others = np.setdiff1d(np.arange(len(before[0])), slots)
    return all(np.array_equal(a[others], b[others], equal_nan=True)
               for a, b in zip(before, after))


def test_rls_kernel_refuses_bad_input_and_never_writes_outside_its_slots():
    reached = []

    @FUZZ
    @given(dim=st.sampled_from([3, 36]), k=st.integers(0, 5),
           slots=st.lists(st.integers(0, 6), max_size=5, unique=True),
           bad=st.sampled_from([None] * 6 + ['nan', 'inf', 'range', 'repeat', 'shape', 'empty']),
           forgetting=st.sampled_from([1.0, 0.9]), mode=st.sampled_from(rls.FORGETTING_MODES),
           seed=st.integers(0, 1000))
    def run(dim, k, slots, bad, forgetting, mode, seed):
        rng = np.random.default_rng(seed)
        bank = rls.RLSBank(8, dim=dim, forgetting=forgetting, forgetting_mode=mode)
        bank.start(np.arange(7), rng.normal(size=(7, dim)), np.stack([np.eye(dim)] * 7))
        slots = list(slots) + {'range': [8], 'repeat': slots[:1], 'empty': [7]}.get(bad, [])
        rows = rng.normal(size=(len(slots), k, dim + (bad == 'shape'))) * rng.choice(
            [1e-3, 1.0, 1e3])
        e = rng.normal(size=(len(slots), k))
        if bad in ('nan', 'inf') and rows.size:
            rows.flat[rng.integers(rows.size)] = np.nan if bad == 'nan' else np.inf
        before = [a.copy() for a in (bank.theta, bank.sigma, bank.noise, bank.updates)]
        try:
            bank.update(np.array(slots, dtype=np.int64), rows, e)
        except ValueError:
            after = (bank.theta, bank.sigma, bank.noise, bank.updates)
            assert unchanged_outside(before, after, []), 'a refused update changed the bank'
            reached.append(False)
            return
        after = (bank.theta, bank.sigma, bank.noise, bank.updates)
        assert unchanged_outside(before, after, slots)
        assert np.all(np.isfinite(bank.theta[slots])) and np.all(np.isfinite(bank.sigma[slots]))
        reached.append(True)

    run()
    print('RLS kernel: %d of %d inputs reached the property' % (sum(reached), len(reached)))
    assert sum(reached) >= 0.5 * len(reached)


def test_learner_kernels_never_write_outside_their_slots():
    reached = []

    @FUZZ
    @given(picks=st.lists(st.integers(0, 15), min_size=1, max_size=6, unique=True),
           counts=st.lists(st.integers(0, 40), min_size=6, max_size=6),
           extended=st.booleans(), block=st.integers(1, 8), seed=st.integers(0, 1000),
           motion=st.sampled_from([0.01, 0.3, 3.0]))
    def run(picks, counts, extended, block, seed, motion):
        rng = np.random.default_rng(seed)
        slots = np.array(sorted(picks), dtype=np.int64)
        sizes = np.array(counts[:len(slots)], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        samples = np.empty((int(starts[-1]), 16))
        for i in range(len(samples)):
            H = geometry.random_transform(rng, motion, 0.1 * motion)
            samples[i, :12] = visuomotor.motion_features(H)
            samples[i, 12:] = rng.uniform(-1, 1, size=4)
        theta = rng.normal(size=(16, 36)) * 0.1
        sigma = np.stack([np.eye(36)] * 16)
        before = [theta.copy(), sigma.copy()]
        live, square, bad = kernels.learn_samples(theta, sigma, slots, starts, samples,
                                                  extended, block, 0.95, True, 1e4)
        assert unchanged_outside(before, (theta, sigma), slots)
        assert np.all(live <= 2 * sizes) and np.all(square >= 0.0)
        # The reservoir kernel: only the buffers of its rows change.
        data = rng.normal(size=(16, 8, 16))
        count = rng.integers(0, 20, size=16)
        checked = np.minimum(count, rng.integers(0, 20, size=16))
        before = [data.copy(), count.copy(), checked.copy()]
        kernels.collect_samples(slots, data, count, checked, starts,
                                np.arange(len(samples), dtype=np.int64), samples,
                                rng.uniform(size=len(samples)), 4, 16)
        assert unchanged_outside(before, (data, count, checked), slots)
        assert np.array_equal(count[slots], before[1][slots] + sizes)
        reached.append(True)

    run()
    print('learner kernels: %d of %d inputs reached the property' % (sum(reached), len(reached)))
    assert sum(reached) >= 0.5 * len(reached)


def test_solve_transform_on_valid_shapes_returns_a_rigid_motion_or_refuses():
    # Shapes that pass validation (3-8 targets), parameters near a real rig's or
    # garbage, goals near or far, a NaN now and then: every input that is not
    # refused must give a rigid motion and a finite residual.
    reached = []
    rig = synthetic.SyntheticRig()
    E = synthetic.home_pose()

    @FUZZ
    @given(n=st.integers(3, 8), seed=st.integers(0, 10_000),
           noise=st.sampled_from([0.0, 1e-3, 0.1, 10.0]), far=st.sampled_from([0.5, 20.0, 500.0]),
           loss=st.sampled_from(solver.LOSSES), nan=st.integers(0, 19))
    def run(n, seed, noise, far, loss, nan):
        rng = np.random.default_rng(seed)
        targets = synthetic.scene_targets(rng, E, rig, n=n)
        current, _ = rig.project(E, targets)
        thetas = np.stack([rig.true_parameters(E, t) for t in targets])
        thetas = thetas * (1.0 + noise * rng.normal(size=thetas.shape))
        goal = current + rng.normal(scale=far, size=current.shape)
        if nan == 0:
            goal[0, 0] = np.nan
        try:
            H, residual = solver.solve_transform(thetas, current, goal, loss=loss, scale=2.0)
        except ValueError:
            reached.append(False)
            return
        geometry.check_transform(H)
        assert np.isfinite(residual)
        reached.append(True)

    run()
    print('solve_transform: %d of %d inputs reached the property' % (sum(reached), len(reached)))
    assert sum(reached) >= 0.5 * len(reached)
