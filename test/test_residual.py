"""The hybrid's image residual field (core.residual): a smooth B-spline fit of the residuals."""

import numpy as np
import pytest

from visuomotor_ros.core.residual import (central_differences, fixed_point, ImageResidual,
                                          TileResidual)

SIZE = (640, 480)


def warp(points):
    """Return a smooth 1 px warp per camera (periods 256 px along u, 240 px along v), (n, 4)."""
    a, b = 2.0 * np.pi / 256.0, 2.0 * np.pi / 240.0
    out = np.empty_like(points)
    for c, phase in enumerate((0.4, 1.7)):
        u, v = points[:, 2 * c], points[:, 2 * c + 1]
        out[:, 2 * c] = np.sin(a * u + phase) * np.cos(b * v + 0.3)
        out[:, 2 * c + 1] = np.cos(a * u + 0.8) * np.sin(b * v + phase)
    return out


def sample(rng, n, low=(0.0, 0.0), high=SIZE):
    """Stereo points (n, 4) uniform in a box of both images."""
    return np.column_stack([rng.uniform(low[0], high[0], n), rng.uniform(low[1], high[1], n),
                            rng.uniform(low[0], high[0], n), rng.uniform(low[1], high[1], n)])


def test_the_field_learns_a_smooth_warp_and_its_differences():
    rng = np.random.default_rng(3)
    field = ImageResidual(SIZE)
    points = sample(rng, 1200, (80.0, 60.0), (560.0, 420.0))
    field.update(points, warp(points) + rng.normal(0.0, 0.1, points.shape))
    tests = sample(np.random.default_rng(4), 400, (100.0, 80.0), (540.0, 400.0))
    error = np.abs(field.offset(tests) - warp(tests)).mean()
    # Differences over 60 px: what the prediction of a motion needs.
    moved = tests + np.array([60.0, -40.0, 50.0, 30.0])
    difference = np.abs((field.offset(moved) - field.offset(tests))
                        - (warp(moved) - warp(tests))).mean()
    print('\nwarp of 1 px: field error %.4f px, of its 60 px differences %.4f px'
          % (error, difference))
    # Measured 0.0299 and 0.0619 px; margin 0.02 px (the warp's mean |w| is 0.4 px, of its
    # differences 0.5 px).
    assert error < 0.05 and difference < 0.082
    # Its local affine map: the Jacobian equals the warp's to a few per cent of its 0.025 max.
    step = np.zeros(4)
    step[0] = 1e-3
    expected = (warp(tests + step) - warp(tests - step))[:, 0] / 2e-3
    assert np.abs(field.jacobian(tests)[:, 0, 0, 0] - expected).mean() < 0.003


def offset_reference(field, points):
    """Numpy :meth:`ImageResidual.offset` (the compiled kernel's reference), (n, 4)."""
    out = np.zeros_like(points)
    for c, (coef, inverse, s2) in enumerate(field._solve()):
        h = field.width
        u = np.clip(points[:, 2 * c], 0.0, field.image_size[0] - 1.0) / h
        v = np.clip(points[:, 2 * c + 1], 0.0, field.image_size[1] - 1.0) / h
        iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)

        def weights(t):
            return np.column_stack([(1 - t) ** 3, 3 * t ** 3 - 6 * t ** 2 + 4,
                                    -3 * t ** 3 + 3 * t ** 2 + 3 * t + 1, t ** 3]) / 6.0
        w = (weights(v - iv)[:, :, None] * weights(u - iu)[:, None, :]).reshape(-1, 16)
        four = np.arange(4)
        cols = ((iv[:, None, None] + four[:, None]) * field.grid[1]
                + iu[:, None, None] + four[None, :]).reshape(-1, 16)
        B = np.zeros((len(points), field.size))
        np.put_along_axis(B, cols, w, axis=1)
        delta = B @ coef
        variance = s2 * np.einsum('ni,ij,nj->n', B, inverse, B)
        size = (delta ** 2).sum(axis=1)
        keep = np.maximum(0.0, 1.0 - 2.0 * variance / np.where(size > 0, size, 1.0))
        out[:, 2 * c:2 * c + 2] = delta * np.where(size > 0.0, keep, 0.0)[:, None]
    return out


