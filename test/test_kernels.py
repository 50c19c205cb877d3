"""The compiled kernels against slow numpy references (Eqs. 14, 16, 17, 18).

The references live here only: the kernels are the code. Equality is to
1e-10 relative on the learner's states, Sigma, theta and predictions, for
both cameras, both modes and both kinds of forgetting; the bootstrap's batch
solutions and Gauss-Newton steps are held to their numpy forms too.
"""

import copy

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, kernels, rls, tiles, visuomotor
from visuomotor_ros.core.learner import VisuomotorLearner
from visuomotor_ros.core.tile_learner import PendingSamples, TileLearner


def reference_rank1(bank, slot, rows, innovations):
    """Apply rows one at a time (numpy): Eqs. 14 and 16, innovation at the current theta."""
    lam, directional, max_trace = bank.forgetting_arguments()
    if not directional and np.trace(bank.sigma[slot]) >= max_trace:
        lam = 1.0
    theta0 = bank.theta[slot].copy()
    live, square = 0, 0.0
    for a, e in zip(rows, innovations):
        if not a.any():
            continue
        sigma = bank.sigma[slot]
        g = sigma @ a
        eps = a @ g
        s = lam + eps
        bank.theta[slot] += g * (e - a @ (bank.theta[slot] - theta0)) / s
        if directional:
            sigma = sigma - (1.0 - (1.0 - lam) / eps) * np.outer(g, g) / s
        else:
            sigma = (sigma - np.outer(g, g) / s) / lam
        bank.sigma[slot] = 0.5 * (sigma + sigma.T)
        live += 1
        square += e * e
    return live, square


class ReferenceTiles(TileLearner):
    """The tile learner with its update kernel replaced by the numpy reference."""

    def _rank1_update(self, c, slots, data):
        if not len(slots):
            return 0
        bank, cfg = self.banks[c], self.config
        order = np.argsort(slots, kind='stable')
        slots, data = slots[order], data[order]
        unique, starts = np.unique(slots, return_index=True)
        ends = np.append(starts[1:], len(slots))
        self._updated_tiles += len(unique)
        live = np.zeros(len(unique), dtype=np.int64)
        square = np.zeros(len(unique))
        for n, (slot, a, b) in enumerate(zip(unique, starts, ends)):
            for first in range(a, b, cfg.max_block):
                block = data[first:min(first + cfg.max_block, b)]
                phi, p1, p2 = block[:, :12], block[:, 12:14], block[:, 14:16]
                theta = bank.theta[slot]
                if cfg.mode == 'extended':
                    predicted, J, D = visuomotor.ratio_prediction_jacobian(theta, phi, p1)
                    e = np.where((D > 0.0)[:, None], p2 - predicted, 0.0)
                    J = np.where((D > 0.0)[:, None, None], J, 0.0)
                else:
                    J = visuomotor._regressor(phi, p1, p2)
                    e = (p2 - p1) - J @ theta
                count, sq = reference_rank1(bank, slot, J.reshape(-1, 36), e.reshape(-1))
                live[n] += count
                square[n] += sq
        bad = np.diagonal(bank.sigma[unique], axis1=1, axis2=2).min(axis=1) <= 0.0
        return bank.record(unique, live, square, bad)


def reference_learner(**settings):
    """Return a learner whose tiles make their rank-1 updates with :class:`ReferenceTiles`."""
    learner = VisuomotorLearner(**settings)
    learner.tile_learner = ReferenceTiles(learner.config)
    return learner


def stream(seed, count):
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=3)
    return [(rig.observe(E, targets, rng), E)
            for E in synthetic.explore_poses(rng, E_home, count)], rig, targets, E_home


@pytest.mark.parametrize('mode, forgetting, forgetting_mode', [
    ('extended', 1.0, 'directional'), ('paper', 1.0, 'directional'),
    ('extended', 0.95, 'directional'), ('paper', 0.95, 'exponential'),
    ('extended', 0.95, 'exponential')])
