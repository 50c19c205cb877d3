"""Property-based fuzzing of the core's public functions: bad input is a ValueError, never a crash.

Every function either returns finite results of the documented shape or raises
``ValueError``; no other exception escapes. Inputs are mostly of the right
shape with extreme or bad values, plus a share of wrong shapes and types
(``wild``); each test counts how many of its inputs got past validation to
its property assert and requires at least half (``fuzzing.Reach``). Seeded
(hypothesis' derandomised profile), so runs are repeatable.
"""

import numpy as np
from fuzzing import mostly, Reach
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
#: Finite values over many magnitudes (pixels, metres, parameters).
extreme = st.one_of(st.floats(-1e4, 1e4), st.floats(-1.0, 1.0),
                    st.sampled_from([0.0, 1e-300, -1e-300, 1e6, -1e6]))


@st.composite
def arrays(draw, shape, low=None, high=None, bad=0.05):
    """Arrays of ``shape``: seeded values over many magnitudes (or uniform in [low, high]).

    In a share ``bad`` of them one element is NaN, Inf or an extreme value; in
    some, one element is zero (a boundary case, not an error).
    """
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    if low is None:
        values = rng.normal(size=shape) * draw(st.sampled_from([1e-3, 1.0, 1e2, 1e4]))
    else:
        values = rng.uniform(low, high, size=shape)
    if values.size and draw(st.sampled_from(['none'] * 8 + ['zero', 'bad'])) != 'none':
        index = tuple(rng.integers(0, n) for n in values.shape)
        values[index] = 0.0
    if values.size and rng.random() < bad:
        index = tuple(rng.integers(0, n) for n in values.shape)
        values[index] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    return values


def rigid(rng_seed):
    rng = np.random.default_rng(rng_seed)
    return geometry.random_transform(rng, 0.3, 0.1)


@st.composite
def motions(draw):
    """Rigid transforms (small, large, far), or near-rigid ones that must be refused."""
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    kind = draw(st.sampled_from(['small'] * 12 + ['large', 'far', 'not_rigid', 'nan']))
    if kind == 'small':
        return geometry.random_transform(rng, 0.3, 0.1)
    if kind == 'large':
        return geometry.random_transform(rng, np.pi, 2.0)
    H = geometry.random_transform(rng, np.pi, 1.0)
    if kind == 'far':
        H[:3, 3] *= 1e3
    elif kind == 'not_rigid':
        H[:3, :3] *= 1.0 + draw(st.floats(1e-3, 1.0))
    else:
        H[draw(st.integers(0, 3)), draw(st.integers(0, 3))] = np.nan
    return H


def test_regressor_and_predict():
    # The left-camera parameters of a target in view of the home pose.
    rig, home = synthetic.SyntheticRig(), synthetic.home_pose()
    target = synthetic.scene_targets(np.random.default_rng(0), home, rig, n=1)[0]
    theta = rig.true_parameters(home, target)[0]
    reach = {'regressor': Reach('regressor'), 'predict': Reach('predict')}
    points = mostly(st.one_of(arrays((2,), 0.0, 640.0), arrays((2,), 0.0, 640.0), arrays((2,))),
                    wild, 9)

    @FUZZ
    @given(H=mostly(motions(), wild, 9), p1=points, p2=points)
    def run(H, p1, p2):
        for name, call in (('regressor', lambda: visuomotor.regressor(H, p1, p2)),
                           ('predict', lambda: visuomotor.predict(theta, H, p1))):
            reach[name].generated()
            try:
                out = call()
            except ValueError:
                continue
            reach[name].reached()
            assert np.all(np.isfinite(out))
    run()
    for counter in reach.values():
        counter.check()


def test_parameters_from_camera():
    reach = Reach('parameters_from_camera')

    @FUZZ
    @given(M=mostly(arrays((3, 4)), wild), P=mostly(arrays((3,)), wild))
    def run(M, P):
        reach.generated()
        try:
            theta = visuomotor.parameters_from_camera(M, P)
        except ValueError:
            return
        reach.reached()
        assert theta.shape == (36,) and np.all(np.isfinite(theta))
    run()
    reach.check()


@st.composite
def quaternions(draw):
    """Quaternions: unit ones mostly, unnormalised or zero ones (refused), bad values."""
    q = draw(arrays((4,), -10.0, 10.0, bad=0.05))
    norm = np.linalg.norm(q)
    if np.isfinite(norm) and norm > 0.0 and draw(st.sampled_from([True] * 8 + [False])):
        q = q / norm
    return q


def test_geometry_checks():
    reach = Reach('check_transform / rotation_from_quaternion')

    @FUZZ
    @given(E=mostly(motions(), wild), q=mostly(quaternions(), wild))
    def run(E, q):
        for call in (lambda: geometry.check_transform(E),
                     lambda: geometry.rotation_from_quaternion(q)):
            reach.generated()
            try:
                out = call()
            except ValueError:
                continue
            reach.reached()
            R = out[:3, :3]
            assert np.all(np.isfinite(out)) and np.allclose(R.T @ R, np.eye(3), atol=1e-6)
    run()
    reach.check()


def test_tile_keys():
    coder = tiles.TileCoder(tilings=4)
    reach = Reach('TileCoder.keys')

    @FUZZ
    @given(states=mostly(st.integers(0, 6).flatmap(lambda n: arrays((n, 4), -1e3, 2e3)), wild))
    def run(states):
        reach.generated()
        try:
            keys = coder.keys(states)
        except ValueError:
            return
        reach.reached()
        assert keys.shape == (len(states), 4)
    run()
    reach.check()


