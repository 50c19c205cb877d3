"""Recursive least squares (Eqs. 13-16) against batch least squares."""

import numpy as np
import pytest

from visuomotor_ros.core import kernels, rls


def problem(rng, rows, dim=36, noise=0.0):
    A = rng.normal(size=(rows, dim))
    theta = rng.normal(size=dim)
    return A, theta, A @ theta + noise * rng.normal(size=rows)


def test_batch_solution_matches_lstsq_and_is_vectorised():
    rng = np.random.default_rng(0)
    As, bs = [], []
    for _ in range(5):
        A, _, b = problem(rng, 80, noise=0.1)
        As.append(A * rng.uniform(0.1, 10.0, size=36))
        bs.append(b)
    theta, sigma, ok = rls.batch_solution(np.stack(As), np.stack(bs), 1e-8)
    assert ok.all()
    for k in range(5):
        expected = np.linalg.lstsq(As[k], bs[k], rcond=None)[0]
        assert np.allclose(theta[k], expected, atol=1e-10)
        assert np.allclose(sigma[k], np.linalg.inv(As[k].T @ As[k]), rtol=1e-8, atol=1e-12)


def test_batch_solution_refuses_ill_conditioned_equations():
    rng = np.random.default_rng(1)
    A, _, b = problem(rng, 80)
    A[:, 5] = A[:, 4] * 2.0 + 1e-9 * rng.normal(size=80)
    theta, sigma, ok = rls.batch_solution(A, b, 1e-6)
    assert not ok and np.isnan(theta).all() and np.isnan(sigma).all()
    few = rls.batch_solution(A[:20], b[:20], 1e-6)[2]
    assert not few, 'fewer rows than parameters can never bootstrap'


@pytest.mark.parametrize('block', [1, 2, 5])
def test_bootstrap_then_rank1_updates_equal_batch_least_squares(block):
    rng = np.random.default_rng(2)
    A, _, b = problem(rng, 400, noise=0.3)
    bank = rls.RLSBank(3)
    theta0, sigma0, ok = rls.batch_solution(A[:50], b[:50], 1e-10)
    assert ok
    bank.start(np.array([1]), theta0[None], sigma0[None])
    count = 0
    for start in range(50, 400, block):
        rows = A[start:start + block]
        innovation = b[start:start + block] - rows @ bank.theta[1]
        count += bank.update(np.array([1]), rows[None], innovation[None])
    assert count == 350
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.allclose(bank.theta[1], expected, atol=1e-9)
    assert np.allclose(bank.sigma[1], np.linalg.inv(A.T @ A), rtol=1e-6, atol=1e-12)
    assert bank.updates[1] == 350
    assert not bank.active[0] and not bank.active[2]


def test_zero_rows_are_padding_and_slots_update_independently():
    rng = np.random.default_rng(3)
    bank = rls.RLSBank(2, dim=4)
    bank.start(np.array([0, 1]), np.zeros((2, 4)), np.stack([np.eye(4)] * 2))
    rows = np.zeros((2, 3, 4))
    rows[0, 0] = rng.normal(size=4)
    innovations = np.zeros((2, 3))
    innovations[0, 0] = 1.0
    assert bank.update(np.array([0, 1]), rows, innovations) == 1
    assert np.array_equal(bank.theta[1], np.zeros(4))
    assert np.array_equal(bank.sigma[1], np.eye(4))
    assert not np.array_equal(bank.theta[0], np.zeros(4))


def test_sigma_stays_symmetric_positive_definite_over_100000_updates():
    rng = np.random.default_rng(4)
    slots = np.arange(64)
    bank = rls.RLSBank(64)
    bank.start(slots, np.zeros((64, 36)), np.stack([np.eye(36) * 1e3] * 64))
    scales = rng.uniform(1e-3, 1e3, size=36)  # badly scaled regressors
    for _ in range(1563):
        rows = rng.normal(size=(64, 1, 36)) * scales
        bank.update(slots, rows, rng.normal(size=(64, 1)))
    assert bank.updates.sum() >= 100000
    assert np.array_equal(bank.sigma, np.swapaxes(bank.sigma, 1, 2))
    assert bank.min_eigenvalue(slots).min() > 0.0