def test_compiled_learning_equals_the_numpy_reference(mode, forgetting, forgetting_mode):
    frames, rig, targets, E_home = stream(21, 90)
    settings = dict(mode=mode, forgetting=forgetting, forgetting_mode=forgetting_mode,
                    tilings=4, tile_widths=(96.0,) * 4, queue_length=12, budget=6000,
                    max_trace=1e3)
    assert '_rank1_update' in vars(TileLearner), 'the reference replaces a real stage'
    compiled, reference = VisuomotorLearner(**settings), reference_learner(**settings)
    counts = [(compiled.observe(*f), reference.observe(*f)) for f in frames]
    assert all(a == b for a, b in counts)
    total = sum(a for a, _ in counts)
    assert total > 5000, 'the comparison covers rank-1 updates'
    worst = 0.0
    for c in range(2):
        one, two = compiled.banks[c], reference.banks[c]
        assert np.array_equal(one.active, two.active) and one.active.sum() >= 8
        held = np.flatnonzero(one.active)
        for name in ('theta', 'sigma', 'noise'):
            a, b = getattr(one, name)[held], getattr(two, name)[held]
            error = np.abs(a - b).max(axis=tuple(range(1, a.ndim))) / np.maximum(
                np.abs(b).max(axis=tuple(range(1, b.ndim))), 1e-300)
            worst = max(worst, error.max())
        assert np.array_equal(one.updates, two.updates)
    assert np.array_equal(compiled.store.keys, reference.store.keys)
    rng = np.random.default_rng(2)
    motions = [geometry.random_transform(rng, 0.1, 0.03) for _ in range(5)]
    compared = 0
    for state in [s for f in frames[-20:] for s in f[0].values()]:
        for H in motions:
            try:
                expected = reference.predict(state, H)
            except ValueError:
                continue
            # Eq. 12's prediction divides by the depth ratio (1 + w2) / (1 + w1): where
            # it is far from 1 the prediction amplifies any difference in theta.
            theta = reference.parameters(state)[:, 24:]
            ratio = (1.0 + theta @ visuomotor.motion_features(H)) / (
                1.0 + theta @ visuomotor.PHI_IDENTITY)
            if np.any(np.abs(np.log(np.abs(ratio))) > np.log(1.5)):
                continue
            got = compiled.predict(state, H)
            worst = max(worst, np.abs(got - expected).max() / np.abs(expected).max())
            compared += 1
    print('%s, lambda %.2f %s: %d rank-1 updates, %d predictions, worst relative difference '
          '%.1e' % (mode, forgetting, forgetting_mode, total, compared, worst))
    assert compared > 0 and worst <= 1e-10


def test_bank_update_with_forgetting_equals_the_reference_over_many_blocks():
    rng = np.random.default_rng(8)
    for directional in (True, False):
        bank = VisuomotorLearner(mode='extended', forgetting=0.9, max_trace=np.inf, capacity=8,
                                 tilings=4, forgetting_mode='directional' if directional
                                 else 'exponential').banks[0]
        bank.start(np.arange(8), rng.normal(size=(8, 36)), np.stack([np.eye(36)] * 8))
        twin = copy.deepcopy(bank)
        for _ in range(20):
            rows = rng.normal(size=(8, 6, 36))
            rows[:, 5] = 0.0                        # padding
            e = rng.normal(size=(8, 6))
            e[:, 5] = 0.0
            assert bank.update(np.arange(8), rows, e) == 40
            for s in range(8):
                reference_rank1(twin, s, rows[s], e[s])
        for name in ('theta', 'sigma'):
            a, b = getattr(bank, name), getattr(twin, name)
            assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max()


@pytest.mark.parametrize('dim, k', [(36, 1), (36, 16), (36, 37), (3, 7), (45, 19)])
def test_bank_update_on_near_collinear_rows_equals_the_reference(dim, k):
    """The blocked kernel against row-by-row updates where the rows of a tile nearly coincide.

    Rows of one tile are near-identical in practice; the kernel's elimination
    on k x k numbers cancels there. Also one row, sub-blocks past 16 rows, an
    odd block, a dimension past one 40-column panel, and zero rows between.
    """
    rng = np.random.default_rng(11)
    worst = 0.0
    for mode in rls.FORGETTING_MODES:
        for lam in (1.0, 0.95):
            bank = rls.RLSBank(4, dim=dim, forgetting=lam, forgetting_mode=mode,
                               max_trace=np.inf)
            X = rng.normal(size=(3 * dim, dim))
            sigma0 = np.linalg.inv(X.T @ X)
            bank.start(np.arange(4), rng.normal(size=(4, dim)),
                       np.stack([0.5 * (sigma0 + sigma0.T)] * 4))
            twin = copy.deepcopy(bank)
            for spread in (1e-3, 1e-6, 1e-9):
                rows = rng.normal(size=(4, 1, dim)) + spread * rng.normal(size=(4, k, dim))
                rows[:, 2::5] = 0.0                 # padding between the rows
                e = np.where(rows.any(axis=2), rng.normal(size=(4, k)), 0.0)
                bank.update(np.arange(4), rows, e)
                for s in range(4):
                    reference_rank1(twin, s, rows[s], e[s])
            assert np.array_equal(bank.sigma, np.swapaxes(bank.sigma, 1, 2))
            for name in ('theta', 'sigma'):
                a, b = getattr(bank, name), getattr(twin, name)
                worst = max(worst, np.abs(a - b).max() / np.abs(b).max())
    print('near-collinear rows, p %d, blocks of %d: worst relative difference %.1e'
          % (dim, k, worst))
    assert worst <= 1e-10