@st.composite
def solver_inputs(draw):
    """(thetas (n, 2, 36), current (n, 4), goal (n, 4)): true or random parameters, n 3-6."""
    n = draw(st.integers(3, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    rig, home = synthetic.SyntheticRig(), synthetic.home_pose()
    if draw(st.booleans()):
        targets = synthetic.scene_targets(rng, home, rig, n=n)
        thetas = np.stack([rig.true_parameters(home, p) for p in targets])
        thetas = thetas * (1.0 + draw(st.sampled_from([0.0, 0.01, 0.5])) * rng.normal(
            size=thetas.shape))
    else:
        thetas = rng.normal(size=(n, 2, 36)) * draw(st.sampled_from([1e-3, 1.0, 1e3]))
    current = rng.uniform(0.0, 640.0, size=(n, 4))
    goal = current + draw(arrays((n, 4), -100.0, 100.0, bad=0.05))
    if draw(st.sampled_from([True] * 9 + [False])):
        return thetas, current, goal
    broken = draw(st.sampled_from(['thetas', 'current', 'rows']))
    if broken == 'thetas':
        thetas[0, 0, draw(st.integers(0, 35))] = draw(st.sampled_from([np.nan, np.inf]))
    elif broken == 'current':
        current = current[:, :3]
    else:
        goal = goal[:-1]
    return thetas, current, goal


def test_solve_transform():
    reach = Reach('solve_transform')

    @FUZZ
    @given(inputs=mostly(solver_inputs(), st.tuples(wild, wild, wild), 9))
    def run(inputs):
        thetas, current, goal = inputs
        reach.generated()
        try:
            H, residual = solver.solve_transform(thetas, current, goal)
        except ValueError:
            return
        reach.reached()
        geometry.check_transform(H)
        assert np.isfinite(residual)
    run()
    reach.check()


def test_solve_transform_with_garbage_parameters():
    reach = Reach('solve_transform, garbage parameters')

    @FUZZ
    @given(noise=hnp.arrays(np.float64, (4, 4), elements=st.floats(-50, 50)),
           scale=st.sampled_from([1.0, 1e3, 1e9, 0.0]), seed=st.integers(0, 50))
    def run(noise, scale, seed):
        reach.generated()
        rng = np.random.default_rng(seed)
        thetas = rng.normal(size=(4, 2, 36)) * scale
        current = rng.uniform(0, 640, size=(4, 4))
        try:
            H, residual = solver.solve_transform(thetas, current, current + noise)
        except ValueError:
            return
        reach.reached()
        geometry.check_transform(H)
    run()
    reach.check()


@st.composite
def frames(draw):
    """Features ``{id: (4,)}``: in the images mostly, a bad id or value in some."""
    n = draw(st.integers(0, 6))
    features = {}
    for i in draw(st.lists(st.integers(0, 9), min_size=n, max_size=n, unique=True)):
        features[i] = draw(arrays((4,), 0.0, 479.0, bad=0.03))
    mutation = draw(st.sampled_from(['none'] * 8 + ['id', 'shape']))
    if mutation == 'id':
        features[draw(st.one_of(st.text(max_size=2), st.floats(0.5, 0.7)))] = np.zeros(4)
    elif mutation == 'shape':
        features[99] = draw(wild)
    return features


def test_learner_observe():
    reach = Reach('VisuomotorLearner.observe')

    @settings(max_examples=300, deadline=None, derandomize=True)
    @given(features=mostly(frames(), st.dictionaries(
        st.one_of(st.integers(-3, 3), st.text(max_size=2), st.floats()), wild, max_size=3)),
        pose=mostly(st.integers(0, 20).map(rigid), wild))
    def run(features, pose):
        reach.generated()
        learner = VisuomotorLearner(mode='extended', queue_length=4, tilings=4, capacity=64)
        try:
            learner.observe(features, pose)
        except ValueError:
            return
        reach.reached()
        assert learner.stats.frames == 1
    run()
    reach.check()


@st.composite
def feature_messages(draw):
    """STEREO_FEATURES messages: well formed with wild values, or with a broken layout."""
    n = draw(st.integers(0, 5))
    features = {i: draw(arrays((4,), -2.0, 481.0, bad=0.05)) for i in range(n)}
    message = interfaces.features_message(features)
    mutation = draw(st.sampled_from(['none'] * 8 + ['data', 'width', 'step', 'fields']))
    if mutation == 'data':
        message.data = draw(st.binary(max_size=80))
    elif mutation == 'width':
        message.width = draw(st.integers(0, 4))
    elif mutation == 'step':
        message.point_step = draw(st.integers(0, 40))
    elif mutation == 'fields':
        names = draw(st.lists(st.sampled_from(interfaces.STEREO_FEATURES + ('junk',)),
                              max_size=6))
        message.fields = [f for f in message.fields if f.name in names]
    return message


def test_features_message_parsing():
    reach = Reach('features_from_message')

    @settings(max_examples=300, deadline=None, derandomize=True)
    @given(message=feature_messages())
    def run(message):
        reach.generated()
        try:
            features = interfaces.features_from_message(message, 640, 480)
        except ValueError:
            return
        reach.reached()
        for value in features.values():
            value = np.asarray(value)
            assert value.shape == (4,) and np.all(np.isfinite(value))
            assert np.all(value >= -0.5) and np.all(value[0::2] <= 639.5)
    run()
    reach.check()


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
