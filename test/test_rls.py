"""Recursive least squares (Eqs. 13-16) against batch least squares."""

import numpy as np
import pytest

from visuomotor_ros.core import rls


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


def test_forgetting_tracks_a_change_and_does_not_wind_up():
    rng = np.random.default_rng(5)
    dim = 6
    results = {}
    for forgetting in (1.0, 0.98):
        bank = rls.RLSBank(1, dim=dim, forgetting=forgetting, max_trace=1e3)
        bank.start(np.array([0]), np.zeros((1, dim)), np.eye(dim)[None])
        truth = np.ones(dim)
        for k in range(1200):
            if k == 600:
                truth = -np.ones(dim)
            row = rng.normal(size=(1, 1, dim))
            y = row[0, 0] @ truth + 0.01 * rng.normal()
            bank.update(np.array([0]), row, np.array([[y - row[0, 0] @ bank.theta[0]]]))
        results[forgetting] = np.abs(bank.theta[0] - truth).max()
    assert results[0.98] < 0.05 < results[1.0]
    # No excitation at all: forgetting stops once the trace passes max_trace.
    bank = rls.RLSBank(1, dim=dim, forgetting=0.9, max_trace=50.0)
    bank.start(np.array([0]), np.zeros((1, dim)), np.eye(dim)[None])
    row = np.zeros((1, 1, dim))
    row[0, 0, 0] = 1.0
    for _ in range(500):
        bank.update(np.array([0]), row, np.zeros((1, 1)))
    assert np.trace(bank.sigma[0]) < 50.0 / 0.9 ** 1 + 1.0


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