def test_the_compiled_field_equals_the_numpy_reference():
    """Inside, on the border, outside (clamped) the images; a warp and pure noise."""
    rng = np.random.default_rng(8)
    reached = 0
    for trial in range(6):
        field = ImageResidual(SIZE, width=(64.0, 48.0, 100.0)[trial % 3])
        points = sample(rng, 600)
        residual = rng.normal(0.0, 0.1, points.shape) + (warp(points) if trial < 4 else 0.0)
        field.update(points, residual)
        tests = np.vstack([sample(rng, 300, (-50.0, -50.0), (700.0, 530.0)),
                           [[0.0, 0.0, 639.0, 479.0], [639.0, 479.0, 0.0, 0.0]]])
        compiled, reference = field.offset(tests), offset_reference(field, tests)
        scale = np.abs(reference).max()
        assert np.all(np.abs(compiled - reference) <= 1e-12 * max(scale, 1e-300))
        reached += int(np.count_nonzero(reference))
    print('offsets compared: %d non-zero of %d' % (reached, 6 * 302 * 4))
    assert reached >= 0.5 * 4 * 302 * 4   # the 4 warped fields are not shrunk to 0


def test_a_field_of_pure_noise_stays_near_zero():
    rng = np.random.default_rng(5)
    field = ImageResidual(SIZE)
    points = sample(rng, 1200)
    field.update(points, rng.normal(0.0, 0.1, points.shape))
    size = np.abs(field.offset(sample(np.random.default_rng(6), 400)))
    print('\nnoise of 0.1 px: field mean %.4f px, largest %.4f px' % (size.mean(), size.max()))
    # Measured mean 0.0042 px, largest 0.0914 px (at a border with few samples); margins
    # 0.005 and 0.05 px.
    assert size.mean() < 0.0092 and size.max() < 0.142


def test_nothing_learned_is_no_offset_and_a_downweighted_field_keeps_its_shape():
    field = ImageResidual(SIZE)
    points = sample(np.random.default_rng(7), 50)
    assert np.array_equal(field.offset(points), np.zeros_like(points))
    assert np.array_equal(field.correct(points), points)
    field.update(points, np.tile([0.5, -0.3, 0.2, 0.4], (50, 1)))
    before = field.offset(points)
    weight = field.weight.sum()
    field.downweight(0.1)
    assert field.weight.sum() == pytest.approx(0.1 * weight)
    assert np.all(np.abs(field.offset(points)) <= np.abs(before) + 1e-12)
    model = field.correct(points)
    assert np.allclose(model + field.offset(model), points, atol=1e-6)


def test_compiled_correct_is_the_fixed_point_of_offset_and_remembers_only_its_fit():
    """Bit for bit the iteration ``x_m = observed - offset(x_m)``; a copy; refit: recomputed."""
    rng = np.random.default_rng(9)
    field = ImageResidual(SIZE)
    points = sample(rng, 200)
    field.update(points, warp(points))
    observed = sample(rng, 30)
    for iterations in (0, 1, 3, 5):
        want = fixed_point(field.offset, observed, iterations)
        got = field.correct(observed, iterations)
        assert np.array_equal(got, want)
    # the compiled Jacobian: central differences of offset, bit for bit
    assert np.array_equal(field.jacobian(observed),
                          central_differences(field.offset, observed, 0.1 * field.width))
    first = field.correct(observed)
    before = first.copy()
    first[:] = 0.0                                    # the caller's copy
    assert np.array_equal(field.correct(observed), before)
    field.update(points[:20], 2.0 * warp(points[:20]))
    assert np.array_equal(field.correct(observed), fixed_point(field.offset, observed, 3))
    moved = np.abs(field.correct(observed) - before).max()
    print('\nthe refit moved the corrected points by up to %.3g px' % moved)
    assert moved > 1e-3


def test_state_round_trips_and_a_format_2_tile_field_loads_as_then():
    rng = np.random.default_rng(8)
    points = sample(rng, 300)
    residuals = warp(points)
    field = ImageResidual(SIZE)
    field.update(points, residuals)
    again = ImageResidual(SIZE)
    again.restore(field.state())
    assert np.array_equal(again.offset(points), field.offset(points))
    tiles = TileResidual(SIZE, 32.0, 16, 2.0)
    tiles.update(points, residuals)
    loaded = ImageResidual(SIZE, legacy=(32.0, 16, 2.0))
    loaded.restore(tiles.state())
    assert np.array_equal(loaded.offset(points), tiles.offset(points))
    assert sorted(loaded.state()) == sorted(tiles.state())
    loaded.reset()
    assert sorted(loaded.state()) == sorted(field.state())


def test_bad_settings_and_arrays_are_refused():
    for bad in ({'width': 0.0}, {'smoothing': -1.0}, {'prior_weight': 0.0},
                {'forgetting': 1.5}):
        with pytest.raises(ValueError):
            ImageResidual(SIZE, **bad)
    field = ImageResidual(SIZE)
    with pytest.raises(ValueError):
        field.update(np.full((1, 4), np.nan), np.zeros((1, 4)))
    state = field.state()
    state['normal'] = state['normal'][:, :3]
    with pytest.raises(ValueError):
        field.restore(state)
    state = field.state()
    state['moment'][0, 0, 0] = np.inf
    with pytest.raises(ValueError):
        field.restore(state)