def track_change(mode, forgetting, seed=5, dim=6):
    """Return the final parameter error after the truth flips at row 600 of 1200."""
    rng = np.random.default_rng(seed)
    bank = rls.RLSBank(1, dim=dim, forgetting=forgetting, max_trace=1e3, forgetting_mode=mode)
    bank.start(np.array([0]), np.zeros((1, dim)), np.eye(dim)[None])
    truth = np.ones(dim)
    for k in range(1200):
        if k == 600:
            truth = -np.ones(dim)
        row = rng.normal(size=(1, 1, dim))
        y = row[0, 0] @ truth + 0.01 * rng.normal()
        bank.update(np.array([0]), row, np.array([[y - row[0, 0] @ bank.theta[0]]]))
    return np.abs(bank.theta[0] - truth).max()


@pytest.mark.parametrize('mode, forgetting', [('exponential', 0.98), ('directional', 0.9)])
def test_forgetting_tracks_a_change(mode, forgetting):
    # Directional forgetting forgets 1 - lambda of the information along each row
    # only: with rows spread over 6 directions its memory is ~6 / (1 - lambda) rows.
    error = track_change(mode, forgetting)
    print('%s lambda %.2f: error %.2g after the change (no forgetting: %.2g)'
          % (mode, forgetting, error, track_change(mode, 1.0)))
    assert error < 0.05 < track_change(mode, 1.0)


def test_exponential_forgetting_stops_at_max_trace():
    dim = 6
    bank = rls.RLSBank(1, dim=dim, forgetting=0.9, max_trace=50.0, forgetting_mode='exponential')
    bank.start(np.array([0]), np.zeros((1, dim)), np.eye(dim)[None])
    row = np.zeros((1, 1, dim))
    row[0, 0, 0] = 1.0
    for _ in range(500):
        bank.update(np.array([0]), row, np.zeros((1, 1)))
    assert np.trace(bank.sigma[0]) < 50.0 / 0.9 ** 1 + 1.0


def test_directional_forgetting_forgets_only_excited_directions():
    # One direction excited by unit rows: its information settles at 1 / (1 - lambda);
    # the five others keep theirs exactly (no wind-up), with no guard at all.
    dim, lam = 6, 0.9
    bank = rls.RLSBank(1, dim=dim, forgetting=lam, max_trace=np.inf)
    bank.start(np.array([0]), np.zeros((1, dim)), 0.5 * np.eye(dim)[None])
    row = np.zeros((1, 4, dim))
    row[0, :, 0] = 1.0
    for _ in range(200):
        bank.update(np.array([0]), row, np.zeros((1, 4)))
    information = np.linalg.inv(bank.sigma[0])
    assert abs(information[0, 0] - 1.0 / (1.0 - lam)) < 1e-9
    assert np.allclose(information[1:, 1:], 2.0 * np.eye(dim - 1), rtol=0, atol=1e-9)


@pytest.mark.parametrize('mode', rls.FORGETTING_MODES)
def test_a_block_of_k_rows_equals_k_rank1_updates_with_forgetting(mode):
    rng = np.random.default_rng(6)
    dim = 36
    A = rng.normal(size=(16, dim))
    e = rng.normal(size=16)
    X = rng.normal(size=(80, dim))
    sigma0 = np.linalg.inv(X.T @ X)
    sigma0 = 0.5 * (sigma0 + sigma0.T)
    banks = [rls.RLSBank(1, dim=dim, forgetting=0.9, forgetting_mode=mode, max_trace=np.inf)
             for _ in range(2)]
    for bank in banks:
        bank.start(np.array([0]), np.zeros((1, dim)), sigma0[None])
    banks[0].update(np.array([0]), A[None], e[None])
    for i in range(16):   # one row at a time, innovation at the current theta
        innovation = e[i] - A[i] @ banks[1].theta[0]
        banks[1].update(np.array([0]), A[None, i:i + 1], np.array([[innovation]]))
    for name in ('theta', 'sigma'):
        a, b = getattr(banks[0], name)[0], getattr(banks[1], name)[0]
        assert np.abs(a - b).max() <= 1e-10 * np.abs(b).max()