def test_tile_keys_and_average_equal_their_references():
    rng = np.random.default_rng(9)
    coder = tiles.TileCoder((20.0, 30.0, 40.0, 50.0), tilings=7)
    states = rng.uniform(-2000, 2000, size=(200, 4))
    c = np.floor((states[:, None, :] + coder.offsets[None]) / coder.widths).astype(np.int64)
    c += tiles._BIAS
    expected = np.arange(7, dtype=np.int64)[None, :] << (4 * tiles._BITS)
    for d in range(4):
        expected = expected | (c[..., d] << ((3 - d) * tiles._BITS))
    assert np.array_equal(coder.keys(states), expected)
    values = rng.normal(size=(5, 7, 36))
    active = rng.uniform(size=(5, 7)) < 0.5
    active[0] = False
    weights = rng.uniform(0.1, 2.0, size=(5, 7))
    mean, count = tiles.tile_average(values, active, weights)
    w = active * weights
    with np.errstate(invalid='ignore'):
        reference = np.einsum('mnp,mn->mp', values, w) / w.sum(axis=1)[:, None]
    assert np.array_equal(count, active.sum(axis=1))
    assert np.isnan(mean[0]).all()
    assert np.allclose(mean[1:], reference[1:], rtol=1e-12, atol=0)
    assert kernels.tile_keys.signatures and kernels.tile_average.signatures


def reference_batch_solution(A, b, rcond):
    """Eq. 13 with Eq. 15 as numpy solves it: eigenvalues decide, the inverse by LU."""
    norms = np.linalg.norm(A, axis=-2)
    As = A / np.where(norms > 0.0, norms, 1.0)[:, None, :]
    normal = np.swapaxes(As, 1, 2) @ As
    w = np.linalg.eigvalsh(normal)
    ok = np.all(norms > 0.0, axis=1) & (w[:, 0] > rcond ** 2 * w[:, -1])
    inverse = np.linalg.inv(normal[ok])
    theta = (inverse @ (np.swapaxes(As[ok], 1, 2) @ b[ok][..., None]))[..., 0] / norms[ok]
    return theta, inverse / (norms[ok][:, :, None] * norms[ok][:, None, :]), ok, \
        w[:, 0] / (rcond ** 2 * w[:, -1])


def test_batch_solution_decides_and_solves_as_the_eigenvalue_reference():
    rng = np.random.default_rng(12)
    rcond = 2e-3
    # Rows of a shrinking direction: reciprocal conditions on both sides of rcond.
    A = rng.normal(size=(400, 96, 36)) * rng.uniform(0.1, 10.0, size=(400, 1, 36))
    A[..., 5] = A[..., 4] + np.geomspace(3e-4, 1.0, 400)[:, None] * rng.normal(size=(400, 96))
    A[::50, :, 7] = 0.0                                    # a zero column never bootstraps
    b = rng.normal(size=(400, 96))
    theta, sigma, ok = rls.batch_solution(A, b, rcond)
    expected_theta, expected_sigma, expected_ok, margin = reference_batch_solution(A, b, rcond)
    # Decisions: equal wherever the eigenvalues are not within rounding of the threshold.
    clear = np.abs(margin - 1.0) > 1e-9
    assert clear.sum() >= 390 and np.array_equal(ok[clear], expected_ok[clear])
    assert 100 <= ok.sum() <= 300, 'the problems straddle the threshold'
    states = kernels.solve_scaled(*kernels.scaled_normal_equations(A, b), rcond)[2]
    assert set(states.tolist()) == {-1, 0, 1}, 'every way of deciding is exercised'
    assert np.isnan(theta[~ok]).all() and np.isnan(sigma[~ok]).all()
    both = ok[expected_ok]
    error = max(np.abs(theta[ok] - expected_theta[both]).max() / np.abs(expected_theta).max(),
                np.abs(sigma[ok] - expected_sigma[both]).max() / np.abs(expected_sigma).max())
    print('batch solutions: %d of 400 conditioned, worst relative difference %.1e'
          % (ok.sum(), error))
    assert error <= 1e-10       # measured 1.4e-11 (condition numbers up to 1 / rcond^2)


