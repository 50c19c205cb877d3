"""Tile coding (Eqs. 17-18) and the sparse tile store."""

import numpy as np
import pytest

from visuomotor_ros.core import tiles


def test_offsets_spread_over_the_tile_in_every_dimension():
    coder = tiles.TileCoder((32, 32, 32, 32), 32)
    for d in range(4):
        assert len(np.unique(coder.offsets[:, d])) == 32
    assert coder.offsets.min() >= 0.0 and coder.offsets.max() < 32.0


def test_each_tiling_holds_the_state_in_exactly_one_tile():
    rng = np.random.default_rng(0)
    coder = tiles.TileCoder((32, 24, 40, 16), 8)
    states = rng.uniform(0, 640, size=(50, 4))
    c = coder.coordinates(states)
    low = c * coder.widths - coder.offsets
    assert np.all(low <= states[:, None, :]) and np.all(states[:, None, :] < low + coder.widths)
    keys = coder.keys(states)
    tiling, decoded = tiles.TileCoder.decode(keys)
    assert np.array_equal(decoded, c)
    assert np.array_equal(tiling, np.broadcast_to(np.arange(8), keys.shape))


def test_nearby_states_share_tiles_in_proportion_to_their_distance():
    coder = tiles.TileCoder((32, 32, 32, 32), 32)
    s = np.array([[300.0, 200.0, 280.0, 200.0]])
    for shift in (0, 1, 5, 16, 31, 32, 40):
        t = s + np.array([[shift, 0.0, 0.0, 0.0]])
        shared = np.sum(coder.keys(s)[0] == coder.keys(t)[0])
        assert shared == max(32 - shift, 0)


def test_coder_rejects_bad_settings_and_states():
    with pytest.raises(ValueError, match='positive'):
        tiles.TileCoder((32, 0, 32, 32), 4)
    with pytest.raises(ValueError, match='tilings'):
        tiles.TileCoder((32,) * 4, 0)
    coder = tiles.TileCoder()
    with pytest.raises(ValueError, match='NaN'):
        coder.keys(np.array([[np.nan, 1, 2, 3]]))
    with pytest.raises(ValueError, match='range'):
        coder.keys(np.array([[1e9, 1, 2, 3]]))
    with pytest.raises(ValueError, match='shape'):
        coder.keys(np.zeros((2, 3)))


def test_store_acquires_finds_and_evicts_the_least_recently_used():
    store = tiles.TileStore(4)
    slots, created = store.acquire(np.array([10, 11]), tick=1)
    assert len(created) == 2 and len(store) == 2
    assert np.array_equal(store.find(np.array([11, 10, 99])), [slots[1], slots[0], -1])
    store.acquire(np.array([12, 13]), tick=2)
    store.acquire(np.array([10]), tick=3)          # 10 is used again: 11 is now the oldest
    slots, created = store.acquire(np.array([14, 12]), tick=4)
    assert len(created) == 1 and store.evictions == 1
    assert store.find(np.array([11]))[0] == -1
    assert np.all(store.find(np.array([10, 12, 13, 14])) >= 0)
    assert len(store) == 4


def test_store_never_evicts_what_the_request_uses():
    store = tiles.TileStore(3)
    store.acquire(np.array([1, 2, 3]), tick=1)
    slots, created = store.acquire(np.array([1, 2, 4]), tick=2)
    assert store.find(np.array([3]))[0] == -1 and np.all(slots >= 0)
    with pytest.raises(ValueError, match='at most 3'):
        store.acquire(np.array([5, 6, 7, 8]), tick=3)


def test_store_state_round_trip():
    store = tiles.TileStore(5)
    store.acquire(np.array([7, 8, 9]), tick=4)
    copy = tiles.TileStore(5)
    copy.restore(**store.state())
    assert np.array_equal(copy.find(np.array([7, 8, 9, 1])), store.find(np.array([7, 8, 9, 1])))
    with pytest.raises(ValueError, match='capacity'):
        tiles.TileStore(6).restore(**store.state())


def test_tile_average_is_eq_18_over_active_tiles():
    values = np.arange(12.0).reshape(4, 3)
    mean, count = tiles.tile_average(values, np.array([True, False, True, False]))
    assert count == 2 and np.allclose(mean, (values[0] + values[2]) / 2)
    mean, count = tiles.tile_average(values, np.zeros(4, dtype=bool))
    assert count == 0 and np.isnan(mean).all()
    mean, _ = tiles.tile_average(values, np.ones(4, dtype=bool), weights=np.array([1, 0, 0, 3]))
    assert np.allclose(mean, (values[0] + 3 * values[3]) / 4)


@pytest.mark.parametrize('tilings', range(1, 65))
def test_offsets_are_distinct_along_every_axis(tilings):
    coder = tiles.TileCoder((32.0, 24.0, 40.0, 16.0), tilings)
    for d in range(4):
        assert len(np.unique(coder.offsets[:, d])) == tilings, 'axis %d' % d
    assert np.all((coder.offsets >= 0.0) & (coder.offsets < coder.widths))
    if np.gcd(tilings, 105) == 1:   # the paper's 32 and every N coprime to 3, 5, 7: unchanged
        assert tiles.displacements(tilings).tolist() == [1, 3, 5, 7]