def test_update_refuses_bad_input_and_leaves_the_bank_unchanged():
    bank = rls.RLSBank(3, dim=4)
    bank.start(np.array([0, 1]), np.zeros((2, 4)), np.stack([np.eye(4)] * 2))
    rows = np.ones((1, 2, 4))
    e = np.zeros((1, 2))
    bad = [(np.array([0]), np.full((1, 2, 4), np.nan), e, 'NaN'),
           (np.array([0]), rows, np.array([[np.inf, 0.0]]), 'NaN'),
           (np.array([0]), np.ones((1, 2, 5)), e, 'shape'),
           (np.array([0, 0]), np.ones((2, 2, 4)), np.zeros((2, 2)), 'distinct'),
           (np.array([3]), rows, e, 'range'),
           (np.array([-1]), rows, e, 'range'),
           (np.array([2]), rows, e, 'bootstrapped'),
           (np.array([0.5]), rows, e, 'integers')]
    # Two faults at once: the one checked first is told (slots, then rows, then innovations).
    bad += [(np.array([3]), np.ones((1, 2, 5)), e, 'range'),
            (np.array([2]), np.full((1, 2, 4), np.nan), e, 'bootstrapped'),
            (np.array([0]), np.full((1, 2, 4), np.nan), np.array([[np.nan, 0.0]]), 'rows'),
            (np.array([0]), rows, np.array([[np.nan, 0.0]]), 'innovations')]
    books = [getattr(bank, name).copy() for name in ('noise', 'updates', 'fast', 'quiet')]
    for slots, A, innovation, match in bad:
        with pytest.raises(ValueError, match=match):
            bank.update(slots, A, innovation)
    assert np.array_equal(bank.theta[:2], np.zeros((2, 4)))
    assert np.array_equal(bank.sigma[:2], np.stack([np.eye(4)] * 2))
    for before, name in zip(books, ('noise', 'updates', 'fast', 'quiet')):
        assert np.array_equal(getattr(bank, name), before), name


def test_update_books_the_rows_and_alarms_as_the_kernel_and_record_do():
    """update()'s one compiled call: the same bank as kernels.bank_update then record()."""
    rng = np.random.default_rng(12)
    banks = [rls.RLSBank(40, dim=6, change_threshold=3.0, change_cooldown=8) for _ in range(2)]
    for bank in banks:
        bank.start(np.arange(40), np.zeros((40, 6)), np.stack([np.eye(6)] * 40))
    alarms = 0
    for k in range(60):
        slots = rng.choice(40, 12, replace=False)
        A = rng.normal(size=(12, 3, 6))
        A[rng.random((12, 3)) < 0.2] = 0.0                          # padding rows
        noise = 0.01 if k < 30 else 1.0                             # a change half-way
        e = rng.normal(0.0, noise, (12, 3)) * np.any(A != 0.0, axis=2)
        applied = banks[0].update(slots, A, e)
        ordered = np.ascontiguousarray(slots, dtype=np.int64)
        live, square, bad = kernels.bank_update(banks[1].theta, banks[1].sigma, ordered, A, e,
                                                *banks[1].forgetting_arguments())
        assert applied == banks[1].record(ordered, live, square, bad)
        assert np.array_equal(banks[0].last_alarms, banks[1].last_alarms)
        alarms += len(banks[0].last_alarms)
    print('\n%d alarms over 60 updates' % alarms)
    assert alarms > 0 and banks[0].alarms == banks[1].alarms == alarms
    for name in ('theta', 'sigma', 'noise', 'updates', 'fast', 'quiet'):
        assert np.array_equal(getattr(banks[0], name), getattr(banks[1], name)), name


def test_covariance_reset_keeps_parameters_and_only_touches_active_slots():
    bank = rls.RLSBank(3, dim=4)
    bank.start(np.array([0]), np.ones((1, 4)), np.eye(4)[None] * 1e-6)
    bank.reset_covariance(np.array([0, 1]), 5.0)
    assert np.array_equal(bank.sigma[0], 5.0 * np.eye(4))
    assert np.array_equal(bank.theta[0], np.ones(4))
    assert np.array_equal(bank.sigma[1], np.zeros((4, 4)))


def test_bad_forgetting_factor_is_refused():
    with pytest.raises(ValueError, match='forgetting'):
        rls.RLSBank(2, forgetting=1.5)
    with pytest.raises(ValueError, match='forgetting'):
        rls.RLSBank(2, forgetting=0.0)