def reference_refine(psi, phi, p1, p2, iterations):
    """Gauss-Newton on the prediction error as numpy did it, all tiles at once."""
    b, m = phi.shape[:2]

    def evaluate(t):
        predicted, J, D = visuomotor.ratio_prediction_jacobian(t[:, None, :], phi, p1)
        return (p2 - predicted).reshape(b, 2 * m), J.reshape(b, 2 * m, 36), D.min(axis=1)

    residual, J, depth = evaluate(psi)
    cost = np.einsum('bm,bm->b', residual, residual)
    for _ in range(iterations):
        normal = np.swapaxes(J, 1, 2) @ J
        normal += 1e-12 * np.trace(normal, axis1=1, axis2=2)[:, None, None] * np.eye(36)
        step = np.linalg.solve(normal, np.swapaxes(J, 1, 2) @ residual[..., None])[..., 0]
        r, Jc, Dc = evaluate(psi + step)
        better = np.einsum('bm,bm->b', r, r) < cost
        if not better.any():
            break
        psi = np.where(better[:, None], psi + step, psi)
        residual = np.where(better[:, None], r, residual)
        J = np.where(better[:, None, None], Jc, J)
        depth = np.where(better, Dc, depth)
        cost = np.where(better, np.einsum('bm,bm->b', r, r), cost)
    return psi, J, residual, cost, depth


def test_refine_ratio_equals_the_numpy_gauss_newton():
    rng = np.random.default_rng(13)
    rig = synthetic.SyntheticRig()
    E = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E, rig, n=8)
    tiles_, m = 8, 64
    phi = np.empty((tiles_, m, 12))
    p1 = np.empty((tiles_, m, 2))
    p2 = np.empty((tiles_, m, 2))
    for j in range(m):
        H = geometry.random_transform(rng, 0.1, 0.03)
        phi[:, j] = visuomotor.motion_features(H)
        before, _ = rig.project(E, targets)
        after, _ = rig.project(E @ H, targets)
        p1[:, j], p2[:, j] = before[:, :2] / 500.0, after[:, :2] / 500.0
    p2 += rng.normal(scale=1e-3, size=p2.shape)
    psi0, _, ok = rls.batch_solution(visuomotor.ratio_regressor(phi, p1, p2).reshape(
        tiles_, 2 * m, 36), (p2 - p1).reshape(tiles_, 2 * m), 1e-8)    # the bootstrap's start
    assert ok.all()
    samples = np.concatenate([phi, p1, p2], axis=-1)
    costs = [reference_refine(psi0, phi, p1, p2, n)[3] for n in range(4)]
    assert np.all(np.diff(costs, axis=0) < 0.0), 'every tile takes its first 3 steps'
    # Along the path the compiled steps equal numpy's ...
    worst = 0.0
    for a, b in zip(kernels.refine_ratio(psi0, samples, 3),
                    reference_refine(psi0, phi, p1, p2, 3)):
        worst = max(worst, np.abs(a - b).max() / np.abs(b).max())
    # ... (the 1e-10; measured 3e-13) and at the minimum, where whether a step of
    # rounding size lowers the error is itself rounding (psi may then differ by 1e-7 along
    # the flattest direction), so does the error reached (measured 3e-14).
    cost = kernels.refine_ratio(psi0, samples, 5)[3]
    expected = reference_refine(psi0, phi, p1, p2, 5)[3]
    print('Gauss-Newton: worst relative difference %.1e after 3 steps, %.1e in the error after '
          '5' % (worst, np.abs(cost - expected).max() / expected.max()))
    assert worst <= 1e-10 and np.abs(cost - expected).max() <= 1e-12 * expected.max()


def reference_due(slots, ticks, tick, max_block, max_delay, limit):
    """Return the deferral's due mask as numpy computes it (``PendingSamples.due``)."""
    if tick is None:
        due = np.ones(len(slots), dtype=bool)
    else:
        unique, inverse, counts = np.unique(slots, return_inverse=True, return_counts=True)
        oldest = np.full(len(unique), np.iinfo(np.int64).max)
        np.minimum.at(oldest, inverse, ticks)
        due = ((counts >= max_block) | (oldest <= tick - max_delay))[inverse]
    if limit is not None:
        due = np.flatnonzero(due)
        due = np.isin(np.arange(len(slots)),
                      due[np.argsort(ticks[due], kind='stable')[:max(limit // 2, 0)]])
    return due


def test_pending_due_equals_the_numpy_reference():
    rng = np.random.default_rng(21)
    some = 0
    for trial in range(300):
        k = int(rng.integers(0, 400))
        slots = rng.integers(0, int(rng.integers(1, 200)), size=k)
        ticks = rng.integers(0, 12, size=k)
        if trial % 2:
            ticks = np.sort(ticks)               # as the learner appends them
        tick = None if trial % 7 == 0 else 12
        limit = None if trial % 3 == 0 else int(rng.integers(-4, 2 * k + 4))
        max_block, max_delay = int(rng.integers(1, 9)), int(rng.integers(0, 6))
        pending = PendingSamples(slots, np.zeros((k, 16)), ticks)
        due = pending.due(tick, max_block, max_delay, limit)
        expected = reference_due(slots, ticks, tick, max_block, max_delay, limit)
        assert np.array_equal(due, expected)
        some += 0 < due.sum() < k
    print('pending_due: %d of 300 masks neither empty nor full' % some)
    assert some >= 200, some                        # measured 225


def test_group_slots_equals_a_stable_argsort():
    rng = np.random.default_rng(22)
    for trial in range(50):
        slots = rng.integers(0, int(rng.integers(1, 300)), size=int(rng.integers(0, 500)))
        order, unique, starts = kernels.group_slots(slots)
        expected = np.argsort(slots, kind='stable')
        assert np.array_equal(order, expected)
        first, index = np.unique(slots[expected], return_index=True)
        assert np.array_equal(unique, first)
        assert np.array_equal(starts, np.append(index, len(slots)))


def test_the_depth_ratio_normal_equations_equal_the_dense_ones_of_the_formed_rows():
    rng = np.random.default_rng(21)
    B, m = 60, 40
    U = rng.normal(size=(B, m, 12)) * rng.uniform(0.01, 1.0, size=(B, 1, 12))
    U[::7, :, 3] = 0.0                          # a zero column: x, y and c blocks of it
    points = rng.normal(size=(B, m, 2))
    b = rng.normal(size=(B, 2 * m))
    A = np.zeros((B, m, 2, 36))
    A[:, :, 0, :12] = U
    A[:, :, 1, 12:24] = U
    A[:, :, 0, 24:] = -points[:, :, 0, None] * U
    A[:, :, 1, 24:] = -points[:, :, 1, None] * U
    A = A.reshape(B, 2 * m, 36)
    for got, want in zip(kernels.scaled_ratio_normal_equations(U, points, b),
                         kernels.scaled_normal_equations(A, b)):
        assert np.abs(got - want).max() <= 1e-13 * np.abs(want).max()
    theta, sigma, ok = rls.ratio_batch_solution(U, points, b, 1e-3)
    expected_theta, expected_sigma, expected_ok = rls.batch_solution(A, b, 1e-3)
    assert np.array_equal(ok, expected_ok) and 0 < ok.sum() < B    # the zero columns fail
    error = [np.abs(x[ok] - y[ok]).max() / np.abs(y[ok]).max()
             for x, y in ((theta, expected_theta), (sigma, expected_sigma))]
    print('depth-ratio batch solutions: %d of %d conditioned, worst relative difference '
          '%.1e (theta), %.1e (Sigma)' % (ok.sum(), B, *error))
    assert max(error) <= 1e-10


def test_refine_ratio_returns_the_points_it_predicts():
    rng = np.random.default_rng(22)
    samples = np.concatenate([np.tile(visuomotor.PHI_IDENTITY, (3, 20, 1))
                              + rng.normal(scale=0.05, size=(3, 20, 12)),
                              rng.normal(scale=0.3, size=(3, 20, 4))], axis=-1)
    psi, J, residual, cost, depth, points = kernels.refine_ratio(
        rng.normal(scale=0.1, size=(3, 36)), samples, 2)
    assert np.allclose(points.reshape(3, 40), samples[:, :, 14:].reshape(3, 40) - residual,
                       rtol=0, atol=1e-14)
    assert np.array_equal(J[:, 0::2, 24:], -points[:, :, :1] * J[:, 0::2, :12])
